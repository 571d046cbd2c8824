"""A global descriptor made of a shape's own local descriptors: the log of their covariance matrix.

Not in the paper. A complete query is ranked by a fusion of eq. 9 with global descriptors (`sparseshape.ranking`,
docs/method.md §7); this is the one that needs no second eigen solve: the covariance ``C`` of the descriptors
`describe` already computed (one row per vertex, boundary band excluded), mapped to a vector by the matrix
logarithm (the log-Euclidean metric of Arsigny et al. 2006, used as a 3D shape descriptor by Tabia et al. 2014).
Two shapes are as far apart as ``||log C_a - log C_b||_F``, which the vector's Euclidean norm gives: the upper
triangle of ``log C``, off-diagonal entries times sqrt(2).

It sees how a shape's descriptors vary together, which a dictionary of 12 atoms coded two at a time summarises
only coarsely; measured alone on complete queries it is ahead of eq. 9, HKS-BoF and Shape-DNA on watertight07
(docs/evaluation.md "The covariance of a shape's own descriptors"). A partial query is compared with the nearer
of a candidate's own covariance and that of its partial version (`partial_distances`).
"""

from __future__ import annotations

import numpy as np

# The diagonal is lifted by this share of the mean variance before the logarithm, so that descriptors that vary
# in fewer directions than they have values (a sphere: every vertex alike) give a finite logarithm.
RIDGE = 1e-6


def covariance_length(n_values: int) -> int:
    """Length of the vector of `log_covariance` for descriptors of ``n_values`` values."""
    return n_values * (n_values + 1) // 2


def log_covariance(descriptors: np.ndarray) -> np.ndarray:
    """The vector of ``log C`` (upper triangle, off-diagonal times sqrt(2)) of ``descriptors`` (N, n), rounded to
    float16 (how the service's index holds it: 110 bytes a shape for n = 10), returned as float32.

    Raises ValueError for fewer than two descriptors (no covariance) or non-finite values.
    """
    X = np.asarray(descriptors, dtype=np.float64)
    if X.ndim != 2 or X.shape[0] < 2:
        raise ValueError(f"a covariance needs at least two descriptors (N, n); got shape {X.shape}")
    if not np.isfinite(X).all():
        raise ValueError("descriptors must be finite")
    C = np.cov(X, rowvar=False).reshape(X.shape[1], X.shape[1])
    C += (RIDGE * max(float(np.trace(C)) / len(C), 1e-300)) * np.eye(len(C))
    values, vectors = np.linalg.eigh(C)
    log_c = (vectors * np.log(np.maximum(values, 1e-300))) @ vectors.T
    rows, cols = np.triu_indices(len(C))
    vector = log_c[rows, cols] * np.where(rows == cols, 1.0, np.sqrt(2.0))
    return vector.astype(np.float16).astype(np.float32)


def log_covariance_or_none(descriptors: np.ndarray) -> np.ndarray | None:
    """`log_covariance`, or None for a shape that has none (fewer than two descriptors): a fusion then goes on
    without it."""
    try:
        return log_covariance(descriptors)
    except ValueError:
        return None


def covariance_distances(query: np.ndarray, database: np.ndarray) -> np.ndarray:
    """Log-Euclidean distance of one query's `log_covariance` vector to each row of ``database``: (S,) float64."""
    q = np.asarray(query, dtype=np.float64)
    db = np.asarray(database, dtype=np.float64)
    if q.ndim != 1 or db.ndim != 2 or db.shape[1] != q.shape[0]:
        raise ValueError(f"query (n,) and database (S, n) differ: {q.shape} and {db.shape}")
    return np.linalg.norm(db - q[None, :], axis=1)


def partial_distances(query: np.ndarray, own: np.ndarray, versions: np.ndarray) -> np.ndarray:
    """Distance of a *partial* query's `log_covariance` vector to each candidate: to the nearer of the candidate's
    own covariance and its partial version's (``versions``, the descriptors its dictionary also learned from,
    `Params.augment`; a NaN row where it has none, which leaves its own). A part of a shape lacks the descriptors
    of what is missing, so its covariance is nearer a version with parts missing than the whole's."""
    d_own = covariance_distances(query, own)
    d_versions = covariance_distances(query, versions)
    return np.where(np.isnan(d_versions), d_own, np.minimum(d_own, d_versions))
