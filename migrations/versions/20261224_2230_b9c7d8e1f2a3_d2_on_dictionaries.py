"""the D2 shape distribution of a shape and of its partial version, beside its other global descriptors (nullable:
NULL before they existed)

Revision ID: b9c7d8e1f2a3
Revises: a8b6c7d0e1f2
Create Date: 2026-12-24 22:30:00+00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "b9c7d8e1f2a3"
down_revision: str | None = "a8b6c7d0e1f2"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("dictionaries") as batch:
        batch.add_column(sa.Column("d2", sa.LargeBinary(), nullable=True))
        batch.add_column(sa.Column("version_d2", sa.LargeBinary(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("dictionaries") as batch:
        batch.drop_column("version_d2")
        batch.drop_column("d2")
