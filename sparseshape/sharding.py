"""Coarse-to-fine scoring of a library split into disjoint slices (shards): each slice is scored on its own and
the merged candidates are `sparseshape.cascade.coarse_to_fine`'s on the whole library, to the last bit."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sparseshape.cascade import CascadeParams, QuerySample, _check_int, coarse_scores, sample_query
from sparseshape.similarity import _validate_descriptors, _validate_dictionaries, score_many, top_k
from sparseshape.sparse import _as_real_2d, _validate_sparsity

__all__ = ["ShardPlan", "ShardQuery", "ShardCandidates", "plan_query", "score_shard", "merge_shards"]


@dataclass(frozen=True)
class ShardPlan:
    """What every shard does with one query: the decision `coarse_to_fine` makes for the whole library.

    Attributes
    ----------
    k : int
        The caller's top-k (one more when a row is left out afterwards, as for `coarse_to_fine`).
    exhaustive : bool
        Every row is scored exactly (`coarse_to_fine`'s Notes 1, decided on the whole library's size).
    candidates : int
        C of the whole library (`CascadeParams.candidates`); unused when ``exhaustive``.
    keep_all : bool
        When exhaustive, return every row's distance, not only the shard's best ``k`` (a caller that
        standardises over every scored row, as the fused ranking does).
    """

    k: int
    exhaustive: bool
    candidates: int
    keep_all: bool = False


@dataclass(frozen=True)
class ShardQuery:
    """One query as every shard receives it (made once by `plan_query`, sent once).

    descriptors : ndarray of shape (n, d), float32 or float64 -- all the query's descriptors
    sample : QuerySample or None -- the coarse stage's sample (None when ``plan.exhaustive``)
    """

    descriptors: np.ndarray
    sample: QuerySample | None
    plan: ShardPlan
    sparsity: int = 2


@dataclass(frozen=True)
class ShardCandidates:
    """What one shard found.

    Attributes
    ----------
    ids : ndarray of shape (r,), int64
        Shape ids of the rows it scored exactly, ascending.
    distances : ndarray of shape (r,), float64
        Their eq. 9 distances, bit-identical to `score_many` on the whole library.
    coarse : ndarray of shape (r,), float64 or None
        Their coarse estimates (None when exhaustive): what `merge_shards` selects the whole library's
        candidates by.
    size : int
        Rows in the shard's slice.
    """

    ids: np.ndarray
    distances: np.ndarray
    coarse: np.ndarray | None
    size: int


def plan_query(
    descriptors: np.ndarray,
    size: int,
    k: int,
    sparsity: int = 2,
    *,
    params: CascadeParams | None = None,
    keep_all: bool = False,
) -> ShardQuery:
    """The query every shard scores, for a library of ``size`` rows in all shards together.

    Exhaustive exactly when `coarse_to_fine` on the whole library would be (``size <= exhaustive_up_to`` or
    ``size m + C n >= size n``); otherwise the coarse sample (`sample_query`) is made here, once, for every
    shard.
    """
    params = params or CascadeParams()
    X = _as_real_2d("descriptors", descriptors)
    if X.shape[0] < 1:
        raise ValueError(f"`descriptors` should have shape (n, d) with n >= 1, shape is {X.shape}")
    _check_int("size", size, minimum=0)
    _check_int("k", k, minimum=1)
    C = params.candidates(int(k), int(size))
    n = X.shape[0]
    m = min(params.sample, n)
    exhaustive = size <= params.exhaustive_up_to or size * m + C * n >= size * n
    sample = None if exhaustive else sample_query(X, m)
    return ShardQuery(X, sample, ShardPlan(int(k), bool(exhaustive), int(C), bool(keep_all)), int(sparsity))


def score_shard(dictionaries: np.ndarray, ids: np.ndarray, query: ShardQuery) -> ShardCandidates:
    """Score one shard's slice of the library.

    Parameters
    ----------
    dictionaries : ndarray of shape (S_r, d, K), float32 or float64
        The shard's rows (any subset of the library; disjoint from the other shards').
    ids : ndarray of shape (S_r,), int64, ascending
        Their shape ids (ties are broken by id, as `top_k` does).
    query : ShardQuery

    Returns
    -------
    ShardCandidates
        Exhaustive: every row (``keep_all``) or the shard's best ``k`` by (distance, id). Otherwise the rows
        whose coarse estimate is at most the shard's own C-th smallest (all rows when the slice has at most C):
        a superset of the whole library's candidates in this slice, since a row with fewer than C rows ahead of
        it in the library has fewer than C ahead of it in any slice. Every returned distance is exact.
    """
    Ds = _validate_dictionaries(dictionaries)
    ids = np.asarray(ids, dtype=np.int64)
    if ids.shape != (Ds.shape[0],):
        raise ValueError(f"`ids` should have shape ({Ds.shape[0]},), shape is {ids.shape}")
    X = _validate_descriptors(query.descriptors, Ds.shape[1])
    _validate_sparsity(query.sparsity, Ds.shape[2])
    S, plan = Ds.shape[0], query.plan
    if S == 0:
        empty = np.zeros(0)
        return ShardCandidates(ids, empty, None if plan.exhaustive else empty, 0)
    if plan.exhaustive:
        distances = score_many(Ds, X, query.sparsity)
        if plan.keep_all:
            return ShardCandidates(ids, distances, None, S)
        best = np.sort(top_k(distances, ids, plan.k))
        return ShardCandidates(ids[best], distances[best], None, S)
    if query.sample is None:
        raise ValueError("a coarse-to-fine `query` needs its `sample` (made by `plan_query`)")
    coarse = coarse_scores(Ds, query.sample, query.sparsity)
    C = min(plan.candidates, S)
    kth = coarse[np.argpartition(coarse, C - 1)[C - 1]]
    positions = np.flatnonzero(coarse <= kth)  # as coarse_to_fine: every row tied with the C-th too
    return ShardCandidates(ids[positions], score_many(Ds[positions], X, query.sparsity), coarse[positions], S)


def merge_shards(parts: Sequence[ShardCandidates], query: ShardQuery) -> tuple[np.ndarray, np.ndarray]:
    """The whole library's exactly scored rows from every shard's `score_shard`: (ids ascending, distances).

    Coarse-to-fine: the rows whose coarse estimate is at most the C-th smallest of all the shards' estimates,
    which is the whole library's C-th smallest (every row at or below it was returned by its shard), so these
    are `coarse_to_fine`'s candidates and its distances. Exhaustive: every returned row; ranked by (distance,
    id), their best ``k`` are the whole library's.
    """
    if not parts:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    ids = np.concatenate([p.ids for p in parts]).astype(np.int64, copy=False)
    distances = np.concatenate([p.distances for p in parts]).astype(np.float64, copy=False)
    if not query.plan.exhaustive and ids.size:
        coarse = np.concatenate([p.coarse if p.coarse is not None else np.full(p.ids.size, np.inf) for p in parts])
        C = min(query.plan.candidates, coarse.size)
        kth = np.partition(coarse, C - 1)[C - 1]
        keep = coarse <= kth
        ids, distances = ids[keep], distances[keep]
    order = np.argsort(ids, kind="stable")
    return ids[order], distances[order]
