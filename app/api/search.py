"""/v1/search (query by upload), /v1/search/{handle}/explain/{shape_id} (explain a match of a kept query) and
/v1/shapes/{id}/similar (query by a stored shape)."""

from __future__ import annotations

import time
from typing import Annotated, Any

from fastapi import APIRouter, Depends, File, Path, Query, UploadFile

from app.api.deps import AUTH_ERRORS, FAIRNESS_ERRORS, Fairness, SearchAccess, ServicesDep, SessionDep, ShapeId
from app.api.params import LABEL_HELP, TOP_K_HELP, UploadSearchParams, search_params
from app.api.schemas import ErrorBody, Explain, SearchResponse
from app.api.uploads import read_mesh_upload
from app.services import search as service

router = APIRouter(tags=["search"])

_ERRORS: dict[int | str, dict[str, Any]] = {
    **{code: {"model": ErrorBody} for code in (404, 409, 413, 415, 422, 503)},
    **AUTH_ERRORS,  # only with SPARSESHAPE_AUTH_SEARCH
    **FAIRNESS_ERRORS,
}
QueryHandle = Annotated[
    str,
    Path(
        min_length=1,
        max_length=64,
        pattern="^[A-Za-z0-9_-]+$",
        description="the query_handle of a search response",
    ),
]


@router.post(
    "/v1/search", response_model=SearchResponse, responses=_ERRORS, dependencies=[SearchAccess, Fairness]
)
def search(
    services: ServicesDep,
    file: Annotated[UploadFile, File(description="the query mesh (full or partial)")],
    given: Annotated[UploadSearchParams, Depends()],
) -> SearchResponse:
    """Database shapes ranked by the mean sparse reconstruction error of the query's descriptors (eq. 9).

    ``top_k``, ``label``, ``explain`` and ``explain_shape_id`` may each be a form field or in the query string.
    """
    started = time.perf_counter()
    params = given.validated(services.settings.top_k_max)
    data, filename = read_mesh_upload(file, services.settings.max_upload_bytes)
    result = service.search_upload(
        services,
        data=data,
        filename=filename,
        top_k=params.top_k,
        label=params.label,
        explain=params.explain,
        started=started,
    )
    return SearchResponse.of(result)


@router.get(
    "/v1/search/{handle}/explain/{shape_id}",
    response_model=Explain,
    responses={
        404: {
            "model": ErrorBody,
            "description": "the query expired (search again, with explain_shape_id), or the shape is not searchable",
        },
        422: {"model": ErrorBody},
        503: {"model": ErrorBody, "description": "the scorer is saturated"},
        **AUTH_ERRORS,  # only with SPARSESHAPE_AUTH_SEARCH
    },
    dependencies=[SearchAccess],
)
def explain_match(services: ServicesDep, handle: QueryHandle, shape_id: ShapeId) -> Explain:
    """The same body as ``POST /v1/search?explain_shape_id=<shape_id>``'s ``explain``, for a query searched
    moments ago.

    No upload and no describe: the query's description is kept, by handle, in the memory of the API process
    that searched it (a few dozen, for minutes). Another process, or an expired handle, answers 404.
    """
    return Explain.of(service.explain_kept_query(services, handle=handle, shape_id=shape_id))


@router.get(
    "/v1/shapes/{shape_id}/similar",
    response_model=SearchResponse,
    responses=_ERRORS,
    dependencies=[SearchAccess, Fairness],
)
def similar(
    services: ServicesDep,
    session: SessionDep,
    shape_id: ShapeId,
    top_k: Annotated[int | None, Query(description=TOP_K_HELP)] = None,
    label: Annotated[str | None, Query(max_length=255, description=LABEL_HELP)] = None,
) -> SearchResponse:
    """The same ranking, with the stored shape's own descriptors as the query (the shape itself excluded).

    Parameters in the query string (a GET has no form).
    """
    started = time.perf_counter()
    params = search_params(top_k, label, None, None, services.settings.top_k_max)
    result = service.search_similar(
        services, session, shape_id=shape_id, top_k=params.top_k, label=params.label, started=started
    )
    return SearchResponse.of(result)
