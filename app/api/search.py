"""/v1/search (query by upload) and /v1/shapes/{id}/similar (query by a stored shape)."""

from __future__ import annotations

import time
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, File, Form, Query, UploadFile

from app.api import compute
from app.api.deps import AUTH_ERRORS, MAX_ID, SearchAccess, Services, ServicesDep, SessionDep, ShapeId
from app.api.schemas import ErrorBody, Explain, Match, SearchResponse
from app.api.uploads import clean_text, detect_format, read_upload, safe_filename
from app.errors import Conflict, InvalidInput, NotFound
from app.mesh_limits import MeshLimits, check_declared_sizes
from app.store.index import IndexSnapshot, top_k
from app.store.models import ShapeStatus
from app.store.repositories import ShapeRepository

router = APIRouter(tags=["search"])

_ERRORS: dict[int | str, dict[str, Any]] = {
    **{code: {"model": ErrorBody} for code in (404, 409, 413, 415, 422, 503)},
    **AUTH_ERRORS,  # only with SPARSESHAPE_AUTH_SEARCH
}


def _check_top_k(services: Services, value: int) -> int:
    if not 1 <= value <= services.settings.top_k_max:
        raise InvalidInput(f"top_k must be between 1 and {services.settings.top_k_max}, got {value}")
    return value


@router.post("/v1/search", response_model=SearchResponse, responses=_ERRORS, dependencies=[SearchAccess])
def search(
    services: ServicesDep,
    file: Annotated[UploadFile, File(description="the query mesh (full or partial)")],
    top_k: Annotated[int, Form(ge=1, description="at most SPARSESHAPE_TOP_K_MAX (default 100)")] = 10,
    label: Annotated[str | None, Form(max_length=255)] = None,
    explain: Annotated[
        int | None,
        Query(ge=1, le=MAX_ID, description="a shape id: add per-vertex errors under its dictionary"),
    ] = None,
) -> SearchResponse:
    """Database shapes ranked by the mean sparse reconstruction error of the query's descriptors (eq. 9)."""
    started = time.perf_counter()
    k = _check_top_k(services, top_k)
    label = clean_text(label, "label")
    data = read_upload(file, services.settings.max_upload_bytes)
    fmt = detect_format(safe_filename(file.filename), data)
    limits = MeshLimits(services.settings.max_vertices, services.settings.max_faces)
    check_declared_sizes(data, fmt, limits)
    full = services.index.refresh()
    candidates = full.select(label=label or None)
    explain_dictionary = None
    if explain is not None:
        position = full.position(explain)
        if position is None:  # it may have become ready since the last (rate-limited) refresh
            full = services.index.refresh(force=True)
            candidates = full.select(label=label or None)
            position = full.position(explain)
        if position is None:
            raise NotFound(f"shape {explain} is not searchable (unknown, not ready, or other parameters)")
        explain_dictionary = full.dictionaries[position]
    described = services.pool.run(
        compute.describe_upload, data, fmt, services.params, limits, explain_dictionary is not None
    )
    descriptors = described["descriptors"]
    distances, score_s = services.scorer.score(candidates.dictionaries, descriptors, services.params.sparsity)
    explained = None
    if explain is not None:
        errors = services.scorer.errors(explain_dictionary, descriptors, services.params.sparsity)
        vertex_error = np.full(described["query"]["vertices"], np.nan)
        vertex_error[described["kept_vertices"]] = errors
        explained = Explain(
            shape_id=explain,
            vertices=described["vertices"].tolist(),
            faces=described["faces"].tolist(),
            vertex_error=[None if np.isnan(e) else float(e) for e in vertex_error],
        )
    response = _respond(
        services, candidates, distances, described["describe_s"], score_s, k, described["query"], started
    )
    response.explain = explained
    return response


@router.get(
    "/v1/shapes/{shape_id}/similar",
    response_model=SearchResponse,
    responses=_ERRORS,
    dependencies=[SearchAccess],
)
def similar(
    services: ServicesDep,
    session: SessionDep,
    shape_id: ShapeId,
    top_k: Annotated[int, Query(ge=1, description="at most SPARSESHAPE_TOP_K_MAX (default 100)")] = 10,
    label: Annotated[str | None, Query(max_length=255)] = None,
) -> SearchResponse:
    """The same ranking, with the stored shape's own descriptors as the query (the shape itself excluded)."""
    started = time.perf_counter()
    k = _check_top_k(services, top_k)
    label = clean_text(label, "label")
    shape = ShapeRepository(session).get(shape_id)
    if shape is None:
        raise NotFound(f"shape {shape_id} not found")
    if shape.status != ShapeStatus.READY or not shape.descriptors_key:
        raise Conflict(f"shape {shape_id} is {shape.status}, not ready")
    descriptors = services.blobs.get_arrays(shape.descriptors_key)["descriptors"]
    session.close()
    # scored against the shape itself too, then left out of the ranking: excluding it first would copy the
    # whole index (46 MB at 100k shapes) for one row
    candidates = services.index.refresh().select(label=label or None)
    distances, score_s = services.scorer.score(candidates.dictionaries, descriptors, services.params.sparsity)
    query = {
        "shape_id": shape.id,
        "vertices": shape.n_vertices,
        "faces": shape.n_faces,
        "descriptors": int(descriptors.shape[0]),
        "boundary_vertices_excluded": shape.boundary_vertices_excluded,
        "components_removed": shape.components_removed,
        "area": shape.area,
    }
    return _respond(services, candidates, distances, 0.0, score_s, k, query, started, exclude_id=shape_id)


def _respond(
    services: Services,
    candidates: IndexSnapshot,
    distances: np.ndarray,
    describe_s: float,
    score_s: float,
    k: int,
    query: dict[str, Any],
    started: float,
    exclude_id: int | None = None,
) -> SearchResponse:
    # a shape deleted while the query was computed must not come back (positions only: no copy of the index)
    eligible = np.isin(candidates.ids, services.index.snapshot().ids)
    if exclude_id is not None:
        eligible &= candidates.ids != exclude_id
    positions = np.flatnonzero(eligible)
    order = positions[top_k(distances[positions], candidates.ids[positions], k)]
    excluded = exclude_id is not None and candidates.position(exclude_id) is not None
    matches = [
        Match(
            rank=rank,
            shape_id=int(candidates.ids[i]),
            name=str(candidates.names[i]),
            label=candidates.labels[i],
            distance=float(distances[i]),
            thumbnail_url=f"/v1/shapes/{int(candidates.ids[i])}/thumbnail.png"
            if candidates.thumbnails[i]
            else None,
        )
        for rank, i in enumerate(order, start=1)
    ]
    return SearchResponse(
        matches=matches,
        query=query,
        database_size=candidates.size - int(excluded),
        params_version=services.params.version,
        timing_ms={
            "describe": round(describe_s * 1000, 2),
            "score": round(score_s * 1000, 2),
            "total": round((time.perf_counter() - started) * 1000, 2),
        },
    )
