"""the angle–distance shape distribution replaces D2: new columns, the D2 histograms dropped (NULL: `sparseshape
reindex` fills them, each shape's own from its stored mesh)

Revision ID: e2f0a1b4c5d6
Revises: d1e9f0a3b4c5
Create Date: 2026-12-25 15:00:00+00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "e2f0a1b4c5d6"
down_revision: str | None = "d1e9f0a3b4c5"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # the same 32 bytes mean another histogram: a D2 row read as an angle–distance one would rank silently wrong
    with op.batch_alter_table("dictionaries") as batch:
        batch.add_column(sa.Column("distribution", sa.LargeBinary(), nullable=True))
        batch.add_column(sa.Column("version_distribution", sa.LargeBinary(), nullable=True))
        batch.drop_column("d2")
        batch.drop_column("version_d2")


def downgrade() -> None:
    with op.batch_alter_table("dictionaries") as batch:
        batch.add_column(sa.Column("d2", sa.LargeBinary(), nullable=True))
        batch.add_column(sa.Column("version_d2", sa.LargeBinary(), nullable=True))
        batch.drop_column("distribution")
        batch.drop_column("version_distribution")
