"""The baselines the paper compares against: HKS bag-of-features (§5.2) and Shape-DNA (Reuter et al. 2006).

Both read the same spectrum: the first eigenpairs of the Laplace-Beltrami operator of the mesh *scaled to unit
surface area*, so that the fixed HKS times of §5.2 and the eigenvalues mean the same thing on a model in
millimetres and one in metres (eigenvalues scale as 1/area, eigenvectors as 1/sqrt(area)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# The HKS bag-of-features is the service's too (it fuses complete queries with it): one definition, in the core.
# §5.2: "t = alpha^(i-1) t0 with t0 = 0.006, alpha = 2 and i = 1, ..., 6", 100 eigenpairs without lambda_0.
from sparseshape.bof import (
    HKS_TIMES,
    N_EIGENPAIRS,
    N_SHAPE_DNA,
    N_WORDS,
    Vocabulary,
    bag_of_features,
    hks_signature,
    learn_vocabulary,
    shape_dna,
    shape_dna_distances,
)
from sparseshape.mesh import Mesh
from sparseshape.spectrum import eigenpairs, laplacian

__all__ = [
    "HKS_TIMES",
    "N_EIGENPAIRS",
    "N_SHAPE_DNA",
    "N_WORDS",
    "SpectralFeatures",
    "Vocabulary",
    "bag_of_features",
    "l1_distances",
    "learn_vocabulary",
    "shape_dna_distances",
    "spectral_features",
]


@dataclass(frozen=True, eq=False)
class SpectralFeatures:
    """What both baselines need from one mesh.

    Attributes
    ----------
    hks : ndarray of shape (n_vertices, 6), float32
        HKS at `HKS_TIMES` on the unit-area mesh, without the constant eigenpair, rows scaled to unit L2 norm
        (the compact descriptor of Ovsjanikov et al. 2011, the paper's eq. 3).
    shape_dna : ndarray of shape (N_SHAPE_DNA,), float64
        The first non-zero eigenvalues of the unit-area mesh.
    """

    hks: np.ndarray
    shape_dna: np.ndarray


def spectral_features(mesh: Mesh, laplacian_kind: str = "robust") -> SpectralFeatures:
    """HKS descriptors and Shape-DNA of one mesh (one eigen solve for both).

    Computes ``N_EIGENPAIRS + 1`` eigenpairs and drops the first (lambda_0 = 0, constant phi_0), as §5.4 says
    the HKS baseline does; all vertices are used (no boundary exclusion: that is part of the paper's method,
    not of the baselines).
    """
    L, M = laplacian(mesh.vertices, mesh.faces, laplacian_kind)
    values, vectors = eigenpairs(L, M, k=N_EIGENPAIRS + 1)
    area = float(M.diagonal().sum())
    signature = hks_signature(values, vectors, area)
    return SpectralFeatures(hks=signature.astype(np.float32), shape_dna=shape_dna(values, area))


def l1_distances(queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    """L1 distances between histograms, shape (n_queries, n_database)."""
    queries = np.atleast_2d(np.asarray(queries, dtype=np.float64))
    database = np.atleast_2d(np.asarray(database, dtype=np.float64))
    return np.abs(queries[:, None, :] - database[None, :, :]).sum(axis=2)
