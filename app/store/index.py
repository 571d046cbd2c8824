"""In-memory search index: every ready dictionary of one params version as one contiguous float32 array.

The arrays are immutable snapshots swapped under a lock, so a search scores a consistent view without
holding the lock. ``refresh`` polls the database incrementally (at most every ``min_interval_s``);
``remove`` applies a deletion at once.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from datetime import datetime, timedelta

import numpy as np
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from app.store.models import Dictionary, Shape, ShapeStatus


@dataclass(frozen=True)
class IndexSnapshot:
    ids: np.ndarray  # (S,) int64, ascending
    dictionaries: np.ndarray  # (S, d, K) float32, C-contiguous
    labels: np.ndarray  # (S,) object (str or None)
    names: np.ndarray  # (S,) object
    thumbnails: np.ndarray  # (S,) bool: a thumbnail blob exists

    @property
    def size(self) -> int:
        return int(self.ids.shape[0])

    def select(self, label: str | None = None, exclude_id: int | None = None) -> IndexSnapshot:
        """The entries matching ``label`` (all when None), without ``exclude_id``.

        The whole snapshot itself when nothing is filtered out; otherwise one copy of the matching rows only
        (480 bytes per shape with d = 10, K = 12), which is what the scoring kernel needs contiguously.
        """
        mask = np.ones(self.size, dtype=bool)
        if label is not None:
            mask &= self.labels == label
        if exclude_id is not None:
            mask &= self.ids != exclude_id
        if mask.all():
            return self
        return self.take(mask)

    def take(self, mask: np.ndarray) -> IndexSnapshot:
        return IndexSnapshot(
            self.ids[mask],
            np.ascontiguousarray(self.dictionaries[mask]),
            self.labels[mask],
            self.names[mask],
            self.thumbnails[mask],
        )

    def position(self, shape_id: int) -> int | None:
        pos = int(np.searchsorted(self.ids, shape_id))
        return pos if pos < self.size and self.ids[pos] == shape_id else None


def empty_snapshot(n_times: int = 10, n_atoms: int = 12) -> IndexSnapshot:
    return IndexSnapshot(
        np.zeros(0, dtype=np.int64),
        np.zeros((0, n_times, n_atoms), dtype=np.float32),
        np.zeros(0, dtype=object),
        np.zeros(0, dtype=object),
        np.zeros(0, dtype=bool),
    )


def top_k(distances: np.ndarray, ids: np.ndarray, k: int) -> np.ndarray:
    """Positions of the ``k`` smallest distances, ascending, ties broken by id (argpartition, exact sort)."""
    n = distances.shape[0]
    if n == 0 or k <= 0:
        return np.zeros(0, dtype=np.int64)
    if k < n:
        kth = distances[np.argpartition(distances, k - 1)[k - 1]]  # O(n), no full sort
        # every entry tied with the k-th value is a candidate, so the id tie-break is exact
        candidates = np.flatnonzero(distances <= kth)
    else:
        candidates = np.arange(n)
    order = np.lexsort((ids[candidates], distances[candidates]))
    return candidates[order][:k]


class ShapeIndex:
    """The ready dictionaries for ``params_version``; factor once (load), query many (snapshot)."""

    def __init__(self, engine: Engine, params_version: str, *, min_interval_s: float = 0.5) -> None:
        self.engine = engine
        self.params_version = params_version
        self.min_interval_s = min_interval_s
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

    def _ready(self):  # type: ignore[no-untyped-def]
        return (Shape.status == ShapeStatus.READY) & (Shape.params_version == self.params_version)

    def _refresh_locked(self, session: Session) -> None:
        stats = select(func.count(), func.max(Shape.updated_at)).where(self._ready())
        count, newest = session.execute(stats).one()
        if count == self._count and newest == self._watermark:
            return
        snap = self._snapshot
        # rows touched since the watermark (>=, and a small overlap: equal timestamps from another writer)
        query = (
            select(
                Shape.id,
                Shape.name,
                Shape.label,
                Shape.thumbnail_key,
                Dictionary.data,
                Dictionary.n_times,
                Dictionary.n_atoms,
            )
            .join(
                Dictionary,
                (Dictionary.shape_id == Shape.id) & (Dictionary.params_version == self.params_version),
            )
            .where(self._ready())
        )
        if self._watermark is not None and snap.size:
            query = query.where(Shape.updated_at >= self._watermark - timedelta(seconds=1))
        fresh = session.execute(query).all()
        live_ids = np.array(session.scalars(select(Shape.id).where(self._ready())).all(), dtype=np.int64)
        new_ids = np.array([r.id for r in fresh], dtype=np.int64)
        keep = np.isin(snap.ids, live_ids) & ~np.isin(snap.ids, new_ids)
        if fresh:
            new_dicts = np.stack(
                [np.frombuffer(r.data, dtype=np.float32).reshape(r.n_times, r.n_atoms) for r in fresh]
            )
        else:
            new_dicts = np.zeros((0,) + snap.dictionaries.shape[1:], dtype=np.float32)
        ids = np.concatenate([snap.ids[keep], new_ids])
        order = np.argsort(ids, kind="stable")
        self._snapshot = IndexSnapshot(
            ids[order],
            np.ascontiguousarray(np.concatenate([snap.dictionaries[keep], new_dicts])[order]),
            np.concatenate([snap.labels[keep], _objects([r.label for r in fresh])])[order],
            np.concatenate([snap.names[keep], _objects([r.name for r in fresh])])[order],
            np.concatenate(
                [snap.thumbnails[keep], np.array([bool(r.thumbnail_key) for r in fresh], dtype=bool)]
            )[order],
        )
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


def _objects(values: list[object]) -> np.ndarray:
    array = np.empty(len(values), dtype=object)
    array[:] = values
    return array
