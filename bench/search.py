"""`python -m bench.search`: latency, throughput and memory of `score_many` (one query against many dictionaries).

Dictionaries are synthetic but realistic: K-SVD dictionaries learned from real descriptors of `--preset` (the
service's `robust` by default, the projected sihks + I-HKS pair; `paper`: I-HKS) of procedural meshes from
`bench.meshes` (plus `../shared/data/sumner_poses` meshes when present), each copied many times with Gaussian
perturbation and its columns re-normalised. Query descriptors are real descriptors of the same meshes (tiled).

For each (shapes, descriptors) case: median of warm repeats, throughput in shape-descriptor pairs per second, index
memory (the float32 stack) and tracemalloc's peak during the call; and, in the same run on the same data, the ratio
against (a) a per-dictionary Python loop over the reference `sparseshape.distance` and (b) scikit-learn
`orthogonal_mp_gram`, each timed on a subset of the dictionaries and extrapolated linearly.

    python -m bench.search                                   # the full grid: 1,200/10,000/100,000 x 2k/8k/15k
    python -m bench.search --shapes 1200 --descriptors 15000 --json   # one JSON line with "seconds"
    python -m bench.search --shapes 1200 --descriptors 15000 --signature sihks+ihks   # twice as wide
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
import tracemalloc
from dataclasses import replace
from pathlib import Path

import numba
import numpy as np
from threadpoolctl import threadpool_limits

from bench.meshes import bumpy_sphere, bumpy_torus
from sparseshape import PRESETS, describe, distance, load_mesh, score_many
from sparseshape.descriptors import SIGNATURES

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sumner_poses" / "meshes"
SHAPES = (1200, 10_000, 100_000)
DESCRIPTORS = (2000, 8000, 15_000)


def learned_dictionaries(
    max_iter: int = 200, n_shared: int = 4, preset: str = "robust", signature: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(base dictionaries (B, d, 12) float32, real descriptors (N, d) float32) of a few described meshes, under
    ``preset``'s descriptors (d = its `Params.descriptor_size`: the width is what the cost per pair follows)."""
    meshes = [bumpy_sphere(4), bumpy_torus(3000), bumpy_torus(6000)]
    blobs = [(m.export(file_type="ply"), "ply") for m in meshes]
    if SHARED.is_dir():
        paths = sorted(SHARED.glob("*/*.obj"))
        step = max(1, len(paths) // n_shared)
        blobs += [(str(p), None) for p in paths[::step][:n_shared]]
    params = replace(PRESETS[preset], max_iter=max_iter)
    params = replace(params, signature=signature) if signature else params
    bases, descriptors = [], []
    for data, fmt in blobs:
        with threadpool_limits(1):  # BLAS threads only spin against numba's and other processes here
            described = describe(load_mesh(data, fmt), params)
        bases.append(described.dictionary)
        descriptors.append(described.descriptors)
    return np.stack(bases), np.concatenate(descriptors)


def perturbed(bases: np.ndarray, n_shapes: int, noise: float = 0.05, seed: int = 0) -> np.ndarray:
    """(n_shapes, d, K) float32: base dictionaries in turn, perturbed, columns re-normalised."""
    rng = np.random.default_rng(seed)
    out = np.empty((n_shapes,) + bases.shape[1:], dtype=np.float32)
    chunk = 10_000
    for lo in range(0, n_shapes, chunk):
        hi = min(n_shapes, lo + chunk)
        block = bases[np.arange(lo, hi) % len(bases)].astype(np.float64)
        block += noise * rng.standard_normal(block.shape)
        block /= np.linalg.norm(block, axis=1, keepdims=True)
        out[lo:hi] = block
    return out


def query(descriptors: np.ndarray, n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.ascontiguousarray(descriptors[rng.permutation(len(descriptors))[np.arange(n) % len(descriptors)]])


def timed(function, repeats: int) -> tuple[float, list[float], object]:
    times, result = [], None
    for _ in range(repeats):
        started = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - started)
    return statistics.median(times), times, result


def peak_bytes(function) -> int:
    tracemalloc.start()
    try:
        function()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def sklearn_distance(dictionary: np.ndarray, X: np.ndarray, sparsity: int) -> float:
    from sklearn.linear_model import orthogonal_mp_gram

    D = dictionary.astype(np.float64)
    codes = orthogonal_mp_gram(D.T @ D, D.T @ X.T, n_nonzero_coefs=sparsity, copy_Gram=False, copy_Xy=False)
    residual = X.T - D @ codes.reshape(D.shape[1], -1)
    return float(np.mean(np.einsum("ij,ij->j", residual, residual)))


def run_case(Ds: np.ndarray, X: np.ndarray, repeats: int, loop_subset: int, sk_subset: int) -> dict:
    S, n = Ds.shape[0], X.shape[0]
    score_many(Ds[:2], X[:16])  # compiled already; touch the code path
    peak = peak_bytes(lambda: score_many(Ds, X)) if S * n <= 100_000_000 else None
    seconds, times, distances = timed(lambda: score_many(Ds, X), repeats)
    if peak is None:  # a large case: trace the one timed call (a handful of big allocations, no overhead)
        tracemalloc.start()
        started = time.perf_counter()
        distances = score_many(Ds, X)
        times.append(time.perf_counter() - started)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        seconds = statistics.median(times)
    row = {
        "shapes": S,
        "descriptors": n,
        "seconds": seconds,
        "best_s": min(times),
        "repeats": repeats,
        "pairs_per_s": S * n / seconds,
        "index_mb": Ds.nbytes / 2**20,
        "peak_mb": peak / 2**20,
    }
    m = min(S, loop_subset)
    loop_s, _, loop = timed(lambda: [distance(Ds[s], X) for s in range(m)], 1)
    row["loop_s_extrapolated"] = loop_s * S / m
    row["speedup_vs_loop"] = row["loop_s_extrapolated"] / seconds
    row["max_rel_diff_loop"] = float(np.max(np.abs(np.array(loop) - distances[:m]) / distances[:m]))
    try:
        m = min(S, sk_subset)
        sk_s, _, sk = timed(lambda: [sklearn_distance(Ds[s], X, 2) for s in range(m)], 1)
        row["sklearn_s_extrapolated"] = sk_s * S / m
        row["speedup_vs_sklearn"] = row["sklearn_s_extrapolated"] / seconds
        rel = np.abs(np.array(sk) - distances[:m]) / distances[:m]
        row["sklearn_median_rel_diff"] = float(np.median(rel))
    except ImportError:  # scikit-learn is in the bench extra only
        row["sklearn_s_extrapolated"] = float("nan")
    return row


def budget_study(budgets: list[int], top: int = 10) -> dict:
    """How often the top-10 changes when each sumner_poses mesh, as a query, keeps only `budget` descriptors.

    Every mesh is described once (paper parameters, 1,000 K-SVD iterations); each is then the query against
    the other 46, with all its descriptors and with a farthest-point subset of each budget.
    """
    from sparseshape.sampling import farthest_point_subset

    paths = sorted(SHARED.glob("*/*.obj"))
    if not paths:
        raise SystemExit(f"no meshes under {SHARED}")
    meshes = [load_mesh(str(p)) for p in paths]
    with threadpool_limits(1):
        described = [describe(m) for m in meshes]
    labels = [p.parent.name for p in paths]
    Ds = np.stack([d.dictionary for d in described])
    out: dict = {"meshes": len(paths), "classes": len(set(labels)), "budgets": {}}
    full_rank = []
    for q, d in enumerate(described):
        others = np.array([s for s in range(len(paths)) if s != q])
        full_rank.append(others[np.argsort(score_many(Ds[others], d.descriptors), kind="stable")][:top])
    for budget in budgets:
        same_list = same_set = same_first = 0
        overlap, precision = [], []
        for q, d in enumerate(described):
            keep = farthest_point_subset(meshes[q].vertices, d.kept_vertices, budget)
            rows = np.searchsorted(d.kept_vertices, keep)
            others = np.array([s for s in range(len(paths)) if s != q])
            ranked = others[np.argsort(score_many(Ds[others], d.descriptors[rows]), kind="stable")][:top]
            same_list += bool(np.array_equal(ranked, full_rank[q]))
            same_set += set(ranked.tolist()) == set(full_rank[q].tolist())
            same_first += ranked[0] == full_rank[q][0]
            overlap.append(len(set(ranked.tolist()) & set(full_rank[q].tolist())) / top)
            precision.append(np.mean([labels[s] == labels[q] for s in ranked[:5]]))
        out["budgets"][budget] = {
            "queries": len(paths),
            "top10_order_unchanged": same_list / len(paths),
            "top10_set_unchanged": same_set / len(paths),
            "top1_unchanged": same_first / len(paths),
            "mean_top10_overlap": float(np.mean(overlap)),
            "precision_at_5": float(np.mean(precision)),
        }
    out["full_precision_at_5"] = float(np.mean(
        [np.mean([labels[s] == labels[q] for s in full_rank[q][:5]]) for q in range(len(paths))]))
    out["descriptors_per_query"] = [int(d.n_descriptors) for d in described]
    return out


def machine() -> dict:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": model or platform.processor() or platform.machine(),
        "nproc": os.cpu_count(),
        "numba_threads": numba.get_num_threads(),
        "load_1min": os.getloadavg()[0],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shapes", type=int, nargs="*", default=None, help="default: 1200 10000 100000")
    parser.add_argument("--descriptors", type=int, nargs="*", default=None, help="default: 2000 8000 15000")
    parser.add_argument("--repeats", type=int, default=7, help="warm repeats per case (at most 3 above 1e8 pairs)")
    parser.add_argument("--json", action="store_true", help="one JSON line (the first case's median as `seconds`)")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="robust",
                        help="whose descriptors and dictionaries (default: robust, the service's)")
    parser.add_argument("--signature", choices=SIGNATURES, default=None,
                        help="instead of the preset's (sihks+ihks: twice as wide)")
    parser.add_argument("--budgets", type=int, nargs="*", default=None,
                        help="instead: the query-descriptor budget study on ../shared/data/sumner_poses")
    args = parser.parse_args()
    if args.budgets:
        print(json.dumps(budget_study(args.budgets)))
        return
    shapes = args.shapes or list(SHAPES)
    counts = args.descriptors or list(DESCRIPTORS)
    started = time.perf_counter()
    bases, real = learned_dictionaries(preset=args.preset, signature=args.signature)
    setup_s = time.perf_counter() - started
    info = {**machine(), "preset": args.preset, "signature": args.signature, "descriptor_size": int(bases.shape[1])}
    rows = []
    for S in shapes:
        Ds = perturbed(bases, S)
        for n in counts:
            X = query(real, n)
            pairs = S * n
            repeats = args.repeats if pairs <= 100_000_000 else min(args.repeats, 3 if pairs <= 500_000_000 else 1)
            rows.append(run_case(Ds, X, repeats, loop_subset=max(20, 240_000_000 // (S * n) + 20), sk_subset=5))
    info["load_1min_end"] = os.getloadavg()[0]
    if args.json:
        print(json.dumps({"seconds": rows[0]["seconds"], "machine": info, "setup_s": setup_s, "rows": rows}))
        return
    print(f"# bench.search: {info['cpu']}, {info['nproc']} CPUs, numba threads {info['numba_threads']}, "
          f"load {info['load_1min']:.1f} -> {info['load_1min_end']:.1f}; {len(bases)} learned base dictionaries, "
          f"preset {args.preset}{' with ' + args.signature if args.signature else ''} "
          f"({bases.shape[1]} values per descriptor)")
    header = (f"{'shapes':>7} {'desc':>6} {'median s':>9} {'best s':>7} {'Mpairs/s':>9} {'index MB':>9} "
              f"{'peak MB':>8} {'loop s*':>8} {'x loop':>7} {'sklearn s*':>10} {'x skl':>7}")
    print(header)
    for r in rows:
        print(f"{r['shapes']:>7} {r['descriptors']:>6} {r['seconds']:>9.4f} {r['best_s']:>7.4f} "
              f"{r['pairs_per_s'] / 1e6:>9.1f} {r['index_mb']:>9.2f} {r['peak_mb']:>8.1f} "
              f"{r['loop_s_extrapolated']:>8.2f} {r['speedup_vs_loop']:>7.1f} "
              f"{r['sklearn_s_extrapolated']:>10.1f} {r.get('speedup_vs_sklearn', float('nan')):>7.0f} "
              f"{r['max_rel_diff_loop']:>8.1e}")
    print("* extrapolated linearly from a subset of the dictionaries (same data, same run); rel diff: the largest "
          "relative difference from the reference loop on that subset")


if __name__ == "__main__":
    main()
