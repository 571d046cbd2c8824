"""`python -m bench.core`: per-stage timings of the numeric core on ~10k and ~15k vertex meshes.

Stages: load+clean, Laplacian, eigenpairs, I-HKS, K-SVD (paper settings), one distance over all descriptors; then
the sparse-coding peer comparison from `bench.core_sparse` (scikit-learn's orthogonal_mp_gram on the same signals).
BLAS is pinned to one thread so the figures are those of one worker core.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
from threadpoolctl import threadpool_limits

from bench.meshes import bumpy_sphere, bumpy_torus
from sparseshape import Params, distance, load_mesh
from sparseshape.mesh import grow_mask
from sparseshape.pipeline import local_descriptors
from sparseshape.sparse import ksvd
from sparseshape.spectrum import eigenpairs, laplacian


def best_of(repeats: int, function, *args, **kwargs):
    """(minimum seconds over `repeats` runs, last result)."""
    best, result = float("inf"), None
    for _ in range(repeats):
        started = time.perf_counter()
        result = function(*args, **kwargs)
        best = min(best, time.perf_counter() - started)
    return best, result


def stage_rows(name: str, data: bytes, params: Params, repeats: int) -> list[dict]:
    rows = []
    seconds, mesh = best_of(repeats, load_mesh, data, "ply")
    rows.append({"mesh": name, "stage": "load+clean", "seconds": seconds, "note": f"{mesh.n_vertices} vertices"})
    seconds, (L, M) = best_of(repeats, laplacian, mesh.vertices, mesh.faces, params.laplacian)
    rows.append({"mesh": name, "stage": "laplacian", "seconds": seconds, "note": params.laplacian})
    seconds, (values, vectors) = best_of(repeats, eigenpairs, L, M, params.n_eigenpairs)
    rows.append({"mesh": name, "stage": "eigenpairs", "seconds": seconds, "note": f"k={params.n_eigenpairs}"})
    seconds, descriptors = best_of(repeats, local_descriptors, values, vectors, params)
    kept = ~grow_mask(mesh.faces, mesh.boundary_vertices, params.boundary_rings)
    descriptors = descriptors[kept]
    rows.append(
        {"mesh": name, "stage": params.signature, "seconds": seconds, "note": f"{len(descriptors)} descriptors"}
    )
    ksvd(descriptors[:100], params.n_atoms, params.sparsity, max_iter=2, seed=params.seed)  # compile first
    seconds, learned = best_of(
        1, ksvd, descriptors, params.n_atoms, params.sparsity, params.max_iter, params.tolerance, params.seed
    )
    rows.append({"mesh": name, "stage": "k-svd", "seconds": seconds,
                 "note": f"{learned.n_iter} iterations, error {learned.errors[-1]:.2e}"})
    distance(learned.dictionary, descriptors[:10])  # compile first
    seconds, _ = best_of(max(repeats, 20), distance, learned.dictionary, descriptors)
    rows.append({"mesh": name, "stage": "distance", "seconds": seconds, "note": f"{len(descriptors)} descriptors"})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args()
    params = Params()
    meshes = {"bumpy sphere ~10k": bumpy_sphere(5), "bumpy torus ~15k": bumpy_torus(15_000)}
    rows: list[dict] = []
    with threadpool_limits(1):
        for name, mesh in meshes.items():
            rows += stage_rows(name, mesh.export(file_type="ply"), params, args.repeats)
        try:
            from bench.core_sparse import run_sparse_bench

            signals = _descriptors_of(meshes["bumpy torus ~15k"], params)
            rows += [dict(row, mesh="torus descriptors") for row in run_sparse_bench(signals)]
        except ImportError as exc:  # scikit-learn is in the bench extra only
            rows.append({"mesh": "-", "stage": "peer comparison", "seconds": float("nan"), "note": str(exc)})
    if args.json:
        print(json.dumps({"machine": platform.processor() or platform.machine(), "rows": rows}))
        return
    print(f"# bench.core on {platform.node()} ({platform.machine()}, Python {platform.python_version()}), "
          "1 BLAS thread")
    print(f"{'mesh':<22} {'stage':<28} {'seconds':>10}  note")
    for row in rows:
        print(f"{row['mesh']:<22} {row['stage']:<28} {row['seconds']:>10.4f}  {row.get('note', '')}")


def _descriptors_of(mesh, params: Params) -> np.ndarray:
    from sparseshape import describe_query

    return describe_query(load_mesh(mesh.export(file_type="ply"), "ply"), params).descriptors.astype(np.float64)


if __name__ == "__main__":
    main()
