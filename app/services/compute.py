"""Where the API computes: a bounded pool of child processes that parse and describe meshes, and a scorer
that scores queries in the API process itself, so the event loop never computes.

Describing (parse, clean, spectrum, HKS descriptors) runs in spawned children with one BLAS/numba thread each: it is
single-threaded work with native pools that would fight each other across processes. The children return the
query's descriptors and cleaned mesh (``describe_upload``), never receive the dictionaries: pickling the
(S, 10, 12) index to a child on every query cost 46 MB at 100k shapes. Scoring runs in the request's thread
(FastAPI runs the sync routes in its threadpool) with numba's parallel kernel, which releases the GIL
(``nogil``) and uses all of numba's threads; ``Scorer`` lets one call run at a time. This module imports nothing
heavy at the top: a child sets its thread limits first.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import TYPE_CHECKING, Any

from app.errors import OverBudget, ServiceUnavailable, TooManyRequests

if TYPE_CHECKING:
    from app.services.queries import DescribedQuery
    from app.settings import Settings

log = logging.getLogger("sparseshape.api")
STARTUP_S = 120.0  # a query process's imports (seconds on a loaded machine), outside any query's time budget


def _init_child(memory_mb: int = 0) -> None:
    from app.runtime import limit_address_space, prepare_compute_process

    # Ctrl-C in a terminal signals the whole process group: the API shuts its pool down, and a child that took
    # the SIGINT itself would only die mid-call (or print a KeyboardInterrupt traceback from its idle wait).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    prepare_compute_process()
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), name="parent-watch", daemon=True).start()
    _warm_up()  # the imports' address space is reserved before the ceiling, which then bounds the queries only
    limit_address_space(memory_mb)


def _exit_with_parent(parent: int) -> None:
    # A SIGKILLed API cannot shut its pool down, and an idle child blocks on its call queue forever: without
    # this, every hard restart of the API would leave its query processes (hundreds of MB each) behind.
    while True:
        time.sleep(1.0)
        if os.getppid() != parent:
            os._exit(0)


def _warm_up() -> bool:
    """Import the core (numpy, scipy, trimesh, numba) and the result types (pydantic) once, off the request
    path; describing compiles nothing."""
    try:
        import app.services.queries  # noqa: F401
        import sparseshape  # noqa: F401
    except Exception:  # a failed warm-up only costs the first query its imports
        return False
    return True


def _child_main(connection: Connection, memory_mb: int) -> None:
    """A query child: one ``(function, args)`` call at a time from ``connection``, until ``None`` or EOF.

    The reply is ``("ok", value)``, ``("error", exception)`` or ``("memory", None)``: a ``MemoryError`` (the
    ceiling) is told apart, since the parent answers it with 413 and replaces this process.
    """
    _init_child(memory_mb)
    connection.send(("ready", None))
    while True:
        try:
            task = connection.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        function, args = task
        try:
            reply: tuple[str, Any] = ("ok", function(*args))
        except MemoryError:
            reply = ("memory", None)
        except Exception as exc:
            reply = ("error", exc)
        try:
            connection.send(reply)
        except MemoryError:
            connection.send(("memory", None))
        except Exception as exc:  # an unpicklable result or exception: nothing was sent yet
            connection.send(("error", RuntimeError(f"the query's result could not be sent back: {exc!r}")))


@dataclass(eq=False)
class _Child:
    process: BaseProcess
    connection: Connection
    ready: bool = False  # its imports are done ("ready" received): the time budget counts from here


@dataclass(eq=False)
class _Ticket:
    """One call waiting for a child; ``child`` is set by the dispatcher under the pool's lock."""

    client: str
    child: _Child | None = None


class QueryPool:
    """``size`` child processes that parse and describe, shared fairly between clients.

    Each call runs in one child under a memory ceiling (``memory_mb``, ``RLIMIT_AS`` in the child) and a time
    budget (``timeout_s``). A child over either is stopped and replaced, and only its call fails, with 413
    (`app.errors.OverBudget`); any other call keeps its child. A child that dies otherwise fails its call with 503.

    Fairness (issue 16): calls are tagged with the client of the request (`app.services.fairness.current_client`;
    untagged calls share one client). A client has at most ``client_max_inflight`` calls running in children and
    ``client_max_queued`` waiting, served in its arrival order; a free child goes to the waiting client whose
    last turn is the oldest (round robin), so one client's burst waits behind itself, not in front of the
    others. Past its queue a client gets 429 (`app.errors.TooManyRequests`); past ``max_waiting`` calls waiting
    in all, or after waiting ``timeout_s`` for a child, 503.
    """

    def __init__(
        self,
        size: int,
        timeout_s: float,
        *,
        memory_mb: int = 0,
        client_max_inflight: int | None = None,
        client_max_queued: int = 8,
        max_waiting: int | None = None,
    ) -> None:
        self.size = size
        self.timeout_s = timeout_s
        self.memory_mb = memory_mb
        self.client_max_inflight = client_max_inflight or size
        self.client_max_queued = client_max_queued
        self.max_waiting = max(16, 4 * size) if max_waiting is None else max_waiting
        self._context = multiprocessing.get_context("spawn")
        self._lock = threading.Condition()
        self._idle: list[_Child] = [self._new_child() for _ in range(size)]
        self._children: set[_Child] = set(self._idle)
        self._waiting: dict[str, deque[_Ticket]] = {}  # each client's calls in arrival order
        self._running: dict[str, int] = {}
        self._last_turn: dict[str, int] = {}  # of clients running or waiting: when each was last given a child
        self._turns = 0
        self._call_s = 1.0  # running mean of a call's seconds, for Retry-After
        self._closed = False

    @classmethod
    def from_settings(cls, settings: Settings) -> QueryPool:
        return cls(
            settings.query_pool_size,
            settings.query_timeout_s,
            memory_mb=settings.query_memory_mb,
            client_max_inflight=settings.client_max_inflight,
            client_max_queued=settings.client_max_queued,
        )

    def _new_child(self) -> _Child:
        # The children pin their own thread pools in `_init_child`, before any parallel kernel starts numba's
        # threads. This process's environment is left alone: once numba's threads run here (in-process tests,
        # or an API that scored before), a changed NUMBA_NUM_THREADS makes numba's next compile raise.
        ours, theirs = self._context.Pipe()
        process = self._context.Process(
            target=_child_main, args=(theirs, self.memory_mb), name="sparseshape-query", daemon=True
        )
        process.start()
        theirs.close()
        return _Child(process, ours)

    # ---- the call ----------------------------------------------------------------------------------------
    def run(self, function: Any, *args: Any) -> Any:
        """Call ``function(*args)`` in a child and wait (in the caller's thread, not the event loop)."""
        from app.services.fairness import current_client

        ticket = self._enqueue(current_client.get() or "")
        child = self._wait_for_child(ticket)
        started = time.perf_counter()
        try:
            return self._call(child, function, args)
        finally:
            self._finish(ticket.client, child, time.perf_counter() - started)

    def _enqueue(self, client: str) -> _Ticket:
        with self._lock:
            if self._closed:
                raise ServiceUnavailable("the query pool is shut down")
            if sum(len(q) for q in self._waiting.values()) >= self.max_waiting:
                raise ServiceUnavailable("the query pool is saturated; try again shortly")
            ticket = _Ticket(client)
            queue = self._waiting.setdefault(client, deque())
            queue.append(ticket)
            self._dispatch()
            if ticket.child is None and len(queue) > self.client_max_queued:
                queue.pop()
                if not queue:
                    del self._waiting[client]
                ahead = len(queue) + self._running.get(client, 0)
                raise TooManyRequests(
                    f"this client has {ahead} queries being described or waiting (at most "
                    f"{self.client_max_inflight} at once and {self.client_max_queued} waiting); retry later",
                    reason="client_queue",
                    retry_after_s=self._call_s * ahead / min(self.size, self.client_max_inflight),
                )
            return ticket

    def _dispatch(self) -> None:
        """Give idle children to waiting calls, one client at a time in turn (the caller holds the lock)."""
        while self._idle:
            eligible = [c for c in self._waiting if self._running.get(c, 0) < self.client_max_inflight]
            if not eligible:
                return
            client = min(eligible, key=lambda c: self._last_turn.get(c, -1))  # the longest since its last turn
            queue = self._waiting[client]
            ticket = queue.popleft()
            if not queue:
                del self._waiting[client]
            self._turns += 1
            self._last_turn[client] = self._turns
            ticket.child = self._idle.pop()
            self._running[client] = self._running.get(client, 0) + 1
            self._lock.notify_all()

    def _wait_for_child(self, ticket: _Ticket) -> _Child:
        deadline = time.monotonic() + self.timeout_s
        with self._lock:
            while ticket.child is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closed:
                    queue = self._waiting.get(ticket.client)
                    if queue is not None:
                        queue.remove(ticket)
                        if not queue:
                            del self._waiting[ticket.client]
                            if ticket.client not in self._running:
                                self._last_turn.pop(ticket.client, None)
                    raise ServiceUnavailable(f"the query pool was busy for {self.timeout_s:.0f} s; try again")
                self._lock.wait(remaining)
            return ticket.child

    def _call(self, child: _Child, function: Any, args: tuple[Any, ...]) -> Any:
        try:
            if not child.ready:  # a fresh child's imports are not the query's time
                if not child.connection.poll(STARTUP_S):
                    self._replace(child)
                    raise ServiceUnavailable(f"a query process did not start within {STARTUP_S:.0f} s; try again")
                child.connection.recv()
                child.ready = True
            child.connection.send((function, args))
            if not child.connection.poll(self.timeout_s):
                self._replace(child)
                raise OverBudget(
                    f"the query took longer than {self.timeout_s:.0f} s to describe (SPARSESHAPE_QUERY_TIMEOUT_S)",
                    reason="query_time",
                )
            outcome, value = child.connection.recv()
        except (EOFError, OSError):
            exitcode = self._replace(child)
            raise ServiceUnavailable(f"a query process died (exit code {exitcode}); try again") from None
        if outcome == "memory":
            self._replace(child)  # its heap may stay fragmented and large: a fresh process instead
            raise OverBudget(
                f"the query needs more than {self.memory_mb} MB to describe (SPARSESHAPE_QUERY_MEMORY_MB)",
                reason="query_memory",
            )
        if outcome == "error":
            raise value
        return value

    def _replace(self, child: _Child) -> int | None:
        """Stop ``child`` and put a fresh process in its place; the stopped one's exit code."""
        if child.process.is_alive():
            child.process.kill()
        child.process.join(5.0)
        child.connection.close()
        with self._lock:
            self._children.discard(child)
            if self._closed:
                return child.process.exitcode
        successor = self._new_child()
        with self._lock:
            self._children.add(successor)
            self._idle.append(successor)
            self._dispatch()
        log.warning("query process %s (exit code %s) replaced", child.process.pid, child.process.exitcode)
        return child.process.exitcode

    def _finish(self, client: str, child: _Child, seconds: float) -> None:
        with self._lock:
            self._running[client] -= 1
            if not self._running[client]:
                del self._running[client]
                if client not in self._waiting:
                    del self._last_turn[client]
            self._call_s = 0.8 * self._call_s + 0.2 * seconds
            if not self._closed and child in self._children:
                self._idle.append(child)
            self._dispatch()

    def shutdown(self, timeout_s: float = 1.0) -> None:
        """Stop the children now: a query still running is abandoned (its client is gone with the server)."""
        with self._lock:
            self._closed = True
            idle, children = list(self._idle), list(self._children)
            self._idle.clear()
            self._lock.notify_all()
        for child in idle:  # idle children exit on the sentinel; busy ones are stopped
            try:
                child.connection.send(None)
            except OSError:
                pass
        deadline = time.monotonic() + timeout_s
        for child in children:
            child.process.join(max(0.0, deadline - time.monotonic()))
            if child.process.is_alive():
                child.process.terminate()
                child.process.join(1.0)
            child.connection.close()


class Scorer:
    """Scores queries in the API process, one call at a time.

    The kernel releases the GIL and already uses all of numba's threads, so a second concurrent call would gain
    nothing, and numba's workqueue threading layer (used where OpenMP/TBB are missing) is not thread-safe. A
    caller waits at most ``timeout_s`` for its turn, then gets 503; beyond ``max_waiting`` callers already
    waiting, at once (each waiter holds one of the server's request threads, which uploads need too).
    """

    def __init__(self, timeout_s: float, max_waiting: int = 16, exhaustive_up_to: int = 5_000) -> None:
        from sparseshape.cascade import CascadeParams  # the API process loads the core anyway (warm-up)

        self.timeout_s = timeout_s
        # SPARSESHAPE_EXHAUSTIVE_UP_TO and the documented rule for the candidates (see ``score``)
        self.cascade = CascadeParams(exhaustive_up_to=exhaustive_up_to)
        self._lock = threading.Lock()
        self._waiting = threading.BoundedSemaphore(max_waiting)

    @contextmanager
    def _turn(self) -> Iterator[None]:
        if not self._waiting.acquire(blocking=False):
            raise ServiceUnavailable("too many searches are waiting to be scored; try again shortly")
        try:
            acquired = self._lock.acquire(timeout=self.timeout_s)
        finally:
            self._waiting.release()
        if not acquired:
            raise ServiceUnavailable(f"the scorer was busy for {self.timeout_s:.0f} s; try again shortly")
        try:
            yield
        finally:
            self._lock.release()

    def score(
        self,
        dictionaries: Any,
        descriptors: Any,
        sparsity: int,
        top_k: int | None = None,
        *,
        shift: Any = None,
        scale: Any = None,
    ) -> tuple[Any, float]:
        """Distances (S,) float64 of the query to the dictionaries (paper eq. 9), and the seconds scoring took.

        Without ``top_k``, every distance (`sparseshape.score_many`). With it, coarse-to-fine
        (`sparseshape.cascade.coarse_to_fine` with ``self.cascade``): up to ``exhaustive_up_to`` dictionaries
        are still scored exhaustively (the same bytes); above, only the candidates for the best ``top_k`` get
        their exact distance (bit-identical to the exhaustive one) and every other entry is +inf, never ranked.
        Ask for one more than you show when a row is dropped afterwards (/similar leaves the query shape out).
        ``shift`` and ``scale`` (S,): per-dictionary calibration, applied before the candidates are chosen; the
        distances returned stay raw.
        """
        import numpy as np

        from sparseshape import score_many
        from sparseshape.cascade import coarse_to_fine

        with self._turn():
            started = time.perf_counter()
            if not len(dictionaries):
                distances = np.zeros(0)
            elif top_k is None:
                distances = np.asarray(score_many(dictionaries, descriptors, sparsity), dtype=np.float64)
            else:
                candidates = coarse_to_fine(
                    dictionaries, descriptors, top_k, sparsity, params=self.cascade, shift=shift, scale=scale
                )
                distances = candidates.dense()
            return distances, time.perf_counter() - started

    def errors(self, dictionary: Any, descriptors: Any, sparsity: int) -> Any:
        """Per-descriptor reconstruction errors (n,) under one dictionary (paper eq. 8), for explain."""
        from sparseshape import reconstruction_errors

        with self._turn():
            return reconstruction_errors(dictionary, descriptors, sparsity)

    def warm_up_in_background(self) -> threading.Thread:
        """Load (from numba's cache) or compile the scoring kernels in a daemon thread, not blocking startup, so
        that the first query does not pay for it."""
        thread = threading.Thread(target=self._warm_up, name="scorer-warm-up", daemon=True)
        thread.start()
        return thread

    def _warm_up(self) -> None:
        try:
            import numpy as np

            rng = np.random.default_rng(0)
            dictionaries = rng.standard_normal((2, 10, 12)).astype(np.float32)
            dictionaries /= np.linalg.norm(dictionaries, axis=1, keepdims=True)
            descriptors = rng.random((16, 10)).astype(np.float32)
            self.score(dictionaries, descriptors, 2)  # the index is float32; explain's single dictionary too
            self.errors(dictionaries[0], descriptors, 2)
            from sparseshape.cascade import coarse_scores, sample_query

            with self._turn():  # the coarse stage's kernels, used above ``exhaustive_up_to`` shapes
                coarse_scores(dictionaries, sample_query(descriptors, 4), 2)
        except Exception:  # a failed warm-up only costs the first query its compile time
            log.warning("scorer warm-up failed", exc_info=True)


# ---- functions executed in the children --------------------------------------------------------------------


def _load_checked(data: bytes, fmt: str, limits: Any, keep: str = "largest") -> Any:
    """Parse and clean an upload (``keep``: `sparseshape.mesh.clean_mesh`'s step 7, the largest connected
    component or every piece); ``limits`` (``MeshLimits``) are checked on the parsed counts (the cleaning
    report's input sizes; merged vertices for STL, which repeats every corner) -- the header was checked before
    parsing."""
    from app.mesh_files import check_counts
    from sparseshape import load_mesh

    mesh = load_mesh(data, fmt, keep=keep)
    if limits is not None:
        parsed_vertices = mesh.n_vertices if fmt == "stl" else mesh.report.input_vertices
        check_counts(parsed_vertices, mesh.report.input_faces, limits, stage="after parsing")
    return mesh


def validate_mesh(data: bytes, fmt: str, limits: Any = None, keep: str = "largest") -> dict[str, int]:
    """Parse and clean an upload (raises ``InvalidMeshError``, or ``PayloadTooLarge`` past ``limits``).

    ``keep`` as for `sparseshape.mesh.clean_mesh`: stored shapes keep the largest component (the default). With
    ``"pieces"`` the sizes returned are of every piece, and the vertex minimum is checked on the largest piece,
    the one `describe_query` always describes and holds to that minimum.
    """
    from sparseshape import InvalidMeshError, pipeline
    from sparseshape.pieces import split_pieces

    mesh = _load_checked(data, fmt, limits, keep)
    largest = split_pieces(mesh)[0].mesh if keep == "pieces" else mesh
    if largest.n_vertices < pipeline.MIN_VERTICES:  # describe would refuse it; say so now rather than from a worker
        where = "the mesh" if largest is mesh else "the mesh's largest piece"
        raise InvalidMeshError(
            f"{where} has {largest.n_vertices} vertices after cleaning; at least {pipeline.MIN_VERTICES} are needed"
        )
    return {"n_vertices": int(mesh.n_vertices), "n_faces": int(mesh.n_faces)}


def clean_mesh_arrays(data: bytes, fmt: str) -> tuple[Any, Any]:
    import numpy as np

    from sparseshape import load_mesh

    mesh = load_mesh(data, fmt)
    return np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.int32)


def describe_upload(data: bytes, fmt: str, params: Any, limits: Any = None) -> DescribedQuery:
    """Parse, check and describe a query mesh; the API process scores it (see the module docstring).

    The cleaned mesh comes back too, so that the query can be explained later without a second upload
    (``app.services.queries``). Measured on a 15k-vertex query: 1.8 MB pickled instead of 0.72 MB, about 2 ms
    more to pass back, next to about 1.9 s of describing.

    With ``params.min_piece_share`` or ``params.bridge_share`` set, cleaning keeps every connected piece and
    `describe_query` describes those the rule admits (`sparseshape.pieces`) or joins them (`sparseshape.bridging`);
    the mesh that comes back is then every piece. Otherwise the largest component only, as stored shapes are
    cleaned.

    Above ``limits.vertex_budget`` vertices (after the ``max_vertices`` check) the cleaned mesh is simplified first
    (`sparseshape.budget`, timed as ``simplify``); the descriptors, the bag-of-features and the mesh that comes
    back are then all of the simplified mesh, and ``info.simplified_from_vertices`` says from how many vertices.
    """
    import numpy as np

    from app.services.queries import DescribedQuery, QueryInfo
    from sparseshape import describe_query
    from sparseshape.covariance import log_covariance_or_none
    from sparseshape.levels import as_stored

    started = time.perf_counter()
    keep = "pieces" if params is not None and params.uses_pieces else "largest"
    mesh = _load_checked(data, fmt, limits, keep)
    budgeted, simplify_s = _within_budget(mesh, limits, keep, params)
    mesh = budgeted.mesh
    query = describe_query(mesh, params)
    if budgeted.simplified:
        query.timings["simplify"] = simplify_s
    global_features = _query_global_features(mesh, query, params)
    partial = bool(query.boundary_vertices_excluded)
    return DescribedQuery(
        descriptors=query.descriptors,
        kept_vertices=np.asarray(query.kept_vertices),
        vertices=np.round(np.asarray(mesh.vertices, dtype=np.float64), 6),
        faces=np.asarray(mesh.faces),
        info=QueryInfo.of_description(query, simplified_from_vertices=budgeted.simplified_from_vertices),
        describe_s=time.perf_counter() - started,
        # rounded as the index holds the candidates' (uint8 levels, float16), so that a stored shape's mesh
        # uploaded as a query ranks as its /similar does
        bof=None if global_features is None else as_stored(global_features.histogram),
        shape_dna=None if global_features is None or partial
        else global_features.shape_dna.astype(np.float16).astype(np.float32),
        covariance=log_covariance_or_none(query.descriptors) if _uses_covariance(params) else None,
        distribution=_query_distribution(mesh, query, params),
    )


def _within_budget(mesh: Any, limits: Any, keep: str, params: Any) -> tuple[Any, float]:
    """``sparseshape.budget.apply_vertex_budget`` under ``limits.vertex_budget`` (none without limits), with the
    band the parameters exclude kept, and the seconds it took."""
    from sparseshape.budget import apply_vertex_budget

    started = time.perf_counter()
    budget = 0 if limits is None else limits.vertex_budget
    rings = 1 if params is None else params.boundary_rings
    budgeted = apply_vertex_budget(mesh, budget, keep=keep, band_rings=rings)
    return budgeted, time.perf_counter() - started


def _uses_covariance(params: Any) -> bool:
    """Whether the preset's ranking fuses some query with the descriptor covariance (`sparseshape.covariance`)."""
    from sparseshape.ranking import PRESET_RANKINGS

    if params is None:
        return False
    ranking = PRESET_RANKINGS[params.preset]
    return ranking.covariance_fusion > 0 or ranking.partial_covariance_fusion > 0


def _query_distribution(mesh: Any, query: Any, params: Any) -> Any:
    """The query's shape distribution (`sparseshape.distribution`) when its preset fuses queries of its kind with it,
    else None (timed as ``query.timings["distribution"]``): of a complete query's largest piece, as stored shapes keep
    theirs and as its bag-of-features is taken; of every piece of a partial one, as the evaluation measured it."""
    from sparseshape.distribution import distribution_or_none
    from sparseshape.pieces import split_pieces
    from sparseshape.ranking import PRESET_RANKINGS

    if params is None:
        return None
    ranking = PRESET_RANKINGS[params.preset]
    partial = bool(query.boundary_vertices_excluded)
    if (ranking.partial_distribution_fusion if partial else ranking.distribution_fusion) == 0:
        return None
    started = time.perf_counter()
    described = mesh if partial else split_pieces(mesh)[0].mesh
    histogram = distribution_or_none(described.vertices, described.faces)
    query.timings["distribution"] = time.perf_counter() - started
    return histogram


def _query_global_features(mesh: Any, query: Any, params: Any) -> Any:
    """The query's HKS bag-of-features and Shape-DNA when its preset fuses complete queries and it has no
    boundary: those of its description's own solve where there are (`ShapeDescription.global_features`), else
    from a second solve (timed as ``query.timings["bof"]``; see `workers.describe.global_features_or_none`). With
    a boundary, those of its capped surface (`ShapeDescription.capped_features`, from the same solve) when the
    preset fuses partial queries with the bag-of-features. Else None."""
    from sparseshape import SpectrumError
    from sparseshape.bof import global_descriptors
    from sparseshape.ranking import PRESET_RANKINGS

    if params is None:
        return None
    ranking = PRESET_RANKINGS[params.preset]
    if query.boundary_vertices_excluded:
        return query.capped_features if ranking.partial_bof_fusion > 0 else None
    if not ranking.fuses(False):
        return None
    if query.global_features is not None:
        return query.global_features
    started = time.perf_counter()
    try:
        features = global_descriptors(mesh, params.laplacian)
    except (SpectrumError, ValueError):  # no spectrum, or one too short for a Shape-DNA (~30 vertices)
        return None  # ranked by eq. 9 alone
    query.timings["bof"] = time.perf_counter() - started
    return features
