"""the vertex count a shape was simplified from to fit the compute budget (issue 16; NULL: described as uploaded)

Revision ID: e6f4a5b8c9d0
Revises: d5e3f4a7b8c9
Create Date: 2026-12-16 12:00:00+00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "e6f4a5b8c9d0"
down_revision: str | None = "d5e3f4a7b8c9"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("shapes") as batch:
        batch.add_column(sa.Column("simplified_from_vertices", sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("shapes") as batch:
        batch.drop_column("simplified_from_vertices")
