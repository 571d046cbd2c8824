"""The D2 shape distribution (`sparseshape.distribution`): what it measures, what it ignores, how it fails."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from sparseshape.distribution import N_BINS, RANGE, d2_distances, d2_histogram, d2_or_none, partial_d2_distances
from sparseshape.ranking import PRESET_RANKINGS, Ranking


def _sphere(subdivisions: int = 4) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=subdivisions)


def _d2(mesh: trimesh.Trimesh) -> np.ndarray:
    return d2_histogram(mesh.vertices, mesh.faces)


def test_a_sphere_gives_the_known_distribution_of_chord_lengths():
    """Two uniform points on a sphere of radius R are d apart with density d / (2 R^2) on [0, 2R], mean 4R/3: over
    the mean, a density rising linearly to 1.5 and nothing beyond."""
    histogram = _d2(_sphere()).astype(np.float64)
    assert histogram.dtype == np.float64 and histogram.max() == 255
    width = RANGE / N_BINS
    last = int(1.5 / width)  # the bin that holds 1.5
    assert histogram[last + 1:].sum() == 0
    centres = (np.arange(last) + 0.5) * width
    expected = centres / centres[-1] * histogram[last - 1]
    np.testing.assert_allclose(histogram[2:last], expected[2:], rtol=0.1)


def test_pose_in_space_scale_and_resolution_do_not_matter_but_shape_does():
    sphere = _sphere()
    moved = sphere.copy()
    moved.vertices = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).apply(moved.vertices) * 250.0 + [5.0, -3.0, 7.0]
    finer = _sphere(subdivisions=5)
    box = trimesh.creation.box(extents=[1.0, 1.0, 4.0]).subdivide().subdivide()
    base = _d2(sphere)[None, :]

    def far(mesh: trimesh.Trimesh) -> float:
        return float(d2_distances(_d2(mesh), base)[0])

    assert far(moved) < 0.02  # only rounding at the bins' edges
    assert far(finer) < 0.1  # another draw of points on a finer mesh of the same sphere
    assert far(box) > 5 * far(finer)
    np.testing.assert_array_equal(_d2(sphere), _d2(sphere))  # seeded: the same mesh, the same histogram


def test_a_mesh_with_no_area_has_none_and_a_missing_row_gives_nan():
    flat = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=np.float64)
    with pytest.raises(ValueError, match="no area"):
        d2_histogram(flat, np.array([[0, 1, 2]]))
    assert d2_or_none(flat, np.array([[0, 1, 2]])) is None
    huge = _sphere(2)
    with pytest.raises(ValueError, match="too large"):  # its areas overflow float64: refused, not a NaN histogram
        d2_histogram(huge.vertices * 1e160, huge.faces)
    with pytest.raises(ValueError, match="triangle mesh"):
        d2_histogram(flat, np.zeros((0, 3), dtype=np.int64))
    query = _d2(_sphere(2))
    rows = np.stack([query, np.zeros(N_BINS, np.uint8)])
    distances = d2_distances(query, rows)
    assert distances[0] == 0 and np.isnan(distances[1])
    with pytest.raises(ValueError, match="differ"):
        d2_distances(query, np.zeros((2, N_BINS + 1)))


def test_a_partial_query_is_as_far_as_the_nearer_of_a_candidates_own_and_version_histogram():
    query = _d2(_sphere(2))
    box = _d2(trimesh.creation.box(extents=[1.0, 1.0, 4.0]).subdivide())
    own = np.stack([box, box])
    versions = np.stack([query, np.zeros(N_BINS, np.uint8)])  # candidate 1 has no version: its own counts
    distances = partial_d2_distances(query, own, versions)
    assert distances[0] == 0 and distances[1] == pytest.approx(d2_distances(query, own)[1])
    robust = PRESET_RANKINGS["robust"]
    assert robust.partial_d2_fusion == pytest.approx(0.25) and robust.partial_covariance_fusion == pytest.approx(0.25)
    assert Ranking(partial_d2_fusion=0.5).fuses(has_boundary=True)
    with pytest.raises(ValueError, match="partial_d2_fusion"):
        Ranking(partial_covariance_fusion=0.75, partial_d2_fusion=0.5)
    with pytest.raises(ValueError, match="scope"):
        Ranking(partial_d2_fusion=0.25, scope="all")
    assert Ranking(partial_bof_fusion=0.1).fuses(has_boundary=True)
    assert not Ranking(partial_dna_fusion=0.1).fuses(has_boundary=False)
    with pytest.raises(ValueError, match="sum to at most 1"):
        Ranking(partial_covariance_fusion=0.25, partial_d2_fusion=0.25, partial_bof_fusion=0.25, partial_dna_fusion=0.3)
