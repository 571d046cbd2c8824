"""the Shape-DNA of a shape without boundary, beside its bag-of-features (nullable: NULL before it existed)

Revision ID: f7a5b6c9d0e1
Revises: e6f4a5b8c9d0
Create Date: 2026-12-22 03:20:00+00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "f7a5b6c9d0e1"
down_revision: str | None = "e6f4a5b8c9d0"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("dictionaries") as batch:
        batch.add_column(sa.Column("shape_dna", sa.LargeBinary(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("dictionaries") as batch:
        batch.drop_column("shape_dna")
