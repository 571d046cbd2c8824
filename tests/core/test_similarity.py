"""Reconstruction errors, distance and score_many: agreement with each other and textbook OMP; validation."""

import numpy as np
import pytest

from sparseshape import sparse
from sparseshape.similarity import distance, reconstruction_errors, score_many
from sparseshape.sparse import omp_errors
from tests.core.omp_reference import positive_unit_rows, reference_omp


def unit_columns(rng, shape):
    D = rng.standard_normal(shape)
    return D / np.linalg.norm(D, axis=-2, keepdims=True)


def textbook_errors(D, X, T):
    return reference_omp(D, X, T)[1]


def with_near_duplicates(rng, S, gap):
    """Dictionaries whose atom 11 nearly repeats atom 2 and whose atom 5 nearly repeats -atom 0."""
    Ds = unit_columns(rng, (S, 10, 12))
    Ds[:, :, 11] = Ds[:, :, 2] + gap * rng.standard_normal((S, 10))
    Ds[:, :, 5] = -Ds[:, :, 0] + gap * rng.standard_normal((S, 10))
    return Ds / np.linalg.norm(Ds, axis=1, keepdims=True)


def test_reconstruction_errors_are_textbook_omp_and_distance_is_their_mean():
    rng = np.random.default_rng(0)
    D = unit_columns(rng, (10, 12))
    X = positive_unit_rows(rng, 500)
    for T in [1, 2, 3]:
        errors = reconstruction_errors(D, X, T)
        assert errors.shape == (500,) and errors.dtype == np.float64
        np.testing.assert_allclose(errors, textbook_errors(D, X, T), rtol=1e-9, atol=1e-13)
        np.testing.assert_allclose(distance(D, X, T), errors.mean(), rtol=1e-12)
        assert isinstance(distance(D, X, T), float)
    np.testing.assert_array_equal(reconstruction_errors(D, X, 2, exact=True), omp_errors(D, X, 2, exact=True))
    assert distance(D, X, 2, exact=True) <= distance(D, X, 2)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("T", [1, 2, 3])
def test_score_many_equals_a_loop_of_distance(dtype, T):
    rng = np.random.default_rng(T)
    Ds = unit_columns(rng, (37, 10, 12)).astype(dtype)
    X = positive_unit_rows(rng, 1000)
    scores = score_many(Ds, X, T)
    assert scores.shape == (37,) and scores.dtype == np.float64
    loop = np.array([distance(D, X, T) for D in Ds])
    np.testing.assert_allclose(scores, loop, rtol=1e-5)
    np.testing.assert_allclose(scores, [reconstruction_errors(D, X, T).mean() for D in Ds], rtol=1e-12)
    perm = rng.permutation(37)
    np.testing.assert_array_equal(score_many(Ds[perm], X, T), scores[perm])


def test_score_many_threaded_path_gives_the_same_bytes(monkeypatch):
    rng = np.random.default_rng(4)
    Ds = unit_columns(rng, (50, 10, 12)).astype(np.float32)
    X = positive_unit_rows(rng, 2000)
    serial = score_many(Ds, X, 2)
    monkeypatch.setattr(sparse, "SERIAL_BELOW", 0)
    assert score_many(Ds, X, 2).tobytes() == serial.tobytes()  # tasks over whole dictionaries
    assert score_many(Ds[:3], X, 2).tobytes() == serial[:3].tobytes()  # fewer dictionaries than tasks
    assert distance(Ds[7], X, 2) == serial[7]


@pytest.mark.parametrize("gap", [0.0, 1e-12, 1e-6, 1e-3])
def test_score_many_with_near_duplicate_atoms(gap):
    rng = np.random.default_rng(1)
    Ds = with_near_duplicates(rng, 12, gap)
    X = np.vstack([positive_unit_rows(rng, 300), Ds[0, :, 2], Ds[0, :, 11], np.zeros(10)])
    for T in [1, 2, 3]:
        scores = score_many(Ds, X, T)
        assert np.isfinite(scores).all()
        np.testing.assert_allclose(scores, [distance(D, X, T) for D in Ds], rtol=1e-5)
        np.testing.assert_allclose(
            scores[:3], [textbook_errors(D, X, T).mean() for D in Ds[:3]], rtol=1e-5, atol=1e-12
        )


def test_score_many_handles_float32_descriptors_zero_rows_and_block_edges():
    rng = np.random.default_rng(2)
    Ds = unit_columns(rng, (5, 10, 12)).astype(np.float32)
    for n in [1, 127, 128, 129, 300]:
        X = positive_unit_rows(rng, n).astype(np.float32)
        X[0] = 0.0
        np.testing.assert_allclose(
            score_many(Ds, X, 2), [textbook_errors(D.astype(np.float64), X.astype(np.float64), 2).mean()
                                   for D in Ds], rtol=1e-9, atol=1e-15)
    assert score_many(Ds[:0], positive_unit_rows(rng, 10), 2).shape == (0,)


@pytest.mark.parametrize(
    ("dictionaries", "descriptors", "sparsity", "message"),
    [
        (np.ones((10, 12), np.float32), np.ones((3, 10)), 2, r"\(10, 12\)"),
        (np.ones((4, 10, 12), np.float32), np.ones((3, 9)), 2, r"\(3, 9\)"),
        (np.ones((4, 10, 12), np.float32), np.ones((0, 10)), 2, r"\(0, 10\)"),
        (np.ones((4, 10, 12), np.int64), np.ones((3, 10)), 2, "int64"),
        (np.ones((4, 10, 12), np.float32), np.ones((3, 10)), 13, "got 13"),
        (np.full((4, 10, 12), np.nan, np.float32), np.ones((3, 10)), 2, "NaN"),
    ],
)
def test_score_many_validates_its_inputs(dictionaries, descriptors, sparsity, message):
    with pytest.raises(ValueError, match=message):
        score_many(dictionaries, descriptors, sparsity)


def test_distance_and_errors_validate_their_inputs():
    D = np.ones((10, 12))
    with pytest.raises(ValueError, match=r"\(3, 9\)"):
        distance(D, np.ones((3, 9)))
    with pytest.raises(ValueError, match=r"\(0, 10\)"):
        distance(D, np.ones((0, 10)))
    with pytest.raises(ValueError, match=r"\(0, 10\)"):
        distance(D, np.ones((0, 10)), exact=True)
    with pytest.raises(ValueError, match=r"\(12,\)"):
        distance(np.ones(12), np.ones((3, 10)))
    with pytest.raises(ValueError, match="sparsity=3"):
        reconstruction_errors(D, np.ones((3, 10)), 3, exact=True)

