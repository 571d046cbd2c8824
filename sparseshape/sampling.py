"""Deterministic, spatially even vertex subsets (farthest-point sampling) for a query-descriptor budget."""

from __future__ import annotations

import numpy as np

__all__ = ["farthest_point_subset"]


def farthest_point_subset(
    vertices: np.ndarray, candidates: np.ndarray | None, budget: int, seed: int = 0
) -> np.ndarray:
    """At most ``budget`` of the ``candidates``, spread evenly over the surface by farthest-point sampling.

    Parameters
    ----------
    vertices : ndarray of shape (n_vertices, 3)
        Vertex positions.
    candidates : ndarray of shape (n_candidates,) of int, or None
        Vertex indices to choose from (e.g. the vertices away from the boundary); None means every vertex.
    budget : int, >= 1
        How many to keep.
    seed : int, default 0
        Picks the first vertex (``np.random.default_rng(seed)``); the rest follow deterministically.

    Returns
    -------
    indices : ndarray of shape (min(budget, n_candidates),), int64
        Vertex indices, a subset of ``candidates``, ascending. When ``budget >= n_candidates`` they are all
        the candidates (ascending), so the budget is a no-op.

    Raises
    ------
    ValueError
        ``vertices`` not a finite (n, 3) array, ``candidates`` out of range, or ``budget`` not a positive int.

    Notes
    -----
    Greedy farthest-point sampling in Euclidean distance (Gonzalez 1985): each next vertex is the candidate
    farthest from those already taken (the lowest index among exact ties), so the kept set covers the
    candidates within a factor 2 of the best possible covering radius. Euclidean rather than geodesic distance:
    on a bent limb two sides can be close in space and far along the surface, and then both are still covered
    by the points between them; the cost is O(budget * n_candidates), about 0.1 s for 4,000 of 10,000.
    """
    V = np.asarray(vertices)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"`vertices` should have shape (n, 3), shape is {V.shape}")
    if not np.isfinite(V).all():
        raise ValueError("`vertices` contains NaN or infinite values")
    if isinstance(budget, bool) or not isinstance(budget, int | np.integer) or budget < 1:
        raise ValueError(f"`budget` should be a positive int, got {budget!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ValueError(f"`seed` should be an int, got {seed!r}")
    if candidates is None:
        pool = np.arange(V.shape[0], dtype=np.int64)
    else:
        pool = np.unique(np.asarray(candidates, dtype=np.int64))  # sorted, so the result does not depend on order
        if pool.size and (pool[0] < 0 or pool[-1] >= V.shape[0]):
            raise ValueError(
                f"`candidates` should be vertex indices in [0, {V.shape[0]}), range is [{pool[0]}, {pool[-1]}]"
            )
    if budget >= pool.size:
        return pool
    points = np.ascontiguousarray(V[pool], dtype=np.float64)
    taken = np.empty(int(budget), dtype=np.int64)
    taken[0] = int(np.random.default_rng(int(seed)).integers(pool.size))
    nearest2 = np.einsum("ij,ij->i", points - points[taken[0]], points - points[taken[0]])
    for j in range(1, int(budget)):
        taken[j] = int(np.argmax(nearest2))
        diff = points - points[taken[j]]
        np.minimum(nearest2, np.einsum("ij,ij->i", diff, diff), out=nearest2)
    return np.sort(pool[taken])
