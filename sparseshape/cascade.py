"""Coarse-to-fine scoring of one query against a large library: a weighted descriptor sample ranks every
dictionary, the best candidates are scored exactly (eq. 9) with every descriptor."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sparseshape._kernels import BLOCK, _farthest_rows, _weighted_score_kernel
from sparseshape.similarity import _validate_descriptors, _validate_dictionaries, score_many, top_k
from sparseshape.sparse import _as_real_2d, _parallelism, _prepare_signals, _validate_sparsity

__all__ = ["CascadeParams", "QuerySample", "Candidates", "sample_query", "coarse_scores", "coarse_to_fine"]


def _check_int(name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"`{name}` should be an int >= {minimum}, got {value!r}")


@dataclass(frozen=True)
class CascadeParams:
    """When and how `coarse_to_fine` narrows the library (docs/method.md §5, docs/performance.md, issue 14).

    Attributes
    ----------
    exhaustive_up_to : int
        Libraries of at most this many dictionaries are scored exhaustively: the same bytes as `score_many`.
    sample : int
        Descriptors in the coarse stage's sample (`sample_query`).
    min_candidates, per_result : int
        The fine stage scores ``C = max(min_candidates, per_result * k, ceil(share * S))`` candidates for a
        top-``k`` out of ``S`` dictionaries.
    share : float
        The share of the library that is always a candidate (C grows with the library).
    """

    exhaustive_up_to: int = 5_000
    sample: int = 256
    min_candidates: int = 200
    per_result: int = 10
    share: float = 0.001

    def __post_init__(self) -> None:
        _check_int("exhaustive_up_to", self.exhaustive_up_to, minimum=0)
        for name in ("sample", "min_candidates", "per_result"):
            _check_int(name, getattr(self, name), minimum=1)
        if isinstance(self.share, bool) or not isinstance(self.share, float | int) or not 0 <= self.share <= 1:
            raise ValueError(f"`share` should be a number in [0, 1], got {self.share!r}")

    def candidates(self, k: int, size: int) -> int:
        """C, the number of dictionaries scored with every descriptor, for a top-``k`` of ``size``."""
        return max(self.min_candidates, self.per_result * k, math.ceil(self.share * size))


@dataclass(frozen=True)
class QuerySample:
    """A weighted summary of a query's descriptors (`sample_query`): ``sum_i weights[i] * E(descriptors[i], D)``
    estimates the mean error over all of them (eq. 9). ``descriptors`` (m, d), ``weights`` (m,) summing to 1."""

    descriptors: np.ndarray
    weights: np.ndarray


@dataclass(frozen=True)
class Candidates:
    """What `coarse_to_fine` scored exactly.

    Attributes
    ----------
    positions : ndarray of shape (C,), int64
        Rows of the library scored with every descriptor, ascending (every row when ``exhaustive``).
    distances : ndarray of shape (C,), float64
        Their eq. 9 distances: ``distances[i] == score_many(dictionaries, descriptors)[positions[i]]`` bit for bit.
    keys : ndarray of shape (C,), float64
        What to rank by: ``(distances - shift[positions]) / scale[positions]``, or ``distances`` itself when
        no calibration was given.
    size : int
        Rows in the library (S).
    exhaustive : bool
        True when every row was scored exactly (a small library, or a query too small to sample).
    """

    positions: np.ndarray
    distances: np.ndarray
    keys: np.ndarray
    size: int
    exhaustive: bool

    def dense(self) -> np.ndarray:
        """(S,) float64: the exact distance of every candidate, +inf for a row that is not one."""
        if self.exhaustive:
            return self.distances
        out = np.full(self.size, np.inf)
        out[self.positions] = self.distances
        return out

    def best(self, ids: np.ndarray, k: int) -> np.ndarray:
        """Library rows of the ``k`` best candidates by ``keys``, ties broken by ``ids`` (S,) as `top_k` does."""
        ids = np.asarray(ids)
        if ids.shape != (self.size,):
            raise ValueError(f"`ids` should have shape ({self.size},), shape is {ids.shape}")
        return self.positions[top_k(self.keys, ids[self.positions], k)]


def sample_query(descriptors: np.ndarray, size: int) -> QuerySample:
    """A weighted summary of a query's descriptors in at most ``size`` rows: the query's descriptors split into
    cells around descriptors spread evenly in descriptor space, each cell represented by its mean and weighted by
    its share of the descriptors.

    Parameters
    ----------
    descriptors : ndarray of shape (n, d), n >= 1
    size : int, >= 1

    Returns
    -------
    QuerySample
        All the descriptors with weight 1/n each when ``n <= size``. Otherwise ``m <= size`` cells: the centres
        are chosen by farthest-point sampling in Euclidean descriptor distance, from the row nearest the mean
        (lowest index among ties); each descriptor belongs to the cell of its nearest centre (the earliest chosen
        among ties); a row of the sample is the mean of a cell's descriptors, its weight the cell's size / n.
        Fewer than ``size`` cells only when every row coincides with a centre.

    Notes
    -----
    Descriptor space rather than the surface (`sparseshape.sampling.farthest_point_subset`): the scorer may have
    no vertex positions (``/similar`` scores a stored shape's descriptors), and eq. 9 is a mean over descriptors,
    so the sample covers them where the error is a function of the descriptor (farthest-point sampling covers
    them within twice the best covering radius, Gonzalez 1985). For a fixed OMP support the error
    ``f^T (I - P) f`` is quadratic, so a cell's mean error is the error of the cell's mean plus a term of the
    order of the cell's spread: the mean is the better representative, and measured in docs/performance.md it
    needs about half the candidates that the sampled descriptors themselves need. Deterministic: no randomness,
    the same bytes for the same rows in the same order. O(size * n * d).
    """
    X = _as_real_2d("descriptors", descriptors)
    _check_int("size", size, minimum=1)
    n = X.shape[0]
    if n < 1:
        raise ValueError(f"`descriptors` should have shape (n, d) with n >= 1, shape is {X.shape}")
    X = np.ascontiguousarray(X, dtype=np.float64)
    if n <= size:
        return QuerySample(X, np.full(n, 1.0 / n))
    centred = X - X.mean(axis=0)
    first = int(np.argmin(np.einsum("ij,ij->i", centred, centred)))
    taken, owner = _farthest_rows(X, int(size), first)
    counts = np.bincount(owner, minlength=taken.size)
    means = np.zeros((taken.size, X.shape[1]))
    np.add.at(means, owner, X)  # in row order: deterministic
    return QuerySample(means / counts[:, None], counts / n)


def coarse_scores(dictionaries: np.ndarray, sample: QuerySample, sparsity: int = 2) -> np.ndarray:
    """The coarse stage: ``sum_i w_i E(f_i, D_s)`` for every dictionary, (S,) float64.

    The same greedy Batch-OMP as `score_many` on the sample's descriptors, each error weighted; an estimate of
    eq. 9, not equal to it (use `coarse_to_fine` or `score_many` for distances).
    """
    Ds = _validate_dictionaries(dictionaries)
    F = _validate_descriptors(sample.descriptors, Ds.shape[1])
    w = np.asarray(sample.weights, dtype=np.float64)
    if w.shape != (F.shape[0],) or not np.isfinite(w).all() or (w < 0).any():
        raise ValueError(f"`weights` should be {F.shape[0]} finite non-negative numbers, shape is {w.shape}")
    T = _validate_sparsity(sparsity, Ds.shape[2])
    if Ds.shape[0] == 0:
        return np.zeros(0)
    FT, norms2 = _prepare_signals(F)
    lanes = np.zeros(FT.shape[0] * BLOCK)
    lanes[: w.size] = w
    with _parallelism(Ds.shape[0] * F.shape[0]) as n_tasks:
        return _weighted_score_kernel(np.ascontiguousarray(Ds), FT, norms2, lanes.reshape(-1, BLOCK), T, n_tasks)


def _calibration(values: object, name: str, size: int, positive: bool) -> np.ndarray | None:
    if values is None:
        return None
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (size,) or not np.isfinite(array).all() or (positive and (array <= 0).any()):
        what = "positive finite" if positive else "finite"
        raise ValueError(f"`{name}` should be {size} {what} numbers (one per dictionary), shape is {array.shape}")
    return array


def _calibrated(scores: np.ndarray, positions: np.ndarray | None, shift, scale) -> np.ndarray:
    if shift is None and scale is None:
        return scores
    out = scores if shift is None else scores - (shift if positions is None else shift[positions])
    return out if scale is None else out / (scale if positions is None else scale[positions])


def coarse_to_fine(
    dictionaries: np.ndarray,
    descriptors: np.ndarray,
    k: int,
    sparsity: int = 2,
    *,
    params: CascadeParams | None = None,
    shift: np.ndarray | None = None,
    scale: np.ndarray | None = None,
) -> Candidates:
    """Exact eq. 9 distances of the dictionaries that can be among a query's best ``k``, found in two stages.

    Parameters
    ----------
    dictionaries : ndarray of shape (S, d, K), float32 or float64
        The library (as for `score_many`).
    descriptors : ndarray of shape (n, d), n >= 1
        The query's descriptors.
    k : int, >= 1
        How many results the caller will rank (ask for one more when a row is to be left out afterwards).
    sparsity : int, default 2
    params : CascadeParams, optional
        Default ``CascadeParams()``.
    shift, scale : ndarray of shape (S,), optional
        Per-dictionary calibration: candidates are chosen, and ``keys`` computed, from ``(score - shift) /
        scale`` (``scale > 0``). None: no shift (0) / no scaling (1).

    Returns
    -------
    Candidates

    Notes
    -----
    1. With ``S <= params.exhaustive_up_to``, or when the two stages would not pair fewer descriptors with
       dictionaries than one exhaustive pass (``S m + C n >= S n``), every row is scored with `score_many`:
       the same bytes, ``exhaustive=True``.
    2. Coarse: every dictionary is scored on `sample_query`'s weighted sample of ``m = params.sample``
       descriptors (`coarse_scores`); the ``C = params.candidates(k, S)`` best by calibrated coarse score (and
       every row tied with the C-th) are the candidates.
    3. Fine: the candidates are scored with every descriptor by `score_many` on their rows. Its sums run in a
       fixed order whatever the rows and threads, so each distance is bit-identical to the exhaustive one.

    The ranking among the candidates is therefore exact; a dictionary outside them is never ranked. It is
    missed only when the coarse stage puts more than ``C - k`` others ahead of a true top-``k`` dictionary
    (measured in docs/performance.md: recall of the exhaustive top-10).
    """
    params = params or CascadeParams()
    Ds = _validate_dictionaries(dictionaries)
    X = _validate_descriptors(descriptors, Ds.shape[1])
    _validate_sparsity(sparsity, Ds.shape[2])
    _check_int("k", k, minimum=1)
    S, n = Ds.shape[0], X.shape[0]
    shift = _calibration(shift, "shift", S, positive=False)
    scale = _calibration(scale, "scale", S, positive=True)
    C = params.candidates(int(k), S)
    m = min(params.sample, n)
    if S <= params.exhaustive_up_to or S * m + C * n >= S * n:
        distances = score_many(Ds, X, sparsity)
        return Candidates(np.arange(S, dtype=np.int64), distances, _calibrated(distances, None, shift, scale), S,
                          True)
    coarse = _calibrated(coarse_scores(Ds, sample_query(X, m), sparsity), None, shift, scale)
    kth = coarse[np.argpartition(coarse, C - 1)[C - 1]]
    positions = np.flatnonzero(coarse <= kth)  # ascending; every row tied with the C-th too
    distances = score_many(Ds[positions], X, sparsity)
    return Candidates(positions, distances, _calibrated(distances, positions, shift, scale), S, False)
