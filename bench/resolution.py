"""Resolution independence under the compute budget (issue 16 part 1): does a query's top-3 depend on the
resolution it was uploaded at?

    .venv/bin/python -m bench.resolution [DATASET_DIR] [--budget 20000] [--levels 0 1 2] [--stride N]

Every mesh of the set (default ``../shared/data/sumner_poses``, research-only: nothing derived from it is written)
is a database shape at its own resolution (``describe``, robust preset, under the budget like a worker). Each is
then a query at subdivision level 0 (as is), 1 and 2 (trimesh ``subdivide``: x4 faces each), cleaned, put under
the budget (`sparseshape.budget`) and described (``describe_query``), as the service describes a query, and ranked
against all the database shapes by eq. 9 (``score_many``; the service fuses complete queries with the HKS
bag-of-features on top of this, not measured here). Reported: how often the top-3 at levels 1 and 2 is the same as
at level 0, as an ordered list and as a set, with the query's own original in the database and left out.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import trimesh

from sparseshape import PRESETS, describe, describe_query, load_mesh, score_many
from sparseshape.budget import apply_vertex_budget
from sparseshape.evaluation.run import read_dataset
from sparseshape.mesh import clean_mesh

DEFAULT_SET = Path(__file__).resolve().parents[2] / "shared" / "data" / "sumner_poses"


def subdivided(path: Path, level: int) -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.load(path, process=False, force="mesh")
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    for _ in range(level):
        vertices, faces = trimesh.remesh.subdivide(vertices, faces)
    return vertices, faces


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", nargs="?", type=Path, default=DEFAULT_SET)
    parser.add_argument("--budget", type=int, default=20_000)
    parser.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--stride", type=int, default=1, help="every N-th mesh as a query (1: all)")
    args = parser.parse_args()
    params = PRESETS["robust"]
    rows = read_dataset(args.dataset)
    files = [args.dataset / "meshes" / file for file, _ in rows]
    labels = [label for _, label in rows]

    started = time.perf_counter()
    dictionaries, own_descriptors = [], []
    for path in files:
        budgeted = apply_vertex_budget(load_mesh(path), args.budget, band_rings=params.boundary_rings)
        description = describe(budgeted.mesh, params)
        dictionaries.append(description.dictionary)
        own_descriptors.append(description.descriptors)
    library = np.stack(dictionaries)
    print(f"{len(files)} database shapes described in {time.perf_counter() - started:.0f} s; budget {args.budget}")

    tops: dict[int, list[list[int]]] = {level: [] for level in args.levels}
    loo: dict[int, list[list[int]]] = {level: [] for level in args.levels}
    sizes: dict[int, list[tuple[int, int]]] = {level: [] for level in args.levels}
    queries = range(0, len(files), args.stride)
    for q in queries:
        for level in args.levels:
            vertices, faces = subdivided(files[q], level)
            mesh = clean_mesh(vertices, faces)
            budgeted = apply_vertex_budget(mesh, args.budget, band_rings=params.boundary_rings)
            if level == 0 and not budgeted.simplified:  # as the database shape: the same descriptors
                descriptors = own_descriptors[q]
            else:
                descriptors = describe_query(budgeted.mesh, params).descriptors
            distances = score_many(library, descriptors, params.sparsity)
            order = [int(i) for i in np.lexsort((np.arange(len(distances)), distances))]
            tops[level].append(order[:3])
            loo[level].append([i for i in order if i != q][:3])
            sizes[level].append((mesh.n_vertices, budgeted.mesh.n_vertices))
        print(f"{q:3d} {files[q].relative_to(args.dataset / 'meshes')}: "
              + "  ".join(f"L{level} {sizes[level][-1][0]}->{sizes[level][-1][1]} {tops[level][-1]}"
                          for level in args.levels), flush=True)

    n = len(queries)
    base = args.levels[0]
    print(f"\n{n} queries (every {args.stride}. mesh), {time.perf_counter() - started:.0f} s in all")
    print("level  vertices (median, uploaded -> described)  same top-3 list  same top-3 set  "
          "(own original left out: list, set)  top-1 class right")
    for level in args.levels:
        uploaded = int(np.median([s[0] for s in sizes[level]]))
        described = int(np.median([s[1] for s in sizes[level]]))
        same_list = sum(tops[level][i] == tops[base][i] for i in range(n))
        same_set = sum(set(tops[level][i]) == set(tops[base][i]) for i in range(n))
        loo_list = sum(loo[level][i] == loo[base][i] for i in range(n))
        loo_set = sum(set(loo[level][i]) == set(loo[base][i]) for i in range(n))
        right = sum(labels[loo[level][i][0]] == labels[q] for i, q in enumerate(queries))
        print(f"L{level:<5d} {uploaded:>8d} -> {described:<8d}                  {same_list:3d}/{n}          "
              f"{same_set:3d}/{n}           {loo_list:3d}/{n}, {loo_set:3d}/{n}                    {right:3d}/{n}")


if __name__ == "__main__":
    main()
