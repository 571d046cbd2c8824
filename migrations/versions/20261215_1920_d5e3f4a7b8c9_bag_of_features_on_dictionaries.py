"""the HKS bag-of-features of a shape without boundary, beside its dictionary (nullable: NULL before it existed)

Revision ID: d5e3f4a7b8c9
Revises: c4d2e3f6a7b8
Create Date: 2026-12-15 19:20:00+00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "d5e3f4a7b8c9"
down_revision: str | None = "c4d2e3f6a7b8"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("dictionaries") as batch:
        batch.add_column(sa.Column("bof", sa.LargeBinary(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("dictionaries") as batch:
        batch.drop_column("bof")
