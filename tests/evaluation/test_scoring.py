"""The evaluation's scoring of partial queries (plain or trimmed mean) and its leave-out calibration."""

import numpy as np

from sparseshape.evaluation.run import library_calibrator
from sparseshape.evaluation.scoring import Scoring
from sparseshape.ranking import Ranking, trimmed_mean
from sparseshape.similarity import reconstruction_errors, score_many


def _unit_rows(rng, n, d):
    rows = np.abs(rng.normal(size=(n, d)))
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def test_trimmed_rows_are_each_dictionarys_trimmed_mean_and_plain_rows_eq9():
    rng = np.random.default_rng(1)
    stack = np.stack([_unit_rows(rng, 12, 10).T for _ in range(3)]).astype(np.float32)
    query = _unit_rows(rng, 40, 10).astype(np.float32)
    plain = Scoring({"ours": stack}, {"ours": 2}, "greedy").partial_rows(query)["ours"]
    np.testing.assert_array_equal(plain, score_many(stack, query, 2))
    trimmed = Scoring({"ours": stack}, {"ours": 2}, "greedy", trim=0.5).partial_rows(query)["ours"]
    expected = [trimmed_mean(reconstruction_errors(D, query, 2), 0.5) for D in stack]
    np.testing.assert_allclose(trimmed, expected)
    assert np.all(trimmed < plain)


def test_calibration_leaves_out_the_source_and_each_dictionarys_own_shape():
    rng = np.random.default_rng(2)
    complete = rng.uniform(0.1, 1.0, size=(6, 6))
    row = rng.uniform(0.1, 1.0, size=6)
    ranking = Ranking(calibration="znorm", scope="all")
    hashes = [f"{i:02x}" for i in range(6)]
    before = library_calibrator(complete, hashes, ranking)(row, 2)
    changed = complete.copy()
    changed[2, :] = 100.0  # the source's own distances
    np.fill_diagonal(changed, 100.0)  # each dictionary to its own shape
    np.testing.assert_array_equal(library_calibrator(changed, hashes, ranking)(row, 2), before)
    changed[3, 0] = 100.0  # any other shape's distance counts
    assert library_calibrator(changed, hashes, ranking)(row, 2)[0] != before[0]


def test_a_library_sample_of_n_shapes_counts_only_the_n_first_by_hash():
    rng = np.random.default_rng(3)
    complete = rng.uniform(0.1, 1.0, size=(6, 6))
    row = rng.uniform(0.1, 1.0, size=6)
    hashes = ["e", "a", "f", "b", "d", "c"]  # by hash: 1, 3, 5 first
    ranking = Ranking(calibration="znorm", sample_shapes=3)
    before = library_calibrator(complete, hashes, ranking)(row, 0)
    changed = complete.copy()
    changed[[2, 4], :] = 100.0  # outside the sample
    np.testing.assert_array_equal(library_calibrator(changed, hashes, ranking)(row, 0), before)
    changed[5, 0] = 100.0  # inside it
    assert library_calibrator(changed, hashes, ranking)(row, 0)[0] != before[0]
