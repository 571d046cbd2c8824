"""Resolution independence under the compute budget, at test size: a shape uploaded at its own resolution, and
subdivided once and twice (x4, x16 faces), is put under the same vertex budget and retrieves the same shapes.

Generated meshes only (``python -m bench.resolution`` measures the shared set). Four classes of two noisy copies
each, 640-642 vertices, a budget of 400: every level of every query is simplified, so the query differs only in
the resolution it was uploaded at. Checked: the two shapes of the query's class are its top 2 at every level.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sparseshape import PRESETS, describe, describe_query, score_many
from sparseshape.budget import apply_vertex_budget
from sparseshape.mesh import clean_mesh

BUDGET = 400
KINDS = ("sphere", "ellipsoid", "fat torus", "thin torus")


def noisy_shape(kind: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    if kind in ("sphere", "ellipsoid"):
        mesh = trimesh.creation.icosphere(subdivisions=3)
        vertices = mesh.vertices * ([1.8, 1.0, 0.7] if kind == "ellipsoid" else 1.0)
    else:
        minor = 0.45 if kind == "fat torus" else 0.2
        mesh = trimesh.creation.torus(1.0, minor, major_sections=40, minor_sections=16)
        vertices = mesh.vertices
    return vertices + rng.normal(0.0, 0.004, vertices.shape), np.asarray(mesh.faces)


@pytest.fixture(scope="module")
def library() -> np.ndarray:
    params = PRESETS["robust"]
    meshes = [clean_mesh(*noisy_shape(kind, seed)) for kind in KINDS for seed in (0, 1)]
    return np.stack([describe(apply_vertex_budget(m, BUDGET).mesh, params).dictionary for m in meshes])


@pytest.mark.parametrize("kind", KINDS)
def test_the_top_two_do_not_depend_on_the_upload_resolution(library, kind):
    params = PRESETS["robust"]
    vertices, faces = noisy_shape(kind, 0)
    same_class = {2 * KINDS.index(kind), 2 * KINDS.index(kind) + 1}
    for level in range(3):
        budgeted = apply_vertex_budget(clean_mesh(vertices, faces), BUDGET)
        assert budgeted.simplified and budgeted.mesh.n_vertices <= BUDGET
        distances = score_many(library, describe_query(budgeted.mesh, params).descriptors, params.sparsity)
        assert set(np.argsort(distances)[:2].tolist()) == same_class, (level, distances.round(4))
        vertices, faces = trimesh.remesh.subdivide(vertices, faces)
