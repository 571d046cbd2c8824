"""Laplace-Beltrami spectrum: known sphere eigenvalues, orthonormality, matrix properties, failure paths."""

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from sparseshape import SpectrumError
from sparseshape.spectrum import eigenpairs, laplacian


@pytest.fixture(scope="module")
def unit_sphere():
    s = trimesh.creation.icosphere(subdivisions=4)
    return np.asarray(s.vertices), np.asarray(s.faces)


@pytest.mark.parametrize("kind", ["robust", "cotangent"])
def test_unit_sphere_eigenvalues_are_l_times_l_plus_one(unit_sphere, kind):
    L, M = laplacian(*unit_sphere, kind=kind)
    values, vectors = eigenpairs(L, M, k=9)
    assert values[0] == pytest.approx(0.0, abs=1e-8)
    np.testing.assert_allclose(values[1:4], 2.0, rtol=0.01)
    np.testing.assert_allclose(values[4:9], 6.0, rtol=0.01)
    assert np.all(np.diff(values) >= 0)
    np.testing.assert_allclose(vectors.T @ (M @ vectors), np.eye(9), atol=1e-8)


def test_eigenvectors_match_their_eigenvalues(unit_sphere):
    L, M = laplacian(*unit_sphere)
    values, vectors = eigenpairs(L, M, k=20)
    residual = L @ vectors - (M @ vectors) * values
    assert np.abs(residual).max() < 1e-6 * max(1.0, values.max())


def test_spectrum_scales_as_inverse_area(unit_sphere):
    vertices, faces = unit_sphere
    small, _ = eigenpairs(*laplacian(vertices, faces), k=10)
    large, _ = eigenpairs(*laplacian(vertices * 1000.0, faces), k=10)
    np.testing.assert_allclose(large[1:] * 1e6, small[1:], rtol=1e-6)


@pytest.mark.parametrize("kind", ["robust", "cotangent"])
def test_laplacian_is_symmetric_psd_with_zero_row_sums(kind):
    rng = np.random.default_rng(3)
    s = trimesh.creation.icosphere(subdivisions=2)
    vertices = s.vertices + 0.05 * rng.standard_normal(s.vertices.shape)
    L, M = laplacian(vertices, s.faces, kind=kind)
    assert abs(L - L.T).max() < 1e-12
    np.testing.assert_allclose(np.asarray(L.sum(axis=1)).ravel(), 0.0, atol=1e-10)
    assert np.all(np.linalg.eigvalsh(L.toarray()) > -1e-9)
    assert np.all(M.diagonal() > 0)


def test_dense_and_sparse_paths_agree(monkeypatch):
    import sparseshape.spectrum as spectrum

    s = trimesh.creation.icosphere(subdivisions=3)  # 642 vertices: the sparse path
    L, M = laplacian(s.vertices, s.faces)
    sparse_values, _ = eigenpairs(L, M, k=30)
    monkeypatch.setattr(spectrum, "DENSE_LIMIT", 10_000)
    dense_values, _ = eigenpairs(L, M, k=30)
    np.testing.assert_allclose(sparse_values, dense_values, rtol=1e-7, atol=1e-9)


def test_k_is_capped_below_the_vertex_count():
    s = trimesh.creation.icosphere(subdivisions=0)  # 12 vertices
    values, vectors = eigenpairs(*laplacian(s.vertices, s.faces), k=100)
    assert values.shape == (11,)
    assert vectors.shape == (12, 11)


def test_bad_matrices_raise_spectrum_error():
    n = 5
    L = sp.csr_matrix(np.eye(n))
    with pytest.raises(SpectrumError, match="mass"):
        eigenpairs(L, sp.csr_matrix(np.diag([1, 1, 0, 1, 1.0])), k=2)
    with pytest.raises(SpectrumError, match="non-finite"):
        eigenpairs(sp.csr_matrix(np.full((n, n), np.nan)), sp.identity(n, format="csr"), k=2)
    with pytest.raises(SpectrumError, match="at least 3"):
        eigenpairs(sp.identity(2, format="csr"), sp.identity(2, format="csr"), k=1)
    with pytest.raises(ValueError, match="kind"):
        laplacian(np.eye(3), np.array([[0, 1, 2]]), kind="fancy")


def test_solver_failure_is_retried_then_reported(monkeypatch):
    import scipy.sparse.linalg as spla

    import sparseshape.spectrum as spectrum

    calls = []

    def failing(*args, **kwargs):
        calls.append(kwargs["sigma"])
        raise spla.ArpackNoConvergence("no convergence", np.zeros(0), np.zeros((0, 0)))

    s = trimesh.creation.icosphere(subdivisions=4)
    L, M = laplacian(s.vertices, s.faces)
    monkeypatch.setattr(spectrum.spla, "eigsh", failing)
    with pytest.raises(SpectrumError, match="did not converge"):
        eigenpairs(L, M, k=10)
    assert calls == list(spectrum.SHIFTS)
