"""Shapes: store an upload (deduplicated by content) and queue it, delete one, its cleaned mesh for the viewer.

The functions take the request's session and commit it themselves where the flow needs commits in between
(``store_upload`` releases SQLite's write lock while the mesh is parsed); rows are written only through
``app.store``'s repositories.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.errors import NotFound, PayloadTooLarge
from app.mesh_files import check_mesh_file
from app.services import compute
from app.services.container import Services
from app.store.blobs import sha256_hex
from app.store.models import Shape, ShapeStatus
from app.store.repositories import ShapeRepository

log = logging.getLogger("sparseshape.api")


@dataclass(frozen=True)
class StoredUpload:
    """The shape an upload names: queued now, or already stored with the same content (``duplicate``).

    ``note`` says which of the upload's fields a duplicate did not apply (the stored ones are kept).
    """

    shape: Shape
    job_id: int | None
    duplicate: bool
    note: str | None = None


def get_shape(session: Session, shape_id: int) -> Shape:
    shape = ShapeRepository(session).get(shape_id)
    if shape is None:
        raise NotFound(f"shape {shape_id} not found")
    return shape


def catch_up_index(services: Services, shapes: Sequence[Shape]) -> None:
    """Refresh this process's search index now if it lags a ready shape about to be reported as ready.

    The index polls the database every ``SPARSESHAPE_INDEX_REFRESH_S``: without this, a client that polled a
    shape until ``ready`` (``upload(wait=True)``, a curl loop) and searched at once could miss it. Now the next
    search in this API process finds it; another API process within one refresh interval, as before.
    """
    snapshot = services.index.snapshot()
    if any(
        shape.status == ShapeStatus.READY
        and shape.params_version == services.params.version
        and snapshot.position(shape.id) is None
        for shape in shapes
    ):
        services.index.refresh(force=True)


def store_upload(
    services: Services,
    session: Session,
    *,
    data: bytes,
    filename: str,
    name: str | None,
    label: str | None,
    metadata: dict[str, Any],
) -> StoredUpload:
    """Check, parse and store a mesh file, and queue it for description (shape and job in one commit).

    ``filename`` is already harmless (``app.api.uploads.safe_filename``), ``name``/``label``/``metadata``
    validated form fields. Raises ``PayloadTooLarge``, ``UnsupportedFormat``, ``InvalidInput`` (declared sizes,
    format) before parsing, ``InvalidMeshError`` from parsing, ``ServiceUnavailable`` when the pool is full.
    """
    fmt = check_mesh_file(filename, data, services.limits)  # before any parser allocates for what it claims
    sha = sha256_hex(data)
    repo = ShapeRepository(session)
    given = {"name": name or None, "label": label or None, "metadata_": metadata or None}
    existing = repo.get_by_sha256(sha)
    if existing is not None:
        return _duplicate(repo, existing, given)
    session.rollback()  # release SQLite's write lock while the mesh is parsed

    sizes = services.pool.run(compute.validate_mesh, data, fmt, services.limits)  # InvalidMeshError -> 422
    key = services.blobs.put(data)  # durable before the row that names it
    fields = {
        "name": (name or filename.rsplit(".", 1)[0])[:255],
        "label": label or None,
        "metadata_": metadata,
        "sha256": sha,
        "filename": filename,
        "format": fmt,
        "size_bytes": len(data),
        "file_key": key,
        "n_vertices": sizes["n_vertices"],
        "n_faces": sizes["n_faces"],
    }
    try:
        shape, job = repo.create_with_job(**fields)
        session.commit()
    except IntegrityError:  # the same content uploaded concurrently: theirs won
        session.rollback()
        existing = repo.get_by_sha256(sha)
        if existing is None:
            raise
        return _duplicate(repo, existing, given)
    log.info(
        "shape queued",
        extra={"shape_id": shape.id, "job_id": job.id, "format": fmt, "size_bytes": len(data)},
    )
    return StoredUpload(shape, job.id, duplicate=False)


def _duplicate(repo: ShapeRepository, shape: Shape, given: dict[str, Any]) -> StoredUpload:
    job = repo.latest_job(shape.id)
    return StoredUpload(shape, job.id if job else None, duplicate=True, note=_unapplied(shape, given))


def _unapplied(shape: Shape, given: dict[str, Any]) -> str | None:
    """A note naming the upload's fields that differ from the stored duplicate's (which are kept), or None."""
    kept = []
    for field, value in given.items():
        stored = getattr(shape, field)
        if value is None or value == stored:
            continue
        if field == "metadata_":
            kept.append("its metadata (this upload's differs)")
        else:
            kept.append(f"its {field} {'(none)' if stored is None else repr(stored)} (this upload: {value!r})")
    if not kept:
        return None
    return (
        f"the same content is already stored as shape {shape.id}, so nothing was changed: kept "
        f"{', '.join(kept)}; change them with PATCH /v1/shapes/{shape.id}"
    )


def update_shape(services: Services, session: Session, shape_id: int, changes: dict[str, Any]) -> Shape:
    """Change a shape's ``name``, ``label`` and/or ``metadata`` (validated values; committed).

    This process's search index is refreshed at once, so a search with ``label=`` sees the new label on the
    next request; other API processes see it within one refresh interval (the row's ``updated_at`` moved).
    """
    shape = get_shape(session, shape_id)
    ShapeRepository(session).update_details(
        shape, **{("metadata_" if key == "metadata" else key): value for key, value in changes.items()}
    )
    session.commit()
    services.index.refresh(force=True)
    log.info("shape updated", extra={"shape_id": shape_id, "fields": sorted(changes)})
    return shape


def delete_shape(services: Services, session: Session, shape_id: int) -> None:
    """Remove the shape's rows (committed) and blobs; it stops appearing in search results at once."""
    shape = get_shape(session, shape_id)
    keys = ShapeRepository(session).delete(shape)
    session.commit()
    services.index.remove(shape_id)
    for key in keys:
        try:
            services.blobs.delete(key)
        except OSError:  # an orphan blob is harmless; `sparseshape doctor` (issue 7) reports it
            log.warning("could not delete blob %s of shape %s", key, shape_id, exc_info=True)


def cleaned_mesh(services: Services, shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    """The cleaned mesh (largest component) of a stored shape: (vertices (n, 3), faces (m, 3)).

    The worker's stored copy once described; before that, the original cleaned now in a query child.
    ``PayloadTooLarge`` past ``SPARSESHAPE_MESH_VIEW_MAX_FACES``.
    """
    limit = services.settings.mesh_view_max_faces
    if shape.n_faces is not None and shape.n_faces > limit:
        raise PayloadTooLarge(f"shape {shape.id} has {shape.n_faces} faces; the viewer limit is {limit}")
    if shape.mesh_key and services.blobs.exists(shape.mesh_key):
        arrays = services.blobs.get_arrays(shape.mesh_key)
        vertices, faces = arrays["vertices"], arrays["faces"]
    else:  # not described yet: clean the original now
        vertices, faces = services.pool.run(
            compute.clean_mesh_arrays, services.blobs.get(shape.file_key), shape.format
        )
    if faces.shape[0] > limit:
        raise PayloadTooLarge(f"shape {shape.id} has {faces.shape[0]} faces; the viewer limit is {limit}")
    return vertices, faces
