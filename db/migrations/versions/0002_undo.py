"""Undo: a label keeps its row with ``retracted_at``; one *standing* answer per pair and annotator.

The table-level UNIQUE (pair_id, annotator) would forbid answering an undone pair again, and SQLite
cannot drop a constraint: batch mode rebuilds the table (new table, copy, drop, rename; ids kept).

Revision ID: 0002
Revises: 0001
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

NOT_RETRACTED = sa.text("retracted_at IS NULL")
RETRACTED = sa.text("retracted_at IS NOT NULL")


def upgrade() -> None:
    with op.batch_alter_table("labels") as batch:
        batch.add_column(sa.Column("retracted_at", sa.DateTime(timezone=True), nullable=True))
        batch.drop_constraint("one_label_per_annotator", type_="unique")
    op.create_index("one_label_per_annotator", "labels", ["pair_id", "annotator"], unique=True,
                    sqlite_where=NOT_RETRACTED, postgresql_where=NOT_RETRACTED)
    op.create_index("retracted_labels", "labels", ["retracted_at"], sqlite_where=RETRACTED, postgresql_where=RETRACTED)
