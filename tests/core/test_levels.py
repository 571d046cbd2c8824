"""Histograms held as uint8 levels (`sparseshape.levels`): the index's bag-of-features columns."""

import numpy as np

from sparseshape.levels import as_stored, histogram_levels, level_histograms


def test_levels_keep_a_histogram_to_within_half_a_level_and_mark_none_with_zero():
    rng = np.random.default_rng(0)
    histograms = rng.dirichlet(np.ones(64), size=5)
    histograms[3] = np.nan  # a shape stored without one
    levels = histogram_levels(histograms)
    assert levels.dtype == np.uint8 and levels.shape == (5, 64)
    assert (levels[[0, 1, 2, 4]].max(axis=1) == 255).all() and not levels[3].any()
    back = level_histograms(levels)
    assert np.isnan(back[3]).all()
    kept = [0, 1, 2, 4]
    np.testing.assert_allclose(back[kept].sum(axis=1), 1.0)
    # each bin within half a level of the largest bin's 255
    scale = histograms[kept].max(axis=1, keepdims=True)
    assert (np.abs(levels[kept] * scale / 255 - histograms[kept]) <= scale * (0.5 / 255) + 1e-12).all()
    np.testing.assert_allclose(back[kept], levels[kept] / levels[kept].sum(axis=1, keepdims=True))
    one = as_stored(histograms[0])
    assert one.shape == (64,) and np.array_equal(one, back[0]) and as_stored(None) is None
    assert not histogram_levels(np.zeros(64)).any()  # an empty histogram is none too
