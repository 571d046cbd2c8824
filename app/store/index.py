"""In-memory search index: every ready dictionary of one params version as one contiguous float32 array.

The arrays are immutable snapshots swapped under a lock, so a search scores a consistent view without
holding the lock. ``refresh`` polls the database incrementally (at most every ``min_interval_s``);
``remove`` applies a deletion at once.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, fields
from datetime import datetime, timedelta
from typing import Any

import numpy as np
from sqlalchemy import Engine, Select, func, select
from sqlalchemy.orm import Session

from app.store.models import Dictionary, Shape, ShapeStatus
from sparseshape.bof import N_SHAPE_DNA, N_WORDS
from sparseshape.covariance import covariance_length
from sparseshape.distribution import N_BINS
from sparseshape.levels import histogram_levels
from sparseshape.ranking import affinity_levels


@dataclass(frozen=True)
class IndexSnapshot:
    """What a search ranks by, one row per ready shape. Names are not held (a name is up to 255 characters, more
    than a shape's dictionary): a search reads those of its matches (`app.services.search`)."""

    ids: np.ndarray  # (S,) int64, ascending
    dictionaries: np.ndarray  # (S, d, K) float32, C-contiguous
    labels: np.ndarray  # (S,) object (str or None)
    thumbnails: np.ndarray  # (S,) bool: a thumbnail blob exists
    # (S, N_WORDS) uint8: bag-of-features histograms as levels (sparseshape.bof, sparseshape.levels; the evaluation
    # rounds them the same way), zero rows where none; and of its partial version's capped surface, zero rows where
    # none
    bof: np.ndarray
    version_bof: np.ndarray
    # (S, N_SHAPE_DNA) float16: Shape-DNA (sparseshape.bof; the evaluation's fusion rounds it the same way), NaN
    # rows where none
    shape_dna: np.ndarray
    # (S, d (d + 1) / 2) float16 (the values `sparseshape.covariance` rounds to): the log-covariance of each shape's
    # descriptors, NaN rows where none; and of its partial version's (Params.augment), NaN rows where none
    covariance: np.ndarray
    version_covariance: np.ndarray
    # (S, N_BINS) uint8: the shape distribution of each shape (sparseshape.distribution), zero rows where none; and of
    # its partial version's, zero rows where none
    distribution: np.ndarray
    version_distribution: np.ndarray
    # (S, N_LINKS) int32 and uint8: each shape's nearest others under the complete ranking (shape ids, -1 where
    # none) and their affinities in 255ths (`sparseshape.ranking.neighbour_links`, `affinity_levels`; stored by
    # `app.services.links`), which a diffusing ranking walks; and (S,) bool, whether a shape's links are known
    # (False: not linked since it was stored; `no_links`).
    link_ids: np.ndarray
    link_affinities: np.ndarray
    linked: np.ndarray

    @property
    def size(self) -> int:
        return int(self.ids.shape[0])

    def select(self, label: str | None = None) -> IndexSnapshot:
        """The entries with ``label`` (all when None).

        The whole snapshot itself when nothing is filtered out; otherwise one copy of the matching rows only
        (480 bytes per shape with d = 10, K = 12), which is what the scoring kernel needs contiguously. (A single
        shape to leave out, as for /similar, is better scored and then dropped from the ranking: no copy.)
        """
        if label is None:
            return self
        mask = self.labels == label
        return self if mask.all() else self.take(mask)

    def columns(self) -> list[np.ndarray]:
        """Every per-shape array, in the order of the fields (what the constructor takes)."""
        return [getattr(self, f.name) for f in fields(self)]

    def take(self, mask: np.ndarray) -> IndexSnapshot:
        return IndexSnapshot(*(np.ascontiguousarray(column[mask]) for column in self.columns()))

    def position(self, shape_id: int) -> int | None:
        pos = int(np.searchsorted(self.ids, shape_id))
        return pos if pos < self.size and self.ids[pos] == shape_id else None


# Links per shape the index holds (`IndexSnapshot.link_ids`): the robust preset's diffusion links each shape to
# its 5 nearest (`sparseshape.ranking.PRESET_RANKINGS`); a longer stored list is cut to its strongest 5. At 1M
# shapes 26 MB of the index's memory (ids 20, affinities 5, the linked flags 1).
N_LINKS = 5


def no_links(size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`IndexSnapshot`'s last three columns for ``size`` shapes none of which is linked."""
    return (np.full((size, N_LINKS), -1, dtype=np.int32), np.zeros((size, N_LINKS), dtype=np.uint8),
            np.zeros(size, dtype=bool))


def empty_snapshot(n_times: int = 10, n_atoms: int = 12) -> IndexSnapshot:
    return IndexSnapshot(
        np.zeros(0, dtype=np.int64),
        np.zeros((0, n_times, n_atoms), dtype=np.float32),
        np.zeros(0, dtype=object),
        np.zeros(0, dtype=bool),
        np.zeros((0, N_WORDS), dtype=np.uint8),
        np.zeros((0, N_WORDS), dtype=np.uint8),
        np.zeros((0, N_SHAPE_DNA), dtype=np.float16),
        np.zeros((0, covariance_length(n_times)), dtype=np.float16),
        np.zeros((0, covariance_length(n_times)), dtype=np.float16),
        np.zeros((0, N_BINS), dtype=np.uint8),
        np.zeros((0, N_BINS), dtype=np.uint8),
        *no_links(0),
    )


class ShapeIndex:
    """The ready dictionaries for ``params_version``; factor once (load), query many (snapshot)."""

    def __init__(
        self, engine: Engine, params_version: str, *, min_interval_s: float = 0.5, shard: tuple[int, int] | None = None
    ) -> None:
        """``shard = (r, n)``: hold only the shapes with ``id % n == r`` (a shard of sharded scoring,
        ``app.services.shards``); every query of the poll is restricted to them, so the incremental logic below
        is the same for the whole library and for a shard."""
        if shard is not None and not (isinstance(shard[1], int) and shard[1] >= 1 and 0 <= shard[0] < shard[1]):
            raise ValueError(f"`shard` should be (r, n) with 0 <= r < n, got {shard!r}")
        self.engine = engine
        self.params_version = params_version
        self.min_interval_s = min_interval_s
        self.shard = shard
        self._lock = threading.Lock()
        self._snapshot = empty_snapshot()
        self._last_refresh = 0.0
        self._watermark: datetime | None = None  # max shapes.updated_at seen
        self._count = -1

    def snapshot(self) -> IndexSnapshot:
        return self._snapshot

    def refresh(self, force: bool = False) -> IndexSnapshot:
        """Bring the snapshot up to date with the database; cheap when nothing changed."""
        with self._lock:
            if not force and time.monotonic() - self._last_refresh < self.min_interval_s:
                return self._snapshot
            self._last_refresh = time.monotonic()
            with Session(self.engine) as session:
                self._refresh_locked(session)
            return self._snapshot

    def _searchable(self, *columns: Any) -> Select[Any]:
        """``select(*columns)`` over the ready shapes of this params version, joined with their dictionaries."""
        return (
            select(*columns)
            .join(
                Dictionary,
                (Dictionary.shape_id == Shape.id) & (Dictionary.params_version == self.params_version),
            )
            .where(self._ready())
        )

    def _ready(self) -> Any:
        """The ready shapes of this params version (of this shard)."""
        ready = (Shape.status == ShapeStatus.READY) & (Shape.params_version == self.params_version)
        if self.shard is not None:
            ready &= Shape.id % self.shard[1] == self.shard[0]
        return ready

    def _refresh_locked(self, session: Session, reload: bool = False) -> None:
        # Core rows, not ORM ones: the ORM's per-row work was most of the time of a 100k-shape load
        connection = session.connection()
        # shapes only, no join: this runs twice a second (the join cost 10x as much on PostgreSQL at 100k shapes)
        stats = select(func.count(), func.max(Shape.updated_at)).where(self._ready())
        count, newest = connection.execute(stats).one()
        if count == self._count and newest == self._watermark:
            return
        snap = self._snapshot
        # rows touched since the watermark (>=, and a small overlap: equal timestamps from another writer)
        query = self._searchable(
            Shape.id, Shape.label, Shape.thumbnail_key, Dictionary.data, Dictionary.n_times,
            Dictionary.n_atoms, Dictionary.bof, Dictionary.version_bof, Dictionary.shape_dna, Dictionary.covariance,
            Dictionary.version_covariance, Dictionary.distribution, Dictionary.version_distribution, Dictionary.links,
        ).order_by(Shape.id)
        if self._watermark is not None and snap.size:
            query = query.where(Shape.updated_at >= self._watermark - timedelta(seconds=1))
        fresh = connection.execute(query).all()
        new_ids = np.fromiter((r.id for r in fresh), dtype=np.int64, count=len(fresh))  # ascending
        reread = np.isin(snap.ids, new_ids)  # held rows read again: the fresh copy replaces them
        keep = ~reread
        # Every ready shape is either held or re-read, so a count that differs means some shape stopped being
        # ready (deleted, or re-described by another process) or was missed: only then read all the searchable
        # ids (100k rows).
        if int(keep.sum()) + new_ids.size != count:
            live = np.fromiter(connection.execute(self._searchable(Shape.id)).scalars(), dtype=np.int64)
            keep &= np.isin(snap.ids, live)
            if not reload and not np.isin(live, np.concatenate([snap.ids[keep], new_ids])).all():
                # searchable shapes neither held nor re-read: their updated_at is older than the watermark (a
                # writer whose clock is more than the 1 s overlap behind ours). Read everything once.
                self._snapshot, self._watermark, self._count = empty_snapshot(), None, -1
                self._refresh_locked(session, reload=True)
                return
        if snap.size == 0:  # the empty snapshot's (10, 12) is only a default: take the rows' own (d, K)
            snap = empty_snapshot(*((fresh[0].n_times, fresh[0].n_atoms) if fresh else (10, 12)))
        new_dicts = _dictionaries(fresh, snap.dictionaries.shape[1:])
        labels = _objects(_shared([r.label for r in fresh]))
        thumbnails = np.array([bool(r.thumbnail_key) for r in fresh], dtype=bool)
        bofs, version_bofs = (histogram_levels(_vectors(fresh, name, N_WORDS)) for name in ("bof", "version_bof"))
        dnas = _vectors(fresh, "shape_dna", N_SHAPE_DNA).astype(np.float16)
        covariances = _vectors(fresh, "covariance", snap.covariance.shape[1]).astype(np.float16)
        versions = _vectors(fresh, "version_covariance", snap.covariance.shape[1]).astype(np.float16)
        distributions = _histograms(fresh, "distribution")
        version_distributions = _histograms(fresh, "version_distribution")
        link_ids, link_affinities, linked = _links(fresh)
        new_columns = [new_ids, new_dicts, labels, thumbnails, bofs, version_bofs, dnas, covariances, versions,
                       distributions, version_distributions, link_ids, link_affinities,
                       linked]  # in the order of IndexSnapshot's fields
        added = ~np.isin(new_ids, snap.ids)
        if (keep | reread).all() and (snap.size == 0 or not added.any() or new_ids[added][0] > snap.ids[-1]):
            # the usual case: nothing gone and new shapes above every held id (they become ready in id order):
            # one copy, the re-read rows (the poll's overlap) overwritten in place, no reordering
            at = np.searchsorted(snap.ids, new_ids[~added])
            columns = []
            for old, new in zip(snap.columns(), new_columns, strict=True):
                if not old.size:  # the first load: no copy at all
                    columns.append(new)
                    continue
                column = np.concatenate([old, new[added]])  # a new array: the old snapshot stays as it was
                column[at] = new[~added]
                columns.append(column)
            self._snapshot = IndexSnapshot(*columns)
        else:
            order = np.argsort(np.concatenate([snap.ids[keep], new_ids]), kind="stable")
            self._snapshot = IndexSnapshot(*(
                np.ascontiguousarray(np.concatenate([old[keep], new])[order])
                for old, new in zip(snap.columns(), new_columns, strict=True)
            ))
        self._count, self._watermark = count, newest

    def remove(self, shape_id: int) -> None:
        """Drop one shape at once (the DELETE endpoint calls this after its commit)."""
        with self._lock:
            snap = self._snapshot
            keep = snap.ids != shape_id
            if keep.all():
                return
            self._snapshot = snap.take(keep)
            self._count = -1  # force the next poll to re-read


def _dictionaries(rows: Sequence[Any], shape: tuple[int, ...]) -> np.ndarray:
    """(len(rows), d, K) float32 from the rows' blobs, (d, K) = ``shape``: one join and one copy; row by row
    when a row has other dimensions (which then fails to join the index, as it should)."""
    d, K = shape
    if all(r.n_times == d and r.n_atoms == K and len(r.data) == 4 * d * K for r in rows):
        return np.frombuffer(b"".join(r.data for r in rows), dtype=np.float32).reshape(len(rows), d, K)
    return np.stack([np.frombuffer(r.data, dtype=np.float32).reshape(r.n_times, r.n_atoms) for r in rows])


def _vectors(rows: Sequence[Any], column: str, length: int) -> np.ndarray:
    """(len(rows), length) float32 from each row's ``column`` blob (a global descriptor, `sparseshape.bof` or
    `sparseshape.covariance`); a NaN row for a dictionary stored without one."""
    out = np.full((len(rows), length), np.nan, dtype=np.float32)
    for i, r in enumerate(rows):
        blob = getattr(r, column)
        if blob is not None and len(blob) == 4 * length:
            out[i] = np.frombuffer(blob, dtype=np.float32)
    return out


def _histograms(rows: Sequence[Any], column: str) -> np.ndarray:
    """(len(rows), N_BINS) uint8 from each row's ``column`` blob (a shape distribution, `sparseshape.distribution`); a
    zero row (no counts) for a dictionary stored without one."""
    out = np.zeros((len(rows), N_BINS), dtype=np.uint8)
    for i, r in enumerate(rows):
        blob = getattr(r, column)
        if blob is not None and len(blob) == N_BINS:
            out[i] = np.frombuffer(blob, dtype=np.uint8)
    return out


def _links(rows: Sequence[Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(len(rows), N_LINKS) int32 shape ids (-1 where none) and uint8 affinities (`affinity_levels`) from each
    row's ``links`` blob (`app.services.links`: k int64 ids, then k float32 affinities, strongest first), and
    (len(rows),) bool: whether the row has links at all (NULL: never linked). Ids beyond int32 are dropped: they
    cannot be held."""
    ids, affinities, linked = no_links(len(rows))
    for i, r in enumerate(rows):
        blob = r.links
        if blob is None or len(blob) % 12:
            continue
        k = len(blob) // 12
        neighbours = np.frombuffer(blob, dtype=np.int64, count=k)
        weights = np.frombuffer(blob, dtype=np.float32, offset=8 * k)
        fits = (neighbours >= 0) & (neighbours <= np.iinfo(np.int32).max)
        neighbours, weights = neighbours[fits][:N_LINKS], weights[fits][:N_LINKS]
        ids[i, : neighbours.size] = neighbours
        affinities[i, : weights.size] = affinity_levels(weights)
        linked[i] = True
    return ids, affinities, linked


def _shared(values: list[str | None]) -> list[str | None]:
    """One str object per distinct value: a label repeats over many rows, and each row read from the database
    is a new str (~55 bytes; 55 MB at 1M shapes otherwise)."""
    seen: dict[str, str] = {}
    return [None if v is None else seen.setdefault(v, v) for v in values]


def _objects(values: Sequence[object]) -> np.ndarray:
    array = np.empty(len(values), dtype=object)
    array[:] = values
    return array
