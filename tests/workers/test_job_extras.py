"""The describe job beside `describe`: global descriptors from its own eigen solve, the version it cut."""

import numpy as np
import pytest
import trimesh

import sparseshape.bof
from sparseshape import PRESETS, InvalidMeshError, describe
from sparseshape.bof import MIN_SHAPE_DNA_VERTICES, N_SHAPE_DNA
from sparseshape.mesh import clean_mesh
from workers.describe import global_features_or_none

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
    assert MIN_SHAPE_DNA_VERTICES == N_SHAPE_DNA + 2  # a Shape-DNA needs N_SHAPE_DNA non-zero eigenvalues
    cylinder = trimesh.creation.cylinder(0.5, 1.0, sections=15)  # 32 vertices: at the floor, it has one
    at_floor = clean_mesh(cylinder.vertices, cylinder.faces)
    assert at_floor.n_vertices == MIN_SHAPE_DNA_VERTICES
    assert global_features_or_none(at_floor, describe(at_floor, FAST), FAST).shape_dna.shape == (N_SHAPE_DNA,)
    sphere = trimesh.creation.uv_sphere(count=[4, 6])  # 26 vertices: 25 non-zero eigenvalues
    mesh = clean_mesh(sphere.vertices, sphere.faces)
    description = describe(mesh, FAST)
    assert mesh.n_vertices == 26 and description.global_features is None
    with pytest.raises(InvalidMeshError, match="26 vertices; the robust preset needs at least 32"):
        global_features_or_none(mesh, description, FAST)
    assert global_features_or_none(mesh, description, PRESETS["paper"]) is None  # a preset that does not fuse


def test_the_version_s_d2_comes_from_the_version_describe_cut(monkeypatch):
    """The job takes the shape distribution of the version its dictionary learned from without cutting it again."""
    import sparseshape.pipeline
    from sparseshape.pipeline import version_descriptors
    from workers.describe import version_distribution

    sphere = trimesh.creation.icosphere(subdivisions=3)
    mesh = clean_mesh(sphere.vertices * [1.0, 1.2, 0.9], sphere.faces)
    description = describe(mesh, FAST)
    assert len(description.version_meshes) == 1
    np.testing.assert_array_equal(description.version_descriptors, version_descriptors(mesh, FAST))
    cut_again = version_distribution(mesh, FAST)
    assert cut_again.shape == (32,)

    def no_second_cut(*args, **kwargs):
        raise AssertionError("the version was cut again")

    monkeypatch.setattr(sparseshape.pipeline, "partial_versions", no_second_cut)
    np.testing.assert_array_equal(version_distribution(mesh, FAST, description), cut_again)


def test_the_version_s_bag_of_features_is_that_of_its_capped_surface():
    """The job stores the histogram `describe` took of its version's capped surface: the version described again
    as a query gives the same; a shape without a version stores an empty one, a preset that does not fuse none."""
    from dataclasses import replace

    from sparseshape import describe_query
    from workers.describe import version_bof

    sphere = trimesh.creation.icosphere(subdivisions=3)
    mesh = clean_mesh(sphere.vertices * [1.0, 1.2, 0.9], sphere.faces)
    description = describe(mesh, FAST)
    stored = version_bof(description, FAST)
    again = describe_query(description.version_meshes[0], FAST).capped_features
    assert stored is not None and stored.shape == (64,)
    np.testing.assert_array_equal(stored, again.histogram)
    assert version_bof(replace(description, version_features=None), FAST).size == 0
    assert version_bof(description, PRESETS["paper"]) is None
