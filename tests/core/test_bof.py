"""The HKS bag-of-features of complete queries: the shipped vocabulary, invariances, validation."""

import numpy as np
import pytest
import trimesh

from sparseshape.bof import (
    HKS_TIMES,
    N_WORDS,
    Vocabulary,
    bag_of_features,
    global_features,
    hks_signature,
    l1_distances,
    load_vocabulary,
    partial_l1_distances,
    partial_shape_dna_distances,
    procedural_vocabulary,
)
from sparseshape.mesh import clean_mesh
from sparseshape.pipeline import PRESETS
from sparseshape.ranking import PRESET_RANKINGS
from tests.core.shapes import make_creature


def test_the_shipped_vocabulary_loads_with_64_words_of_six_times():
    vocabulary = load_vocabulary()
    assert vocabulary.words.shape == (N_WORDS, HKS_TIMES.size)
    assert np.isfinite(vocabulary.words).all() and 0 < vocabulary.sigma < 1
    # HKS rows are unit-norm and non-negative: so are k-means centres of them, nearly
    assert np.all(vocabulary.words >= 0)
    assert np.allclose(np.linalg.norm(vocabulary.words, axis=1), 1, atol=0.1)


@pytest.mark.slow
def test_the_generator_reproduces_the_shipped_vocabulary():
    shipped, regenerated = load_vocabulary(), procedural_vocabulary()
    assert np.allclose(regenerated.words, shipped.words, atol=1e-6)
    assert regenerated.sigma == pytest.approx(shipped.sigma, rel=1e-6)


def test_the_histogram_is_invariant_to_rotation_and_scale():
    mesh = make_creature("quadruped", pose_seed=3, subdivisions=3)
    rotation = trimesh.transformations.random_rotation_matrix(np.random.default_rng(1).random(3))[:3, :3]
    moved = clean_mesh(37.5 * mesh.vertices @ rotation.T + 4.0, mesh.faces)
    vocabulary = load_vocabulary()
    a, b = global_features(mesh, vocabulary=vocabulary), global_features(moved, vocabulary=vocabulary)
    assert a.shape == (N_WORDS,) and a.dtype == np.float32
    assert a.sum() == pytest.approx(1, abs=1e-5)
    assert np.abs(a - b).sum() < 1e-3
    # and it tells shapes apart: another body plan is much further away
    other = global_features(make_creature("tripod", pose_seed=3, subdivisions=3), vocabulary=vocabulary)
    assert np.abs(a - other).sum() > 100 * np.abs(a - b).sum()


def test_hks_signature_and_histograms_reject_bad_input():
    with pytest.raises(ValueError, match="eigenvectors"):
        hks_signature(np.zeros(5), np.zeros((10, 4)), 1.0)
    with pytest.raises(ValueError, match="area"):
        hks_signature(np.zeros(5), np.zeros((10, 5)), 0.0)
    vocabulary = load_vocabulary()
    with pytest.raises(ValueError, match="descriptors"):
        bag_of_features(np.zeros((3, 5)), vocabulary)
    with pytest.raises(ValueError, match="sigma"):
        Vocabulary(words=vocabulary.words, sigma=0.0)
    with pytest.raises(ValueError, match="differ"):
        l1_distances(np.zeros(N_WORDS), np.zeros((2, 3)))


def test_l1_distances_are_nan_for_rows_without_a_histogram():
    database = np.array([[0.5, 0.5], [np.nan, np.nan], [1.0, 0.0]])
    assert np.allclose(l1_distances(np.array([1.0, 0.0]), database), [1.0, np.nan, 0.0], equal_nan=True)


def test_partial_distances_take_the_nearer_of_a_shape_and_its_version():
    own = np.array([[1.0, 0.0], [0.5, 0.5], [0.0, 1.0]])
    versions = np.array([[0.0, 1.0], [np.nan, np.nan], [1.0, 0.0]])  # the middle candidate has no version
    query = np.array([0.0, 1.0])
    # candidate 0: its version is the query; 1: its own only; 2: its own is nearer than its version
    assert np.allclose(partial_l1_distances(query, own, versions), [0.0, 1.0, 0.0])
    weyl = 4 * np.pi * np.arange(1, 4)
    dna_own = np.stack([weyl, 2 * weyl])
    dna_versions = np.stack([np.full(3, np.nan), weyl])
    distances = partial_shape_dna_distances(weyl, dna_own, dna_versions)
    assert distances == pytest.approx([0.0, 0.0])
    assert partial_shape_dna_distances(2 * weyl, dna_own, dna_versions) == pytest.approx([np.sqrt(3), 0.0])


def test_every_preset_has_a_ranking():
    assert set(PRESET_RANKINGS) == set(PRESETS)
    assert PRESET_RANKINGS["paper"].fusion == 0
    robust = PRESET_RANKINGS["robust"]
    assert robust.fuses(has_boundary=False) and robust.scope == "complete"  # the histogram: complete queries only
    assert robust.fuses(has_boundary=True) and robust.partial_covariance_fusion > 0  # partial: the covariance alone
