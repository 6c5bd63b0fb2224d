"""The first store: segments, pairs and labels, one answer per pair and annotator.

Revision ID: 0001
Revises:
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "segments",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("env", sa.String(32), nullable=False),
        sa.Column("episode", sa.Integer, nullable=False),
        sa.Column("start_step", sa.Integer, nullable=False),
        sa.Column("num_steps", sa.Integer, nullable=False),
        sa.Column("task_return", sa.Float, nullable=False),
        sa.Column("payload", sa.LargeBinary, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_table(
        "pairs",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("segment_1_id", sa.Integer, sa.ForeignKey("segments.id"), nullable=False),
        sa.Column("segment_2_id", sa.Integer, sa.ForeignKey("segments.id"), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_table(
        "labels",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("pair_id", sa.Integer, sa.ForeignKey("pairs.id"), nullable=False),
        sa.Column("annotator", sa.String(128), nullable=False),
        sa.Column("preference", sa.String(8), nullable=False),
        sa.Column("p_left", sa.Float, nullable=True),
        sa.Column("shown_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("answered_at", sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint("pair_id", "annotator", name="one_label_per_annotator"),
        sa.CheckConstraint("preference IN ('left', 'right', 'equal', 'skip')", name="known_preference"),
    )
    op.create_index("ix_labels_pair_id", "labels", ["pair_id"])
