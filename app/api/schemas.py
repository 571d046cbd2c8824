"""Response models of the API (the OpenAPI schema at /docs is generated from these)."""

from __future__ import annotations

from datetime import datetime
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from app.services.queries import QueryInfo  # the query of a search response, built with its description
from app.store.models import Job, Shape

if TYPE_CHECKING:
    from app.services.search import Explanation, RankedShape, SearchResult


class ErrorBody(BaseModel):
    error: str = Field(examples=["NotFound"])
    detail: str = Field(examples=["shape 42 not found"])


def _iso(value: datetime | None) -> str | None:
    return None if value is None else value.isoformat(timespec="milliseconds") + "Z"


class ShapeRecord(BaseModel):
    id: int
    name: str
    label: str | None
    metadata: dict[str, Any]
    sha256: str
    filename: str
    format: str
    size_bytes: int
    status: str = Field(description="queued | processing | ready | failed")
    error: str | None
    n_vertices: int | None
    n_faces: int | None
    n_descriptors: int | None
    area: float | None
    boundary_vertices_excluded: int | None
    components_removed: int | None
    training_error: float | None
    params_version: str | None
    timings: dict[str, float] | None
    simplified_from_vertices: int | None = Field(
        default=None,
        description="the cleaned mesh's vertex count before it was simplified to `n_vertices` to fit the compute "
        "budget (SPARSESHAPE_VERTEX_BUDGET); null when it was described as uploaded. The original file "
        "(`file_url`) is unchanged; `mesh_url` serves the mesh that was described",
    )
    file_url: str
    mesh_url: str
    thumbnail_url: str | None
    job_id: int | None = None
    created_at: str
    updated_at: str
    duplicate: bool = False
    note: str | None = Field(
        default=None,
        description="what the request asked for and did not get: a duplicate upload keeps the stored shape's "
        "label, name and metadata (change them with PATCH /v1/shapes/{id})",
    )

    @classmethod
    def of(
        cls, shape: Shape, *, job_id: int | None = None, duplicate: bool = False, note: str | None = None
    ) -> ShapeRecord:
        base = f"/v1/shapes/{shape.id}"
        return cls(
            id=shape.id,
            name=shape.name,
            label=shape.label,
            metadata=shape.metadata_ or {},
            sha256=shape.sha256,
            filename=shape.filename,
            format=shape.format,
            size_bytes=shape.size_bytes,
            status=shape.status,
            error=shape.error,
            n_vertices=shape.n_vertices,
            n_faces=shape.n_faces,
            n_descriptors=shape.n_descriptors,
            area=shape.area,
            boundary_vertices_excluded=shape.boundary_vertices_excluded,
            components_removed=shape.components_removed,
            training_error=shape.training_error,
            params_version=shape.params_version,
            timings=shape.timings,
            simplified_from_vertices=shape.simplified_from_vertices,
            file_url=f"{base}/file",
            mesh_url=f"{base}/mesh",
            thumbnail_url=f"{base}/thumbnail.png" if shape.thumbnail_key else None,
            job_id=job_id,
            created_at=_iso(shape.created_at) or "",
            updated_at=_iso(shape.updated_at) or "",
            duplicate=duplicate,
            note=note,
        )


class ShapeUpdate(BaseModel):
    """``PATCH /v1/shapes/{id}``: the fields to change, each optional; a field left out is kept."""

    model_config = ConfigDict(extra="forbid")  # a misspelt field is a 422, not a silent no-op

    name: str | None = Field(default=None, max_length=255, description="a non-empty name")
    label: str | None = Field(default=None, max_length=255, description="the new label; null or \"\": none")
    metadata: dict[str, Any] | None = Field(
        default=None, description="a JSON object that replaces the stored one (not merged); null or {}: none"
    )


class ShapePage(BaseModel):
    items: list[ShapeRecord]
    next_cursor: str | None


class LabelCount(BaseModel):
    label: str | None
    count: int
    ready: int


class MeshBody(BaseModel):
    vertices: list[list[float]]
    faces: list[list[int]]


class JobRecord(BaseModel):
    id: int
    kind: str
    shape_id: int | None
    status: str = Field(description="queued | running | done | failed")
    attempts: int
    last_error: str | None
    run_after: str | None
    created_at: str | None
    updated_at: str | None
    finished_at: str | None

    @classmethod
    def of(cls, job: Job) -> JobRecord:
        return cls(
            id=job.id,
            kind=job.kind,
            shape_id=job.shape_id,
            status=job.status,
            attempts=job.attempts,
            last_error=job.last_error,
            run_after=_iso(job.run_after),
            created_at=_iso(job.created_at),
            updated_at=_iso(job.updated_at),
            finished_at=_iso(job.finished_at),
        )


class Match(BaseModel):
    rank: int
    shape_id: int
    name: str
    label: str | None
    distance: float
    thumbnail_url: str | None

    @classmethod
    def of(cls, match: RankedShape) -> Match:
        return cls(
            rank=match.rank,
            shape_id=match.shape_id,
            name=match.name,
            label=match.label,
            distance=match.distance,
            thumbnail_url=f"/v1/shapes/{match.shape_id}/thumbnail.png" if match.has_thumbnail else None,
        )


class Explain(BaseModel):
    shape_id: int
    vertices: list[list[float]]
    faces: list[list[int]]
    vertex_error: list[float | None]

    @classmethod
    def of(cls, explanation: Explanation) -> Explain:
        return cls(
            shape_id=explanation.shape_id,
            vertices=explanation.vertices.tolist(),
            faces=explanation.faces.tolist(),
            vertex_error=[None if np.isnan(e) else float(e) for e in explanation.vertex_error],
        )


class SearchResponse(BaseModel):
    matches: list[Match]
    query: QueryInfo
    database_size: int
    params_version: str
    timing_ms: dict[str, float]
    explain: Explain | None = None
    query_handle: str | None = Field(
        default=None,
        description="explain a match of this search without uploading again: "
        "GET /v1/search/{query_handle}/explain/{shape_id} (short-lived, this API process only; "
        "none for /similar or a query too large to keep)",
    )
    ranking: Literal["diffused", "fused", "raw"] = Field(
        default="raw",
        description="what the matches are ordered by: 'fused', for a query under a preset that fuses (robust), a "
        "late fusion of eq. 9 with global descriptor distances, each scaled over the candidates; 'diffused', for a "
        "query without boundary, that fused ranking re-ranked by a walk over the library's neighbour links "
        "(`sparseshape relink` stores them); 'raw', eq. 9 alone. A match's distance is eq. 9 in every case",
    )
    ranking_reason: str | None = Field(
        default=None,
        description="why a query was ranked with less than its preset uses (eq. 9 alone, a fusion without one of "
        "its rows, or candidates not walked because `sparseshape relink` has not linked them yet); absent otherwise",
    )

    @classmethod
    def of(cls, result: SearchResult) -> SearchResponse:
        return cls(
            matches=[Match.of(m) for m in result.matches],
            query=result.query,
            database_size=result.database_size,
            params_version=result.params_version,
            timing_ms=result.timing_ms,
            explain=Explain.of(result.explain) if result.explain is not None else None,
            query_handle=result.query_handle,
            ranking="diffused" if result.ranking == "diffused" else "fused" if result.ranking == "fused" else "raw",
            ranking_reason=result.ranking_reason,
        )


class Health(BaseModel):
    status: str


class Readiness(BaseModel):
    status: str
    database: str
    revision: str | None
    head: str | None
