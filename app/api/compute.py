"""The bounded process pool that runs the numeric core for the API, so the event loop never computes.

Functions below run in spawned child processes with one BLAS/numba thread each. They take and return plain
picklable values. This module imports nothing heavy at the top: the child sets its thread limits first.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import threading
import time
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from app.errors import ServiceUnavailable


def _init_child() -> None:
    from app.mesh_limits import harden_decoders
    from workers.threads import pin_environment, pin_loaded_libraries

    pin_environment()
    pin_loaded_libraries()
    harden_decoders()
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), name="parent-watch", daemon=True).start()


def _exit_with_parent(parent: int) -> None:
    # A SIGKILLed API cannot shut its pool down, and an idle child blocks on its call queue forever: without
    # this, every hard restart of the API would leave its query processes (hundreds of MB each) behind.
    while True:
        time.sleep(1.0)
        if os.getppid() != parent:
            os._exit(0)


def _warm_up() -> bool:
    """Import the core and load (or compile) its numba kernels once, off the request path."""
    try:
        import numpy as np

        from sparseshape import score_many

        rng = np.random.default_rng(0)
        dictionaries = rng.standard_normal((2, 10, 12)).astype(np.float32)
        dictionaries /= np.linalg.norm(dictionaries, axis=1, keepdims=True)
        descriptors = rng.random((16, 10)).astype(np.float32)
        score_many(dictionaries, descriptors, 2)
    except Exception:  # a failed warm-up only costs the first query its compile time
        return False
    return True


class QueryPool:
    """``size`` child processes; at most ``4 * size`` calls in flight, beyond that callers get 503."""

    def __init__(self, size: int, timeout_s: float) -> None:
        self.size = size
        self.timeout_s = timeout_s
        self._slots = threading.BoundedSemaphore(4 * size)
        self._lock = threading.Lock()
        self._executor = self._new_executor()

    def _new_executor(self) -> concurrent.futures.ProcessPoolExecutor:
        # The children pin their own thread pools in `_init_child`, before any parallel kernel starts numba's
        # threads. This process's environment is left alone: once numba's threads run here (in-process tests,
        # or an API that scored before), a changed NUMBA_NUM_THREADS makes numba's next compile raise.
        executor = concurrent.futures.ProcessPoolExecutor(
            max_workers=self.size, mp_context=multiprocessing.get_context("spawn"), initializer=_init_child
        )
        executor.submit(_warm_up)
        return executor

    def run(self, function: Any, *args: Any) -> Any:
        """Call ``function(*args)`` in a child and wait (in the caller's thread, not the event loop)."""
        if not self._slots.acquire(timeout=self.timeout_s):
            raise ServiceUnavailable("the query pool is saturated; try again shortly")
        try:
            with self._lock:
                executor = self._executor
            try:
                return executor.submit(function, *args).result(timeout=self.timeout_s)
            except BrokenProcessPool:
                with self._lock:
                    if self._executor is executor:  # a child died (OOM, kill): replace the pool once
                        self._executor = self._new_executor()
                raise ServiceUnavailable("a query process died; try again") from None
            except concurrent.futures.TimeoutError:
                raise ServiceUnavailable(f"the query took longer than {self.timeout_s:.0f} s") from None
        finally:
            self._slots.release()

    def shutdown(self, timeout_s: float = 1.0) -> None:
        """Stop the children now: a query still running is abandoned (its client is gone with the server)."""
        executor = self._executor
        processes = list(getattr(executor, "_processes", {}).values())  # no public API lists them
        executor.shutdown(wait=False, cancel_futures=True)
        deadline = time.monotonic() + timeout_s
        for process in processes:  # idle children exit on the shutdown sentinel; busy ones are stopped
            process.join(max(0.0, deadline - time.monotonic()))
            if process.is_alive():
                process.terminate()
                process.join(1.0)
        executor.shutdown(wait=True)


# ---- functions executed in the children --------------------------------------------------------------------


def validate_mesh(data: bytes, fmt: str, limits: Any = None) -> dict[str, int]:
    """Parse and clean an upload (raises ``InvalidMeshError``, or ``PayloadTooLarge`` past ``limits``).

    ``limits`` (``MeshLimits``) are checked on the parsed counts (the cleaning report's input sizes; merged
    vertices for STL, which repeats every corner) -- the header was checked before parsing.
    """
    from app.mesh_limits import check_counts
    from sparseshape import InvalidMeshError, load_mesh, pipeline

    mesh = load_mesh(data, fmt)
    if limits is not None:
        parsed_vertices = mesh.n_vertices if fmt == "stl" else mesh.report.input_vertices
        check_counts(parsed_vertices, mesh.report.input_faces, limits, stage="after parsing")
    minimum = getattr(pipeline, "MIN_VERTICES", 20)
    if mesh.n_vertices < minimum:  # describe would refuse it; say so now rather than from a worker
        raise InvalidMeshError(
            f"the mesh has {mesh.n_vertices} vertices after cleaning; at least {minimum} are needed"
        )
    return {"n_vertices": int(mesh.n_vertices), "n_faces": int(mesh.n_faces)}


def clean_mesh_arrays(data: bytes, fmt: str) -> tuple[Any, Any]:
    import numpy as np

    from sparseshape import load_mesh

    mesh = load_mesh(data, fmt)
    return np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.int32)


def search_upload(
    data: bytes,
    fmt: str,
    params: Any,
    dictionaries: Any,
    explain_dictionary: Any | None,
    limits: Any = None,
) -> dict[str, Any]:
    """Describe a query mesh, score it against ``dictionaries`` (S, d, K); optionally explain one."""
    import numpy as np

    from app.mesh_limits import check_counts
    from sparseshape import describe_query, load_mesh, reconstruction_errors

    started = time.perf_counter()
    mesh = load_mesh(data, fmt)
    if limits is not None:
        parsed_vertices = mesh.n_vertices if fmt == "stl" else mesh.report.input_vertices
        check_counts(parsed_vertices, mesh.report.input_faces, limits, stage="after parsing")
    query = describe_query(mesh, params)
    describe_s = time.perf_counter() - started
    result = score_descriptors(query.descriptors, params, dictionaries)
    result["describe_s"] = describe_s
    result["query"] = {
        "vertices": int(query.n_vertices),
        "faces": int(query.n_faces),
        "descriptors": int(query.descriptors.shape[0]),
        "boundary_vertices_excluded": int(query.boundary_vertices_excluded),
        "components_removed": int(query.components_removed),
        "area": float(query.area),
        "timings": {k: round(float(v), 4) for k, v in query.timings.items()},
    }
    if explain_dictionary is not None:
        errors = reconstruction_errors(explain_dictionary, query.descriptors, params.sparsity)
        vertex_error = np.full(int(query.n_vertices), np.nan)
        vertex_error[np.asarray(query.kept_vertices)] = errors
        result["explain"] = {
            "vertices": np.round(np.asarray(mesh.vertices, dtype=np.float64), 6).tolist(),
            "faces": np.asarray(mesh.faces).tolist(),
            "vertex_error": [None if np.isnan(e) else float(e) for e in vertex_error],
        }
    return result


def score_descriptors(descriptors: Any, params: Any, dictionaries: Any) -> dict[str, Any]:
    """Mean sparse reconstruction error of ``descriptors`` under each dictionary (paper eq. 9)."""
    import numpy as np

    from sparseshape import score_many

    started = time.perf_counter()
    if len(dictionaries):
        distances = np.asarray(score_many(dictionaries, descriptors, params.sparsity), dtype=np.float64)
    else:
        distances = np.zeros(0)
    return {"distances": distances, "score_s": time.perf_counter() - started}
