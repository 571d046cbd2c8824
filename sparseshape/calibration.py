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
(``sparseshape reindex`` recomputes them). Describing the 40 shapes takes about 20 s, so the sample of the
default preset ships as package data (``data/calibration_sample.npz``, float32 rows, written by ``python -m
sparseshape.calibration``); `sample_for` returns it when its params version is the caller's, and describes the
shapes otherwise (once per process).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path

import numpy as np

from sparseshape import bof
from sparseshape.cascade import QuerySample, coarse_scores, sample_query
from sparseshape.pipeline import PRESETS, Params, describe_query
from sparseshape.ranking import calibration_stats

SAMPLE_SEED = 20261222  # not the vocabulary's seed: the sample shares no shape with the vocabulary's training set
SAMPLE_SHAPES = 40  # what `procedural_shapes` makes: 24 creatures, 8 ellipsoids, 8 tori
SAMPLE_ROWS = 256
CALIBRATION_VERSION = f"procedural-{SAMPLE_SEED}-{SAMPLE_ROWS}"
SAMPLE_FILE = "calibration_sample.npz"
SHIPPED_PRESET = "robust"  # the preset whose sample ships: the default, and the one whose ranking calibrates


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


def sample_for(params: Params) -> CalibrationSample:
    """The calibration sample under ``params``: the shipped one when it was made under the same params version and
    sample version, otherwise described now (`calibration_sample`) and kept for this process."""
    shipped = _shipped()
    if shipped is not None and shipped.params_version == params.version:
        return shipped
    return _described(params)


@cache
def _described(params: Params) -> CalibrationSample:
    return calibration_sample(params)


@cache
def _shipped() -> CalibrationSample | None:
    resource = resources.files("sparseshape").joinpath("data", SAMPLE_FILE)
    if not resource.is_file():
        return None
    with resource.open("rb") as handle, np.load(handle) as data:
        if str(data["version"]) != CALIBRATION_VERSION:
            return None
        return _from_arrays(data)


def _from_arrays(data: object) -> CalibrationSample:
    rows = np.asarray(data["rows"], dtype=np.float64)  # type: ignore[index]
    weights = np.asarray(data["weights"], dtype=np.float64)  # type: ignore[index]
    offsets = np.asarray(data["offsets"], dtype=np.int64)  # type: ignore[index]
    shapes = tuple(
        QuerySample(rows[a:b], weights[a:b]) for a, b in zip(offsets[:-1], offsets[1:], strict=True)
    )
    return CalibrationSample(str(data["params_version"]), shapes, str(data["version"]))  # type: ignore[index]


def write_sample(path: str | Path, params: Params | None = None) -> CalibrationSample:
    """Describe the procedural sample under ``params`` (default: the shipped preset) and write it to ``path``."""
    sample = calibration_sample(params or PRESETS[SHIPPED_PRESET])
    offsets = np.cumsum([0] + [rows.weights.size for rows in sample.shapes])
    np.savez_compressed(
        path,
        rows=np.concatenate([rows.descriptors for rows in sample.shapes]).astype(np.float32),
        weights=np.concatenate([rows.weights for rows in sample.shapes]),
        offsets=offsets,
        params_version=np.array(sample.params_version),
        version=np.array(sample.version),
    )
    return sample


def main(argv: list[str] | None = None) -> None:
    """``python -m sparseshape.calibration [PATH]``: rewrite the shipped sample (after a change of the sample or
    of the default preset's descriptors)."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    default = Path(__file__).with_name("data") / SAMPLE_FILE
    parser.add_argument("path", nargs="?", default=str(default))
    path = parser.parse_args(argv).path
    sample = write_sample(path)
    print(f"wrote {path}: {len(sample.shapes)} shapes, params {sample.params_version}, {sample.version}")


if __name__ == "__main__":
    main()
