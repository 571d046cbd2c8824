"""Sharded scoring (`sparseshape.sharding`, issue 14 part 2): a library split into disjoint slices, each scored on
its own, merges into `coarse_to_fine`'s candidates and distances on the whole library, to the last bit; ties
across shards (duplicated dictionaries) are broken by id as on one machine."""

from __future__ import annotations

import numpy as np
import pytest

from sparseshape.cascade import CascadeParams, coarse_to_fine
from sparseshape.sharding import merge_shards, plan_query, score_shard
from sparseshape.similarity import top_k

NARROW = CascadeParams(exhaustive_up_to=0, sample=16, min_candidates=25, per_result=2)


@pytest.fixture(scope="module")
def library():
    """(dictionaries (S, 10, 12) float32 with unit atoms, ids (S,), queries): every fifth dictionary repeated
    at the end of the library, so equal coarse estimates and distances fall in different shards."""
    rng = np.random.default_rng(3)
    D = rng.standard_normal((300, 10, 12))
    D[250:] = D[1:250:5]  # 50 exact copies (row 1's is row 250): ties
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    ids = np.arange(300, dtype=np.int64) * 7 + 2
    queries = [np.abs(rng.standard_normal((n, 10))).astype(np.float32) for n in (40, 200, 333)]
    queries = [q / np.linalg.norm(q, axis=1, keepdims=True) for q in queries]
    return np.ascontiguousarray(D, dtype=np.float32), ids, queries


def _sharded(stack, ids, X, k, shards, params, keep_all=False):
    query = plan_query(X, stack.shape[0], k, params=params, keep_all=keep_all)
    parts = []
    for r in range(shards):
        mine = ids % shards == r  # the service's rule: a shape lives in the shard id % N
        parts.append(score_shard(stack[mine], ids[mine], query))
    return query, merge_shards(parts, query)


@pytest.mark.parametrize("shards", [1, 2, 3, 5])
@pytest.mark.parametrize("k", [1, 5, 11])
def test_shards_merge_into_the_whole_librarys_candidates_bit_for_bit(library, shards, k):
    stack, ids, queries = library
    for X in queries[1:]:
        query, (got_ids, got) = _sharded(stack, ids, X, k, shards, NARROW)
        whole = coarse_to_fine(stack, X, k, params=NARROW)
        assert not query.plan.exhaustive and not whole.exhaustive
        assert got_ids.tolist() == ids[whole.positions].tolist()
        assert got.tobytes() == whole.distances.tobytes()


@pytest.mark.parametrize("shards", [2, 3])
def test_exhaustive_shards_give_the_whole_top_k_and_keep_all_gives_every_row(library, shards):
    stack, ids, queries = library
    X = queries[0]  # 40 descriptors, fewer than the sample: exhaustive whatever the library
    params = CascadeParams(exhaustive_up_to=0, sample=64)
    for keep_all in (False, True):
        query, (got_ids, got) = _sharded(stack, ids, X, 7, shards, params, keep_all)
        whole = coarse_to_fine(stack, X, 7, params=params)
        assert query.plan.exhaustive and whole.exhaustive
        if keep_all:
            assert got_ids.tolist() == ids.tolist() and got.tobytes() == whole.distances.tobytes()
        best = top_k(got, got_ids, 7)
        assert got_ids[best].tolist() == ids[whole.best(ids, 7)].tolist()
        assert got[best].tobytes() == whole.distances[whole.best(ids, 7)].tobytes()


def test_ties_across_shards_are_broken_by_id(library):
    stack, ids, _ = library
    X = np.vstack([stack[1].T[:4], stack[1].T[:4] * 0.5])  # reconstructed exactly by dictionary 1 and its copy
    query, (got_ids, got) = _sharded(stack, ids, X, 2, 2, CascadeParams(exhaustive_up_to=10_000))
    best = top_k(got, got_ids, 2)
    assert got_ids[best].tolist() == [ids[1], ids[250]] and got[best[0]] == got[best[1]]
    assert ids[1] % 2 != ids[250] % 2  # in different shards


def test_the_plan_follows_the_cascades_rule(library):
    stack, _, queries = library
    for X in queries:
        for params in (NARROW, CascadeParams(), CascadeParams(exhaustive_up_to=0, sample=256)):
            for k in (1, 10, 200):
                query = plan_query(X, stack.shape[0], k, params=params)
                assert query.plan.exhaustive == coarse_to_fine(stack, X, k, params=params).exhaustive
                assert query.plan.candidates == params.candidates(k, stack.shape[0])


def test_an_empty_shard_and_bad_arguments(library):
    stack, ids, queries = library
    query = plan_query(queries[2], stack.shape[0], 5, params=NARROW)
    empty = score_shard(stack[:0], ids[:0], query)
    assert empty.size == 0 and empty.ids.size == 0
    with pytest.raises(ValueError, match="`ids` should have shape"):
        score_shard(stack, ids[:-1], query)
    with pytest.raises(ValueError, match="`descriptors` should have shape"):
        plan_query(np.zeros((0, 10)), 10, 5)
    with pytest.raises(ValueError, match="`k` should be an int >= 1"):
        plan_query(queries[0], 10, 0)
