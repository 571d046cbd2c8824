"""the log-covariance of a shape's descriptors and of its partial version's, beside its other global descriptors
(nullable: NULL before they existed)

Revision ID: a8b6c7d0e1f2
Revises: f7a5b6c9d0e1
Create Date: 2026-12-24 19:30:00+00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "a8b6c7d0e1f2"
down_revision: str | None = "f7a5b6c9d0e1"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("dictionaries") as batch:
        batch.add_column(sa.Column("covariance", sa.LargeBinary(), nullable=True))
        batch.add_column(sa.Column("version_covariance", sa.LargeBinary(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("dictionaries") as batch:
        batch.drop_column("version_covariance")
        batch.drop_column("covariance")
