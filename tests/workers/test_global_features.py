"""The describe job's global descriptors (what complete queries are fused with): one eigen solve for a closed shape."""

import numpy as np
import pytest
import trimesh

import sparseshape.bof
from sparseshape import PRESETS, InvalidMeshError, describe
from sparseshape.bof import N_SHAPE_DNA
from sparseshape.mesh import clean_mesh
from workers.describe import MIN_FUSED_VERTICES, global_features_or_none

FAST = PRESETS["robust"]


def _solved(mesh, laplacian_kind):
    raise AssertionError("a second eigen solve")


def test_a_closed_shape_is_fused_from_its_description_s_own_solve(monkeypatch):
    sphere = trimesh.creation.icosphere(subdivisions=3)
    mesh = clean_mesh(sphere.vertices * [1.0, 1.2, 0.9], sphere.faces)
    description = describe(mesh, FAST)
    expected = sparseshape.bof.global_descriptors(mesh, FAST.laplacian)
    monkeypatch.setattr(sparseshape.bof, "global_descriptors", _solved)
    features = global_features_or_none(mesh, description, FAST)
    assert features is description.global_features
    np.testing.assert_array_equal(features.histogram, expected.histogram)


def test_a_capped_shape_gets_a_second_solve_of_itself_uncapped(monkeypatch):
    sphere = trimesh.creation.icosphere(subdivisions=3)
    keep = sphere.triangles_center[:, 2] < 0.6
    mesh = clean_mesh(sphere.vertices, sphere.faces[keep])
    description = describe(mesh, FAST)
    assert description.global_features is None  # its descriptors come from the capped mesh's spectrum
    expected = sparseshape.bof.global_descriptors(mesh, FAST.laplacian)
    features = global_features_or_none(mesh, description, FAST)
    np.testing.assert_array_equal(features.histogram, expected.histogram)
    monkeypatch.setattr(sparseshape.bof, "global_descriptors", _solved)
    with pytest.raises(AssertionError, match="second eigen solve"):
        global_features_or_none(mesh, description, FAST)


def test_a_shape_too_small_for_a_shape_dna_is_refused_with_the_reason():
    """Stored without global descriptors it would turn the fusion off for every complete query of the library."""
    assert MIN_FUSED_VERTICES == N_SHAPE_DNA + 2  # a Shape-DNA needs N_SHAPE_DNA non-zero eigenvalues
    sphere = trimesh.creation.uv_sphere(count=[4, 6])  # 26 vertices: 25 non-zero eigenvalues
    mesh = clean_mesh(sphere.vertices, sphere.faces)
    description = describe(mesh, FAST)
    assert mesh.n_vertices == 26 and description.global_features is None
    with pytest.raises(InvalidMeshError, match="26 vertices; the robust preset needs at least 32"):
        global_features_or_none(mesh, description, FAST)
    assert global_features_or_none(mesh, description, PRESETS["paper"]) is None  # a preset that does not fuse
