"""A synchronous Python client for the sparseshape HTTP API (``/v1``), on httpx, with typed results.

A package of its own beside the numeric core: it imports httpx, numpy and the standard library only, nothing
of ``sparseshape`` or ``app``, so it can talk to a service without the numeric stack's heavier parts.

Example
-------
>>> with Client("http://127.0.0.1:8000") as api:                       # doctest: +SKIP
...     shape = api.upload("chair.off", label="chair", wait=True)
...     result = api.search("partial_chair.ply", top_k=5)
...     [(m.rank, m.name, round(m.distance, 4)) for m in result.matches]
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import httpx
import numpy as np

__all__ = [
    "ApiError",
    "Client",
    "Health",
    "Match",
    "SearchResult",
    "Shape",
    "WaitTimeout",
    "file_sha256",
    "mesh_to_ply",
]

DEFAULT_TIMEOUT = 60.0
TERMINAL_STATUSES = frozenset({"ready", "failed"})


class ApiError(Exception):
    """The API answered with an error. ``error`` and ``detail`` are the API's ``{"error", "detail"}`` body."""

    def __init__(self, status_code: int, error: str, detail: str) -> None:
        super().__init__(f"{status_code} {error}: {detail}" if detail else f"{status_code} {error}")
        self.status_code = status_code
        self.error = error
        self.detail = detail


class WaitTimeout(TimeoutError):
    """A shape did not reach ``ready`` or ``failed`` in time; ``shape`` is its last known record."""

    def __init__(self, shape: Shape, timeout: float) -> None:
        super().__init__(f"shape {shape.id} still {shape.status!r} after {timeout:g} s")
        self.shape = shape


def _from_json(cls: Any, data: Mapping[str, Any]) -> Any:
    """Build a dataclass from the fields it knows; the whole body stays in ``raw`` for fields added later."""
    known = {f.name for f in fields(cls)} - {"raw"}
    return cls(**{k: data.get(k) for k in known if k in data}, raw=dict(data))


@dataclass(frozen=True)
class Shape:
    """A stored shape's record. ``status`` is one of ``queued``, ``processing``, ``ready``, ``failed``.

    ``id`` is the API's integer id, the one every ``shape_id`` argument of :class:`Client` takes.
    """

    id: int
    status: str
    name: str | None = None
    label: str | None = None
    metadata: dict[str, Any] | None = None
    sha256: str | None = None
    filename: str | None = None
    format: str | None = None
    error: str | None = None
    n_vertices: int | None = None
    n_faces: int | None = None
    n_descriptors: int | None = None
    area: float | None = None
    params_version: str | None = None
    created_at: str | None = None
    updated_at: str | None = None
    thumbnail_url: str | None = None
    duplicate: bool = False
    note: str | None = None  # e.g. a duplicate upload whose label differs from the stored one (which is kept)
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Shape:
        shape: Shape = _from_json(cls, data)
        if shape.duplicate is None:
            object.__setattr__(shape, "duplicate", False)
        return shape

    @property
    def done(self) -> bool:
        """True once processing finished, successfully or not."""
        return self.status in TERMINAL_STATUSES


@dataclass(frozen=True)
class Match:
    """One ranked result: smaller ``distance`` (mean sparse reconstruction error) is more similar."""

    rank: int
    shape_id: int
    distance: float
    name: str | None = None
    label: str | None = None
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Match:
        match: Match = _from_json(cls, data)
        return match


@dataclass(frozen=True)
class SearchResult:
    """Matches in the service's order, what the API reported about the query, and timings (milliseconds).
    ``ranking``: what ordered the matches ("diffused", "fused" or "raw": eq. 9 alone, each match's ``distance``
    in every case); ``ranking_reason``: why a query was ranked with less than its preset would use."""

    matches: list[Match]
    query: dict[str, Any]
    database_size: int | None = None
    params_version: str | None = None
    timing_ms: dict[str, float] = field(default_factory=dict)
    explain: dict[str, Any] | None = None
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
    ranking: str | None = None
    ranking_reason: str | None = None

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> SearchResult:
        return cls(
            matches=[Match.from_json(m) for m in data.get("matches", [])],
            query=dict(data.get("query") or {}),
            database_size=data.get("database_size"),
            params_version=data.get("params_version"),
            timing_ms=dict(data.get("timing_ms") or {}),
            explain=data.get("explain"),
            raw=dict(data),
            ranking=data.get("ranking"),
            ranking_reason=data.get("ranking_reason"),
        )

    def to_json(self) -> dict[str, Any]:
        """The API's body, unchanged."""
        return dict(self.raw)


@dataclass(frozen=True)
class Health:
    """``/healthz`` (process up) and, when reachable, ``/readyz`` (database and migrations)."""

    ok: bool
    ready: bool | None
    body: dict[str, Any]
    ready_body: dict[str, Any] | None = None


def file_sha256(path: str | Path, chunk_size: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes: the content hash the API deduplicates uploads by."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(chunk_size):
            digest.update(chunk)
    return digest.hexdigest()


def mesh_to_ply(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """Serialise a triangle mesh to binary little-endian PLY (float64 positions, int32 indices).

    Parameters
    ----------
    vertices : ndarray of shape (n_vertices, 3)
    faces : ndarray of shape (n_faces, 3)
        Indices into ``vertices``.
    """
    vertices = np.asarray(vertices, dtype="<f8")
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"`vertices` should have shape (n_vertices, 3), shape is {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"`faces` should have shape (n_faces, 3), shape is {faces.shape}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(
            f"`faces` indices should lie in [0, {len(vertices)}), range is [{faces.min()}, {faces.max()}]"
        )
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(vertices)}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    face_rows = np.empty(len(faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face_rows["n"] = 3
    face_rows["idx"] = faces
    return header + vertices.tobytes() + face_rows.tobytes()


QueryInput = str | Path | bytes | tuple[np.ndarray, np.ndarray] | Any
# Raw bytes go up under a name without an extension: the API then tells the format from the content, as it does
# for any upload whose name says nothing (OFF, PLY, GLB, glTF and STL by their headers; OBJ by its first lines).
UNNAMED_QUERY = "query"


class _Unset:
    def __repr__(self) -> str:
        return "UNSET"


UNSET: Any = _Unset()  # `update_shape`: a field not given is left as it is (None clears a label)


def _query_file(query: QueryInput, filename: str | None) -> tuple[str, bytes]:
    """(filename, bytes) for a path, raw bytes, a ``sparseshape.Mesh`` or a ``(vertices, faces)`` pair."""
    if isinstance(query, str | Path):
        path = Path(query)
        return filename or path.name, path.read_bytes()
    if isinstance(query, bytes | bytearray | memoryview):
        return filename or UNNAMED_QUERY, bytes(query)
    if isinstance(query, tuple) and len(query) == 2:
        vertices, faces = query
    elif hasattr(query, "vertices") and hasattr(query, "faces"):
        vertices, faces = query.vertices, query.faces
    else:
        raise TypeError(
            f"expected a path, bytes, a Mesh or a (vertices, faces) pair, got {type(query).__name__}"
        )
    return filename or "query.ply", mesh_to_ply(vertices, faces)


class Client:
    """The sparseshape API over HTTP. Use as a context manager, or call :meth:`close`.

    Parameters
    ----------
    base_url : str
        The service root, e.g. ``http://127.0.0.1:8000`` (``/v1`` is added by the client).
    api_key : str, optional
        Sent as ``Authorization: Bearer <key>`` (the service requires one for writes when it has keys).
    timeout : float
        Seconds for each request (searches describe the query on the server, so leave room).
    transport : httpx.BaseTransport, optional
        For tests (``httpx.MockTransport``, ``httpx.WSGITransport``...).
    """

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        headers = {"Accept": "application/json", "User-Agent": "sparseshape-client/0.1"}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        self.base_url = base_url.rstrip("/")
        self._http = httpx.Client(
            base_url=self.base_url, headers=headers, timeout=timeout, transport=transport
        )

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # -- shapes ------------------------------------------------------------------------------------------

    def upload(
        self,
        path: str | Path | bytes,
        label: str | None = None,
        name: str | None = None,
        metadata: Mapping[str, Any] | None = None,
        wait: bool = False,
        timeout: float = 300.0,
        filename: str | None = None,
    ) -> Shape:
        """Store a mesh file; ``Shape.duplicate`` is True when identical content was already stored.

        With ``wait=True``, poll until the shape is ``ready`` or ``failed`` (a failed shape is returned, not
        raised: check ``shape.status`` and ``shape.error``); :class:`WaitTimeout` after ``timeout`` seconds.
        """
        if isinstance(path, bytes | bytearray):
            if not filename:
                raise ValueError(
                    "pass `filename` (e.g. 'shape.off') with raw bytes so the API knows the format"
                )
            upload_name, content = filename, bytes(path)
        else:
            upload_name, content = filename or Path(path).name, Path(path).read_bytes()
        data: dict[str, str] = {}
        if label is not None:
            data["label"] = label
        if name is not None:
            data["name"] = name
        if metadata is not None:
            data["metadata"] = json.dumps(dict(metadata))
        response = self._request("POST", "/v1/shapes", data=data, files={"file": (upload_name, content)})
        shape = Shape.from_json(response.json())
        if wait and not shape.done:
            shape = self.wait(shape.id, timeout=timeout)
        return shape

    def get(self, shape_id: int) -> Shape:
        return Shape.from_json(self._request("GET", f"/v1/shapes/{shape_id}").json())

    def list(
        self,
        label: str | None = None,
        status: str | None = None,
        sha256: str | None = None,
        page_size: int = 100,
    ) -> Iterator[Shape]:
        """Every stored shape matching the filters, fetching pages lazily through ``next_cursor``."""
        params: dict[str, Any] = {"limit": page_size}
        for key, value in (("label", label), ("status", status), ("sha256", sha256)):
            if value is not None:
                params[key] = value
        while True:
            body = self._request("GET", "/v1/shapes", params=params).json()
            for item in body.get("items", []):
                yield Shape.from_json(item)
            cursor = body.get("next_cursor")
            if not cursor:
                return
            params["cursor"] = cursor

    def find_by_sha256(self, sha256: str) -> Shape | None:
        """The stored shape with this content hash (``GET /v1/shapes?sha256=``), or None."""
        body = self._request("GET", "/v1/shapes", params={"sha256": sha256, "limit": 1}).json()
        items = body.get("items", [])
        return Shape.from_json(items[0]) if items else None

    def known_hashes(self) -> dict[str, Shape]:
        """Content hash -> shape for every stored shape (one pass over all pages)."""
        return {shape.sha256: shape for shape in self.list() if shape.sha256}

    def delete(self, shape_id: int) -> None:
        self._request("DELETE", f"/v1/shapes/{shape_id}")

    def update_shape(
        self,
        shape_id: int,
        *,
        label: str | None = UNSET,
        name: str = UNSET,
        metadata: Mapping[str, Any] | None = UNSET,
    ) -> Shape:
        """Change a stored shape's ``label``, ``name`` and/or ``metadata`` (``PATCH /v1/shapes/{id}``).

        Arguments left out are kept; ``label=None`` removes the label, ``metadata`` replaces the stored object
        (``None`` or ``{}``: none). Searches with ``label=`` see the change at once. Returns the updated record.
        """
        changes: dict[str, Any] = {}
        for key, value in (("label", label), ("name", name), ("metadata", metadata)):
            if value is not UNSET:
                changes[key] = dict(value) if isinstance(value, Mapping) else value
        if not changes:
            raise ValueError("give at least one of `label`, `name`, `metadata` to change")
        return Shape.from_json(self._request("PATCH", f"/v1/shapes/{shape_id}", json=changes).json())

    def wait(self, shape_id: int, timeout: float = 300.0, poll_interval: float = 0.25) -> Shape:
        """Poll a shape until it is ``ready`` or ``failed``; :class:`WaitTimeout` after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        delay = min(poll_interval, 0.1)
        while True:
            shape = self.get(shape_id)
            if shape.done:
                return shape
            if time.monotonic() >= deadline:
                raise WaitTimeout(shape, timeout)
            time.sleep(min(delay, max(0.0, deadline - time.monotonic())))
            delay = min(delay * 1.5, max(poll_interval, 2.0))

    def mesh(self, shape_id: int) -> tuple[np.ndarray, np.ndarray]:
        """The cleaned mesh the service stores, as ``(vertices (n,3) float64, faces (m,3) int64)``."""
        body = self._request("GET", f"/v1/shapes/{shape_id}/mesh").json()
        vertices = np.asarray(body["vertices"], dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(body["faces"], dtype=np.int64).reshape(-1, 3)
        return vertices, faces

    def file(self, shape_id: int) -> bytes:
        """The original upload, byte for byte."""
        return self._request("GET", f"/v1/shapes/{shape_id}/file").content

    def thumbnail(self, shape_id: int) -> bytes:
        """The PNG thumbnail (``ApiError`` 404 until the worker has rendered it)."""
        return self._request("GET", f"/v1/shapes/{shape_id}/thumbnail.png").content

    def labels(self) -> Any:
        return self._request("GET", "/v1/labels").json()

    def job(self, job_id: int) -> dict[str, Any]:
        body: dict[str, Any] = self._request("GET", f"/v1/jobs/{job_id}").json()
        return body

    # -- search ------------------------------------------------------------------------------------------

    def search(
        self,
        path_or_mesh: QueryInput,
        top_k: int = 10,
        label: str | None = None,
        explain: int | str | None = None,
        filename: str | None = None,
    ) -> SearchResult:
        """Rank stored shapes by how well their dictionaries reconstruct the query's descriptors.

        ``path_or_mesh`` is a file path, raw bytes (the API tells the format from the content; ``filename``,
        e.g. ``"query.obj"``, names it instead), a ``sparseshape.Mesh`` or a ``(vertices, faces)`` pair (sent as
        binary PLY). ``explain="top"`` adds the per-vertex reconstruction error of the query under the best
        match in ``SearchResult.explain``; ``explain=<shape id>`` under that shape.
        """
        upload_name, content = _query_file(path_or_mesh, filename)
        data: dict[str, str] = {"top_k": str(top_k)}
        if label is not None:
            data["label"] = label
        if isinstance(explain, bool) or (isinstance(explain, str) and explain != "top"):
            raise ValueError(f"`explain` takes 'top' or a shape id, got {explain!r}")
        if explain == "top":
            data["explain"] = "top"
        elif explain is not None:
            data["explain_shape_id"] = str(int(explain))
        response = self._request("POST", "/v1/search", data=data, files={"file": (upload_name, content)})
        return SearchResult.from_json(response.json())

    def similar(self, shape_id: int, top_k: int = 10, label: str | None = None) -> SearchResult:
        """Search with a stored shape's own descriptors as the query (the shape itself excluded)."""
        params: dict[str, Any] = {"top_k": top_k}
        if label is not None:
            params["label"] = label
        body = self._request("GET", f"/v1/shapes/{shape_id}/similar", params=params).json()
        return SearchResult.from_json(body)

    # -- service -----------------------------------------------------------------------------------------

    def health(self) -> Health:
        """``/healthz`` and ``/readyz``. Raises ``httpx.TransportError`` when nothing answers."""
        response = self._http.get("/healthz")
        body = _json_or_text(response)
        ready_body: dict[str, Any] | None = None
        ready: bool | None = None
        try:
            ready_response = self._http.get("/readyz")
        except httpx.HTTPError:
            ready_response = None
        if ready_response is not None and ready_response.status_code != 404:
            ready = ready_response.is_success
            ready_body = _json_or_text(ready_response)
        return Health(ok=response.is_success, ready=ready, body=body, ready_body=ready_body)

    def _request(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        response = self._http.request(method, url, **kwargs)
        if response.is_error:
            raise _api_error(response)
        return response


def _json_or_text(response: httpx.Response) -> dict[str, Any]:
    try:
        body = response.json()
    except ValueError:
        return {"text": response.text}
    return body if isinstance(body, dict) else {"value": body}


def _api_error(response: httpx.Response) -> ApiError:
    """The API's ``{"error", "detail"}`` body; anything else (a proxy's page, a 422 list) put in words."""
    error = response.reason_phrase or "HTTPError"
    detail: Any = ""
    try:
        body = response.json()
    except ValueError:
        detail = response.text.strip()[:500]
    else:
        if isinstance(body, dict):
            error = str(body.get("error") or error)
            detail = body.get("detail", "")
        else:
            detail = body
    if not isinstance(detail, str):
        detail = _flatten_detail(detail)
    return ApiError(response.status_code, error, detail)


def _flatten_detail(detail: Any) -> str:
    """FastAPI validation details (a list of {loc, msg}) as one readable line."""
    if isinstance(detail, list):
        parts = []
        for item in detail:
            if isinstance(item, dict) and "msg" in item:
                location = ".".join(str(p) for p in item.get("loc", []) if p != "body")
                parts.append(f"{location}: {item['msg']}" if location else str(item["msg"]))
            else:
                parts.append(str(item))
        return "; ".join(parts)
    out = io.StringIO()
    json.dump(detail, out)
    return out.getvalue()
