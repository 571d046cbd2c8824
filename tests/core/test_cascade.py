"""Coarse-to-fine scoring (`sparseshape.cascade`, issue 14): exhaustive below the threshold (the same bytes),
candidate distances bit-identical to exhaustive ones, the exact top-k on a generated library, the calibration hook,
and the rule that C never falls below top_k."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from sparseshape import PRESETS, describe, describe_query, score_many
from sparseshape.cascade import CascadeParams, QuerySample, coarse_scores, coarse_to_fine, sample_query
from sparseshape.incomplete import make_incomplete
from sparseshape.pipeline import learn_dictionary
from sparseshape.similarity import top_k
from tests.core.shapes import make_creature_set

# Small enough that the cascade narrows the 369-shape library for ~640-descriptor queries (S m + C n < S n). Each
# creature has 41 near-identical dictionaries, so the top-10 is always among one creature's 41: with a 64-row
# sample the exhaustive top-10 was within the coarse top 10-36 (the most a query needed; 51 with the sampled
# descriptors themselves instead of their cells' means, 76 at 32 rows).
NARROW = CascadeParams(exhaustive_up_to=0, sample=64, min_candidates=60, per_result=2)


@pytest.fixture(scope="module")
def library():
    """(dictionaries (S, 10, 12) float32, ids (S,), queries): 9 generated creatures (3 body plans x 3 poses), each
    with its own dictionary and 40 more K-SVD dictionaries of random halves of its descriptors; queries are every
    creature complete and cut (a part and holes, strength 2)."""
    params = dataclasses.replace(PRESETS["robust"], max_iter=20)
    creatures = make_creature_set(per_class=3, subdivisions=3)
    rng = np.random.default_rng(0)
    dictionaries, queries = [], []
    with threadpool_limits(1):  # a describe with BLAS threads competing with numba's is 40x slower on 2 cores
        for index, (_, mesh) in enumerate(creatures):
            described = describe(mesh, params)
            X = described.descriptors
            dictionaries.append(described.dictionary)
            for j in range(40):
                half = X[np.sort(rng.choice(len(X), len(X) // 2, replace=False))]
                dictionaries.append(learn_dictionary(half, dataclasses.replace(params, seed=j)).dictionary)
            queries.append(X)
            for style in ("parts", "holes"):
                cut = make_incomplete(mesh, 2, seed=index, style=style)
                queries.append(describe_query(cut.query_mesh(), params).descriptors)
    stack = np.ascontiguousarray(np.stack(dictionaries), dtype=np.float32)
    ids = np.arange(stack.shape[0], dtype=np.int64) * 3 + 1  # not positions: the tie-break uses ids
    return stack, ids, queries


def test_a_library_under_the_threshold_is_scored_exhaustively_with_the_same_bytes(library):
    stack, ids, queries = library
    for X in queries[:3]:
        exhaustive = score_many(stack, X)
        candidates = coarse_to_fine(stack, X, 10)  # default threshold 5,000 > S
        assert candidates.exhaustive
        assert candidates.dense().tobytes() == exhaustive.tobytes()
        assert np.array_equal(candidates.positions, np.arange(stack.shape[0]))
        assert np.array_equal(candidates.best(ids, 10), top_k(exhaustive, ids, 10))


def test_candidate_distances_are_the_exhaustive_ones_bit_for_bit(library):
    stack, _, queries = library
    for X in queries:
        exhaustive = score_many(stack, X)
        candidates = coarse_to_fine(stack, X, 5, params=NARROW)
        assert not candidates.exhaustive
        assert candidates.positions.size >= NARROW.candidates(5, stack.shape[0])
        assert candidates.distances.tobytes() == exhaustive[candidates.positions].tobytes()
        dense = candidates.dense()
        assert dense[candidates.positions].tobytes() == exhaustive[candidates.positions].tobytes()
        assert np.isinf(np.delete(dense, candidates.positions)).all()


def test_the_cascade_finds_the_exhaustive_top_k_on_a_generated_library(library):
    """Complete and cut queries: the exact top-10 (ids and distances), with C = 60 of 369 dictionaries and a
    64-descriptor sample of ~640."""
    stack, ids, queries = library
    found = identical = 0
    for X in queries:
        exhaustive = score_many(stack, X)
        truth = top_k(exhaustive, ids, 10)
        candidates = coarse_to_fine(stack, X, 10, params=NARROW)
        best = candidates.best(ids, 10)
        found += np.isin(truth, candidates.positions).sum()
        identical += np.array_equal(best[:3], truth[:3])
        assert np.array_equal(candidates.dense()[best], exhaustive[best])
    assert found / (10 * len(queries)) >= 0.99
    assert identical / len(queries) >= 0.95


def test_calibration_chooses_candidates_and_orders_them(library):
    stack, ids, queries = library
    X = queries[1]
    S = stack.shape[0]
    exhaustive = score_many(stack, X)
    rng = np.random.default_rng(1)
    shift = rng.normal(0.0, 0.1 * exhaustive.std(), S)
    scale = rng.uniform(0.8, 1.25, S)
    worst = int(np.argmax(exhaustive))
    shift[worst] = exhaustive.max() + 1.0  # calibrated, the worst raw match becomes the best
    candidates = coarse_to_fine(stack, X, 5, params=NARROW, shift=shift, scale=scale)
    assert worst in candidates.positions
    keys = (exhaustive - shift) / scale
    assert np.array_equal(candidates.keys, (candidates.distances - shift[candidates.positions])
                          / scale[candidates.positions])
    assert candidates.best(ids, 1)[0] == worst
    assert np.array_equal(candidates.best(ids, 5), top_k(keys, ids, 5))
    assert candidates.distances.tobytes() == exhaustive[candidates.positions].tobytes()  # distances stay raw
    # identity calibration = none, and exhaustive scoring applies it too
    plain = coarse_to_fine(stack, X, 5, params=NARROW)
    same = coarse_to_fine(stack, X, 5, params=NARROW, shift=np.zeros(S), scale=np.ones(S))
    assert np.array_equal(plain.positions, same.positions) and plain.keys.tobytes() == same.keys.tobytes()
    whole = coarse_to_fine(stack, X, 5, shift=shift, scale=scale)
    assert whole.exhaustive and np.array_equal(whole.best(ids, 5), top_k(keys, ids, 5))


@pytest.mark.parametrize(
    ("bad", "message"),
    [({"shift": 3}, "`shift` should be"), ({"scale": 0.0}, "`scale` should be"), ({"scale": -1.0}, "`scale` should be"),
     ({"shift": np.nan}, "`shift` should be")],
)
def test_bad_calibration_is_refused(library, bad, message):
    """A shift of the wrong length, a scale <= 0, a NaN: refused, naming the argument."""
    stack, _, queries = library
    S = stack.shape[0]
    arrays = {name: np.zeros(value) if name == "shift" and value == 3 else np.full(S, value)
              for name, value in bad.items()}
    with pytest.raises(ValueError, match=message):
        coarse_to_fine(stack, queries[0], 5, params=NARROW, **arrays)


def test_candidates_never_fall_below_top_k_and_cover_the_library_when_they_would_exceed_it(library):
    stack, ids, queries = library
    S, X = stack.shape[0], queries[2]
    assert all(NARROW.candidates(k, S) >= k for k in (1, 10, 100, 1000))
    rule = CascadeParams()  # max(200, 10 k, S / 1000)
    assert rule.candidates(10, 100_000) == 200 and rule.candidates(10, 1_000_000) == 1000
    assert rule.candidates(100, 10) == 1000 and rule.candidates(10, 1_000_001) == 1001
    # a top-k whose C reaches the library size is the exhaustive ranking, the same bytes
    k = -(-S // NARROW.per_result)
    candidates = coarse_to_fine(stack, X, k, params=NARROW)
    assert candidates.exhaustive and candidates.dense().tobytes() == score_many(stack, X).tobytes()
    # just below, the cascade narrows, and every result returned is exact
    k = NARROW.min_candidates // NARROW.per_result + 30
    candidates = coarse_to_fine(stack, X, k, params=NARROW)
    assert not candidates.exhaustive and candidates.positions.size >= NARROW.per_result * k
    assert np.isfinite(candidates.dense()[candidates.best(ids, k)]).all()


def test_a_query_too_small_to_sample_is_scored_exhaustively(library):
    stack, _, queries = library
    X = queries[0][:40]  # S m + C n >= S n when m = n: nothing to gain
    candidates = coarse_to_fine(stack, X, 5, params=NARROW)
    assert candidates.exhaustive and candidates.dense().tobytes() == score_many(stack, X).tobytes()


def _reference_cells(X: np.ndarray, m: int) -> np.ndarray:
    """Farthest-point centres from the row nearest the mean, each row's nearest centre: the cell of each row."""
    first = int(np.argmin(((X - X.mean(axis=0)) ** 2).sum(axis=1)))
    nearest = ((X - X[first]) ** 2).sum(axis=1)
    owner = np.zeros(len(X), dtype=np.int64)
    for j in range(1, m):
        far = int(np.argmax(nearest))
        distance = ((X - X[far]) ** 2).sum(axis=1)
        owner[distance < nearest] = j
        nearest = np.minimum(nearest, distance)
    return owner


def test_sample_query_represents_each_cell_by_its_mean_weighted_by_its_share(library):
    _, _, queries = library
    X = queries[0].astype(np.float64)
    sample = sample_query(X, 64)
    assert sample.descriptors.shape == (64, 10) and np.isclose(sample.weights.sum(), 1.0)
    owner = _reference_cells(X, 64)
    assert np.allclose(sample.weights, np.bincount(owner, minlength=64) / len(X))
    means = np.stack([X[owner == j].mean(axis=0) for j in range(64)])
    assert np.allclose(sample.descriptors, means, rtol=0, atol=1e-12)
    # the cells partition the query: the weighted sample has the query's mean
    assert np.allclose(sample.weights @ sample.descriptors, X.mean(axis=0), rtol=0, atol=1e-12)
    again = sample_query(X, 64)
    assert again.descriptors.tobytes() == sample.descriptors.tobytes()  # deterministic, to the bit
    # small queries: every row, equal weights; coinciding rows: fewer cells, exact weights
    small = sample_query(X[:10], 64)
    assert np.array_equal(small.descriptors, X[:10]) and np.allclose(small.weights, 0.1)
    repeated = sample_query(np.repeat(X[:3], 5, axis=0), 8)
    assert repeated.descriptors.shape[0] == 3 and np.allclose(repeated.weights, 1 / 3)
    assert np.allclose(np.sort(repeated.descriptors, axis=0), np.sort(X[:3], axis=0), rtol=0, atol=1e-15)


def test_a_slice_of_the_library_gets_the_same_bytes(library):
    """What a shard of the library would compute: coarse and exact scores per dictionary do not depend on which
    other dictionaries are scored with it, so per-slice candidates merge into the whole library's."""
    stack, ids, queries = library
    X = queries[4]
    sample = sample_query(X, 64)
    whole = coarse_scores(stack, sample)
    halves = [slice(0, 150), slice(150, None)]
    assert np.concatenate([coarse_scores(stack[h], sample) for h in halves]).tobytes() == whole.tobytes()
    C = NARROW.candidates(5, stack.shape[0])
    merged = []
    for h in halves:  # each slice with the whole library's C: its candidates include the whole's in that slice
        part = coarse_to_fine(stack[h], X, 5, params=dataclasses.replace(NARROW, min_candidates=C))
        merged += [(d, i) for d, i in zip(part.distances, ids[h][part.positions], strict=True)]
    best = sorted(merged, key=lambda pair: (pair[0], pair[1]))[:5]
    full = coarse_to_fine(stack, X, 5, params=NARROW)
    assert [i for _, i in best] == ids[full.best(ids, 5)].tolist()
    assert [d for d, _ in best] == full.dense()[full.best(ids, 5)].tolist()


def test_coarse_scores_with_every_descriptor_equal_eq9(library):
    stack, _, queries = library
    X = queries[0]
    exact = score_many(stack, X)
    coarse = coarse_scores(stack, QuerySample(X.astype(np.float64), np.full(len(X), 1.0 / len(X))))
    assert np.allclose(coarse, exact, rtol=1e-12, atol=0)  # other summation order: equal to rounding only


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"sample": 0}, "`sample`"), ({"min_candidates": 0}, "`min_candidates`"), ({"per_result": 1.5}, "`per_result`"),
     ({"exhaustive_up_to": -1}, "`exhaustive_up_to`"), ({"share": 2.0}, "`share`"), ({"sample": True}, "`sample`")],
)
def test_bad_cascade_params_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CascadeParams(**kwargs)


def test_bad_arguments_are_refused(library):
    stack, _, queries = library
    with pytest.raises(ValueError, match="`k` should be an int >= 1"):
        coarse_to_fine(stack, queries[0], 0)
    with pytest.raises(ValueError, match="`size` should be an int >= 1"):
        sample_query(queries[0], 0)
    with pytest.raises(ValueError, match="`descriptors` should have shape"):
        coarse_to_fine(stack, queries[0][:, :9], 5)
    with pytest.raises(ValueError, match="`weights` should be 2 finite non-negative"):
        coarse_scores(stack, QuerySample(queries[0][:2].astype(np.float64), np.array([0.5, -0.5])))
