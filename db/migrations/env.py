"""Alembic's environment for the store: ``db.migrate`` hands it an open connection in
``config.attributes["connection"]``; batch mode lets SQLite rebuild a table where it cannot ALTER it.

A new revision (a change to ``db/models.py``): ``alembic -c db/migrations/alembic.ini revision -m "what"``
with ``DIPPER_DATABASE_URL`` pointing at a store at the current head, then write its ``upgrade``.
"""

from __future__ import annotations

from alembic import context

from db.models import Base

connection = context.config.attributes.get("connection")
if connection is None:  # the alembic command line: a connection of its own to DIPPER_DATABASE_URL
    import os

    from sqlalchemy import create_engine

    url = os.environ.get("DIPPER_DATABASE_URL")
    if not url:
        raise SystemExit("set DIPPER_DATABASE_URL to the store to work on, e.g. sqlite:///runs/x/dipper.db")
    with create_engine(url).connect() as connection:
        context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True)
        with context.begin_transaction():
            context.run_migrations()
else:
    context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()
