"""Pairs on demand: one row says when an annotator last asked for a pair and got none.

Revision ID: 0004
Revises: 0003
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "demand",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("wanted_at", sa.DateTime(timezone=True), nullable=False),
    )
