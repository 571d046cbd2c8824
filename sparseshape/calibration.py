"""Calibration samples for hub calibration (`sparseshape.ranking`), as the evaluation measures them.

`sparseshape.ranking` can rank a query by ``(d - shift_j) / scale_j``, the statistics of dictionary j's distances
to a sample of shapes it does not describe. Issue 13 item 4 asks for a sample that does not depend on the order in
which shapes arrive; two such samples are here, both measured by ``sparseshape evaluate`` and neither adopted
(docs/evaluation.md, "Hub calibration with an order-independent sample"):

- `library_sample`: the library shapes first in the order of their content hash (a function of what the library
  holds, not of when it arrived);
- `calibration_sample`: `SAMPLE_SHAPES` seeded procedural shapes (`sparseshape.bof.procedural_shapes`, the
  generator of the shipped bag-of-features vocabulary, with another seed), described under the caller's `Params`
  as queries are, each summarised in `SAMPLE_ROWS` weighted rows (`sparseshape.cascade.sample_query`), so that
  a dictionary's statistics are a function of that dictionary alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sparseshape import bof
from sparseshape.cascade import QuerySample, coarse_scores, sample_query
from sparseshape.pipeline import Params, describe_query
from sparseshape.ranking import calibration_stats

SAMPLE_SEED = 20261222  # not the vocabulary's seed: the sample shares no shape with the vocabulary's training set
SAMPLE_SHAPES = 40  # what `procedural_shapes` makes: 24 creatures, 8 ellipsoids, 8 tori
SAMPLE_ROWS = 256


@dataclass(frozen=True)
class CalibrationSample:
    """Each sample shape's weighted rows, under one `Params.version`."""

    params_version: str
    shapes: tuple[QuerySample, ...]


def calibration_sample(params: Params, shapes: Sequence[object] | None = None) -> CalibrationSample:
    """Describe the sample shapes (default: the procedural ones) as queries under ``params`` and summarise each in
    `SAMPLE_ROWS` rows. About a second per shape of the default; deterministic for given code."""
    meshes = bof.procedural_shapes(seed=SAMPLE_SEED) if shapes is None else list(shapes)
    rows = []
    for mesh in meshes:
        described = describe_query(mesh, params)  # type: ignore[arg-type]
        rows.append(sample_query(np.asarray(described.descriptors, dtype=np.float64), SAMPLE_ROWS))
    return CalibrationSample(params.version, tuple(rows))


def library_sample(hashes: Sequence[str], size: int) -> np.ndarray:
    """Positions of the library shapes in the calibration sample: the ``size`` first by content hash (all when
    ``size`` is 0 or the library is smaller). The content hash, not an id or an arrival time: the same library
    gives the same sample whatever order its shapes arrived in."""
    order = np.argsort(np.asarray(hashes, dtype=object), kind="stable")
    return np.sort(order if size <= 0 else order[:size])


def sample_distances(dictionaries: np.ndarray, sample: CalibrationSample, sparsity: int) -> np.ndarray:
    """(n_sample_shapes, S) float64: each sample shape's estimated eq. 9 distance to each dictionary."""
    return np.stack([coarse_scores(dictionaries, rows, sparsity) for rows in sample.shapes])


def dictionary_calibration(
    dictionaries: np.ndarray, sample: CalibrationSample, sparsity: int, method: str = "znorm"
) -> tuple[np.ndarray, np.ndarray]:
    """Each dictionary's ``(shift, scale)`` (S,) against the sample (`sparseshape.ranking.calibration_stats`)."""
    return calibration_stats(sample_distances(dictionaries, sample, sparsity), method)
