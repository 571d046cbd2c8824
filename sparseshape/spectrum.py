"""Laplace-Beltrami operator and its first eigenpairs (generalised problem L phi = lambda M phi)."""

from __future__ import annotations

import warnings

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from sparseshape.errors import SpectrumError

LAPLACIAN_KINDS = ("robust", "cotangent")

# Below this many vertices a dense solve is both faster and immune to ARPACK's convergence trouble.
DENSE_LIMIT = 600

# Shift-invert shifts tried in turn, in units of the unit-area problem's eigenvalues (lambda_1 of a unit-area
# sphere is ~25). A negative shift keeps L - sigma M positive definite, so its factorisation never meets the
# constant null vector.
SHIFTS = (-1e-3, -1e-1, -1.0)


def laplacian(vertices: np.ndarray, faces: np.ndarray, kind: str = "robust") -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Positive semi-definite Laplacian and lumped mass matrix.

    Parameters
    ----------
    vertices : ndarray of shape (n_vertices, 3)
    faces : ndarray of shape (n_faces, 3)
    kind : {"robust", "cotangent"}
        ``"robust"``: Sharp & Crane's intrinsic-Delaunay tufted Laplacian (``robust_laplacian.mesh_laplacian``),
        valid on boundaries and non-manifold input. ``"cotangent"``: the classic cotangent Laplacian with
        barycentric lumped mass, kept for comparison.

    Returns
    -------
    L : csr_matrix of shape (n_vertices, n_vertices)
        Symmetric, positive semi-definite, rows sum to zero.
    M : csr_matrix of shape (n_vertices, n_vertices)
        Diagonal, positive.
    """
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    if kind == "robust":
        import robust_laplacian

        L, M = robust_laplacian.mesh_laplacian(vertices, faces)
    elif kind == "cotangent":
        L, M = cotangent_laplacian(vertices, faces)
    else:
        raise ValueError(f"laplacian kind must be one of {LAPLACIAN_KINDS}, got {kind!r}")
    return sp.csr_matrix(L), sp.csr_matrix(M)


def cotangent_laplacian(vertices: np.ndarray, faces: np.ndarray) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Cotangent Laplacian ``L_ij = -(cot a_ij + cot b_ij)/2`` and barycentric lumped mass (area/3 per corner)."""
    n = len(vertices)
    rows, cols, weights = [], [], []
    for corner in range(3):
        i, j, k = faces[:, corner], faces[:, (corner + 1) % 3], faces[:, (corner + 2) % 3]
        u, v = vertices[i] - vertices[k], vertices[j] - vertices[k]
        cross = np.linalg.norm(np.cross(u, v), axis=1)
        cot = np.einsum("ij,ij->i", u, v) / np.maximum(cross, 1e-300)
        rows += [i, j]
        cols += [j, i]
        weights += [0.5 * cot, 0.5 * cot]
    W = sp.coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    W = W.tocsr()
    L = sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    mass = np.bincount(faces.ravel(), weights=np.repeat(areas / 3.0, 3), minlength=n)
    return sp.csr_matrix(L), sp.csr_matrix(sp.diags(mass))


def eigenpairs(L: sp.spmatrix, M: sp.spmatrix, k: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """The `k` smallest eigenpairs of ``L phi = lambda M phi``.

    Solved by shift-invert Lanczos (``scipy.sparse.linalg.eigsh``) with a small negative shift, or densely for
    small meshes. On failure, retried with growing shifts; then `SpectrumError`.

    Parameters
    ----------
    L : sparse matrix of shape (n, n)
        Symmetric positive semi-definite.
    M : sparse matrix of shape (n, n)
        Diagonal positive mass matrix.
    k : int
        Number of eigenpairs; capped at ``n - 1``.

    Returns
    -------
    eigenvalues : ndarray of shape (k,)
        Ascending, tiny negative values clipped to 0.
    eigenvectors : ndarray of shape (n, k)
        Column ``i`` belongs to ``eigenvalues[i]``; M-orthonormal (``phi.T @ M @ phi = I``).

    Raises
    ------
    SpectrumError
        Non-finite matrices, a non-positive mass, or no convergence.
    """
    n = L.shape[0]
    if L.shape != (n, n) or M.shape != (n, n):
        raise ValueError(f"L and M must be square and equal in shape, got {L.shape} and {M.shape}")
    if n < 3:
        raise SpectrumError(f"a spectrum needs at least 3 vertices, got {n}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    k = min(k, n - 1)
    mass = M.diagonal()
    if not (np.all(np.isfinite(mass)) and np.all(mass > 0)):
        raise SpectrumError("the mass matrix has zero, negative or non-finite entries (degenerate triangles?)")
    if not np.all(np.isfinite(L.data)):
        raise SpectrumError("the Laplacian has non-finite entries (degenerate triangles?)")

    # Solve the unit-area problem: eigenvalues then do not depend on the mesh's scale or units, so fixed shifts
    # and tolerances work for a model in millimetres as well as kilometres.
    area = float(mass.sum())
    L_unit = sp.csc_matrix(L, dtype=np.float64)
    M_unit = sp.csc_matrix(M / area, dtype=np.float64)
    # Lanczos converges last, and may skip members of a cluster, at the far end of the requested range; solving
    # for a few extra and keeping the k smallest keeps the last requested eigenpairs right.
    k_solve = min(n - 1, k + max(8, k // 10))
    values, vectors = _solve_unit(L_unit, M_unit, k_solve)
    order = np.argsort(values, kind="stable")[:k]
    values, vectors = values[order], vectors[:, order]
    values = np.clip(values, 0.0, None) / area
    vectors = vectors / np.sqrt(area)
    return values, vectors


def _solve_unit(L: sp.csc_matrix, M: sp.csc_matrix, k: int) -> tuple[np.ndarray, np.ndarray]:
    n = L.shape[0]
    if n <= DENSE_LIMIT:
        try:
            values, vectors = scipy.linalg.eigh(L.toarray(), M.toarray(), subset_by_index=(0, k - 1))
            return values, vectors
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise SpectrumError(f"the dense eigen solve failed: {exc}") from exc
    # A fixed start vector makes ARPACK, and so every descriptor and dictionary, reproducible.
    start = np.random.default_rng(0).standard_normal(n)
    # 40 Krylov vectors beyond k keep every member of a (near-)degenerate eigenvalue cluster: with ARPACK's
    # default 2k + 1, k = 10 on a sphere lost one of the five eigenvalues 6. For large k, k + 40 is also
    # faster than 2k + 1 (the orthogonalisation grows with ncv^2): 1.06 against 1.19 s for 110 eigenpairs of
    # a 10k-vertex mesh, 2.7 against 3.1 s at 15k, with the same eigenpairs to 1e-14.
    ncv = min(n - 1, k + 40)
    last_error: Exception | None = None
    for sigma in SHIFTS:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", sp.SparseEfficiencyWarning)
                values, vectors = spla.eigsh(
                    L, k=k, M=M, sigma=sigma, which="LM", v0=start, tol=1e-10, ncv=ncv,
                    OPinv=_shift_inverse(L, M, sigma),
                )
        except (spla.ArpackNoConvergence, spla.ArpackError, RuntimeError, np.linalg.LinAlgError) as exc:
            last_error = exc
            continue
        if np.all(np.isfinite(values)) and np.all(np.isfinite(vectors)):
            return values, vectors
        last_error = RuntimeError("non-finite eigenpairs")
    raise SpectrumError(f"the eigen solver did not converge for {k} eigenpairs of {n} vertices: {last_error}")


def _shift_inverse(L: sp.csc_matrix, M: sp.csc_matrix, sigma: float) -> spla.LinearOperator:
    """``(L - sigma M)^-1`` as an operator, factorised once with a fill-reducing ordering for symmetric matrices.

    eigsh's own factorisation (``splu`` with the COLAMD column ordering, meant for unsymmetric matrices) fills
    in about 1.6 times as much on a mesh Laplacian, and the solve dominates Lanczos: ~270 solves for 100
    eigenpairs of a 10k-vertex mesh, 5.4 ms each with COLAMD against 2.3 ms with the minimum-degree ordering
    of ``A^T + A`` (measured on one thread). ``L - sigma M`` is symmetric positive definite (sigma < 0), so the
    diagonal pivots are safe: symmetric mode keeps the ordering.
    """
    A = sp.csc_matrix(L - sigma * M)
    lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    return spla.LinearOperator(A.shape, matvec=lu.solve, dtype=np.float64)
