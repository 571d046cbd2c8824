"""How evenly a labelled set is meshed: per mesh, the spread of its vertex areas (a third of the adjacent faces'
areas), summarised as medians over the set. Eq. 9 and K-SVD average over vertices, so on an unevenly meshed set a
densely meshed region weighs more than a coarse one of the same area (`Params.max_descriptors`, docs/evaluation.md).

    .venv/bin/python -m bench.mesh_regularity DATASET_DIR [DATASET_DIR ...]

Prints, per set: meshes, the median vertex count, and the medians of the vertex areas' coefficient of variation
(std / mean) and of their 95th / 5th percentile ratio, for the cleaned meshes the evaluation describes
(``load_mesh``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from sparseshape import load_mesh
from sparseshape.evaluation.run import read_dataset


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Each vertex's share of the surface: a third of the area of every face it belongs to."""
    edges = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    face_areas = 0.5 * np.linalg.norm(edges, axis=1)
    return np.bincount(faces.ravel(), np.repeat(face_areas / 3, 3), minlength=len(vertices))


def summarise(folder: Path) -> str:
    counts, variations, ratios = [], [], []
    for file, _ in read_dataset(folder):
        mesh = load_mesh(folder / "meshes" / file)
        areas = vertex_areas(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces))
        low, high = np.percentile(areas, [5, 95])
        counts.append(len(areas))
        variations.append(areas.std() / areas.mean())
        ratios.append(high / low)
    return (
        f"{folder.name}: {len(counts)} meshes, median {np.median(counts):.0f} vertices; vertex areas: "
        f"coefficient of variation median {np.median(variations):.2f}, p95 / p5 median {np.median(ratios):.1f}\n"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="+", type=Path)
    for folder in parser.parse_args(argv).folders:
        sys.stdout.write(summarise(folder))


if __name__ == "__main__":
    main()
