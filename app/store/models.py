"""SQLAlchemy models: shapes, dictionaries, jobs. The schema itself is created only by migrations."""

from __future__ import annotations

import enum
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

# Alembic-friendly constraint names (reviewable migrations, batch mode on SQLite).
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    """Naive UTC: stored identically by SQLite and PostgreSQL and compared as such in the claim SQL."""
    return datetime.now(UTC).replace(tzinfo=None)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class ShapeStatus(enum.StrEnum):
    # Written only in app.store: a new shape by ShapeRepository.create_with_job, every change by one function of
    # app.store.shapes, always in the same transaction as the job change that causes it.
    #   (upload)             -> queued      create_with_job, with its describe job
    #   queued | ready       -> processing  mark_processing: claim_job (ready: a re-describe by reindex/doctor)
    #   processing           -> processing  mark_processing: claim_job of a job whose lease expired
    #   processing           -> ready       mark_ready: workers.describe, with finish_job and the dictionary
    #   processing           -> failed      mark_failed: fail_job (mesh rejected, unknown job kind, attempts
    #                                       used up), fail_exhausted (lease expired on the last attempt)
    #   processing           -> queued      mark_queued: retry_job (retry with backoff, or released on SIGTERM)
    #   failed               -> queued      mark_queued: requeue_failed (`sparseshape requeue`)
    #   queued | processing | failed -> failed   mark_failed: `doctor --repair`, the uploaded file is gone
    QUEUED = "queued"
    PROCESSING = "processing"
    READY = "ready"
    FAILED = "failed"


class JobStatus(enum.StrEnum):
    # queued -> running (claim, lease) -> done | failed ;
    # running -> queued (retry with backoff, or released on SIGTERM) ;
    # running with an expired lease -> running (claimed again by another worker)
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


class Shape(Base):
    __tablename__ = "shapes"
    # the search index polls count and max(updated_at) of the ready shapes of one params version twice a second
    __table_args__ = (Index("ix_shapes_status_params_version_updated_at", "status", "params_version", "updated_at"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(255))
    label: Mapped[str | None] = mapped_column(String(255), index=True)
    metadata_: Mapped[dict[str, Any]] = mapped_column("metadata", JSON, default=dict)
    sha256: Mapped[str] = mapped_column(String(64), unique=True)
    filename: Mapped[str] = mapped_column(String(255))
    format: Mapped[str] = mapped_column(String(16))
    size_bytes: Mapped[int] = mapped_column(Integer)
    file_key: Mapped[str] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(String(16), index=True, default=ShapeStatus.QUEUED)
    error: Mapped[str | None] = mapped_column(Text)
    n_vertices: Mapped[int | None] = mapped_column(Integer)
    n_faces: Mapped[int | None] = mapped_column(Integer)
    n_descriptors: Mapped[int | None] = mapped_column(Integer)
    area: Mapped[float | None] = mapped_column(Float)
    boundary_vertices_excluded: Mapped[int | None] = mapped_column(Integer)
    components_removed: Mapped[int | None] = mapped_column(Integer)
    training_error: Mapped[float | None] = mapped_column(Float)
    params_version: Mapped[str | None] = mapped_column(String(64), index=True)
    timings: Mapped[dict[str, float] | None] = mapped_column(JSON)
    # the cleaned mesh's vertex count when it was simplified to fit SPARSESHAPE_VERTEX_BUDGET before describing
    # (n_vertices is then the simplified count); NULL when described as uploaded, or before the column
    simplified_from_vertices: Mapped[int | None] = mapped_column(Integer, nullable=True)
    descriptors_key: Mapped[str | None] = mapped_column(String(64))
    mesh_key: Mapped[str | None] = mapped_column(String(64))
    thumbnail_key: Mapped[str | None] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow, onupdate=utcnow, index=True)

    def blob_keys(self) -> list[str]:
        return [k for k in (self.file_key, self.descriptors_key, self.mesh_key, self.thumbnail_key) if k]


class Dictionary(Base):
    __tablename__ = "dictionaries"
    __table_args__ = (UniqueConstraint("shape_id", "params_version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    shape_id: Mapped[int] = mapped_column(ForeignKey("shapes.id", ondelete="CASCADE"), index=True)
    params_version: Mapped[str] = mapped_column(String(64), index=True)
    data: Mapped[bytes] = mapped_column(LargeBinary)  # float32 (d, K), C order
    n_times: Mapped[int] = mapped_column(Integer)
    n_atoms: Mapped[int] = mapped_column(Integer)
    training_error: Mapped[float | None] = mapped_column(Float)
    # float32 (64,): the HKS bag-of-features of a shape without boundary (sparseshape.bof); NULL for a shape with
    # a boundary and for shapes described before the column (`sparseshape reindex` fills it)
    bof: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    # float32 (30,): its Shape-DNA (sparseshape.bof.shape_dna), beside the histogram; NULL as ``bof`` is, and for
    # shapes described before the column
    shape_dna: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    # float32 (n_times (n_times + 1) / 2,): the log-covariance of its descriptors (sparseshape.covariance), beside
    # them; NULL as ``bof`` is, and for shapes described before the column
    covariance: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    # float32, the same length: the log-covariance of its partial version's descriptors (Params.augment), which a
    # partial query is also compared with; empty for a shape that has no version; NULL before the column
    version_covariance: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    # uint8 (32,): the shape distribution of its mesh (sparseshape.distribution); NULL as ``bof`` is, and for
    # shapes described before the column
    distribution: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    # uint8 (32,): the shape distribution of its partial version (Params.augment), which a partial query is also
    # compared with; empty for a shape that has no version; NULL before the column
    version_distribution: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    # float32 (64,): the HKS bag-of-features of its partial version's capped surface (Params.augment;
    # ShapeDescription.version_features), which a partial query's is compared with too; empty for a shape that has
    # no version; NULL before the column
    version_bof: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    # k int64 shape ids, then k float32 affinities: the shape's nearest others under the complete ranking, which
    # a diffusing ranking walks (`app.services.links`); NULL until `sparseshape relink` links it, empty when it
    # had no other shape to link to
    links: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Job(Base):
    __tablename__ = "jobs"
    __table_args__ = (Index("ix_jobs_status_run_after", "status", "run_after"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    kind: Mapped[str] = mapped_column(String(32), default="describe")
    shape_id: Mapped[int | None] = mapped_column(ForeignKey("shapes.id", ondelete="CASCADE"), index=True)
    status: Mapped[str] = mapped_column(String(16), default=JobStatus.QUEUED)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    lease_owner: Mapped[str | None] = mapped_column(String(128))
    lease_expires_at: Mapped[datetime | None] = mapped_column(DateTime)
    run_after: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    last_error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow, onupdate=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime)
    duration_s: Mapped[float | None] = mapped_column(Float)  # run time of the attempt that finished it


class ApiKey(Base):
    """An API key, hashed at rest: ``sha256(salt || secret)``; the plaintext is shown once, at creation.

    The key a client sends is ``ssk_<key_id>_<secret>``: ``key_id`` finds the row, the secret is compared
    in constant time with the stored hash. Revoked rows are kept (403 instead of 401, and an audit trail).
    """

    __tablename__ = "api_keys"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    key_id: Mapped[str] = mapped_column(String(16), unique=True)
    name: Mapped[str] = mapped_column(String(255))
    salt: Mapped[str] = mapped_column(String(32))
    secret_hash: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime)
