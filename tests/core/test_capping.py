"""Hole capping: loops found robustly, caps close the surface consistently, spectra move towards the complete shape."""

import numpy as np
import pytest
import trimesh

from sparseshape.capping import boundary_loops, cap_holes
from sparseshape.mesh import boundary_edges, clean_mesh
from sparseshape.spectrum import eigenpairs, laplacian


def sphere(subdivisions=3):
    return trimesh.creation.icosphere(subdivisions=subdivisions)


def cut(mesh, keep):
    return clean_mesh(mesh.vertices, mesh.faces[keep])


def test_closed_mesh_has_no_loops_and_is_unchanged():
    s = sphere(2)
    capped = cap_holes(s.vertices, s.faces)
    assert boundary_loops(s.faces) == []
    assert len(capped.vertices) == len(s.vertices) and len(capped.faces) == len(s.faces)


def test_one_hole_is_closed_with_consistent_orientation():
    partial = cut(sphere(), sphere().triangles_center[:, 2] < 0.7)
    loops = boundary_loops(partial.faces)
    assert len(loops) == 1
    assert len(loops[0]) == int(partial.boundary_vertices.sum())
    capped = cap_holes(partial.vertices, partial.faces)
    assert len(boundary_edges(capped.faces)) == 0
    result = trimesh.Trimesh(capped.vertices, capped.faces, process=False)
    assert result.is_watertight and result.is_winding_consistent
    # original vertices first and unmoved; cap vertices flagged
    np.testing.assert_array_equal(capped.vertices[: partial.n_vertices], partial.vertices)
    assert capped.cap_vertices.sum() == len(capped.vertices) - partial.n_vertices > 0


def test_several_holes_and_a_triangle_hole():
    s = sphere()
    z = s.triangles_center[:, 2]
    partial = cut(s, (z < 0.7) & (z > -0.7))
    assert len(boundary_loops(partial.faces)) == 2
    capped = cap_holes(partial.vertices, partial.faces)
    assert len(boundary_edges(capped.faces)) == 0
    one_face_missing = cut(s, np.arange(len(s.faces)) != 5)
    capped = cap_holes(one_face_missing.vertices, one_face_missing.faces)
    assert len(capped.vertices) == one_face_missing.n_vertices  # a triangle hole needs no new vertex
    assert len(boundary_edges(capped.faces)) == 0


def test_two_holes_sharing_a_vertex_are_split_into_two_loops():
    s = sphere(2)
    vertex = 0
    around = np.flatnonzero((s.faces == vertex).any(axis=1))  # the fan of faces around one vertex
    removed = around[[0, 2]]  # two faces of the fan that share only the centre vertex
    keep = np.ones(len(s.faces), bool)
    keep[removed] = False
    faces = s.faces[keep]
    loops = boundary_loops(faces)
    assert sorted(len(loop) for loop in loops) == [3, 3]
    assert all(vertex in loop for loop in loops)
    capped = cap_holes(s.vertices, faces)
    assert len(boundary_edges(capped.faces)) == 0


def test_capping_brings_the_spectrum_back_towards_the_complete_shape():
    s = sphere(4)
    complete, _ = eigenpairs(*laplacian(s.vertices, s.faces), k=20)
    partial = cut(s, s.triangles_center[:, 2] < 0.6)
    open_values, _ = eigenpairs(*laplacian(partial.vertices, partial.faces), k=20)
    capped = cap_holes(partial.vertices, partial.faces)
    capped_values, _ = eigenpairs(*laplacian(capped.vertices, capped.faces), k=20)
    open_error = np.abs(open_values[1:] / complete[1:] - 1).mean()
    capped_error = np.abs(capped_values[1:] / complete[1:] - 1).mean()
    assert capped_error < 0.5 * open_error


@pytest.mark.parametrize("iterations", [0, 30])
def test_cap_vertices_stay_inside_the_loops_bounding_box(iterations):
    partial = cut(sphere(), sphere().triangles_center[:, 2] < 0.3)
    capped = cap_holes(partial.vertices, partial.faces, smoothing_iterations=iterations)
    loop = capped.vertices[capped.loops[0]]
    cap = capped.vertices[capped.cap_vertices]
    assert np.all(cap >= loop.min(axis=0) - 1e-9) and np.all(cap <= loop.max(axis=0) + 1e-9)


@pytest.mark.parametrize("rings", ["uniform", "adaptive"])
@pytest.mark.parametrize("fairing", ["membrane", "biharmonic"])
def test_every_fairing_and_triangulation_closes_every_hole_with_consistent_orientation(fairing, rings):
    s = sphere()
    z = s.triangles_center[:, 2]
    partial = cut(s, (z < 0.7) & (z > -0.7))
    capped = cap_holes(partial.vertices, partial.faces, fairing=fairing, rings=rings)
    result = trimesh.Trimesh(capped.vertices, capped.faces, process=False)
    assert result.is_watertight and result.is_winding_consistent
    np.testing.assert_array_equal(capped.vertices[: partial.n_vertices], partial.vertices)


def test_the_biharmonic_cap_continues_the_surface_where_the_membrane_is_flat():
    # a sphere that lost its top: the biharmonic cap is a dome near the lost sphere, the membrane a flatter disc
    s = sphere(4)
    complete, _ = eigenpairs(*laplacian(s.vertices, s.faces), k=20)
    partial = cut(s, s.triangles_center[:, 2] < 0.6)
    caps = {f: cap_holes(partial.vertices, partial.faces, fairing=f) for f in ("membrane", "biharmonic")}
    radius = {f: np.linalg.norm(c.vertices[c.cap_vertices], axis=1) for f, c in caps.items()}
    assert radius["biharmonic"].min() > 0.8 and radius["biharmonic"].max() < 1.02
    assert radius["membrane"].min() < radius["biharmonic"].min() - 0.1
    errors = {}
    for fairing, capped in caps.items():
        values, _ = eigenpairs(*laplacian(capped.vertices, capped.faces), k=20)
        errors[fairing] = np.abs(values[1:] / complete[1:] - 1).mean()
    assert errors["biharmonic"] < 0.7 * errors["membrane"]


def test_an_unknown_fairing_is_refused():
    partial = cut(sphere(2), sphere(2).triangles_center[:, 2] < 0.5)
    with pytest.raises(ValueError, match="fairing"):
        cap_holes(partial.vertices, partial.faces, fairing="plaster")


def test_a_failed_biharmonic_solve_falls_back_to_the_membrane(monkeypatch):
    import sparseshape.capping as capping

    partial = cut(sphere(), sphere().triangles_center[:, 2] < 0.6)
    membrane = cap_holes(partial.vertices, partial.faces, fairing="membrane")
    monkeypatch.setattr(capping, "spsolve", lambda matrix, rhs: np.full(rhs.shape, np.nan))  # a singular system
    fallback = cap_holes(partial.vertices, partial.faces, fairing="biharmonic")
    np.testing.assert_array_equal(fallback.vertices, membrane.vertices)


def test_adaptive_rings_halve_the_caps_and_keep_them_close_to_the_lost_surface():
    s = sphere(4)
    partial = cut(s, s.triangles_center[:, 2] < 0.6)
    uniform = cap_holes(partial.vertices, partial.faces, fairing="biharmonic")
    adaptive = cap_holes(partial.vertices, partial.faces, fairing="biharmonic", rings="adaptive")
    assert 0.4 < adaptive.cap_vertices.sum() / uniform.cap_vertices.sum() < 0.6
    radius = np.linalg.norm(adaptive.vertices[adaptive.cap_vertices], axis=1)
    assert radius.min() > 0.8 and radius.max() < 1.02
    # and the capped spectrum stays at least as close to the complete sphere's (measured 0.5 % vs 1.3 %)
    complete, _ = eigenpairs(*laplacian(s.vertices, s.faces), k=30)
    errors = {}
    for name, capped in (("uniform", uniform), ("adaptive", adaptive)):
        values, _ = eigenpairs(*laplacian(capped.vertices, capped.faces), k=30)
        errors[name] = np.abs(values[1:] / complete[1:] - 1).mean()
    assert errors["adaptive"] < errors["uniform"]
    with pytest.raises(ValueError, match="rings"):
        cap_holes(partial.vertices, partial.faces, rings="spiral")
