"""The angle–distance shape distribution: a joint histogram of how far apart random points of the surface lie and
how their normals turn (the absolute angle–distance histogram of Ohbuchi et al. 2003, "Shape-similarity search
of three-dimensional models using parameterized statistics", a D2 with the angle between normals beside it).

Not in the paper. A complete query is ranked by a fusion of eq. 9 with global descriptors (`sparseshape.ranking`,
docs/method.md §7). The other three (HKS bag-of-features, Shape-DNA, the descriptors' covariance) are intrinsic:
they see the surface as its bending leaves it. This one is extrinsic: how far apart in space the surface's points
lie and whether their surfaces face alike, which tells a cup from a vase of the same intrinsic make and a flat
part from a round one at the same distances. It changes with pose, so it weighs no more than any other global
descriptor. Stop 33 fused the D2 distribution (Osada et al. 2002: the distances alone, 32 bins); stop 39 replaced
it by this joint histogram in the same 32 bytes (docs/evaluation.md "The angle–distance distribution"). A partial
query is compared with the nearer of a candidate's own histogram and that of its partial version
(`partial_distribution_distances`), as for the covariance.

Points are drawn uniformly over the surface's area (so the mesh's resolution does not matter), each with its
face's normal; distances are divided by their mean (so its scale does not), the angle between two normals is
taken as ``|cos|`` (so a mesh's orientation, inward or outward, does not), and the histogram is held as 32 bytes,
each bin rounded to 255ths of the largest one. The draw is seeded: the same mesh always gives the same histogram.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist

N_POINTS = 2048
DISTANCE_BINS = 8
ANGLE_BINS = 4
N_BINS = DISTANCE_BINS * ANGLE_BINS  # bin (i, j) at i * ANGLE_BINS + j: distance bin i, |cos| bin j
# distances over their mean, binned on [0, RANGE); the few beyond go to the last bin
RANGE = 3.0
SEED = 0
BLOCK = 256  # points whose pairs are binned at once


def angle_distance_histogram(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The angle–distance histogram of a triangle mesh: (N_BINS,) uint8, its largest bin 255.

    Raises ValueError for a mesh with no area (or one too large to measure in float64), or whose sampled points
    all coincide.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise ValueError(f"a triangle mesh is needed: vertices (V, 3), faces (F, 3); got {V.shape} and {F.shape}")
    corners = V[F]
    with np.errstate(over="ignore", invalid="ignore"):  # an absurd scale overflows: refused just below
        crossed = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        doubled = np.linalg.norm(crossed, axis=1)
        total = float(doubled.sum()) / 2
    if not np.isfinite(total) or total <= 0:
        raise ValueError("the mesh has no area, or one too large to measure")
    rng = np.random.default_rng(SEED)
    chosen = rng.choice(len(F), N_POINTS, p=doubled / doubled.sum())  # faces of no area are never drawn
    u, v = rng.random(N_POINTS), rng.random(N_POINTS)
    outside = u + v > 1  # reflected back into the triangle: uniform over its area
    u[outside], v[outside] = 1 - u[outside], 1 - v[outside]
    a, b, c = corners[chosen, 0], corners[chosen, 1], corners[chosen, 2]
    points = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    normals = crossed[chosen] / doubled[chosen, None]
    # every ordered pair, each point with itself too: each unordered pair twice, which a histogram held relative to
    # its largest bin does not see, once the points' pairs with themselves (distance 0, |cos| 1) are taken out;
    # BLOCK rows at a time, which keeps each step's arrays in cache (twice as fast as all 4.2M pairs at once)
    rows = [slice(start, start + BLOCK) for start in range(0, N_POINTS, BLOCK)]
    with np.errstate(over="ignore", invalid="ignore"):
        distances = [cdist(points[r], points) for r in rows]
        mean = float(sum(block.sum() for block in distances)) / (N_POINTS * (N_POINTS - 1))
    if not np.isfinite(mean):
        raise ValueError("the mesh is too large to measure its distances")
    if not mean > 0:
        raise ValueError("the sampled points all coincide")
    # each pair's bins, clipped before the cast (the few distances beyond RANGE go to the last bin); the |cos| of
    # the normals in float32, summed axis by axis (three outer products: much faster than a matrix product whose
    # inner size is 3)
    scaled = (normals * ANGLE_BINS).astype(np.float32)
    unit = normals.astype(np.float32)
    counts = np.zeros(N_BINS, dtype=np.int64)
    for r, block in zip(rows, distances, strict=True):
        at_distance = np.minimum(block * (DISTANCE_BINS / (RANGE * mean)), DISTANCE_BINS - 0.5).astype(np.uint8)
        turn = np.multiply.outer(scaled[r, 0], unit[:, 0])
        for axis in (1, 2):
            turn += np.multiply.outer(scaled[r, axis], unit[:, axis])
        np.abs(turn, out=turn)
        at_angle = np.minimum(turn, ANGLE_BINS - 0.5, out=turn).astype(np.uint8)
        counts += np.bincount((at_distance * np.uint8(ANGLE_BINS) + at_angle).ravel(), minlength=N_BINS)
    counts[ANGLE_BINS - 1] -= N_POINTS
    return np.round(counts * (255 / counts.max())).astype(np.uint8)


def distribution_or_none(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray | None:
    """`angle_distance_histogram`, or None for a mesh that has none: a fusion then goes on without it."""
    try:
        return angle_distance_histogram(vertices, faces)
    except ValueError:
        return None


def distribution_distances(query: np.ndarray, database: np.ndarray) -> np.ndarray:
    """L1 distance between one query's histogram and each row of ``database``, each normalised to sum 1 first:
    (S,) float64. A row with no counts (NaN or all zero: no histogram stored) gives NaN."""
    q = np.asarray(query, dtype=np.float64)
    db = np.asarray(database, dtype=np.float64)
    if q.ndim != 1 or db.ndim != 2 or db.shape[1] != q.shape[0]:
        raise ValueError(f"query (n,) and database (S, n) differ: {q.shape} and {db.shape}")
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / q.sum()
        db = db / db.sum(axis=1, keepdims=True)
    return np.abs(db - q[None, :]).sum(axis=1)


def partial_distribution_distances(query: np.ndarray, own: np.ndarray, versions: np.ndarray) -> np.ndarray:
    """Distance of a *partial* query's histogram to each candidate: to the nearer of the candidate's own histogram
    and its partial version's (``versions``, of the version its dictionary also learned from, `Params.augment`;
    a zero row where it has none, which leaves its own). A cut tip takes the longest distances with it, so a part
    of a shape is nearer a version with parts missing than the whole."""
    d_own = distribution_distances(query, own)
    d_versions = distribution_distances(query, versions)
    return np.where(np.isnan(d_versions), d_own, np.fmin(d_own, d_versions))
