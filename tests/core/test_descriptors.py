"""HKS, I-HKS and scale-invariant HKS: definition, adaptive times, unit norm, invariance to rigid motion and scale."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

import sparseshape.descriptors as descriptors_module
from sparseshape.descriptors import LN10, hks, ihks, ihks_times, sihks, sihks_times, wks
from sparseshape.errors import SpectrumError
from sparseshape.spectrum import eigenpairs, laplacian


def spectrum_of(vertices, faces, k=100):
    return eigenpairs(*laplacian(vertices, faces), k=k)


@pytest.fixture(scope="module")
def bumpy():
    """A sphere with low-frequency bumps: no symmetric degeneracies, so descriptors vary over the surface."""
    s = trimesh.creation.icosphere(subdivisions=3)
    v = s.vertices
    radius = 1 + 0.2 * v[:, 0] * v[:, 1] + 0.15 * np.sin(3 * v[:, 2]) + 0.1 * v[:, 0]
    return v * radius[:, None], np.asarray(s.faces)


def test_hks_matches_its_definition():
    rng = np.random.default_rng(0)
    values = np.sort(rng.uniform(0, 10, 6))
    vectors = rng.standard_normal((4, 6))
    times = np.array([0.1, 1.0])
    expected = np.array([[sum(np.exp(-values[k] * t) * vectors[x, k] ** 2 for k in range(6)) for t in times]
                         for x in range(4)])
    np.testing.assert_allclose(hks(values, vectors, times), expected)
    with pytest.raises(ValueError, match="positive"):
        hks(values, vectors, np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="shape"):
        hks(values, vectors[:, :3], times)


def test_ihks_times_follow_eq5_with_the_documented_order():
    values = np.array([0.0, 2.0, 5.0, 40.0])
    times = ihks_times(values, n_times=10)
    t_min, t_max = 4 * LN10 / 40.0, 4 * LN10 / 2.0
    assert times[0] == pytest.approx(t_min)
    assert times[-1] == pytest.approx(t_min + (t_max - t_min) / 10)
    np.testing.assert_allclose(np.diff(np.log10(times)), np.log10(times[1] / times[0]))


def test_ihks_times_need_a_positive_spectrum():
    with pytest.raises(SpectrumError, match="non-zero"):
        ihks_times(np.array([0.0, 0.0, 1.0]))


def test_ihks_is_unit_norm_and_positive(bumpy):
    values, vectors = spectrum_of(*bumpy)
    descriptors = ihks(values, vectors)
    assert descriptors.shape == (len(bumpy[0]), 10)
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, rtol=1e-12)
    assert np.all(descriptors > 0)
    # the descriptor varies over the bumpy surface: not one repeated vector
    assert np.ptp(descriptors[:, -1]) > 1e-3


def test_ihks_is_invariant_to_rotation_translation_and_scale(bumpy):
    vertices, faces = bumpy
    reference = ihks(*spectrum_of(vertices, faces))
    rotation = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()
    moved = 7.5 * vertices @ rotation.T + np.array([3.0, -2.0, 100.0])
    transformed = ihks(*spectrum_of(moved, faces))
    assert np.abs(transformed - reference).max() < 1e-6


def test_sihks_is_unit_norm_and_varies_over_the_surface(bumpy):
    values, vectors = spectrum_of(*bumpy)
    descriptors = sihks(values, vectors, n_times=10)
    assert descriptors.shape == (len(bumpy[0]), 10)
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, rtol=1e-12)
    assert np.ptp(descriptors[:, 1]) > 1e-3
    times = sihks_times(values)
    assert times[0] < ihks_times(values)[0] / 32 and times[-1] > 100 * 4 * LN10 / values[1]


def test_sihks_ignores_a_shift_of_its_time_grid_where_ihks_does_not(bumpy, monkeypatch):
    """The point of the signature: the same diffusion read at times scaled by 2^(1/4) .. 2^2 (what a partial shape's
    own spectrum does to the anchor) moves the rows several times less, relative to how they differ over the
    surface, than the same scaling of the times moves I-HKS."""
    values, vectors = spectrum_of(*bumpy)

    def drift(before, after):
        spread = np.linalg.norm(before - before.mean(axis=0), axis=1).mean()
        return np.linalg.norm(after - before, axis=1).mean() / spread

    reference, reference_ihks = sihks(values, vectors), ihks(values, vectors)
    for octaves in (0.25, 1.0, 2.0):
        monkeypatch.setattr(descriptors_module, "SIHKS_OCTAVES_BELOW", 6 - octaves)
        shifted = sihks(values, vectors)
        assert np.einsum("ij,ij->i", reference, shifted).min() > 0.99
        shifted_ihks = hks(values, vectors, ihks_times(values) * 2**octaves)
        shifted_ihks /= np.linalg.norm(shifted_ihks, axis=1, keepdims=True)
        assert drift(reference, shifted) < drift(reference_ihks, shifted_ihks) / 3


def test_sihks_needs_enough_frequencies(bumpy):
    values, vectors = spectrum_of(*bumpy)
    with pytest.raises(ValueError, match="n_times"):
        sihks(values, vectors, n_times=500)


def test_wks_matches_its_definition_and_ignores_scale(bumpy):
    vertices, faces = bumpy
    values, vectors = spectrum_of(vertices, faces)
    descriptors = wks(values, vectors, n_energies=10)
    assert descriptors.shape == (len(vertices), 10)
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, rtol=1e-12)
    assert np.all(descriptors > 0) and np.ptp(descriptors[:, 5]) > 1e-3
    # one vertex by hand: energies from log lambda_1 + 2 sigma to log lambda_max - 2 sigma, sigma = 7 % of the range
    logs = np.log(values[1:])
    sigma = 0.07 * (logs[-1] - logs[0])
    row = []
    for energy in np.linspace(logs[0] + 2 * sigma, logs[-1] - 2 * sigma, 10):
        weights = np.exp(-((energy - logs) ** 2) / (2 * sigma**2))
        row.append((vectors[17, 1:] ** 2 * weights).sum() / weights.sum())
    np.testing.assert_allclose(descriptors[17], np.array(row) / np.linalg.norm(row), rtol=1e-10)
    # the energies come from the shape's own spectrum: a scaled copy has the same signature
    scaled = wks(*spectrum_of(3.0 * vertices, faces))
    assert np.abs(scaled - descriptors).max() < 1e-6
    with pytest.raises(SpectrumError, match="non-zero"):
        wks(np.array([0.0, 1.0]), np.ones((4, 2)))


def test_sihks_and_ihks_side_by_side_weigh_the_same(bumpy):
    from sparseshape.pipeline import Params, local_descriptors

    values, vectors = spectrum_of(*bumpy)
    params = Params(signature="sihks+ihks", time_window=0.4)
    both = local_descriptors(values, vectors, params)
    assert both.shape == (len(bumpy[0]), 20)
    np.testing.assert_allclose(np.linalg.norm(both, axis=1), 1.0, rtol=1e-12)
    # each half is its signature scaled by 1/sqrt(2): neither dominates the distance
    np.testing.assert_allclose(both[:, :10] * np.sqrt(2), sihks(values, vectors, 10), atol=1e-12)
    np.testing.assert_allclose(both[:, 10:] * np.sqrt(2), ihks(values, vectors, 10, 0.4), atol=1e-12)


def test_the_projected_pair_keeps_the_pair_at_ten_values(bumpy):
    import hashlib
    from importlib import resources

    from sparseshape.descriptors import PAIR_BASIS_FILE, pair_basis
    from sparseshape.pipeline import Params, local_descriptors

    basis = pair_basis()
    assert basis.shape == (20, 10)
    np.testing.assert_allclose(basis.T @ basis, np.eye(10), atol=1e-12)  # orthonormal columns
    # results depend on the file but the params version does not: a new basis needs a new signature name
    shipped = resources.files("sparseshape").joinpath("data", PAIR_BASIS_FILE).read_bytes()
    assert hashlib.sha256(shipped).hexdigest().startswith("06952269ae9edf36")

    values, vectors = spectrum_of(*bumpy)
    pair = local_descriptors(values, vectors, Params(signature="sihks+ihks", time_window=0.4))
    projected = local_descriptors(values, vectors, Params(signature="sihks+ihks/10", time_window=0.4))
    assert projected.shape == (len(bumpy[0]), 10)
    np.testing.assert_allclose(np.linalg.norm(projected, axis=1), 1.0, rtol=1e-12)
    # on a shape the basis never saw, the projection keeps the pair's geometry: inner products barely move
    np.testing.assert_allclose(projected @ projected.T, pair @ pair.T, atol=1e-4)
    assert not np.allclose(projected, pair[:, :10])
    with pytest.raises(ValueError, match="n_times = 10"):
        Params(signature="sihks+ihks/10", n_times=8)
