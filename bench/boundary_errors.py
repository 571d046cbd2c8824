"""Where a partial query's errors tell classes apart: per descriptor, against its distance from the boundary.

For a seeded sample of sources per class, each source is cut as the evaluation cuts it (`--seed`, the same cut
seeds) at one strength, described with the preset, and every descriptor's squared error (eq. 8) is taken under
two dictionaries of the library: the best of the source's own class ("right") and the best of any other class
("wrong"), each chosen by eq. 9 with the source left out. Descriptors are binned by the distance of their vertex
from the query's boundary (edge-length Dijkstra from every boundary vertex, over the square root of the query's
area), and each bin prints its share of the descriptors and the mean errors: a ratio wrong / right near 1 means
the bin barely tells the classes apart. The library's dictionaries come from the evaluation cache (run
``sparseshape evaluate run FOLDER --preset robust --cache DIR`` first); the queries are described here.

    python -m bench.boundary_errors ../shared/data/watertight07 --per-class 3 --strength 2 --cache .eval-cache
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import dijkstra

from sparseshape import PRESETS
from sparseshape.evaluation.cache import StageKeys
from sparseshape.evaluation.run import cut_seed, read_dataset
from sparseshape.evaluation.tasks import database_task
from sparseshape.incomplete import DEFAULT_TARGETS, N_HOLES, PARTIAL_KINDS, _edge_graph, incomplete_levels
from sparseshape.mesh import Mesh, load_mesh
from sparseshape.pipeline import describe_query
from sparseshape.similarity import reconstruction_errors

# Bin edges of distance / sqrt(area); the last bin is open.
EDGES = (0.0, 0.02, 0.05, 0.1, 0.2, np.inf)


def boundary_distance(mesh: Mesh, vertices: np.ndarray) -> np.ndarray:
    """Edge-length graph distance of `vertices` from the mesh's boundary, over the square root of its area."""
    boundary = np.flatnonzero(mesh.boundary_vertices)
    if len(boundary) == 0:
        return np.full(len(vertices), np.inf)
    graph = _edge_graph(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces))
    distance = np.asarray(dijkstra(graph, directed=False, indices=boundary, min_only=True))
    return distance[vertices] / np.sqrt(mesh.area)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    parser.add_argument("--preset", default="robust")
    parser.add_argument("--per-class", type=int, default=3)
    parser.add_argument("--strength", type=int, default=2, choices=(1, 2, 3))
    parser.add_argument("--seed", type=int, default=0, help="the evaluation's --seed (cuts) and the sample's")
    parser.add_argument("--cache", default=".eval-cache")
    args = parser.parse_args()
    params = PRESETS[args.preset]
    keys = StageKeys.of(params)
    rows = read_dataset(args.folder)
    labels = np.array([label for _, label in rows])
    dictionaries = []
    for file, _ in rows:
        path = args.folder / "meshes" / file
        sha = hashlib.sha256(path.read_bytes()).hexdigest()
        dictionaries.append(database_task(str(path), sha, params, keys, args.cache)["dictionary"])
    rng = np.random.default_rng(args.seed)
    sources = [
        int(i) for c in sorted(set(labels)) for i in rng.choice(np.flatnonzero(labels == c), args.per_class, False)
    ]
    for kind in ("cuts", "holes"):
        shares: list[list[float]] = [[] for _ in EDGES[:-1]]
        right: list[list[np.ndarray]] = [[] for _ in EDGES[:-1]]
        wrong: list[list[np.ndarray]] = [[] for _ in EDGES[:-1]]
        for i in sources:
            file = rows[i][0]
            levels = incomplete_levels(
                load_mesh(args.folder / "meshes" / file), args.strength, seed=cut_seed(args.seed, file),
                style=PARTIAL_KINDS[kind], targets=DEFAULT_TARGETS, n_holes=N_HOLES,
            )
            for _ in range(args.strength):
                cut = next(levels)
            query_mesh = cut.query_mesh(keep="largest")
            query = describe_query(query_mesh, params)
            where = np.digitize(boundary_distance(query_mesh, query.kept_vertices), EDGES) - 1
            errors = {
                j: reconstruction_errors(D, query.descriptors, params.sparsity)
                for j, D in enumerate(dictionaries) if j != i
            }
            best_right = min((j for j in errors if labels[j] == labels[i]), key=lambda j: errors[j].mean())
            best_wrong = min((j for j in errors if labels[j] != labels[i]), key=lambda j: errors[j].mean())
            for b in range(len(EDGES) - 1):
                inside = where == b
                shares[b].append(float(inside.mean()))
                right[b].append(errors[best_right][inside])
                wrong[b].append(errors[best_wrong][inside])
        print(f"{kind}, strength {args.strength}, {len(sources)} queries: distance / sqrt(area) | share | "
              "right mean | wrong mean | wrong / right")
        for b in range(len(EDGES) - 1):
            r, w = np.concatenate(right[b]), np.concatenate(wrong[b])
            ratio = w.mean() / r.mean() if len(r) else float("nan")
            print(f"  [{EDGES[b]:.2f}, {EDGES[b + 1]:.2f}) | {100 * np.mean(shares[b]):5.1f} % | "
                  f"{r.mean() if len(r) else float('nan'):.5f} | {w.mean() if len(w) else float('nan'):.5f} | "
                  f"{ratio:.2f}")


if __name__ == "__main__":
    main()
