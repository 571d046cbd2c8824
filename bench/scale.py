"""`python -m bench.scale`: coarse-to-fine scoring (`sparseshape.cascade`) against exhaustive scoring on a
library of 100k-1M realistic dictionaries (issue 14, part 1).

The library and the queries are `bench.scale_library`'s: dictionaries learned from perturbed real shapes of both
shared sets, and real complete and incomplete queries of both sets (cached under ``artifacts/bench-scale/``; the
first run builds them, about an hour of CPU on 2 cores for 1M). For each library size:

* **timing**: the 15k-descriptor queries (`sumner_poses` meshes subdivided once, three complete, one cut),
  cascade and exhaustive *interleaved* in the same run (the VM's speed drifts, and other processes share it):
  ``seconds`` and ``exhaustive_seconds`` are medians over every (query, repeat). Above ``--exhaustive-slice``
  shapes the exhaustive time is measured on the library's first slice and scaled linearly by shapes (exhaustive
  scoring is linear in them, docs/performance.md): ``exhaustive_extrapolated`` says so;
* **safety**: ``--recall-queries`` real queries (complete and incomplete, both sets, a quarter from
  `sumner_poses`), each ranked by the cascade and exhaustively (the exhaustive top-50 per 100k-slice is cached):
  ``top10_recall`` is the share of the exhaustive top-10 in the cascade's top-10, ``top3_identical`` the share
  of queries whose top-3 (ids in order) is the exhaustive one. ``needed_candidates`` is, per query, the coarse
  rank that C must reach for the whole exhaustive top-10 to be candidates (the margin of the rule for C);
* **memory**: ``index_bytes``, the in-memory index (`app.store.index.IndexSnapshot`: dictionaries, ids, labels,
  thumbnail flags, bag-of-features histograms, Shape-DNA, descriptor covariances; the labels shared as
  `ShapeIndex` keeps them; no names since stop 32), by column in ``index_bytes_by_column``.

``--synthetic`` replaces the library by random unit-atom dictionaries (`bench.scale_ray.synthetic_library`) and
reports timing and memory only: the kernels do the same work whatever the atoms' values, but random atoms are far
easier to separate, so recall on them would mean nothing and is not measured. It is what a size whose realistic
library is too long to build on the machine at hand can report (1M: ~2.5 h of CPU cold on 2 cores).

    python -m bench.scale --shapes 100000 1000000 --json     # one JSON line per size
    python -m bench.scale --shapes 100000 --study 128 256 512 1024   # needed C per coarse sample size
    python -m bench.scale_library 1000000                      # only build the cache
    python -m bench.scale --shapes 100000 --ray --json         # instead: 1 vs 2 Ray shard actors (bench.scale_ray)
    python -m bench.scale --shapes 1000000 --synthetic --json  # timing and memory only, no library to build
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import statistics
import sys
import time

import numba
import numpy as np

from bench.scale_library import (
    Query,
    build_library,
    build_timing_queries,
    library,
    load_base,
    timing_queries,
    truth_folder,
)
from bench.search import machine
from sparseshape import score_many
from sparseshape.cascade import CascadeParams, QuerySample, coarse_scores, coarse_to_fine, sample_query
from sparseshape.similarity import top_k

TRUTH_SLICE = 100_000  # the exhaustive ranking is cached per slice of the library: its top TRUTH_TOP
TRUTH_TOP = 50


def recall_queries(count: int) -> list[Query]:
    """``count`` real queries, a quarter of them from sumner_poses, each mesh's complete and incomplete query
    together; meshes in a fixed random order, so a smaller count is a prefix of a larger one's meshes."""
    queries = load_base().queries
    by_set: dict[str, list[list[Query]]] = {}
    for i in range(0, len(queries), 2):
        by_set.setdefault(queries[i].set, []).append([queries[i], queries[i + 1]])
    sumner = max(2, count // 4) // 2 * 2
    chosen = []
    for name, share in (("watertight07", count - sumner), ("sumner_poses", sumner)):
        pairs = by_set[name]
        order = np.random.default_rng(0).permutation(len(pairs))
        chosen += [q for i in order[: share // 2] for q in pairs[i]]
    return chosen


def exhaustive_top(dictionaries: np.ndarray, query: Query, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(positions, distances) of the exhaustive top-``k``, ties by position (the ids are the positions)."""
    positions, distances = [], []
    for lo in range(0, dictionaries.shape[0], TRUTH_SLICE):
        hi = min(dictionaries.shape[0], lo + TRUTH_SLICE)
        file = truth_folder() / f"{query.name.replace('/', '_').replace(' ', '_')}-{lo}-{hi}.npz"
        if file.is_file():
            with np.load(file) as cached:
                p, d = cached["positions"], cached["distances"]
        else:
            scores = score_many(dictionaries[lo:hi], query.descriptors)
            best = top_k(scores, np.arange(lo, hi), TRUTH_TOP)
            p, d = best + lo, scores[best]
            np.savez(file, positions=p, distances=d)
        positions.append(p)
        distances.append(d)
    p, d = np.concatenate(positions), np.concatenate(distances)
    best = top_k(d, p, k)
    return p[best], d[best]


def index_bytes(dictionaries: np.ndarray, row_labels: list[str]) -> dict:
    """Bytes of the `IndexSnapshot` the API would hold for this library, by column: the arrays' buffers plus,
    for the object column, each distinct str once (the labels shared, as `ShapeIndex` keeps them; the index
    holds no names), counted by ``sys.getsizeof`` rounded up to pymalloc's 8-byte blocks."""
    from app.store.index import N_LINKS, IndexSnapshot, _objects, _shared
    from sparseshape.bof import N_SHAPE_DNA, N_WORDS
    from sparseshape.covariance import covariance_length
    from sparseshape.distribution import N_BINS

    S = dictionaries.shape[0]
    ids = np.arange(1, S + 1, dtype=np.int64)
    labels = _objects(_shared([(label + " ")[:-1] for label in row_labels]))  # a new str per row read
    bof = np.zeros((S, N_WORDS), dtype=np.uint8)  # levels (sparseshape.levels), the shape's own and its version's
    dna = np.full((S, N_SHAPE_DNA), np.nan, dtype=np.float16)
    covariance = np.full((S, covariance_length(dictionaries.shape[1])), np.nan, dtype=np.float16)
    distribution = np.zeros((S, N_BINS), dtype=np.uint8)
    link_ids = np.zeros((S, N_LINKS), dtype=np.int32)  # every shape linked: the walk's columns at their size
    link_affinities = np.zeros((S, N_LINKS), dtype=np.uint8)
    snapshot = IndexSnapshot(ids, dictionaries, labels, np.zeros(S, dtype=bool), bof, bof, dna, covariance,
                             covariance, distribution, distribution, link_ids, link_affinities, np.ones(S, dtype=bool))

    def strings(column: np.ndarray) -> int:
        distinct = {id(v): v for v in column.tolist() if v is not None}
        return column.nbytes + sum(-(-sys.getsizeof(v) // 8) * 8 for v in distinct.values())

    parts = {name: int(getattr(snapshot, name).nbytes)
             for name in ("ids", "dictionaries", "thumbnails", "bof", "version_bof", "shape_dna", "covariance",
                          "version_covariance", "distribution", "version_distribution", "link_ids", "link_affinities",
                          "linked")}
    parts["labels"] = strings(snapshot.labels)
    return {"index_bytes": sum(parts.values()), "index_bytes_by_column": parts}


def timed(function, *args, **kwargs):
    started = time.perf_counter()
    result = function(*args, **kwargs)
    return time.perf_counter() - started, result


def timing_rows(dictionaries: np.ndarray, params: CascadeParams, repeats: int, exhaustive_slice: int) -> dict:
    """Cascade and exhaustive, interleaved, on every timing query; medians and the stage split."""
    S = dictionaries.shape[0]
    sliced = dictionaries[: min(S, exhaustive_slice)]
    factor = S / sliced.shape[0]
    queries = timing_queries()
    coarse_to_fine(dictionaries[:50_000], queries[0].descriptors, 10, params=params)  # warm every kernel
    cascade_s, exhaustive_s, stages = [], [], {"sample": [], "coarse": [], "fine": []}
    candidates = []
    for round_ in range(repeats):
        for query in queries:
            seconds, result = timed(coarse_to_fine, dictionaries, query.descriptors, 10, params=params)
            cascade_s.append(seconds)
            candidates.append(int(result.positions.size))
            seconds, _ = timed(score_many, sliced, query.descriptors)
            exhaustive_s.append(seconds * factor)
            print(f"# {S} shapes, {query.name}: cascade {cascade_s[-1]:.3f} s, exhaustive {exhaustive_s[-1]:.2f} s"
                  f"{' (scaled)' if factor > 1 else ''}", file=sys.stderr, flush=True)
        # the stages separately, once per round (the cascade's own call does not expose them)
        query = queries[round_ % len(queries)]
        sample_s, sample = timed(sample_query, query.descriptors, params.sample)
        coarse_s, coarse = timed(coarse_scores, dictionaries, sample)
        chosen = np.argpartition(coarse, candidates[-1] - 1)[: candidates[-1]]
        fine_s, _ = timed(score_many, dictionaries[np.sort(chosen)], query.descriptors)
        stages["sample"].append(sample_s)
        stages["coarse"].append(coarse_s)
        stages["fine"].append(fine_s)
    return {
        "seconds": statistics.median(cascade_s),
        "exhaustive_seconds": statistics.median(exhaustive_s),
        "exhaustive_extrapolated": sliced.shape[0] < S,
        "exhaustive_measured_shapes": int(sliced.shape[0]),
        "speedup": statistics.median(exhaustive_s) / statistics.median(cascade_s),
        "cascade_runs_s": [round(s, 4) for s in cascade_s],
        "exhaustive_runs_s": [round(s, 3) for s in exhaustive_s],
        "stage_median_s": {name: round(statistics.median(v), 4) for name, v in stages.items()},
        "timing_queries": [f"{q.name} ({q.descriptors.shape[0]} descriptors)" for q in queries],
        "candidates": statistics.median(candidates),
    }


def safety_rows(dictionaries: np.ndarray, queries: list[Query], params: CascadeParams) -> dict:
    """Recall of the exhaustive top-10 and identical top-3 over real queries, per set and kind too."""
    ids = np.arange(dictionaries.shape[0])
    per_query = []
    for query in queries:
        truth, truth_d = exhaustive_top(dictionaries, query, 10)
        seconds, result = timed(coarse_to_fine, dictionaries, query.descriptors, 10, params=params)
        best = result.best(ids, 10)
        needed = _needed_candidates(dictionaries, query, truth, params)
        per_query.append({
            "query": query.name, "set": query.set, "complete": query.kind == "complete",
            "descriptors": int(query.descriptors.shape[0]),
            "recall": float(np.isin(truth, best).mean()), "top3": bool(np.array_equal(truth[:3], best[:3])),
            "exact_distances": bool(np.array_equal(result.dense()[truth[np.isin(truth, best)]],
                                                   truth_d[np.isin(truth, best)])),
            "needed": needed, "seconds": seconds, "exhaustive": bool(result.exhaustive),
        })
    groups = {"all": per_query}
    for name in ("watertight07", "sumner_poses"):
        for complete in (True, False):
            groups[f"{name}/{'complete' if complete else 'incomplete'}"] = [
                q for q in per_query if q["set"] == name and q["complete"] == complete]
    summary = {
        key: {"queries": len(rows), "top10_recall": float(np.mean([q["recall"] for q in rows])),
              "top3_identical": float(np.mean([q["top3"] for q in rows]))}
        for key, rows in groups.items() if rows
    }
    needed = np.array([q["needed"] for q in per_query])
    return {
        "top10_recall": summary["all"]["top10_recall"],
        "top3_identical": summary["all"]["top3_identical"],
        "recall_queries": len(per_query),
        "by_group": summary,
        "all_exact": all(q["exact_distances"] for q in per_query),
        "needed_candidates": {"p50": float(np.percentile(needed, 50)), "p90": float(np.percentile(needed, 90)),
                              "p99": float(np.percentile(needed, 99)), "max": int(needed.max())},
        "recall_query_seconds_median": statistics.median(q["seconds"] for q in per_query),
        "misses": [{k: q[k] for k in ("query", "recall", "top3", "needed")} for q in per_query
                   if q["recall"] < 1 or not q["top3"]],
    }


def _needed_candidates(
    dictionaries: np.ndarray, query: Query, truth: np.ndarray, params: CascadeParams, points: bool = False
) -> int:
    """The coarse rank (1-based) of the worst-ranked exhaustive top-10 member: the C that finds all ten.
    ``points``: the study's alternative sample, each cell represented by its sampled descriptor, not its mean."""
    m = min(params.sample, query.descriptors.shape[0])
    sample = sample_query(query.descriptors, m)
    if points and m < query.descriptors.shape[0]:
        sample = _cell_points(query.descriptors, m)
    coarse = coarse_scores(dictionaries, sample)
    worst = coarse[truth].max()
    return int((coarse <= worst).sum())


def _cell_points(descriptors: np.ndarray, m: int) -> QuerySample:
    """`sample_query`'s cells, each represented by its farthest-point-sampled descriptor instead of its mean."""
    from sparseshape._kernels import _farthest_rows

    X = np.ascontiguousarray(descriptors, dtype=np.float64)
    centred = X - X.mean(axis=0)
    taken, owner = _farthest_rows(X, m, int(np.argmin(np.einsum("ij,ij->i", centred, centred))))
    return QuerySample(X[taken], np.bincount(owner, minlength=taken.size) / X.shape[0])


def study(dictionaries: np.ndarray, queries: list[Query], samples: list[int]) -> dict:
    """Needed C per coarse sample size (no cascade timing), for the sample as `sample_query` makes it (cell
    means) and for the sampled descriptors themselves (``points``): the data for the rule for C."""
    out = {}
    truths = [exhaustive_top(dictionaries, query, 10)[0] for query in queries]
    for m, points in ((m, p) for m in samples for p in (False, True)):
        params = CascadeParams(sample=m)
        needed, coarse_s = [], []
        for query, truth in zip(queries, truths, strict=True):
            started = time.perf_counter()
            needed.append(_needed_candidates(dictionaries, query, truth, params, points))
            coarse_s.append(time.perf_counter() - started)
        needed_a = np.array(needed)
        out[f"{m}{' points' if points else ''}"] = {
            "p50": float(np.percentile(needed_a, 50)), "p90": float(np.percentile(needed_a, 90)),
            "p99": float(np.percentile(needed_a, 99)), "max": int(needed_a.max()),
            "share_over_200": float((needed_a > 200).mean()), "share_over_500": float((needed_a > 500).mean()),
            "share_over_1000": float((needed_a > 1000).mean()), "coarse_s_median": statistics.median(coarse_s),
            "worst": sorted(((int(n), q.name) for n, q in zip(needed, queries, strict=True)), reverse=True)[:5],
        }
    return out


def synthetic_row(S: int, params: CascadeParams, repeats: int, exhaustive_slice: int, info: dict,
                  started: float) -> dict:
    """Timing and memory on ``S`` random unit-atom dictionaries (`bench.scale_ray.synthetic_library`), for a
    size whose realistic library is too long to build here. The kernels' work depends on S, the descriptors, the
    sample and C, not on the values, so the seconds and bytes stand; recall does not, and is not measured."""
    from bench.scale_ray import synthetic_library

    dictionaries = synthetic_library(S)
    row = {"shapes": S, "synthetic": True, "cascade": dataclasses.asdict(params),
           "rule_candidates_top10": params.candidates(10, S)}
    row.update(timing_rows(dictionaries, params, repeats, exhaustive_slice))
    row.update(index_bytes(dictionaries, [f"class-{i % 20:02d}" for i in range(S)]))  # 20 classes, as watertight07
    row["max_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    info["load_1min_end"] = os.getloadavg()[0]
    info["numba_threads"] = numba.get_num_threads()
    row["machine"] = info
    row["wall_s"] = round(time.perf_counter() - started, 1)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shapes", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--json", action="store_true", help="one JSON line per size (the default prints them too)")
    parser.add_argument("--repeats", type=int, default=3, help="rounds over the timing queries (default 3)")
    parser.add_argument("--recall-queries", type=int, nargs="+", default=None,
                        help="per size (default 200 up to 200k shapes, 40 above)")
    parser.add_argument("--exhaustive-slice", type=int, default=100_000,
                        help="time exhaustive scoring on at most this many shapes, scaled by shapes (default 100k)")
    parser.add_argument("--sample", type=int, default=None, help="override CascadeParams.sample")
    parser.add_argument("--min-candidates", type=int, default=None)
    parser.add_argument("--per-result", type=int, default=None)
    parser.add_argument("--share", type=float, default=None)
    parser.add_argument("--study", type=int, nargs="*", default=None,
                        help="instead of timing: the C needed at these sample sizes")
    parser.add_argument("--skip-timing", action="store_true")
    parser.add_argument("--ray", action="store_true",
                        help="instead: sharded scoring on a local Ray (bench.scale_ray; pip install '.[ray]')")
    parser.add_argument("--shards", type=int, nargs="+", default=[1, 2], help="shard actors to compare (--ray)")
    parser.add_argument("--synthetic", action="store_true",
                        help="random unit-atom dictionaries, not the cached library: timing and memory only, no "
                             "recall (with --ray: timing and identity)")
    args = parser.parse_args()
    overrides = {k: v for k, v in (("sample", args.sample), ("min_candidates", args.min_candidates),
                                   ("per_result", args.per_result), ("share", args.share)) if v is not None}
    params = dataclasses.replace(CascadeParams(), **overrides)
    if not args.synthetic:
        build_library(max(args.shapes))
    elif not args.ray:
        build_timing_queries()
    counts = args.recall_queries or [200 if s <= 200_000 else 40 for s in args.shapes]
    if len(counts) == 1:
        counts = counts * len(args.shapes)
    for S, count in zip(args.shapes, counts, strict=True):
        started = time.perf_counter()
        info = machine()
        if args.ray:
            from bench.scale_ray import ray_rows, synthetic_library

            dictionaries = synthetic_library(S) if args.synthetic else library(S)[0]
            row = {"shapes": S, "synthetic": args.synthetic, "cascade": dataclasses.asdict(params),
                   "ray": ray_rows(dictionaries, args.shards, args.repeats, params), "machine": info}
            row["wall_s"] = round(time.perf_counter() - started, 1)
            print(json.dumps(row), flush=True)
            continue
        if args.synthetic:
            print(json.dumps(synthetic_row(S, params, args.repeats, args.exhaustive_slice, info, started)),
                  flush=True)
            continue
        dictionaries, sources = library(S)
        queries = recall_queries(count)
        if args.study is not None:
            print(json.dumps({"shapes": S, "recall_queries": len(queries), "study": study(dictionaries, queries,
                                                                                         args.study)}), flush=True)
            continue
        row = {"shapes": S, "cascade": dataclasses.asdict(params),
               "rule_candidates_top10": params.candidates(10, S)}
        if not args.skip_timing:
            row.update(timing_rows(dictionaries, params, args.repeats, args.exhaustive_slice))
        row.update(safety_rows(dictionaries, queries, params))
        labels_of = load_base().labels
        row.update(index_bytes(dictionaries, [labels_of[s] for s in sources.tolist()]))
        row["max_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        info["load_1min_end"] = os.getloadavg()[0]
        info["numba_threads"] = numba.get_num_threads()
        row["machine"] = info
        row["wall_s"] = round(time.perf_counter() - started, 1)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
