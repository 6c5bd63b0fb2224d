"""``--max-pairs-waiting``: a pair the trainer retired keeps its row with ``retired_at``.

Revision ID: 0003
Revises: 0002
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

RETIRED = sa.text("retired_at IS NOT NULL")


def upgrade() -> None:
    op.add_column("pairs", sa.Column("retired_at", sa.DateTime(timezone=True), nullable=True))
    op.create_index("retired_pairs", "pairs", ["retired_at"], sqlite_where=RETIRED, postgresql_where=RETIRED)
