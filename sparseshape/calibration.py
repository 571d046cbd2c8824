"""The calibration sample: procedural shapes every dictionary is scored against once, for hub calibration.

`sparseshape.ranking` ranks a complete query by ``(d - shift_j) / scale_j`` when the preset calibrates, the
statistics of dictionary j's distances to a sample of shapes it does not describe. Issue 13 item 4 asks for a
sample that does not depend on the order in which shapes arrive. This one does not depend on the library at all:
`SAMPLE_SHAPES` seeded procedural shapes (`sparseshape.bof.procedural_shapes`, the generator of the shipped
bag-of-features vocabulary, with another seed), described under the deployment's own `Params` as queries are,
each summarised in `SAMPLE_ROWS` weighted rows (`sparseshape.cascade.sample_query`, an estimate of eq. 9 within
the coarse stage's accuracy). A dictionary's statistics are then a function of that dictionary alone: computed
once at ingest, never recomputed when the library changes, the same on every shard.

`CALIBRATION_VERSION` names the sample (seed, shapes, rows); a change of it makes stored statistics stale
(``sparseshape reindex`` recomputes them).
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
CALIBRATION_VERSION = f"procedural-{SAMPLE_SEED}-{SAMPLE_ROWS}"


@dataclass(frozen=True)
class CalibrationSample:
    """Each sample shape's weighted rows, under one `Params.version`."""

    params_version: str
    shapes: tuple[QuerySample, ...]
    version: str = CALIBRATION_VERSION


def calibration_sample(params: Params, shapes: Sequence[object] | None = None) -> CalibrationSample:
    """Describe the sample shapes (default: the procedural ones) as queries under ``params`` (no boundary, one
    piece) and summarise each in `SAMPLE_ROWS` rows. About a second per shape; deterministic for given code."""
    meshes = bof.procedural_shapes(seed=SAMPLE_SEED) if shapes is None else list(shapes)
    rows = []
    for mesh in meshes:
        described = describe_query(mesh, params)  # type: ignore[arg-type]
        rows.append(sample_query(np.asarray(described.descriptors, dtype=np.float64), SAMPLE_ROWS))
    return CalibrationSample(params.version, tuple(rows))


def sample_distances(dictionaries: np.ndarray, sample: CalibrationSample, sparsity: int) -> np.ndarray:
    """(n_sample_shapes, S) float64: each sample shape's estimated eq. 9 distance to each dictionary."""
    return np.stack([coarse_scores(dictionaries, rows, sparsity) for rows in sample.shapes])


def dictionary_calibration(
    dictionaries: np.ndarray, sample: CalibrationSample, sparsity: int, method: str = "znorm"
) -> tuple[np.ndarray, np.ndarray]:
    """Each dictionary's ``(shift, scale)`` (S,) against the sample (`sparseshape.ranking.calibration_stats`)."""
    return calibration_stats(sample_distances(dictionaries, sample, sparsity), method)
