"""Params.augment: the partial versions of a stored shape its dictionary also learns from."""

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from sparseshape import Params, describe, describe_query
from sparseshape.incomplete import parse_kinds
from sparseshape.mesh import clean_mesh
from sparseshape.pipeline import VERSION_VERTEX_BUDGET, partial_versions, training_descriptors, version_descriptors
from tests.core.shapes import make_creature
from tests.core.test_incomplete import thin_tube

FAST = Params(max_iter=20, cap_holes=True)


@pytest.fixture(scope="module")
def shape():
    return make_creature("quadruped", pose_seed=3, subdivisions=3)


def test_a_version_is_the_shape_with_a_fifth_cut_from_its_tips(shape):
    (version,) = partial_versions(shape, replace(FAST, augment="cuts:2"))
    missing = 1.0 - version.area / shape.area
    assert 0.17 < missing < 0.23  # strength 2: two tips cut, 20 % of the area gone
    assert version.boundary_vertices.any() and version.n_vertices < shape.n_vertices
    assert partial_versions(shape, FAST) == []  # no augment, no versions


def test_versions_depend_on_the_shape_only(shape):
    params = replace(FAST, augment="cuts:2,holes:1")
    first = partial_versions(shape, params)
    again = partial_versions(shape, params)
    assert len(first) == 2
    for a, b in zip(first, again, strict=True):  # the same shape: the same cuts, whatever ran in between
        assert a.vertices.tobytes() == b.vertices.tobytes() and a.faces.tobytes() == b.faces.tobytes()
    assert first[0].n_faces != first[1].n_faces  # a cut and holes: two different versions


def test_a_large_shape_is_cut_from_its_decimation(shape):
    sphere = trimesh.creation.icosphere(subdivisions=5)  # 10,242 vertices
    big = clean_mesh(sphere.vertices * [1.0, 0.5, 2.0], sphere.faces)
    (version,) = partial_versions(big, replace(FAST, augment="holes:2"))
    assert version.n_vertices <= VERSION_VERTEX_BUDGET


def test_describe_learns_from_the_versions_and_keeps_its_own_descriptors(shape):
    plain = describe(shape, FAST)
    augmented = describe(shape, replace(FAST, augment="cuts:2"))
    np.testing.assert_array_equal(augmented.descriptors, plain.descriptors)  # what is stored for the shape
    assert not np.allclose(augmented.dictionary, plain.dictionary)  # what it learned from changed
    assert "versions" in augmented.timings and "versions" not in plain.timings
    extra = version_descriptors(shape, replace(FAST, augment="cuts:2"))
    (version,) = partial_versions(shape, replace(FAST, augment="cuts:2"))
    np.testing.assert_array_equal(extra, describe_query(version, FAST).descriptors)  # described as a query is


def test_a_shape_too_small_to_cut_has_no_versions_and_still_describes():
    tiny = trimesh.creation.icosahedron()
    mesh = clean_mesh(tiny.vertices, tiny.faces)
    params = Params(max_iter=5, n_eigenpairs=8, n_atoms=4, augment="holes:3")
    assert version_descriptors(mesh, params).shape == (0, params.descriptor_size)


def test_the_spec_is_checked_with_the_bad_item_named():
    assert parse_kinds("cuts:2, holes:1") == (("cuts", 2), ("holes", 1))
    for bad in ("holes:4", "cuts", "tips:1", "cuts:2,", ""):
        with pytest.raises(ValueError, match="KIND:STRENGTH"):
            Params(augment=bad)
    assert Params(augment=None).version == Params().version  # the behaviour from before the field
    assert Params(augment="cuts:2").version not in (Params().version, Params(augment="cuts:1").version)


def _grid(n=20):
    """An open, flat square: every cut starts at an existing boundary."""
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    vertices = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(n * n)])
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    return vertices, np.vstack([np.column_stack([a, b, d]), np.column_stack([a, d, c])])


@pytest.mark.parametrize("build", [
    lambda: _grid(),  # open
    lambda: (thin_tube(length=3.0).vertices, thin_tube(length=3.0).faces),  # a hole anywhere splits it
    lambda: (trimesh.creation.box().vertices, trimesh.creation.box().faces),  # 12 faces: too small to cut
    lambda: (trimesh.creation.cylinder(radius=1.0, height=0.01, sections=64).vertices,
             trimesh.creation.cylinder(radius=1.0, height=0.01, sections=64).faces),  # slivers, a disc
], ids=["open-plate", "thin-tube", "box", "flat-cylinder"])
def test_odd_shapes_either_get_versions_or_describe_without_them(build):
    vertices, faces = build()
    mesh = clean_mesh(vertices, faces)
    params = replace(FAST, n_eigenpairs=min(30, mesh.n_vertices - 2), n_atoms=4, augment="cuts:3,holes:3")
    extra = version_descriptors(mesh, params)  # never raises: a version that cannot be made is left out
    assert extra.shape[1] == params.descriptor_size and np.isfinite(extra).all()


def test_a_kind_named_twice_is_cut_twice_differently(shape):
    once = partial_versions(shape, replace(FAST, augment="cuts:2"))
    twice = partial_versions(shape, replace(FAST, augment="cuts:2,cuts:2"))
    assert twice[0].vertices.tobytes() == once[0].vertices.tobytes()  # the first item keeps its cut
    assert twice[1].n_faces != twice[0].n_faces or not np.array_equal(twice[1].vertices, twice[0].vertices)


def test_another_draw_cuts_other_versions_as_deterministically(shape):
    params = replace(FAST, augment="cuts:2")
    (first,) = partial_versions(shape, params)
    assert partial_versions(shape, params, draw=0)[0].vertices.tobytes() == first.vertices.tobytes()  # the service's
    (other,) = partial_versions(shape, params, draw=1)
    (again,) = partial_versions(shape, params, draw=1)
    assert other.vertices.tobytes() == again.vertices.tobytes()
    assert other.n_vertices != first.n_vertices or not np.array_equal(other.vertices, first.vertices)
    with pytest.raises(ValueError, match="draw"):
        partial_versions(shape, params, draw=-1)


@pytest.mark.parametrize("n_own", [50, 300, 4000])  # what a coarse, a medium and a dense mesh give
@pytest.mark.parametrize("share", [0.11, 0.4, 0.5])
def test_the_versions_weigh_their_share_whatever_the_resolution(n_own, share):
    rng = np.random.default_rng(n_own)
    own, versions = rng.random((n_own, 10)), rng.random((120, 10))
    training = training_descriptors(own, versions, replace(FAST, augment="cuts:2", augment_share=share))
    np.testing.assert_array_equal(training[:n_own], own)  # the shape's own, every one, first
    extra = training[n_own:]
    assert abs(len(extra) / len(training) - share) < 0.01 + 1 / len(training)
    rows = {r.tobytes() for r in versions}
    assert all(r.tobytes() in rows for r in extra)  # only version rows, repeated or thinned
    kept = {r.tobytes() for r in extra}
    assert len(kept) == min(len(extra), len(versions))  # evenly: no row repeated while another is left out
    again = training_descriptors(own, versions, replace(FAST, augment="cuts:2", augment_share=share))
    np.testing.assert_array_equal(again, training)  # no randomness


def test_without_a_share_or_versions_the_rows_are_stacked_as_they_come():
    own, versions = np.ones((30, 10)), np.zeros((7, 10))
    np.testing.assert_array_equal(training_descriptors(own, versions, FAST), np.vstack([own, versions]))
    none = np.zeros((0, 10))
    np.testing.assert_array_equal(training_descriptors(own, none, replace(FAST, augment_share=0.4)), own)


def test_the_share_is_checked_and_versioned():
    for bad in (0.0, 1.0, -0.2, 1.5):
        with pytest.raises(ValueError, match="augment_share"):
            Params(augment="cuts:2", augment_share=bad)
    plain = Params(augment="cuts:2")
    assert replace(plain, augment_share=None).version == plain.version  # the behaviour from before the field
    assert replace(plain, augment_share=0.4).version != plain.version


def test_describe_learns_from_the_shared_training_set(shape):
    params = replace(FAST, augment="cuts:2", augment_share=0.4)
    with_share = describe(shape, params)
    without = describe(shape, replace(params, augment_share=None))
    np.testing.assert_array_equal(with_share.descriptors, without.descriptors)
    assert not np.allclose(with_share.dictionary, without.dictionary)
