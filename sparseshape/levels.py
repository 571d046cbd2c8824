"""Histograms held as uint8 levels, the largest bin at 255: how the service's index holds the bag-of-features
histograms (`sparseshape.bof`; a quarter of float32) and how the shape distributions are made
(`sparseshape.distribution`). A query's histogram is rounded the same way before it is compared with them, so that a
stored shape's mesh uploaded as a query ranks as its /similar does, and the evaluation rounds its histograms alike.

Levels keep a histogram's shape and drop its scale; a comparison reads them back as rows summing to 1
(`level_histograms`). An all-zero row stands for "none stored" (a histogram has a largest bin, which is 255).
"""

from __future__ import annotations

from typing import overload

import numpy as np


def histogram_levels(histograms: np.ndarray) -> np.ndarray:
    """Each row (or the one histogram) scaled to 255 at its largest bin and rounded: uint8 of the same shape; a NaN
    or all-zero row gives a zero row (none)."""
    h = np.asarray(histograms, dtype=np.float64)
    rows = np.atleast_2d(h)
    with np.errstate(invalid="ignore", divide="ignore"):
        scaled = rows * (255.0 / rows.max(axis=1, keepdims=True))
    levels = np.where(np.isfinite(scaled).all(axis=1, keepdims=True), np.round(scaled), 0).astype(np.uint8)
    return levels.reshape(h.shape)


def level_histograms(levels: np.ndarray) -> np.ndarray:
    """Rows of levels read back as histograms summing to 1, float64 of the same shape; a zero row gives a NaN row
    (no histogram stored), which a fusion leaves out as it does a missing one."""
    counts = np.asarray(levels, dtype=np.float64)
    rows = np.atleast_2d(counts)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = rows / rows.sum(axis=1, keepdims=True)
    return out.reshape(counts.shape)


@overload
def as_stored(histogram: np.ndarray) -> np.ndarray: ...


@overload
def as_stored(histogram: None) -> None: ...


def as_stored(histogram: np.ndarray | None) -> np.ndarray | None:
    """A histogram as it is compared once held: `level_histograms` of its `histogram_levels`; None stays None."""
    return None if histogram is None else level_histograms(histogram_levels(histogram))
