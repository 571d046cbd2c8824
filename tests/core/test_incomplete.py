"""The incomplete-shape generator: missing rate on target; parts leave one piece, holes and balls keep every piece."""

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components

from sparseshape.incomplete import make_incomplete, make_incomplete_series
from sparseshape.mesh import clean_mesh, triangle_areas, vertex_adjacency
from tests.core.shapes import make_creature


@pytest.fixture(scope="module")
def creature():
    return make_creature("quadruped", pose_seed=7, subdivisions=4)


def thin_tube(length=8.0, radius=0.05, around=12):
    """A closed tube with near-equilateral triangles: a hole anywhere on it cuts it in two."""
    spacing = 2 * np.pi * radius / around
    rings = int(length / spacing) + 1
    angles = 2 * np.pi * np.arange(around) / around
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
    vertices = [np.column_stack([ring, np.full(around, z)]) for z in np.linspace(0, length, rings)]
    vertices = np.vstack([*vertices, [[0, 0, -radius]], [[0, 0, length + radius]]])
    faces = []
    for r in range(rings - 1):
        for i in range(around):
            a, b = r * around + i, r * around + (i + 1) % around
            faces += [[a, b, a + around], [b, b + around, a + around]]
    bottom, top = rings * around, rings * around + 1
    last = (rings - 1) * around
    faces += [[bottom, (i + 1) % around, i] for i in range(around)]
    faces += [[top, last + i, last + (i + 1) % around] for i in range(around)]
    return clean_mesh(vertices, np.array(faces))


def _components(faces, n_vertices):
    return connected_components(vertex_adjacency(faces, n_vertices), directed=False)[0]


@pytest.mark.parametrize("strength, target", [(1, 0.10), (2, 0.20), (3, 0.30)])
def test_parts_leave_one_piece_with_a_boundary(creature, strength, target):
    cut = make_incomplete(creature, strength, seed=3, style="parts")
    assert abs(cut.missing_rate - target) <= 0.02
    assert cut.missing_rate == pytest.approx((creature.area - cut.area) / creature.area)  # eq. 10
    assert _components(cut.faces, len(cut.vertices)) == 1
    assert (cut.n_pieces, cut.outside_largest) == (1, 0.0)
    assert cut.query_mesh().boundary_vertices.any()
    assert len(cut.seeds) == strength and cut.strength == strength and cut.style == "parts"


@pytest.mark.parametrize("strength, target", [(1, 0.10), (2, 0.20), (3, 0.30)])
def test_holes_remove_the_target_area_around_the_given_number_of_centres(creature, strength, target):
    cut = make_incomplete(creature, strength, seed=3, style="holes", n_holes=4)
    assert abs(cut.missing_rate - target) <= 0.005  # exact to one face
    assert cut.missing_rate == pytest.approx((creature.area - cut.area) / creature.area)
    assert len(set(cut.seeds)) == 4
    assert cut.n_pieces == _components(cut.faces, len(cut.vertices))


def test_holes_that_split_the_mesh_keep_every_piece():
    tube = thin_tube()
    cut = make_incomplete(tube, 3, seed=0, style="holes", n_holes=4)
    assert cut.n_pieces >= 3
    assert _components(cut.faces, len(cut.vertices)) == cut.n_pieces
    # nothing but the holes is gone: the pieces together hold 70 % of the area
    assert cut.area == pytest.approx(0.7 * tube.area, abs=0.01 * tube.area)
    pieces_area = triangle_areas(cut.vertices, cut.faces).sum()
    largest = clean_mesh(cut.vertices, cut.faces).area  # today's cleaning keeps the largest piece only
    assert cut.outside_largest == pytest.approx(1 - largest / pieces_area)
    assert 0 < cut.outside_largest < 1


@pytest.mark.parametrize("strength, target", [(1, 0.10), (3, 0.30)])
def test_balls_carve_the_target_area_nearest_the_centres_in_space(creature, strength, target):
    cut = make_incomplete(creature, strength, seed=3, style="balls", n_holes=4)
    holes = make_incomplete(creature, strength, seed=3, style="holes", n_holes=4)
    assert abs(cut.missing_rate - target) <= 0.005
    assert cut.seeds == holes.seeds  # the same centres...
    assert not np.array_equal(cut.removed_faces, holes.removed_faces)  # ...other holes
    assert cut.n_pieces == _components(cut.faces, len(cut.vertices))
    # every removed face is nearer a centre in space (by its farthest vertex) than every kept one
    centres = creature.vertices[list(cut.seeds)]
    near = np.linalg.norm(creature.vertices[:, None, :] - centres[None], axis=2).min(axis=1)
    reach = near[creature.faces].max(axis=1)
    kept = np.setdiff1d(np.arange(creature.n_faces), cut.removed_faces)
    assert reach[cut.removed_faces].max() <= reach[kept].min()


def test_levels_are_nested_and_the_series_equals_single_cuts(creature):
    for style in ("parts", "holes", "balls"):
        series = make_incomplete_series(creature, seed=5, style=style)
        removed = [set(c.removed_faces.tolist()) for c in series]
        assert removed[0] < removed[1] < removed[2]
        for k, cut in enumerate(series, start=1):
            single = make_incomplete(creature, k, seed=5, style=style)
            np.testing.assert_array_equal(single.removed_faces, cut.removed_faces)
            assert single.seeds == cut.seeds


def test_kept_vertices_map_back_to_the_complete_mesh(creature):
    for style in ("parts", "holes", "balls"):
        cut = make_incomplete(creature, 2, seed=1, style=style)
        np.testing.assert_array_equal(cut.vertices, creature.vertices[cut.kept_vertices])
        kept_faces = np.setdiff1d(np.arange(creature.n_faces), cut.removed_faces)
        np.testing.assert_array_equal(cut.kept_vertices[cut.faces], creature.faces[kept_faces])


def test_deterministic_from_the_seed(creature):
    for style in ("parts", "holes", "balls"):
        a = make_incomplete(creature, 3, seed=11, style=style)
        b = make_incomplete(creature, 3, seed=11, style=style)
        np.testing.assert_array_equal(a.removed_faces, b.removed_faces)
        assert a.seeds == b.seeds and a.missing_rate == b.missing_rate


def test_other_seeds_cut_other_parts(creature):
    for style in ("parts", "holes", "balls"):
        assert len({make_incomplete(creature, 1, seed=s, style=style).seeds for s in range(6)}) > 1


def test_first_part_grows_from_an_extremity(creature):
    # a tip is a geodesic extremity: the farthest vertex from the body centre along the surface is one of them
    cut = make_incomplete(creature, 1, seed=0)
    centre = creature.vertices.mean(axis=0)
    radius = np.linalg.norm(creature.vertices - centre, axis=1)
    assert radius[cut.seeds[0]] > np.quantile(radius, 0.9)


def test_custom_targets(creature):
    cut = make_incomplete(creature, 2, seed=0, targets=(0.05, 0.4))
    assert abs(cut.missing_rate - 0.4) <= 0.02


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"strength": 0}, "strength must be"),
        ({"strength": 4}, "strength must be"),
        ({"strength": 1, "style": "slices"}, "style must be"),
        ({"strength": 1, "targets": (0.2, 0.1)}, "targets must increase"),
        ({"strength": 1, "targets": (0.95,)}, "targets must increase"),
        ({"strength": 1, "style": "holes", "n_holes": 0}, "n_holes must be"),
    ],
)
def test_bad_arguments_raise(creature, kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_incomplete(creature, **kwargs)
