"""`sparseshape.calibration`: every dictionary's statistics come from a fixed sample, whatever the library holds."""

import numpy as np
import pytest

from sparseshape import describe, score_many
from sparseshape.calibration import calibration_sample, dictionary_calibration, library_sample, sample_distances
from sparseshape.pipeline import Params
from tests.core.shapes import make_creature_set

PARAMS = Params(preset="robust", signature="sihks", cap_holes=True, max_iter=5, n_eigenpairs=30)


@pytest.fixture(scope="module")
def library():
    shapes = make_creature_set(per_class=2, subdivisions=2)
    return np.stack([describe(mesh, PARAMS).dictionary for _, mesh in shapes]), [m for _, m in shapes]


@pytest.fixture(scope="module")
def sample(library):
    return calibration_sample(PARAMS, shapes=library[1][::2])  # small test shapes stand in for the procedural ones


def test_a_dictionarys_statistics_do_not_depend_on_the_others(library, sample):
    dictionaries, _ = library
    shift, scale = dictionary_calibration(dictionaries, sample, PARAMS.sparsity)
    alone = [dictionary_calibration(dictionaries[j : j + 1], sample, PARAMS.sparsity) for j in (4, 0)]
    np.testing.assert_allclose([alone[0][0][0], alone[1][0][0]], shift[[4, 0]], rtol=1e-12)
    np.testing.assert_allclose([alone[0][1][0], alone[1][1][0]], scale[[4, 0]], rtol=1e-12)
    distances = sample_distances(dictionaries, sample, PARAMS.sparsity)
    np.testing.assert_allclose(shift, distances.mean(axis=0))
    np.testing.assert_allclose(scale, distances.std(axis=0))
    assert (scale > 0).all()


def test_the_weighted_rows_estimate_eq9(library, sample):
    # each sample shape is summarised in SAMPLE_ROWS rows; the sum of their weighted errors estimates the mean
    # error of all its descriptors (eq. 9) -- here every test shape has fewer descriptors than that, so exactly
    dictionaries, meshes = library
    exact = np.stack([
        score_many(dictionaries, describe(mesh, PARAMS).descriptors, PARAMS.sparsity) for mesh in meshes[::2]
    ])
    np.testing.assert_allclose(sample_distances(dictionaries, sample, PARAMS.sparsity), exact, rtol=1e-6)


def test_the_sample_is_deterministic_and_versioned(library):
    again = calibration_sample(PARAMS, shapes=library[1][:2])
    once = calibration_sample(PARAMS, shapes=library[1][:2])
    for a, b in zip(again.shapes, once.shapes, strict=True):
        np.testing.assert_array_equal(a.descriptors, b.descriptors)
        np.testing.assert_array_equal(a.weights, b.weights)
    assert once.params_version == PARAMS.version


def test_the_library_sample_depends_on_content_not_order():
    hashes = ["c3", "a1", "f9", "b2", "e5"]
    np.testing.assert_array_equal(library_sample(hashes, 3), [0, 1, 3])  # a1, b2, c3
    shuffled = [hashes[i] for i in (4, 2, 0, 3, 1)]
    assert sorted(shuffled[i] for i in library_sample(shuffled, 3)) == ["a1", "b2", "c3"]
    np.testing.assert_array_equal(library_sample(hashes, 0), np.arange(5))
    np.testing.assert_array_equal(library_sample(hashes, 9), np.arange(5))

