"""/v1/shapes: upload, list, get, delete, and the stored file, cleaned mesh and thumbnail of a shape."""

from __future__ import annotations

import logging
from typing import Annotated, Any
from urllib.parse import quote

import numpy as np
from fastapi import APIRouter, File, Form, Query, Response, UploadFile
from fastapi.responses import JSONResponse
from sqlalchemy.exc import IntegrityError

from app.api import compute
from app.api.deps import AUTH_ERRORS, ServicesDep, SessionDep, ShapeId, WriteAccess
from app.api.schemas import ErrorBody, MeshBody, ShapePage, ShapeRecord
from app.api.uploads import clean_text, detect_format, parse_metadata, read_upload, safe_filename
from app.errors import InvalidInput, NotFound, PayloadTooLarge
from app.mesh_limits import MeshLimits, check_declared_sizes
from app.store.blobs import sha256_hex
from app.store.models import Shape, ShapeStatus
from app.store.repositories import ShapeRepository

log = logging.getLogger("sparseshape.api")
router = APIRouter(prefix="/v1/shapes", tags=["shapes"])

_ERRORS: dict[int | str, dict[str, Any]] = {404: {"model": ErrorBody}, 422: {"model": ErrorBody}}
_MEDIA_TYPES = {"glb": "model/gltf-binary", "gltf": "model/gltf+json", "stl": "model/stl", "obj": "model/obj"}


def _get_shape(session: SessionDep, shape_id: int) -> Shape:
    shape = ShapeRepository(session).get(shape_id)
    if shape is None:
        raise NotFound(f"shape {shape_id} not found")
    return shape


@router.post(
    "",
    status_code=202,
    response_model=ShapeRecord,
    dependencies=[WriteAccess],
    responses={
        200: {"model": ShapeRecord, "description": "identical content already stored (duplicate: true)"},
        **AUTH_ERRORS,
        413: {"model": ErrorBody, "description": "file, body, vertices or faces over the limit"},
        415: {
            "model": ErrorBody,
            "description": "unknown format, archive, or content contradicting the name",
        },
        422: {"model": ErrorBody, "description": "unreadable mesh, bad metadata or form fields"},
        503: {"model": ErrorBody, "description": "the parsing pool is saturated"},
    },
)
def upload_shape(
    services: ServicesDep,
    session: SessionDep,
    file: Annotated[UploadFile, File(description="OFF, OBJ, PLY, STL, GLB or GLTF mesh")],
    name: Annotated[str | None, Form(max_length=255)] = None,
    label: Annotated[str | None, Form(max_length=255)] = None,
    metadata: Annotated[str | None, Form(description="a JSON object")] = None,
) -> JSONResponse | ShapeRecord:
    """Store a mesh and queue it for description; ``200`` with ``duplicate: true`` if its content is known."""
    settings = services.settings
    name, label = clean_text(name, "name"), clean_text(label, "label")
    meta = parse_metadata(metadata, settings.max_metadata_bytes, settings.max_metadata_depth)
    data = read_upload(file, settings.max_upload_bytes)
    filename = safe_filename(file.filename)
    fmt = detect_format(filename, data)
    limits = MeshLimits(settings.max_vertices, settings.max_faces)
    check_declared_sizes(data, fmt, limits)  # before any parser allocates for what the header claims
    sha = sha256_hex(data)

    repo = ShapeRepository(session)
    existing = repo.get_by_sha256(sha)
    if existing is not None:
        return _duplicate(repo, existing)
    session.rollback()  # release SQLite's write lock while the mesh is parsed

    sizes = services.pool.run(compute.validate_mesh, data, fmt, limits)  # InvalidMeshError -> 422
    key = services.blobs.put(data)  # durable before the row that names it
    try:
        shape, job = repo.create_with_job(
            name=(name or filename.rsplit(".", 1)[0])[:255],
            label=label or None,
            metadata_=meta,
            sha256=sha,
            filename=filename,
            format=fmt,
            size_bytes=len(data),
            file_key=key,
            n_vertices=sizes["n_vertices"],
            n_faces=sizes["n_faces"],
        )
        session.commit()
    except IntegrityError:  # the same content uploaded concurrently: theirs won
        session.rollback()
        existing = repo.get_by_sha256(sha)
        if existing is None:
            raise
        return _duplicate(repo, existing)
    log.info(
        "shape queued",
        extra={"shape_id": shape.id, "job_id": job.id, "format": fmt, "size_bytes": len(data)},
    )
    return ShapeRecord.of(shape, job_id=job.id)


def _duplicate(repo: ShapeRepository, shape: Shape) -> JSONResponse:
    job = repo.latest_job(shape.id)
    record = ShapeRecord.of(shape, job_id=job.id if job else None, duplicate=True)
    return JSONResponse(record.model_dump(mode="json"), status_code=200)


@router.get("", response_model=ShapePage, responses={422: {"model": ErrorBody}})
def list_shapes(
    session: SessionDep,
    label: Annotated[str | None, Query(max_length=255)] = None,
    status: Annotated[ShapeStatus | None, Query(description="queued | processing | ready | failed")] = None,
    sha256: Annotated[
        str | None, Query(description="content hash of the original file", pattern="^[0-9a-fA-F]{64}$")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    cursor: Annotated[str | None, Query(max_length=20)] = None,
) -> ShapePage:
    """Shapes in id order; pass ``next_cursor`` back as ``cursor`` for the next page."""
    label = clean_text(label, "label")
    after_id = None
    if cursor:
        try:
            after_id = int(cursor)
        except ValueError:
            after_id = -1
        if not 0 <= after_id < 2**31:
            raise InvalidInput(f"invalid cursor {cursor!r}") from None
    rows = ShapeRepository(session).page(
        label=label, status=status, sha256=sha256, limit=limit + 1, after_id=after_id
    )
    items = [ShapeRecord.of(shape) for shape in rows[:limit]]
    next_cursor = str(rows[limit - 1].id) if len(rows) > limit else None
    return ShapePage(items=items, next_cursor=next_cursor)


@router.get("/{shape_id}", response_model=ShapeRecord, responses=_ERRORS)
def get_shape(session: SessionDep, shape_id: ShapeId) -> ShapeRecord:
    shape = _get_shape(session, shape_id)
    job = ShapeRepository(session).latest_job(shape_id)
    return ShapeRecord.of(shape, job_id=job.id if job else None)


@router.delete(
    "/{shape_id}",
    status_code=204,
    dependencies=[WriteAccess],
    responses={**_ERRORS, **AUTH_ERRORS},
)
def delete_shape(services: ServicesDep, session: SessionDep, shape_id: ShapeId) -> Response:
    """Remove the shape's rows and blobs; it stops appearing in search results at once."""
    shape = _get_shape(session, shape_id)
    keys = ShapeRepository(session).delete(shape)
    session.commit()
    services.index.remove(shape_id)
    for key in keys:
        try:
            services.blobs.delete(key)
        except OSError:  # an orphan blob is harmless; `sparseshape doctor` (issue 7) reports it
            log.warning("could not delete blob %s of shape %s", key, shape_id, exc_info=True)
    return Response(status_code=204)


@router.get("/{shape_id}/file", responses={200: {"content": {"application/octet-stream": {}}}, **_ERRORS})
def get_shape_file(services: ServicesDep, session: SessionDep, shape_id: ShapeId) -> Response:
    """The original upload, byte for byte."""
    shape = _get_shape(session, shape_id)
    try:
        data = services.blobs.get(shape.file_key)
    except FileNotFoundError:
        raise NotFound(f"the file of shape {shape_id} is missing from the blob store") from None
    return Response(
        data,
        media_type=_MEDIA_TYPES.get(shape.format, "application/octet-stream"),
        headers={"Content-Disposition": _content_disposition(shape.filename)},
    )


def _content_disposition(filename: str) -> str:
    # an ASCII fallback plus RFC 5987's UTF-8 form: headers are latin-1, and a stored name may be anything
    fallback = "".join(ch if 32 <= ord(ch) < 127 and ch not in '"\\;' else "_" for ch in filename)
    return f"attachment; filename=\"{fallback}\"; filename*=UTF-8''{quote(filename, safe='')}"


@router.get(
    "/{shape_id}/mesh",
    response_model=MeshBody,
    responses={**_ERRORS, 413: {"model": ErrorBody}, 503: {"model": ErrorBody}},
)
def get_shape_mesh(services: ServicesDep, session: SessionDep, shape_id: ShapeId) -> MeshBody:
    """The cleaned mesh (largest component) for the 3D viewer."""
    shape = _get_shape(session, shape_id)
    limit = services.settings.mesh_view_max_faces
    if shape.n_faces is not None and shape.n_faces > limit:
        raise PayloadTooLarge(f"shape {shape_id} has {shape.n_faces} faces; the viewer limit is {limit}")
    if shape.mesh_key and services.blobs.exists(shape.mesh_key):
        arrays = services.blobs.get_arrays(shape.mesh_key)
        vertices, faces = arrays["vertices"], arrays["faces"]
    else:  # not described yet: clean the original now
        vertices, faces = services.pool.run(
            compute.clean_mesh_arrays, services.blobs.get(shape.file_key), shape.format
        )
    if faces.shape[0] > limit:
        raise PayloadTooLarge(f"shape {shape_id} has {faces.shape[0]} faces; the viewer limit is {limit}")
    return MeshBody(
        vertices=np.round(vertices.astype(np.float64), 6).tolist(), faces=faces.astype(np.int64).tolist()
    )


@router.get("/{shape_id}/thumbnail.png", responses={200: {"content": {"image/png": {}}}, **_ERRORS})
def get_shape_thumbnail(services: ServicesDep, session: SessionDep, shape_id: ShapeId) -> Response:
    shape = _get_shape(session, shape_id)
    if not shape.thumbnail_key or not services.blobs.exists(shape.thumbnail_key):
        raise NotFound(f"shape {shape_id} has no thumbnail yet")
    return Response(
        services.blobs.get(shape.thumbnail_key),
        media_type="image/png",
        headers={"Cache-Control": "public, max-age=86400, immutable"},
    )
