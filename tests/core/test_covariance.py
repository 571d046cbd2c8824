"""The log-covariance of a shape's own descriptors (`sparseshape.covariance`) and its place in the fusion."""

import numpy as np
import pytest
from scipy.linalg import logm

from sparseshape.covariance import (
    RIDGE,
    covariance_distances,
    covariance_length,
    log_covariance,
    log_covariance_or_none,
    partial_distances,
)
from sparseshape.ranking import PRESET_RANKINGS, Ranking, without


def _descriptors(seed: int, n: int = 500, d: int = 6) -> np.ndarray:
    rng = np.random.default_rng(seed)
    mixing = rng.normal(size=(d, d))
    return rng.normal(size=(n, d)) @ mixing + rng.normal(size=d)


def test_the_distance_is_the_frobenius_norm_between_matrix_logarithms():
    a, b = _descriptors(0), _descriptors(1)

    def lifted(x):  # the covariance with the module's ridge on its diagonal
        c = np.cov(x, rowvar=False)
        return c + RIDGE * np.trace(c) / len(c) * np.eye(len(c))

    expected = np.linalg.norm(logm(lifted(a)) - logm(lifted(b)))
    distance = covariance_distances(log_covariance(a), log_covariance(b)[None])[0]
    assert distance == pytest.approx(expected, rel=1e-3)  # its values rounded to float16, as the index holds them
    vector = log_covariance(a)
    assert vector.shape == (covariance_length(6),) == (21,)
    np.testing.assert_array_equal(vector, vector.astype(np.float16))


def test_it_ignores_the_order_of_the_descriptors_and_a_common_offset():
    a = _descriptors(2)
    shuffled = np.random.default_rng(3).permutation(a) + 5.0
    np.testing.assert_allclose(log_covariance(shuffled), log_covariance(a), atol=1e-2)
    assert covariance_distances(log_covariance(a), log_covariance(a)[None])[0] == pytest.approx(0, abs=1e-6)


def test_descriptors_that_vary_in_fewer_directions_than_their_values_stay_finite():
    flat = np.zeros((50, 4))
    flat[:, 0] = np.linspace(0, 1, 50)  # one direction of four
    assert np.isfinite(log_covariance(flat)).all()
    assert np.isfinite(log_covariance(np.ones((10, 4)))).all()  # every descriptor alike


def test_too_few_or_non_finite_descriptors_are_refused():
    with pytest.raises(ValueError, match="at least two"):
        log_covariance(np.ones((1, 4)))
    with pytest.raises(ValueError, match="finite"):
        log_covariance(np.array([[0.0, np.nan], [1.0, 2.0]]))
    assert log_covariance_or_none(np.ones((1, 4))) is None
    with pytest.raises(ValueError, match="differ"):
        covariance_distances(np.zeros(3), np.zeros((2, 4)))


def test_the_robust_preset_fuses_it_and_leaving_a_descriptor_out_keeps_the_proportions():
    robust = PRESET_RANKINGS["robust"]
    assert robust.covariance_fusion == pytest.approx(0.2) and robust.fusion == robust.dna_fusion == 0.2
    assert robust.distribution_fusion == pytest.approx(0.2)
    no_distribution = without(robust, distribution=True)
    left = no_distribution
    assert (left.fusion, left.dna_fusion, left.covariance_fusion, left.distribution_fusion) == pytest.approx(
        (0.25, 0.25, 0.25, 0))
    no_cov = without(robust, covariance=True, distribution=True)
    assert (no_cov.fusion, no_cov.dna_fusion, no_cov.covariance_fusion) == pytest.approx((1 / 3, 1 / 3, 0))
    no_dna = without(robust, shape_dna=True)
    assert (no_dna.fusion, no_dna.dna_fusion, no_dna.covariance_fusion, no_dna.distribution_fusion) == pytest.approx(
        (0.25, 0, 0.25, 0.25))
    none_left = without(robust, shape_dna=True, covariance=True, distribution=True)
    assert (none_left.fusion, none_left.dna_fusion, none_left.covariance_fusion) == pytest.approx((0.5, 0, 0))
    assert without(robust) is robust
    assert Ranking(covariance_fusion=0.5).fuses(has_boundary=False)
    alone = Ranking(distribution_fusion=0.5)
    assert alone.fuses(has_boundary=False) and not alone.fuses(has_boundary=True)
    with pytest.raises(ValueError, match="covariance_fusion"):
        Ranking(fusion=0.5, dna_fusion=0.25, covariance_fusion=0.5)
    with pytest.raises(ValueError, match="distribution_fusion"):
        Ranking(fusion=0.5, dna_fusion=0.25, covariance_fusion=0.25, distribution_fusion=0.1)


def test_a_partial_query_is_as_far_as_the_nearer_of_a_candidates_own_and_version_covariance():
    own = np.stack([log_covariance(_descriptors(s)) for s in (4, 5)])
    versions = np.stack([log_covariance(_descriptors(6)), np.full(own.shape[1], np.nan, np.float32)])
    query = log_covariance(_descriptors(6)[:400])  # a part of candidate 0's version
    d = partial_distances(query, own, versions)
    assert d[0] == pytest.approx(covariance_distances(query, versions[:1])[0])  # its version is nearer
    assert d[0] < covariance_distances(query, own[:1])[0]
    assert d[1] == pytest.approx(covariance_distances(query, own[1:])[0])  # no version: its own


def test_partial_covariance_fusion_fuses_partial_queries_and_not_under_scope_all():
    ranking = Ranking(partial_covariance_fusion=0.25)
    assert ranking.fuses(has_boundary=True) and not ranking.fuses(has_boundary=False)
    assert PRESET_RANKINGS["robust"].partial_covariance_fusion == pytest.approx(0.25)
    with pytest.raises(ValueError, match="scope"):
        Ranking(partial_covariance_fusion=0.25, scope="all", fusion=0.5)
