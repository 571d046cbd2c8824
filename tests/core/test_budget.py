"""The compute budget (`sparseshape.budget`): untouched under it, at most the budget above it, the boundary and the
band along it kept, deterministic."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from sparseshape import describe_query
from sparseshape.budget import MIN_VERTEX_BUDGET, apply_vertex_budget
from sparseshape.capping import boundary_loops
from sparseshape.mesh import Mesh, boundary_edges, clean_mesh, vertex_components
from sparseshape.pipeline import PRESETS


def bumpy_sphere(subdivisions: int = 4) -> Mesh:
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = sphere.vertices
    radius = 1 + 0.2 * v[:, 0] * v[:, 1] + 0.15 * np.sin(3 * v[:, 2])
    return clean_mesh(v * radius[:, None], sphere.faces)


def with_holes(mesh: Mesh, n_holes: int = 4, radius: float = 0.25, seed: int = 0) -> Mesh:
    """``mesh`` with the faces near ``n_holes`` seeded centres removed."""
    rng = np.random.default_rng(seed)
    centres = mesh.vertices[rng.choice(mesh.n_vertices, n_holes, replace=False)]
    face_centres = mesh.vertices[mesh.faces].mean(axis=1)
    distance = np.min(np.linalg.norm(face_centres[:, None] - centres[None], axis=2), axis=1)
    return clean_mesh(mesh.vertices, mesh.faces[distance > radius])


def boundary_segments(mesh: Mesh) -> set[tuple]:
    """The boundary edges as unordered pairs of coordinates (independent of vertex numbering)."""
    a, b = mesh.vertices[boundary_edges(mesh.faces)].transpose(1, 0, 2)
    return {tuple(sorted((tuple(p), tuple(q)))) for p, q in zip(a.tolist(), b.tolist(), strict=True)}


def points(mesh: Mesh, mask: np.ndarray) -> set[tuple]:
    return {tuple(p) for p in mesh.vertices[mask].tolist()}


N_LOOPS = 4


@pytest.fixture(scope="module")
def holed() -> Mesh:
    mesh = with_holes(bumpy_sphere(5))  # 10,242 vertices before the holes
    assert len(boundary_loops(mesh.faces)) == N_LOOPS
    return mesh


def test_a_mesh_within_the_budget_comes_back_untouched():
    mesh = bumpy_sphere(3)  # 642 vertices
    for budget in (0, mesh.n_vertices, 10 * mesh.n_vertices):
        budgeted = apply_vertex_budget(mesh, budget)
        assert budgeted.mesh is mesh and not budgeted.simplified and budgeted.simplified_from_vertices is None
        assert (budgeted.original_vertices, budgeted.passes) == (mesh.n_vertices, 0)
    params = PRESETS["robust"]
    before = describe_query(mesh, params)
    after = describe_query(apply_vertex_budget(mesh, mesh.n_vertices).mesh, params)
    assert before.descriptors.tobytes() == after.descriptors.tobytes()
    assert before.kept_vertices.tobytes() == after.kept_vertices.tobytes()


def test_a_closed_mesh_over_the_budget_is_simplified_to_at_most_the_budget_and_stays_closed():
    mesh = bumpy_sphere(5)  # 10,242 vertices
    budgeted = apply_vertex_budget(mesh, 2_000)
    simplified = budgeted.mesh
    assert budgeted.simplified and budgeted.simplified_from_vertices == mesh.n_vertices
    assert 1_500 < simplified.n_vertices <= 2_000
    assert len(boundary_edges(simplified.faces)) == 0
    assert vertex_components(simplified.faces, simplified.n_vertices)[0] == 1
    assert simplified.report is mesh.report  # what cleaning removed from the upload
    assert abs(simplified.area - mesh.area) / mesh.area < 0.01
    # no vertex far from the input surface (its nearest input vertex bounds the distance from above)
    distance, _ = cKDTree(mesh.vertices).query(simplified.vertices)
    assert distance.max() < 0.02 * np.ptp(mesh.vertices, axis=0).max()


def test_the_boundary_loops_and_the_excluded_band_stay_where_they_are(holed):
    budgeted = apply_vertex_budget(holed, 2_000)
    simplified = budgeted.mesh
    assert budgeted.simplified and simplified.n_vertices <= 2_000
    assert len(boundary_loops(simplified.faces)) == N_LOOPS
    assert boundary_segments(simplified) == boundary_segments(holed)
    # the one-ring band the descriptors leave out: the same vertices at the same places
    assert points(simplified, simplified.excluded_vertices) == points(holed, holed.excluded_vertices)
    assert points(simplified, simplified.boundary_vertices) == points(holed, holed.boundary_vertices)


def test_a_wider_band_is_kept_when_asked(holed):
    from sparseshape.mesh import grow_mask

    simplified = apply_vertex_budget(holed, 3_000, band_rings=2).mesh
    ring2 = grow_mask(holed.faces, holed.boundary_vertices, rings=2)
    kept_ring2 = grow_mask(simplified.faces, simplified.boundary_vertices, rings=2)
    assert points(simplified, kept_ring2) == points(holed, ring2)


def test_the_budget_is_deterministic(holed):
    first, second = apply_vertex_budget(holed, 2_000).mesh, apply_vertex_budget(holed, 2_000).mesh
    assert first.vertices.tobytes() == second.vertices.tobytes()
    assert first.faces.tobytes() == second.faces.tobytes()


def test_every_piece_is_kept_with_keep_pieces():
    a, b = bumpy_sphere(4), bumpy_sphere(4)
    vertices = np.concatenate([a.vertices, b.vertices + [3.0, 0.0, 0.0]])
    faces = np.concatenate([a.faces, b.faces + a.n_vertices])
    mesh = clean_mesh(vertices, faces, keep="pieces")
    simplified = apply_vertex_budget(mesh, 1_000, keep="pieces").mesh
    assert simplified.n_vertices <= 1_000
    assert vertex_components(simplified.faces, simplified.n_vertices)[0] == 2


def test_a_band_larger_than_the_budget_warns_and_keeps_the_band():
    mesh = with_holes(bumpy_sphere(4), n_holes=40, radius=0.12, seed=1)  # mostly band
    with pytest.warns(RuntimeWarning, match="over the vertex budget of 200"):
        budgeted = apply_vertex_budget(mesh, 200)
    assert budgeted.mesh.n_vertices > 200
    assert boundary_segments(budgeted.mesh) == boundary_segments(mesh)


@pytest.mark.parametrize(
    "budget, keyword, match",
    [
        (-1, {}, "0 \\(off\\) or at least"),
        (MIN_VERTEX_BUDGET - 1, {}, "0 \\(off\\) or at least"),
        (2.5, {}, "must be an integer"),
        (True, {}, "must be an integer"),
        (1_000, {"band_rings": -1}, "band_rings must be >= 0"),
        (1_000, {"keep": "all"}, "keep must be one of"),
    ],
)
def test_bad_arguments_are_refused(budget, keyword, match):
    with pytest.raises(ValueError, match=match):
        apply_vertex_budget(bumpy_sphere(2), budget, **keyword)

