"""farthest_point_subset and describe_query's descriptor budget: deterministic, even, bounded, a no-op when large."""

import numpy as np
import pytest
import trimesh

from sparseshape import Params, describe_query
from sparseshape.mesh import clean_mesh
from sparseshape.sampling import farthest_point_subset


def grid(n=40):
    """A flat n x n grid of points in the unit square (z = 0)."""
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    return np.column_stack([u.ravel(), v.ravel(), np.zeros(n * n)])


def covering_radius(points, subset):
    distribution = ((points[:, None, :] - points[subset][None, :, :]) ** 2).sum(-1)
    return float(np.sqrt(distribution.min(axis=1).max()))


def test_same_seed_same_indices_other_seed_other_start():
    rng = np.random.default_rng(3)
    V = rng.standard_normal((500, 3))
    a = farthest_point_subset(V, None, 50, seed=0)
    assert np.array_equal(a, farthest_point_subset(V, None, 50, seed=0))
    assert not np.array_equal(a, farthest_point_subset(V, None, 50, seed=1))


def test_budget_respected_subset_of_candidates_ascending_unique():
    V = np.random.default_rng(0).random((300, 3))
    candidates = np.arange(0, 300, 3)[::-1]  # order must not matter
    picked = farthest_point_subset(V, candidates, 20)
    assert picked.shape == (20,) and picked.dtype == np.int64
    assert np.all(np.diff(picked) > 0)
    assert set(picked.tolist()) <= set(candidates.tolist())
    assert np.array_equal(picked, farthest_point_subset(V, np.sort(candidates), 20))


@pytest.mark.parametrize("budget", [100, 101, 10_000])
def test_no_op_when_budget_covers_every_candidate(budget):
    V = np.random.default_rng(1).random((200, 3))
    candidates = np.arange(50, 150)
    np.testing.assert_array_equal(farthest_point_subset(V, candidates, budget), candidates)
    np.testing.assert_array_equal(farthest_point_subset(V, None, 10_000), np.arange(200))


def test_spread_is_far_better_than_a_prefix_and_close_to_a_regular_grid():
    points = grid(40)  # spacing 1/39
    picked = farthest_point_subset(points, None, 64, seed=0)
    fps = covering_radius(points, picked)
    prefix = covering_radius(points, np.arange(64))  # the first rows only
    # an 8 x 8 grid of samples covers the square with radius ~ sqrt(2) / 14 ~ 0.10; FPS is within 2x of optimal
    assert fps < 0.2 < prefix
    # no two picks are much closer than the covering radius (evenness)
    d = np.sqrt(((points[picked][:, None] - points[picked][None]) ** 2).sum(-1))
    assert d[~np.eye(64, dtype=bool)].min() >= fps * 0.99


@pytest.mark.parametrize(
    "vertices, candidates, budget, message",
    [
        (np.zeros((5, 2)), None, 2, "shape"),
        (np.full((5, 3), np.nan), None, 2, "NaN"),
        (np.zeros((5, 3)), np.array([0, 5]), 2, "range"),
        (np.zeros((5, 3)), None, 0, "budget"),
        (np.zeros((5, 3)), None, 2.5, "budget"),
    ],
)
def test_invalid_input_raises_value_error_naming_the_problem(vertices, candidates, budget, message):
    with pytest.raises(ValueError, match=message):
        farthest_point_subset(vertices, candidates, budget)


def test_describe_query_budget_keeps_an_even_subset_and_leaves_params_alone():
    sphere = trimesh.creation.icosphere(subdivisions=3)  # 642 vertices, closed
    mesh = clean_mesh(sphere.vertices, sphere.faces)
    params = Params()
    full = describe_query(mesh, params)
    small = describe_query(mesh, params, max_descriptors=100)
    assert small.n_descriptors == 100 and full.n_descriptors == mesh.n_vertices
    assert set(small.kept_vertices.tolist()) <= set(full.kept_vertices.tolist())
    rows = np.searchsorted(full.kept_vertices, small.kept_vertices)
    np.testing.assert_array_equal(small.descriptors, full.descriptors[rows])
    assert small.params_version == full.params_version == params.version
    same = describe_query(mesh, params, max_descriptors=10_000)
    np.testing.assert_array_equal(same.descriptors, full.descriptors)


def test_params_max_descriptors_bounds_stored_shapes_and_queries_alike():
    from dataclasses import replace

    from sparseshape import describe

    sphere = trimesh.creation.icosphere(subdivisions=3)
    mesh = clean_mesh(sphere.vertices, sphere.faces)
    params = Params(max_iter=3)
    bounded = replace(params, max_descriptors=120)
    assert bounded.version != params.version  # it changes results (at None it is unversioned: the pinned presets)
    query = describe_query(mesh, bounded)
    by_argument = describe_query(mesh, params, max_descriptors=120)
    np.testing.assert_array_equal(query.kept_vertices, by_argument.kept_vertices)
    np.testing.assert_array_equal(query.descriptors, by_argument.descriptors)
    stored = describe(mesh, bounded)
    assert stored.n_descriptors == 120 and stored.dictionary is not None
    np.testing.assert_array_equal(stored.kept_vertices, query.kept_vertices)
    assert describe_query(mesh, bounded, max_descriptors=50).n_descriptors == 50  # the smaller bound applies
    with pytest.raises(ValueError, match="max_descriptors"):
        Params(max_descriptors=5)  # fewer than n_atoms
