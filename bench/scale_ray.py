"""`python -m bench.scale --ray`: sharded scoring (issue 14 part 2) on a Ray of this machine, 1 vs 2 shard actors.

Each shard actor holds the library's rows with ``position % N == r`` as one contiguous float32 block (as the
service's shards hold ``id % N``) and runs `sparseshape.sharding.score_shard`, the function the service's actors
run; the driver plans the query once (`plan_query`: the coarse sample), puts it in the object store once, fans it
out and merges (`merge_shards`), as `app.services.shards.ShardSet.score` does. The blocks are given to the actors
directly, not polled from a database (the poll is off the query path). Each actor has one numba thread and one
Ray CPU; the local reference (`coarse_to_fine` in this process, as ``SPARSESHAPE_SCORING=local`` scores) uses
numba's threads. Per query, interleaved over the 15k-descriptor timing queries:

* ``seconds``: plan + put + fan-out + the slowest shard + merge, wall clock;
* ``shard_seconds``: the slowest shard's own scoring time, measured inside the actor;
* ``plan_seconds``: the coarse sample (`sample_query`; local scoring computes it too, inside `coarse_to_fine`);
* ``overhead_seconds``: ``seconds - plan_seconds - shard_seconds``: what the fan-out itself costs (put,
  dispatch, (de)serialisation, get, merge);
* ``identical``: the merged candidates are `coarse_to_fine`'s on the whole library (ids and distance bytes).
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np

from bench.scale_library import timing_queries
from sparseshape.cascade import CascadeParams, coarse_to_fine
from sparseshape.sharding import merge_shards, plan_query, score_shard


def synthetic_library(n_shapes: int, seed: int = 0) -> np.ndarray:
    """(n_shapes, 10, 12) float32 dictionaries with random unit atoms: for timing the fan-out only (``--synthetic``).
    The kernels' work depends on the shapes, the descriptors, the sample and C, not on the values; recall does,
    and is measured on the realistic library only (`bench.scale`)."""
    rng = np.random.default_rng(seed)
    out = np.empty((n_shapes, 10, 12), dtype=np.float32)
    for lo in range(0, n_shapes, 50_000):
        block = rng.standard_normal((min(50_000, n_shapes - lo), 10, 12))
        out[lo:lo + block.shape[0]] = block / np.linalg.norm(block, axis=1, keepdims=True)
    return out


class BenchShard:
    """One shard: a contiguous block of the library and its ids."""

    def __init__(self, dictionaries: np.ndarray, ids: np.ndarray) -> None:
        self.dictionaries = np.ascontiguousarray(dictionaries)  # a copy out of the object store: owned, writable
        self.ids = np.array(ids)

    def score(self, query):
        import numba

        numba.set_num_threads(1)
        started = time.perf_counter()
        part = score_shard(self.dictionaries, self.ids, query)
        return part, time.perf_counter() - started


def ray_rows(dictionaries: np.ndarray, shard_counts: list[int], repeats: int, params: CascadeParams) -> dict:
    import ray

    # every set of actors stays up (interleaved runs), one logical CPU each: idle ones take no time
    ray.init(num_cpus=sum(shard_counts), include_dashboard=False, log_to_driver=False)
    try:
        return _measure(ray, dictionaries, shard_counts, repeats, params)
    finally:
        ray.shutdown()


def _measure(ray, dictionaries, shard_counts, repeats, params) -> dict:
    S = dictionaries.shape[0]
    ids = np.arange(S, dtype=np.int64)
    queries = timing_queries()
    remote = ray.remote(num_cpus=1)(BenchShard)
    sets = {}
    for n in shard_counts:
        actors = [remote.remote(dictionaries[ids % n == r], ids[ids % n == r]) for r in range(n)]
        warm = plan_query(queries[0].descriptors, S, 10, params=params)
        ray.get([a.score.remote(warm) for a in actors])  # the blocks are in place, the kernels loaded
        sets[n] = actors
    coarse_to_fine(dictionaries[:20_000], queries[0].descriptors, 10, params=params)  # warm the local kernels
    runs = {n: {"seconds": [], "shard_seconds": [], "plan_seconds": [], "overhead_seconds": []} for n in sets}
    local, identical = [], True
    for _ in range(repeats):
        for query in queries:
            started = time.perf_counter()
            whole = coarse_to_fine(dictionaries, query.descriptors, 10, params=params)
            local.append(time.perf_counter() - started)
            for n, actors in sets.items():
                started = time.perf_counter()
                planned = plan_query(query.descriptors, S, 10, params=params)
                plan_s = time.perf_counter() - started
                reference = ray.put(planned)
                answers = ray.get([a.score.remote(reference) for a in actors])
                got_ids, got = merge_shards([part for part, _ in answers], planned)
                seconds = time.perf_counter() - started
                shard_s = max(s for _, s in answers)
                identical &= got_ids.tolist() == ids[whole.positions].tolist()
                identical &= got.tobytes() == whole.distances.tobytes()
                for key, value in (("seconds", seconds), ("shard_seconds", shard_s), ("plan_seconds", plan_s),
                                   ("overhead_seconds", seconds - plan_s - shard_s)):
                    runs[n][key].append(value)
                print(f"# {S} shapes, {n} shard(s), {query.name}: {seconds:.3f} s (slowest shard {shard_s:.3f} s,"
                      f" overhead {1000 * (seconds - plan_s - shard_s):.1f} ms); local {local[-1]:.3f} s",
                      file=sys.stderr, flush=True)
    out = {"local_seconds": statistics.median(local), "identical": bool(identical),
           "timing_queries": [f"{q.name} ({q.descriptors.shape[0]} descriptors)" for q in queries]}
    for n, values in runs.items():
        out[f"shards_{n}"] = {key: round(statistics.median(v), 4) for key, v in values.items()}
        out[f"shards_{n}"]["overhead_ms_max"] = round(1000 * max(values["overhead_seconds"]), 2)
    if 1 in runs and len(runs) > 1:
        best = max(runs)
        out[f"speedup_{best}_vs_1"] = round(statistics.median(runs[1]["seconds"]) /
                                            statistics.median(runs[best]["seconds"]), 3)
    return out
