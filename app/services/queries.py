"""Described queries: what a search says about its query (``QueryInfo``), and the last few kept by handle.

A search by upload keeps its description (descriptors, the vertex of each, the cleaned mesh) under a random,
unguessable handle, so that explaining a match later costs one scoring of one dictionary instead of a second
upload, parse and describe. The cache is in this process's memory only: an API run as several processes (behind
a load balancer, or ``uvicorn --workers``) does not share it, and a handle made by one process is unknown to the
others. A client that gets 404 for a handle searches again (``POST /v1/search?explain=<id>``), which the page does.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pydantic import BaseModel, Field

if TYPE_CHECKING:  # numpy and the core stay out of this module's imports: the query children import it
    import numpy as np

    from app.store.models import Shape
    from sparseshape import ShapeDescription

# Bounds of the cache, per API process: enough for the searches a page is looking at, not a store. A 15k-vertex
# query takes about 1.8 MB, the largest accepted (500k vertices) about 60 MB.
MAX_QUERIES = 32
MAX_QUERY_BYTES = 128 * 1024 * 1024
QUERY_TTL_S = 15 * 60.0  # unused this long, a handle expires: it explains a search just made, it keeps nothing
HANDLE_BYTES = 16  # 128 random bits: 22 URL-safe characters


def _is_none(value: object) -> bool:
    return value is None


# An upload of thousands of specks is still answered, with a response its caller can read (its pieces under
# robust's bridge_share can never be used anyway).
MAX_LISTED_PIECES = 32


class QueryPiece(BaseModel):
    """One connected piece of an uploaded query described with pieces (``Params.min_piece_share`` or
    ``Params.bridge_share``)."""

    vertices: int
    faces: int
    area_share: float = Field(description="the piece's share of the query's surface area")
    used: bool = Field(description="whether the piece's descriptors are among the query's")
    descriptors: int = Field(description="the query's descriptors from this piece")
    reason: str | None = Field(default=None, description="why the piece is not used")


class QueryInfo(BaseModel):
    """The query of a search: its sizes after cleaning and the cleaning figures, as described now (an upload)
    or as stored (/similar). ``shape_id`` (/similar), ``timings`` (uploads) and ``pieces`` (an upload in several
    connected pieces) are absent where they do not apply.
    """

    shape_id: int | None = Field(
        default=None, exclude_if=_is_none, description="the stored shape used as the query (/similar only)"
    )
    vertices: int | None
    faces: int | None
    descriptors: int
    boundary_vertices_excluded: int | None
    components_removed: int | None
    area: float | None
    pieces: list[QueryPiece] | None = Field(
        default=None, exclude_if=_is_none,
        description="the query's connected pieces, largest first (an upload in several pieces only): every used "
        f"piece, and unused ones up to {MAX_LISTED_PIECES} in all",
    )
    pieces_not_listed: int | None = Field(
        default=None, exclude_if=_is_none,
        description="how many of the smallest unused pieces `pieces` leaves out (absent when it lists them all)",
    )
    timings: dict[str, float] | None = Field(
        default=None, exclude_if=_is_none, description="seconds per describe stage (uploads only)"
    )
    simplified_from_vertices: int | None = Field(
        default=None, exclude_if=_is_none,
        description="the cleaned query's vertex count before it was simplified to `vertices` to fit the compute "
        "budget (SPARSESHAPE_VERTEX_BUDGET); absent when it was described as uploaded",
    )

    @classmethod
    def of_description(cls, query: ShapeDescription, *, simplified_from_vertices: int | None = None) -> QueryInfo:
        """An uploaded query, as ``describe_query`` described it (``simplified_from_vertices``: the cleaned
        mesh's vertex count when it was simplified to fit the vertex budget first)."""
        pieces, pieces_not_listed = _several_pieces(query)
        return cls(
            simplified_from_vertices=simplified_from_vertices,
            vertices=int(query.n_vertices),
            faces=int(query.n_faces),
            descriptors=int(query.descriptors.shape[0]),
            boundary_vertices_excluded=int(query.boundary_vertices_excluded),
            components_removed=int(query.components_removed),
            area=float(query.area),
            pieces=pieces,
            pieces_not_listed=pieces_not_listed,
            timings={k: round(float(v), 4) for k, v in query.timings.items()},
        )

    @classmethod
    def of_shape(cls, shape: Shape, n_descriptors: int) -> QueryInfo:
        """A stored shape as the query, from its row (described by a worker)."""
        return cls(
            shape_id=shape.id,
            vertices=shape.n_vertices,
            faces=shape.n_faces,
            descriptors=n_descriptors,
            boundary_vertices_excluded=shape.boundary_vertices_excluded,
            components_removed=shape.components_removed,
            area=shape.area,
            simplified_from_vertices=shape.simplified_from_vertices,
        )


def _several_pieces(query: ShapeDescription) -> tuple[list[QueryPiece] | None, int | None]:
    """The pieces to list (every used one, unused ones up to `MAX_LISTED_PIECES` in all, largest first) and how
    many were left out; ``(None, None)`` for a query in one piece."""
    if len(query.pieces) <= 1:
        return None, None
    room = max(0, MAX_LISTED_PIECES - sum(piece.used for piece in query.pieces))
    listed = []
    for piece in query.pieces:
        if not piece.used:
            if room == 0:
                continue
            room -= 1
        listed.append(QueryPiece(
            vertices=piece.vertices, faces=piece.faces, area_share=round(float(piece.area_share), 6),
            used=piece.used, descriptors=piece.descriptors, reason=piece.reason,
        ))
    left_out = len(query.pieces) - len(listed)
    return listed, left_out or None


@dataclass(frozen=True)
class DescribedQuery:
    """An uploaded query, described in a query child (``app.services.compute.describe_upload``).

    descriptors : ndarray of shape (n, d), float32
    kept_vertices : ndarray of shape (n,), int64 -- the vertex of each descriptor (boundary and its ring excluded)
    vertices : ndarray of shape (V, 3), float64 -- the cleaned mesh, rounded to 6 decimals (what explain returns)
    faces : ndarray of shape (F, 3), integer
    bof : ndarray of shape (64,), float64, or None -- the HKS bag-of-features of a query without boundary when the
    preset's ranking fuses (`sparseshape.bof`), of a query with one's capped surface when it fuses partial queries
    with it (``Ranking.partial_bof_fusion``); rounded as the index holds it (`sparseshape.levels.as_stored`);
    None otherwise
    shape_dna : ndarray of shape (30,), float32, or None -- a query without boundary's Shape-DNA, with ``bof``
    covariance : ndarray, float32, or None -- the log-covariance of its descriptors (`sparseshape.covariance`), when
    the preset's ranking fuses some query with it
    distribution : ndarray of shape (32,), uint8, or None -- the shape distribution of the query
    (`sparseshape.distribution`), when the preset's ranking fuses queries of its kind (with or without boundary) with it
    """

    descriptors: np.ndarray
    kept_vertices: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    info: QueryInfo
    describe_s: float = 0.0
    bof: np.ndarray | None = None
    shape_dna: np.ndarray | None = None
    covariance: np.ndarray | None = None
    distribution: np.ndarray | None = None

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in (self.descriptors, self.kept_vertices, self.vertices, self.faces)))


class QueryCache:
    """The last described queries of this process by handle: least recently used first out, bounded by count
    (``max_entries``), total array bytes (``max_bytes``) and time unused (``ttl_s``). Thread-safe.

    Not shared between processes (see the module docstring): an unknown handle may simply be another process's.
    """

    def __init__(
        self,
        max_entries: int = MAX_QUERIES,
        max_bytes: int = MAX_QUERY_BYTES,
        ttl_s: float = QUERY_TTL_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if max_entries < 1 or max_bytes < 1 or ttl_s <= 0:
            raise ValueError(
                f"max_entries, max_bytes and ttl_s must be positive, got {max_entries}, {max_bytes}, {ttl_s}"
            )
        self.max_entries = max_entries
        self.max_bytes = max_bytes
        self.ttl_s = ttl_s
        self._clock = clock
        self._lock = threading.Lock()
        self._entries: OrderedDict[str, tuple[float, DescribedQuery]] = OrderedDict()  # (last used, query)
        self._bytes = 0

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def nbytes(self) -> int:
        """The bytes of the arrays held."""
        return self._bytes

    def put(self, query: DescribedQuery) -> str | None:
        """Keep ``query``; returns its new handle, or None when it alone is over ``max_bytes`` (not kept)."""
        size = query.nbytes
        if size > self.max_bytes:
            return None
        handle = secrets.token_urlsafe(HANDLE_BYTES)
        with self._lock:
            self._entries[handle] = (self._clock(), query)
            self._bytes += size
            self._evict_locked()
        return handle

    def get(self, handle: str) -> DescribedQuery | None:
        """The query kept under ``handle``, or None when unknown, evicted or expired; a hit counts as a use."""
        with self._lock:
            self._evict_locked()
            entry = self._entries.get(handle)
            if entry is None:
                return None
            self._entries[handle] = (self._clock(), entry[1])
            self._entries.move_to_end(handle)
            return entry[1]

    def _evict_locked(self) -> None:
        # least recently used first, so the first entry is also the longest unused
        expired_before = self._clock() - self.ttl_s
        while self._entries:
            handle, (used, query) = next(iter(self._entries.items()))
            over = len(self._entries) > self.max_entries or self._bytes > self.max_bytes
            if not over and used >= expired_before:
                break
            del self._entries[handle]
            self._bytes -= query.nbytes
