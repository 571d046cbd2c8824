"""the HKS bag-of-features of a shape's partial version, beside its own (nullable: NULL before it existed)

Revision ID: d1e9f0a3b4c5
Revises: c0d8e9f2a3b4
Create Date: 2026-12-25 12:00:00+00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "d1e9f0a3b4c5"
down_revision: str | None = "c0d8e9f2a3b4"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("dictionaries") as batch:
        batch.add_column(sa.Column("version_bof", sa.LargeBinary(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("dictionaries") as batch:
        batch.drop_column("version_bof")
