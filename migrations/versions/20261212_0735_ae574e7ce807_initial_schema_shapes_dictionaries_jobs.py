"""initial schema: shapes, dictionaries, jobs

Revision ID: ae574e7ce807
Revises: (none)
Create Date: 2026-12-12 07:35:07.093732+00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "ae574e7ce807"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "shapes",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("name", sa.String(length=255), nullable=False),
        sa.Column("label", sa.String(length=255), nullable=True),
        sa.Column("metadata", sa.JSON(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("filename", sa.String(length=255), nullable=False),
        sa.Column("format", sa.String(length=16), nullable=False),
        sa.Column("size_bytes", sa.Integer(), nullable=False),
        sa.Column("file_key", sa.String(length=64), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("n_vertices", sa.Integer(), nullable=True),
        sa.Column("n_faces", sa.Integer(), nullable=True),
        sa.Column("n_descriptors", sa.Integer(), nullable=True),
        sa.Column("area", sa.Float(), nullable=True),
        sa.Column("boundary_vertices_excluded", sa.Integer(), nullable=True),
        sa.Column("components_removed", sa.Integer(), nullable=True),
        sa.Column("training_error", sa.Float(), nullable=True),
        sa.Column("params_version", sa.String(length=64), nullable=True),
        sa.Column("timings", sa.JSON(), nullable=True),
        sa.Column("descriptors_key", sa.String(length=64), nullable=True),
        sa.Column("mesh_key", sa.String(length=64), nullable=True),
        sa.Column("thumbnail_key", sa.String(length=64), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("updated_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_shapes")),
        sa.UniqueConstraint("sha256", name=op.f("uq_shapes_sha256")),
    )
    with op.batch_alter_table("shapes", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_shapes_label"), ["label"], unique=False)
        batch_op.create_index(batch_op.f("ix_shapes_params_version"), ["params_version"], unique=False)
        batch_op.create_index(batch_op.f("ix_shapes_status"), ["status"], unique=False)
        batch_op.create_index(batch_op.f("ix_shapes_updated_at"), ["updated_at"], unique=False)

    op.create_table(
        "dictionaries",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("shape_id", sa.Integer(), nullable=False),
        sa.Column("params_version", sa.String(length=64), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.Column("n_times", sa.Integer(), nullable=False),
        sa.Column("n_atoms", sa.Integer(), nullable=False),
        sa.Column("training_error", sa.Float(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["shape_id"], ["shapes.id"], name=op.f("fk_dictionaries_shape_id_shapes"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_dictionaries")),
        sa.UniqueConstraint("shape_id", "params_version", name=op.f("uq_dictionaries_shape_id")),
    )
    with op.batch_alter_table("dictionaries", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_dictionaries_params_version"), ["params_version"], unique=False)
        batch_op.create_index(batch_op.f("ix_dictionaries_shape_id"), ["shape_id"], unique=False)

    op.create_table(
        "jobs",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("kind", sa.String(length=32), nullable=False),
        sa.Column("shape_id", sa.Integer(), nullable=True),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("lease_owner", sa.String(length=128), nullable=True),
        sa.Column("lease_expires_at", sa.DateTime(), nullable=True),
        sa.Column("run_after", sa.DateTime(), nullable=False),
        sa.Column("last_error", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("updated_at", sa.DateTime(), nullable=False),
        sa.Column("finished_at", sa.DateTime(), nullable=True),
        sa.ForeignKeyConstraint(
            ["shape_id"], ["shapes.id"], name=op.f("fk_jobs_shape_id_shapes"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_jobs")),
    )
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_jobs_shape_id"), ["shape_id"], unique=False)
        batch_op.create_index("ix_jobs_status_run_after", ["status", "run_after"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_index("ix_jobs_status_run_after")
        batch_op.drop_index(batch_op.f("ix_jobs_shape_id"))
    op.drop_table("jobs")
    with op.batch_alter_table("dictionaries", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_dictionaries_shape_id"))
        batch_op.drop_index(batch_op.f("ix_dictionaries_params_version"))
    op.drop_table("dictionaries")
    with op.batch_alter_table("shapes", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_shapes_updated_at"))
        batch_op.drop_index(batch_op.f("ix_shapes_status"))
        batch_op.drop_index(batch_op.f("ix_shapes_params_version"))
        batch_op.drop_index(batch_op.f("ix_shapes_label"))
    op.drop_table("shapes")
