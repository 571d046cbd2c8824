"""each shape's neighbour links under the complete ranking, beside its dictionary (nullable: NULL until
`sparseshape relink` links it)

Revision ID: c0d8e9f2a3b4
Revises: b9c7d8e1f2a3
Create Date: 2026-12-25 09:00:00+00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "c0d8e9f2a3b4"
down_revision: str | None = "b9c7d8e1f2a3"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("dictionaries") as batch:
        batch.add_column(sa.Column("links", sa.LargeBinary(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("dictionaries") as batch:
        batch.drop_column("links")
