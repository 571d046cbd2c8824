"""one index for the search index's poll: ready shapes of a params version, by updated_at

Revision ID: c4d2e3f6a7b8
Revises: b3c1d2e4f5a6
Create Date: 2026-12-12 11:35:00+00:00
"""

from collections.abc import Sequence

from alembic import op

revision: str = "c4d2e3f6a7b8"
down_revision: str | None = "b3c1d2e4f5a6"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_index("ix_shapes_status_params_version_updated_at", "shapes", ["status", "params_version", "updated_at"])


def downgrade() -> None:
    op.drop_index("ix_shapes_status_params_version_updated_at", table_name="shapes")
