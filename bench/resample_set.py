"""A labelled set at its own resolution, resampled: each mesh subdivided once (x4 faces) and simplified back to
its vertex count by the compute budget (`sparseshape.budget`), for the evaluation to compare with the original set
(issue 16 part 1: retrieval unchanged within its intervals?).

    .venv/bin/python -m bench.resample_set SRC_DIR DST_DIR [--force]

SRC_DIR holds ``labels.csv`` and ``meshes/`` (`sparseshape.evaluation.run.read_dataset`); DST_DIR gets the same
``labels.csv`` (copied byte for byte: its size columns, if any, describe the originals; the evaluation reads only
``file`` and ``class``) and ``meshes/`` with the same file names and formats. The vertex count aimed at is the
cleaned mesh's (``load_mesh``, what the evaluation describes). DST_DIR must be outside this repository: the shared
sets are research-only, and nothing derived from them is committed (use e.g. /tmp/sumner_resampled). Prints, per
mesh, the vertex counts and the largest distance from a resampled vertex to the original surface (to the nearest of
the points of the original subdivided three times: an upper bound, 1/8 of an edge coarse), relative to the
bounding-box diagonal. A mesh under ``MIN_VERTEX_BUDGET`` vertices is copied as it is (said so).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from sparseshape import load_mesh
from sparseshape.budget import MIN_VERTEX_BUDGET, apply_vertex_budget
from sparseshape.evaluation.run import read_dataset
from sparseshape.mesh import clean_mesh

REPOSITORY = Path(__file__).resolve().parents[1]


def resample(path: Path) -> tuple[trimesh.Trimesh, dict[str, float]]:
    """The mesh at ``path`` subdivided once and simplified back to its cleaned vertex count."""
    original = load_mesh(path)
    vertices, faces = trimesh.remesh.subdivide(original.vertices, original.faces)
    fine = clean_mesh(vertices, faces)
    coarse = apply_vertex_budget(fine, original.n_vertices).mesh
    diagonal = float(np.linalg.norm(np.ptp(original.vertices, axis=0)))
    surface = original.vertices, original.faces  # points on the original surface: its vertices, subdivided x3
    for _ in range(3):
        surface = trimesh.remesh.subdivide(*surface)
    distance, _ = cKDTree(surface[0]).query(coarse.vertices)
    figures = {
        "original": original.n_vertices,
        "subdivided": fine.n_vertices,
        "resampled": coarse.n_vertices,
        "max_distance": float(distance.max()) / diagonal,
    }
    return trimesh.Trimesh(coarse.vertices, coarse.faces, process=False), figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("src", type=Path)
    parser.add_argument("dst", type=Path)
    parser.add_argument("--force", action="store_true", help="write into a DST_DIR that is not empty")
    args = parser.parse_args()
    src, dst = args.src.resolve(), args.dst.resolve()
    if dst == REPOSITORY or REPOSITORY in dst.parents:
        print(f"{dst} is inside the repository; write derived sets outside it (e.g. /tmp)", file=sys.stderr)
        return 2
    if dst == src:
        print("DST_DIR must differ from SRC_DIR", file=sys.stderr)
        return 2
    if dst.exists() and any(dst.iterdir()) and not args.force:
        print(f"{dst} is not empty (--force to write into it)", file=sys.stderr)
        return 2
    rows = read_dataset(src)
    (dst / "meshes").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src / "labels.csv", dst / "labels.csv")
    print(f"{'file':40s} {'original':>8s} {'x4':>8s} {'resampled':>9s} {'max dist/diag':>13s}")
    worst = 0.0
    for file, _ in rows:
        target = dst / "meshes" / file
        target.parent.mkdir(parents=True, exist_ok=True)
        if load_mesh(src / "meshes" / file).n_vertices < MIN_VERTEX_BUDGET:  # no budget that small: as it is
            shutil.copyfile(src / "meshes" / file, target)
            print(f"{file:40s} copied as it is: under {MIN_VERTEX_BUDGET} vertices, the smallest budget")
            continue
        mesh, figures = resample(src / "meshes" / file)
        mesh.export(target, file_type=target.suffix.lstrip(".").lower())
        worst = max(worst, figures["max_distance"])
        print(f"{file:40s} {figures['original']:8d} {figures['subdivided']:8d} {figures['resampled']:9d} "
              f"{figures['max_distance']:13.5f}", flush=True)
    print(f"{len(rows)} meshes written to {dst}; largest distance {worst:.5f} of the diagonal")
    return 0


if __name__ == "__main__":
    sys.exit(main())
