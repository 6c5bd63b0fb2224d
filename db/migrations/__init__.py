"""Alembic's environment and revisions of the store's schema (``db.migrate`` runs them)."""
