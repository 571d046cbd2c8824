"""The D2 shape distribution (Osada et al. 2002): a histogram of distances between random points of the surface.

Not in the paper. A complete query is ranked by a fusion of eq. 9 with global descriptors (`sparseshape.ranking`,
docs/method.md §7). The other three (HKS bag-of-features, Shape-DNA, the descriptors' covariance) are intrinsic:
they see the surface as its bending leaves it. D2 is the one extrinsic: how far apart in space the surface's points
lie, which tells a cup from a vase of the same intrinsic make. It changes with pose, so it weighs no more than any
other global descriptor; measured on complete queries of a set of poses (sumner_poses) fused at a fifth, it
changed no result (docs/evaluation.md "The D2 shape distribution"). A partial query is compared with the nearer of
a candidate's own histogram and that of its partial version (`partial_d2_distances`), as for the covariance.

Points are drawn uniformly over the surface's area (so the mesh's resolution does not matter), distances are
divided by their mean (so its scale does not), and the histogram is held as 32 bytes, each bin rounded to 255ths
of the largest one. The draw is seeded: the same mesh always gives the same histogram.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import pdist

N_POINTS = 2048
N_BINS = 32
# distances over their mean, binned on [0, RANGE); the few beyond go to the last bin
RANGE = 3.0
SEED = 0


def d2_histogram(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The D2 histogram of a triangle mesh: (N_BINS,) uint8, its largest bin 255.

    Raises ValueError for a mesh with no area (or one too large to measure in float64), or whose sampled points
    all coincide.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise ValueError(f"a triangle mesh is needed: vertices (V, 3), faces (F, 3); got {V.shape} and {F.shape}")
    corners = V[F]
    with np.errstate(over="ignore", invalid="ignore"):  # an absurd scale overflows: refused just below
        areas = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1) / 2
        total = float(areas.sum())
    if not np.isfinite(total) or total <= 0:
        raise ValueError("the mesh has no area, or one too large to measure")
    rng = np.random.default_rng(SEED)
    chosen = rng.choice(len(F), N_POINTS, p=areas / total)
    u, v = rng.random(N_POINTS), rng.random(N_POINTS)
    outside = u + v > 1  # reflected back into the triangle: uniform over its area
    u[outside], v[outside] = 1 - u[outside], 1 - v[outside]
    a, b, c = corners[chosen, 0], corners[chosen, 1], corners[chosen, 2]
    points = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    with np.errstate(over="ignore", invalid="ignore"):
        distances = pdist(points)
        mean = float(distances.mean())
    if not np.isfinite(mean):
        raise ValueError("the mesh is too large to measure its distances")
    if not mean > 0:
        raise ValueError("the sampled points all coincide")
    counts, _ = np.histogram(np.minimum(distances / mean, np.nextafter(RANGE, 0)), bins=N_BINS, range=(0, RANGE))
    return np.round(counts * (255 / counts.max())).astype(np.uint8)


def d2_or_none(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray | None:
    """`d2_histogram`, or None for a mesh that has none: a fusion then goes on without it."""
    try:
        return d2_histogram(vertices, faces)
    except ValueError:
        return None


def d2_distances(query: np.ndarray, database: np.ndarray) -> np.ndarray:
    """L1 distance between one query's D2 histogram and each row of ``database``, each normalised to sum 1 first:
    (S,) float64. A row with no counts (NaN or all zero: no histogram stored) gives NaN."""
    q = np.asarray(query, dtype=np.float64)
    db = np.asarray(database, dtype=np.float64)
    if q.ndim != 1 or db.ndim != 2 or db.shape[1] != q.shape[0]:
        raise ValueError(f"query (n,) and database (S, n) differ: {q.shape} and {db.shape}")
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / q.sum()
        db = db / db.sum(axis=1, keepdims=True)
    return np.abs(db - q[None, :]).sum(axis=1)


def partial_d2_distances(query: np.ndarray, own: np.ndarray, versions: np.ndarray) -> np.ndarray:
    """Distance of a *partial* query's D2 histogram to each candidate: to the nearer of the candidate's own
    histogram and its partial version's (``versions``, of the version its dictionary also learned from,
    `Params.augment`; a zero row where it has none, which leaves its own). A cut tip takes the longest distances
    with it, so a part of a shape is nearer a version with parts missing than the whole."""
    d_own = d2_distances(query, own)
    d_versions = d2_distances(query, versions)
    return np.where(np.isnan(d_versions), d_own, np.fmin(d_own, d_versions))
