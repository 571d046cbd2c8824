"""Sharded scoring on Ray (``SPARSESHAPE_SCORING=ray``): shard actors that each hold one slice of the index, and
the API's side (``ShardSet``) that fans a query out to them and merges their candidates.

A shape lives in shard ``id % SPARSESHAPE_RAY_SHARDS``: ids grow as shapes are uploaded, so every shard gets its
share of the newest ones (contiguous id ranges would send every new shape to the last shard). Each actor keeps
its slice as one contiguous float32 block, refreshed from the database by the API's own incremental poll
(`app.store.index.ShapeIndex` restricted to the shard), and scores it with `sparseshape.sharding.score_shard`.
The API plans the query once for the whole library (`plan_query`: exhaustive or coarse-to-fine, C, the coarse
sample), puts it in the object store once, and merges the shards' exact candidates (`merge_shards`): the same
ids and distances as scoring the whole library in one process (docs/architecture.md, "Sharded scoring on Ray").

Ray is imported inside functions only: this module is imported only when scoring is ``ray``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from app.errors import ServiceUnavailable
from app.settings import Settings
from app.store.db import make_engine
from app.store.index import IndexSnapshot, ShapeIndex

if TYPE_CHECKING:
    from sparseshape.cascade import CascadeParams
    from sparseshape.sharding import ShardCandidates, ShardQuery

log = logging.getLogger("sparseshape.api")
NEEDS_RAY = "SPARSESHAPE_SCORING=ray needs Ray, which is not installed: pip install 'sparseshape[ray]'"
HEALTH_GROUP = "health"  # the actors' second thread: a status call is answered while the shard scores


class ShardWorker:
    """One shard actor's state: the shapes with ``id % n_shards == shard``, polled like the API's index.

    Methods run one at a time in the actor's default thread (numba's workqueue layer is not thread-safe);
    ``status`` runs in the health group's thread and only reads.
    """

    def __init__(self, values: dict[str, Any], shard: int, n_shards: int, threads: int) -> None:
        settings = Settings(**values)
        self.shard, self.n_shards, self.threads = shard, n_shards, threads
        self.index = ShapeIndex(
            make_engine(settings), settings.params().version, min_interval_s=settings.index_refresh_s,
            shard=(shard, n_shards),
        )
        self._loaded = threading.Event()
        self._error: str | None = None
        self._warm_up()  # in __init__: no query runs before the kernels are loaded (cached) or compiled
        threading.Thread(
            target=self._poll, args=(settings.index_refresh_s,), name="shard-refresh", daemon=True
        ).start()

    def _warm_up(self) -> None:
        from sparseshape.cascade import CascadeParams
        from sparseshape.sharding import plan_query, score_shard

        rng = np.random.default_rng(0)
        dictionaries = rng.standard_normal((4, 10, 12)).astype(np.float32)
        dictionaries /= np.linalg.norm(dictionaries, axis=1, keepdims=True)
        descriptors = rng.random((16, 10))
        for params in (CascadeParams(), CascadeParams(exhaustive_up_to=0, sample=2, min_candidates=1)):
            score_shard(dictionaries, np.arange(4), plan_query(descriptors, 4, 1, params=params))

    def _poll(self, interval_s: float) -> None:
        # a shape that became ready is in its shard within about one refresh interval, queried or not
        while True:
            self._refresh(force=True)
            time.sleep(interval_s)

    def _refresh(self, force: bool = False) -> IndexSnapshot | None:
        try:
            snapshot = self.index.refresh(force=force)
        except Exception as exc:  # the database may be briefly unavailable; the next poll retries
            self._error = f"{type(exc).__name__}: {exc}"
            log.warning("shard %d: index refresh failed", self.shard, exc_info=True)
            return None
        self._error = None
        self._loaded.set()
        return snapshot

    def score(self, query: ShardQuery, label: str | None, expected: int) -> ShardCandidates:
        """This shard's candidates for ``query`` among its shapes with ``label`` (all when None).

        ``expected``: how many shapes of this shard the API's index holds; a different count means this
        shard's poll is behind (or ahead), and it refreshes once before scoring.
        """
        import numba

        from sparseshape.sharding import score_shard

        snapshot = self.index.refresh()
        if snapshot.size != expected or not self._loaded.is_set():
            snapshot = self.index.refresh(force=True)  # raises when the database is unreachable: a failed query
            self._loaded.set()
        part = snapshot.select(label=label)
        # numba's thread count is per thread: set it in the thread that scores (the actor's default group)
        numba.set_num_threads(min(self.threads, numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]
        return score_shard(part.dictionaries, part.ids, query)

    def status(self) -> dict[str, Any]:
        return {"shard": self.shard, "pid": os.getpid(), "loaded": self._loaded.is_set(),
                "size": self.index.snapshot().size, "error": self._error}


@dataclass(frozen=True)
class ShardProblem:
    """A shard that cannot score now, for /readyz."""

    shard: int
    reason: str

    def __str__(self) -> str:
        return f"shard {self.shard}: {self.reason}"


class ShardSet:
    """The API's side: ``n`` shard actors (created by this process, so they end with it), a query's fan-out and
    merge, and their status.

    A shard actor that dies is restarted by Ray (``max_restarts=-1``) and a query it was scoring, or that was
    waiting for it, is retried once on the restarted actor (``max_task_retries=1``): it reloads its slice from
    the database first. A query whose retry fails too, or that waits longer than ``timeout_s``, is refused
    with ``ServiceUnavailable`` naming the shard; a ranking is never made from some of the shards.
    """

    def __init__(self, settings: Settings, *, owns_ray: bool) -> None:
        self.settings = settings
        self.n = settings.ray_shards
        self.timeout_s = settings.query_timeout_s
        self._owns_ray = owns_ray
        self._lock = threading.Lock()
        self._actors = [self._spawn(r) for r in range(self.n)]

    @classmethod
    def start(cls, settings: Settings) -> ShardSet:
        """Connect to the cluster at ``SPARSESHAPE_RAY_ADDRESS`` (unless this process already is) and create
        the shard actors; they load their slices in the background (/readyz says when)."""
        try:
            import ray
        except ImportError:
            raise RuntimeError(NEEDS_RAY) from None
        owns = not ray.is_initialized()
        if owns:
            ray.init(address=settings.ray_address or None, include_dashboard=False, namespace="sparseshape")
        return cls(settings, owns_ray=owns)

    def _spawn(self, shard: int) -> Any:
        import ray

        values = {**self.settings.model_dump(), "database_url": self.settings.resolved_database_url}
        threads = max(1, int(self.settings.ray_shard_cpus))
        actor_class = ray.remote(concurrency_groups={HEALTH_GROUP: 1})(ShardWorker)  # type: ignore[call-overload]
        return actor_class.options(
            num_cpus=self.settings.ray_shard_cpus, max_restarts=-1, max_task_retries=1
        ).remote(values, shard, self.n, threads)

    @property
    def actors(self) -> list[Any]:
        return list(self._actors)

    def score(
        self,
        snapshot: IndexSnapshot,
        candidates: IndexSnapshot,
        descriptors: np.ndarray,
        sparsity: int,
        top_k: int,
        *,
        label: str | None,
        params: CascadeParams,
        keep_all: bool = False,
    ) -> tuple[np.ndarray, float]:
        """Distances (S,) float64 aligned with ``candidates`` (``snapshot`` with ``label``), as
        `compute.Scorer.score` returns them for the same library (+inf where a row is not a candidate), and the
        seconds scoring took. ``keep_all``: every row's distance when exhaustive (a fused ranking)."""
        import ray

        from sparseshape.sharding import merge_shards, plan_query

        started = time.perf_counter()
        if not candidates.size:
            return np.zeros(0), 0.0
        query = plan_query(descriptors, candidates.size, top_k, sparsity, params=params, keep_all=keep_all)
        reference = ray.put(query)  # once: every shard reads the same object
        expected = np.bincount(snapshot.ids % self.n, minlength=self.n)
        actors = self.actors
        pending = [a.score.remote(reference, label, int(expected[r])) for r, a in enumerate(actors)]
        ids, distances = merge_shards(self._gather(pending), query)
        dense = np.full(candidates.size, np.inf)
        at = np.minimum(np.searchsorted(candidates.ids, ids), candidates.size - 1)
        known = candidates.ids[at] == ids  # a shard's shape that the API's index does not hold (yet) is dropped
        dense[at[known]] = distances[known]
        return dense, time.perf_counter() - started

    def _gather(self, pending: list[Any]) -> list[ShardCandidates]:
        import ray
        from ray.exceptions import ActorDiedError, GetTimeoutError, RayError

        deadline = time.monotonic() + self.timeout_s
        parts = []
        for shard, reference in enumerate(pending):
            try:
                parts.append(ray.get(reference, timeout=max(0.0, deadline - time.monotonic())))
            except GetTimeoutError:
                for other in pending[shard:]:
                    ray.cancel(other)
                raise ServiceUnavailable(
                    f"shard {shard} of {self.n} did not answer within {self.timeout_s:.0f} s; try again shortly"
                ) from None
            except RayError as exc:
                log.error("shard %d of %d failed while scoring", shard, self.n, exc_info=exc)
                if isinstance(exc, ActorDiedError):
                    self._replace(shard)
                raise ServiceUnavailable(
                    f"shard {shard} of {self.n} failed while scoring ({type(exc).__name__}), and so did its "
                    "retry; no partial ranking is returned: try again shortly"
                ) from None
        return parts

    def _replace(self, shard: int) -> None:
        # restarts exhausted, or killed for good: a new actor for the next query (it loads its slice first)
        with self._lock:
            self._actors[shard] = self._spawn(shard)

    def status(self, timeout_s: float = 2.0) -> tuple[list[dict[str, Any]], list[ShardProblem]]:
        """Every shard's ``ShardWorker.status`` that answered within ``timeout_s``, and what is wrong with the
        others (not loaded yet, not answering: starting or restarting, or dead)."""
        import ray
        from ray.exceptions import ActorDiedError, RayError

        actors = self.actors
        pending = [a.status.options(concurrency_group=HEALTH_GROUP).remote() for a in actors]
        ray.wait(pending, num_returns=len(pending), timeout=timeout_s)
        answers, problems = [], []
        for shard, reference in enumerate(pending):
            try:
                answer = ray.get(reference, timeout=0)
            except ray.exceptions.GetTimeoutError:
                problems.append(ShardProblem(shard, f"no answer within {timeout_s:g} s (starting or restarting)"))
                continue
            except RayError as exc:
                problems.append(ShardProblem(shard, f"{type(exc).__name__}; a new actor is starting"))
                if isinstance(exc, ActorDiedError):
                    self._replace(shard)
                continue
            answers.append(answer)
            if not answer["loaded"]:
                reason = "not loaded yet" + (f" ({answer['error']})" if answer["error"] else "")
                problems.append(ShardProblem(shard, reason))
        return answers, problems

    def close(self) -> None:
        import ray

        for actor in self.actors:
            try:
                ray.kill(actor)
            except Exception:  # already gone
                pass
        if self._owns_ray:
            ray.shutdown()
