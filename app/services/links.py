"""Each stored shape's neighbour links: its nearest others under the complete ranking, which the `robust` preset's
ranking walks (`sparseshape.ranking.diffused`; docs/method.md "Complete queries: diffused over the library").

A shape's links are its /similar ranking's first ``Ranking.diffusion`` shapes (fused, not diffused) with their
Gaussian affinities (`sparseshape.ranking.neighbour_affinities`), stored in its dictionary row as k int64 ids
then k float32 affinities. `relink` fills them for every ready shape that has none (``everything``: for all of
them again, after the library grew: a shape's list never names shapes stored after it was made, though those
link to it). One /similar search a shape.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from sqlalchemy import select, update

from app.errors import Conflict, NotFound
from app.services.container import Services
from app.services.search import _ranking_scores, stored_query
from app.store.db import transaction
from app.store.models import Dictionary, Shape, ShapeStatus, utcnow
from sparseshape.ranking import PRESET_RANKINGS, strongest_links


@dataclass(frozen=True)
class RelinkReport:
    linked: int  # shapes whose links were written
    skipped: int  # shapes gone or no longer ready meanwhile


def shape_links(services: Services, shape_id: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The shape's ``k`` nearest others (shape ids, strongest link first) and their affinities, under its
    params version's complete ranking before any diffusion: what a diffusing ranking's graph holds for it."""
    with services.reader() as session:
        query = stored_query(services, session, shape_id, k)
    candidates, distances = query.candidates, query.distances
    positions = np.flatnonzero(candidates.ids != shape_id)
    scores, _, _ = _ranking_scores(services, candidates, distances, positions, query.info, query.own, diffuse=False)
    row = np.full(candidates.size, np.inf)
    row[positions] = scores[positions]
    linked, affinities = strongest_links(row, k)
    return candidates.ids[linked].astype(np.int64), affinities.astype(np.float32)


def links_blob(ids: np.ndarray, affinities: np.ndarray) -> bytes:
    """The ``Dictionary.links`` bytes: the ids as int64, then the affinities as float32."""
    return np.asarray(ids, dtype=np.int64).tobytes() + np.asarray(affinities, dtype=np.float32).tobytes()


def relink(
    services: Services,
    *,
    everything: bool = False,
    progress: Callable[[int, int], None] | None = None,
    batch: int = 200,
    stop: threading.Event | None = None,
) -> RelinkReport:
    """Link every ready shape of this params version that has no links (``everything``: every one), ``batch``
    shapes a transaction. The index is brought up to date first, so that the lists are made against the library
    as it is now, as the evaluation's graph is (a shape that becomes ready meanwhile joins the later lists). Each
    written row bumps its shape's ``updated_at``, so the API's index
    reads the links at its next poll. ``progress(done, total)`` after each batch; ``stop`` set: the rest is left
    for the next call."""
    k = PRESET_RANKINGS[services.params.preset].diffusion
    if k == 0:
        return RelinkReport(0, 0)
    version = services.params.version
    with services.reader() as session:
        wanted = select(Dictionary.shape_id).join(Shape, Shape.id == Dictionary.shape_id).where(
            Dictionary.params_version == version, Shape.status == ShapeStatus.READY,
            Shape.params_version == version,
        )
        if not everything:
            wanted = wanted.where(Dictionary.links.is_(None))
        ids = list(session.scalars(wanted.order_by(Dictionary.shape_id)))
    services.index.refresh(force=True)
    if progress is not None:
        progress(0, len(ids))
    linked = skipped = 0
    for start in range(0, len(ids), batch):
        rows = {}
        for shape_id in ids[start : start + batch]:
            if stop is not None and stop.is_set():
                break
            try:
                rows[shape_id] = links_blob(*shape_links(services, shape_id, k))
            except (NotFound, Conflict):  # deleted or re-described since the list was read
                skipped += 1
        with transaction(services.writer) as session:
            now = utcnow()
            for shape_id, blob in rows.items():
                written = session.execute(  # type: ignore[attr-defined]
                    update(Dictionary)
                    .where(Dictionary.shape_id == shape_id, Dictionary.params_version == version)
                    .values(links=blob)
                ).rowcount
                if written:
                    session.execute(update(Shape).where(Shape.id == shape_id).values(updated_at=now))
                linked += int(bool(written))
                skipped += int(not written)
        if progress is not None:
            progress(min(start + batch, len(ids)), len(ids))
        if stop is not None and stop.is_set():
            break
    return RelinkReport(linked, skipped)


class Linker:
    """The API's own relinking (``SPARSESHAPE_RELINK_INTERVAL_S``): what a newcomer's library needs to be ranked
    as the evaluation ranks it, with no job to run. Each `step` links the shapes stored since the last, and every
    shape again once the library has doubled since the last full pass (a list names only the shapes that existed
    when it was made), while it holds at most ``relink_all_up_to`` shapes: the full passes of a library grown to
    N cost about 2N searches in all, and a larger one's is a batch job (`sparseshape relink --all`)."""

    def __init__(self, services: Services) -> None:
        self.services = services
        self.full_size = 0  # the library's size at the last full pass

    def step(self, stop: threading.Event | None = None) -> RelinkReport:
        snapshot = self.services.index.snapshot()
        size = snapshot.size
        if size == 0:
            return RelinkReport(0, 0)
        if self.full_size == 0 and snapshot.linked.any():
            self.full_size = size  # linked before this process started: taken as the last full pass
        grown = 0 < self.full_size and size >= 2 * self.full_size
        everything = grown and size <= self.services.settings.relink_all_up_to
        if not everything and snapshot.linked.all():
            return RelinkReport(0, 0)
        report = relink(self.services, everything=everything, batch=50, stop=stop)
        if (everything or self.full_size == 0) and not (stop is not None and stop.is_set()):
            self.full_size = size
        return report
