"""/v1/shapes: upload, list, get, delete, and the stored file, cleaned mesh and thumbnail of a shape."""

from __future__ import annotations

from typing import Annotated, Any
from urllib.parse import quote

import numpy as np
from fastapi import APIRouter, File, Form, Query, Response, UploadFile
from fastapi.responses import JSONResponse

from app.api.deps import AUTH_ERRORS, Fairness, ServicesDep, SessionDep, ShapeId, WriteAccess
from app.api.schemas import ErrorBody, MeshBody, ShapePage, ShapeRecord, ShapeUpdate
from app.api.uploads import clean_text, parse_metadata, read_mesh_upload, validated_update
from app.errors import InvalidInput, NotFound
from app.services import shapes as service
from app.store.models import ShapeStatus
from app.store.repositories import ShapeRepository

router = APIRouter(prefix="/v1/shapes", tags=["shapes"])

_ERRORS: dict[int | str, dict[str, Any]] = {404: {"model": ErrorBody}, 422: {"model": ErrorBody}}
_MEDIA_TYPES = {"glb": "model/gltf-binary", "gltf": "model/gltf+json", "stl": "model/stl", "obj": "model/obj"}


@router.post(
    "",
    status_code=202,
    response_model=ShapeRecord,
    dependencies=[WriteAccess, Fairness],
    responses={
        200: {
            "model": ShapeRecord,
            "description": "identical content already stored (duplicate: true); the stored label, name and "
            "metadata are kept, and `note` says which of this upload's differ",
        },
        **AUTH_ERRORS,
        413: {
            "model": ErrorBody,
            "description": "file, body, vertices or faces over the limit, or parsing over its memory or time",
        },
        415: {
            "model": ErrorBody,
            "description": "unknown format, archive, or content contradicting the name",
        },
        422: {"model": ErrorBody, "description": "unreadable mesh, bad metadata or form fields"},
        429: {"model": ErrorBody, "description": "over the client's rate or share of the parsing pool"},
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
    """Store a mesh and queue it for description; ``200`` with ``duplicate: true`` if its content is known
    (nothing is changed then: ``note`` names the fields of this upload that were not applied)."""
    settings = services.settings
    name, label = clean_text(name, "name"), clean_text(label, "label")
    meta = parse_metadata(metadata, settings.max_metadata_bytes, settings.max_metadata_depth)
    data, filename = read_mesh_upload(file, settings.max_upload_bytes)
    stored = service.store_upload(
        services, session, data=data, filename=filename, name=name, label=label, metadata=meta
    )
    record = ShapeRecord.of(stored.shape, job_id=stored.job_id, duplicate=stored.duplicate, note=stored.note)
    if stored.duplicate:
        return JSONResponse(record.model_dump(mode="json"), status_code=200)
    return record


@router.get("", response_model=ShapePage, responses={422: {"model": ErrorBody}})
def list_shapes(
    services: ServicesDep,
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
    service.catch_up_index(services, rows[:limit])  # a shape listed as ready is searchable on the next request
    items = [ShapeRecord.of(shape) for shape in rows[:limit]]
    next_cursor = str(rows[limit - 1].id) if len(rows) > limit else None
    return ShapePage(items=items, next_cursor=next_cursor)


@router.get("/{shape_id}", response_model=ShapeRecord, responses=_ERRORS)
def get_shape(services: ServicesDep, session: SessionDep, shape_id: ShapeId) -> ShapeRecord:
    """The shape's record; once it says ``ready``, searches (in this API process) find the shape."""
    shape = service.get_shape(session, shape_id)
    service.catch_up_index(services, [shape])
    job = ShapeRepository(session).latest_job(shape_id)
    return ShapeRecord.of(shape, job_id=job.id if job else None)


@router.patch(
    "/{shape_id}",
    response_model=ShapeRecord,
    dependencies=[WriteAccess],
    responses={**_ERRORS, **AUTH_ERRORS},
)
def update_shape(
    services: ServicesDep, session: SessionDep, shape_id: ShapeId, changes: ShapeUpdate
) -> ShapeRecord:
    """Change a shape's label, name and/or metadata (a JSON object; validated as for uploads).

    Fields left out are kept; ``label: null`` removes the label, ``metadata`` replaces the stored object.
    Searches with ``label=`` see the new label at once.
    """
    settings = services.settings
    fields = validated_update(
        changes.model_dump(include=changes.model_fields_set),
        settings.max_metadata_bytes,
        settings.max_metadata_depth,
    )
    shape = service.update_shape(services, session, shape_id, fields)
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
    service.delete_shape(services, session, shape_id)
    return Response(status_code=204)


@router.get("/{shape_id}/file", responses={200: {"content": {"application/octet-stream": {}}}, **_ERRORS})
def get_shape_file(services: ServicesDep, session: SessionDep, shape_id: ShapeId) -> Response:
    """The original upload, byte for byte."""
    shape = service.get_shape(session, shape_id)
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
    vertices, faces = service.cleaned_mesh(services, service.get_shape(session, shape_id))
    return MeshBody(
        vertices=np.round(vertices.astype(np.float64), 6).tolist(), faces=faces.astype(np.int64).tolist()
    )


@router.get("/{shape_id}/thumbnail.png", responses={200: {"content": {"image/png": {}}}, **_ERRORS})
def get_shape_thumbnail(services: ServicesDep, session: SessionDep, shape_id: ShapeId) -> Response:
    shape = service.get_shape(session, shape_id)
    if not shape.thumbnail_key or not services.blobs.exists(shape.thumbnail_key):
        raise NotFound(f"shape {shape_id} has no thumbnail yet")
    return Response(
        services.blobs.get(shape.thumbnail_key),
        media_type="image/png",
        headers={"Cache-Control": "public, max-age=86400, immutable"},
    )
