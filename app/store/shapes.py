"""Every write of a shape's status after its upload: one function per transition of ``ShapeStatus``.

The transitions, and who calls each, are listed beside the enum in ``app.store.models``. Each is one UPDATE in
the caller's transaction (the job queue's, or the worker's ``complete``) and never commits, so a shape's status
and its job's status change together or not at all.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from sqlalchemy import update
from sqlalchemy.orm import Session

from app.store.models import Shape, ShapeStatus, utcnow


@dataclass(frozen=True)
class ShapeResults:
    """What a finished describe job stores on its shape: the description's summary and the blobs' keys."""

    n_vertices: int
    n_faces: int
    n_descriptors: int
    area: float
    boundary_vertices_excluded: int
    components_removed: int
    training_error: float | None
    params_version: str
    timings: dict[str, float]  # seconds per stage
    descriptors_key: str
    mesh_key: str
    thumbnail_key: str | None
    simplified_from_vertices: int | None = None  # the cleaned mesh's vertex count, when the budget simplified it


def mark_processing(session: Session, shape_id: int) -> None:
    """A worker claimed the shape's job."""
    _write(session, shape_id, status=ShapeStatus.PROCESSING)


def mark_ready(session: Session, shape_id: int, results: ShapeResults) -> None:
    """The shape is described; the caller writes its dictionary in the same transaction."""
    _write(session, shape_id, status=ShapeStatus.READY, error=None, **asdict(results))


def mark_failed(session: Session, shape_id: int, reason: str) -> None:
    """The shape will not be described (rejected mesh, attempts used up, upload lost); ``reason`` is shown."""
    _write(session, shape_id, status=ShapeStatus.FAILED, error=reason)


def mark_queued(session: Session, shape_id: int) -> None:
    """The shape's job is queued again (a retry, a job released on shutdown, or a requeue of a failed one)."""
    _write(session, shape_id, status=ShapeStatus.QUEUED, error=None)


def _write(session: Session, shape_id: int, **values: object) -> None:
    session.execute(
        update(Shape)
        .where(Shape.id == shape_id)
        .values(**values, updated_at=utcnow())
        .execution_options(synchronize_session=False)
    )
