"""The shape distribution (`sparseshape.distribution`): what it measures, what it ignores, how it fails."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from sparseshape.distribution import (
    ANGLE_BINS,
    DISTANCE_BINS,
    N_BINS,
    RANGE,
    angle_distance_histogram,
    distribution_distances,
    distribution_or_none,
    partial_distribution_distances,
)
from sparseshape.ranking import PRESET_RANKINGS, Ranking


def _sphere(subdivisions: int = 4) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=subdivisions)


def _histogram(mesh: trimesh.Trimesh) -> np.ndarray:
    return angle_distance_histogram(mesh.vertices, mesh.faces)


def _grid(histogram: np.ndarray) -> np.ndarray:
    """(DISTANCE_BINS, ANGLE_BINS): rows by distance over the mean, columns by |cos| between the normals."""
    return histogram.astype(np.float64).reshape(DISTANCE_BINS, ANGLE_BINS)


def test_a_sphere_gives_the_known_joint_distribution_of_chords_and_normals():
    """Two uniform points on a sphere of radius R are d apart with density d / (2 R^2) on [0, 2R], mean 4R/3: over
    the mean (x = 3d / 4R), a density rising linearly to 1.5 and nothing beyond. Their normals meet at the angle
    the chord subtends: cos = 1 - d^2 / 2R^2 = 1 - 8x^2 / 9, so each distance bin's pairs lie in the |cos| bins
    that its range of x maps to, and nowhere else (bar the faceting of the mesh at a bin's edge)."""
    histogram = _histogram(_sphere())
    assert histogram.dtype == np.uint8 and histogram.max() == 255
    grid = _grid(histogram)
    width = RANGE / DISTANCE_BINS
    last = int(1.5 / width)  # distance bins at or beyond 1.5 are empty
    assert grid[last:].sum() == 0
    marginal = grid.sum(axis=1)[:last]
    centres = (np.arange(last) + 0.5) * width
    np.testing.assert_allclose(marginal / marginal.sum(), centres / centres.sum(), rtol=0.1)
    stray = 0.0
    for row in range(last):
        x = np.linspace(row * width, (row + 1) * width, 1001)
        turn = np.abs(1 - 8 * x**2 / 9)
        allowed = np.unique(np.minimum((turn * ANGLE_BINS).astype(int), ANGLE_BINS - 1))
        stray += np.delete(grid[row], allowed).sum()
    assert stray < 0.03 * grid.sum()


def test_a_flat_plate_has_every_pair_of_normals_parallel_and_how_faces_are_wound_does_not_matter():
    plate = trimesh.creation.box(extents=[2.0, 2.0, 1e-9]).subdivide().subdivide()
    plate = trimesh.Trimesh(plate.vertices, plate.faces[np.abs(plate.face_normals[:, 2]) > 0.5])  # its two faces
    grid = _grid(_histogram(plate))
    assert grid[:, : ANGLE_BINS - 1].sum() == 0 and grid[:, -1].sum() > 0  # |cos| = 1: the last angle bin only
    sphere = _sphere()
    faces = sphere.faces.copy()
    faces[::2] = faces[::2, ::-1]  # every other face's normal turned inward: a mesh wound inconsistently
    wound = trimesh.Trimesh(sphere.vertices, faces, process=False)
    base = _histogram(sphere)[None, :]
    assert float(distribution_distances(_histogram(wound), base)[0]) < 0.05  # another draw of its points only


def test_pose_in_space_scale_and_resolution_do_not_matter_but_shape_does():
    sphere = _sphere()
    moved = sphere.copy()
    moved.vertices = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).apply(moved.vertices) * 250.0 + [5.0, -3.0, 7.0]
    finer = _sphere(subdivisions=5)
    box = trimesh.creation.box(extents=[1.0, 1.0, 4.0]).subdivide().subdivide()
    base = _histogram(sphere)[None, :]

    def far(mesh: trimesh.Trimesh) -> float:
        return float(distribution_distances(_histogram(mesh), base)[0])

    assert far(moved) < 0.02  # only rounding at the bins' edges
    assert far(finer) < 0.1  # another draw of points on a finer mesh of the same sphere
    assert far(box) > 5 * far(finer)
    np.testing.assert_array_equal(_histogram(sphere), _histogram(sphere))  # seeded: the same mesh, the same histogram


def test_a_mesh_with_no_area_has_none_and_a_missing_row_gives_nan():
    flat = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=np.float64)
    with pytest.raises(ValueError, match="no area"):
        angle_distance_histogram(flat, np.array([[0, 1, 2]]))
    assert distribution_or_none(flat, np.array([[0, 1, 2]])) is None
    huge = _sphere(2)
    with pytest.raises(ValueError, match="too large"):  # its areas overflow float64: refused, not a NaN histogram
        angle_distance_histogram(huge.vertices * 1e160, huge.faces)
    with pytest.raises(ValueError, match="triangle mesh"):
        angle_distance_histogram(flat, np.zeros((0, 3), dtype=np.int64))
    query = _histogram(_sphere(2))
    rows = np.stack([query, np.zeros(N_BINS, np.uint8)])
    distances = distribution_distances(query, rows)
    assert distances[0] == 0 and np.isnan(distances[1])
    with pytest.raises(ValueError, match="differ"):
        distribution_distances(query, np.zeros((2, N_BINS + 1)))


def test_a_partial_query_is_as_far_as_the_nearer_of_a_candidates_own_and_version_histogram():
    query = _histogram(_sphere(2))
    box = _histogram(trimesh.creation.box(extents=[1.0, 1.0, 4.0]).subdivide())
    own = np.stack([box, box])
    versions = np.stack([query, np.zeros(N_BINS, np.uint8)])  # candidate 1 has no version: its own counts
    distances = partial_distribution_distances(query, own, versions)
    assert distances[0] == 0 and distances[1] == pytest.approx(distribution_distances(query, own)[1])
    robust = PRESET_RANKINGS["robust"]
    assert robust.partial_distribution_fusion == pytest.approx(0.25)
    assert robust.partial_covariance_fusion == pytest.approx(0.25)
    assert Ranking(partial_distribution_fusion=0.5).fuses(has_boundary=True)
    with pytest.raises(ValueError, match="partial_distribution_fusion"):
        Ranking(partial_covariance_fusion=0.75, partial_distribution_fusion=0.5)
    with pytest.raises(ValueError, match="scope"):
        Ranking(partial_distribution_fusion=0.25, scope="all")
    assert Ranking(partial_bof_fusion=0.1).fuses(has_boundary=True)
    assert not Ranking(partial_dna_fusion=0.1).fuses(has_boundary=False)
    with pytest.raises(ValueError, match="sum to at most 1"):
        Ranking(partial_covariance_fusion=0.25, partial_distribution_fusion=0.25, partial_bof_fusion=0.25,
                partial_dna_fusion=0.3)
