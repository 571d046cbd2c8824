"""Dictionaries that have seen their shape in part: a lever measured by the evaluation (issue 13, item 5).

A partial query's descriptors near its caps are unlike any complete shape's, so every library dictionary
reconstructs them about equally badly and they add noise to eq. 9. With augmentation each library shape's
dictionary is learned from its own descriptors *and* those of partial versions of itself (cut and punched by
`sparseshape.evaluation.incomplete`, described as queries are: capped, boundary excluded), so it has atoms for
what its own parts look like when the rest is missing.

No query can profit from its own source: every query is ranked with its source left out, so its source's
(augmented) dictionary never counts. The versions are cut with their own seeds (`AUGMENT_SEED_OFFSET` beyond the
run's seed), never a draw's queries, and their descriptors cached as a query's are
(`tasks.query_descriptors`; no baseline features: no baseline is augmented).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sparseshape.errors import ShapeError
from sparseshape.evaluation.cache import StageKeys, cut_key
from sparseshape.evaluation.tasks import PARTIAL_KINDS, QueryJob, _Levels, query_descriptors
from sparseshape.pipeline import Params

# The versions of a run with seed s are cut with seed s + this: never one of the draws (0, 1, 2, ...) compared.
AUGMENT_SEED_OFFSET = 1000


def parse_augment(specs: Sequence[str]) -> tuple[tuple[str, int], ...]:
    """``["cuts:2", "holes:2"]`` -> ``(("cuts", 2), ("holes", 2))``: one partial version per item, of that kind
    at that strength (1..3)."""
    parsed = []
    for spec in specs:
        kind, _, strength = spec.partition(":")
        if kind not in PARTIAL_KINDS or strength not in ("1", "2", "3"):
            raise ValueError(f"an augmentation is KIND:STRENGTH with KIND in {sorted(PARTIAL_KINDS)} and "
                             f"STRENGTH in 1..3; got {spec!r}")
        parsed.append((kind, int(strength)))
    return tuple(parsed)


def augment_task(jobs: list[QueryJob], params: Params, keys: StageKeys, cache: str | None) -> np.ndarray:
    """The descriptors of one shape's partial versions (one job each, one strength), stacked; none for a version
    that cannot be made."""
    stacked = []
    for job in jobs:
        (strength,) = job.strengths
        cut_id = cut_key(keys, job.sha256, job.kind, strength, job.targets, job.n_holes, job.cut_seed)
        try:
            described = query_descriptors(_Levels(job), strength, cut_id, params, keys, cache)
        except ShapeError:
            continue
        stacked.append(np.asarray(described["descriptors"]))
    if not stacked:
        return np.zeros((0, params.descriptor_size), dtype=np.float32)
    return np.vstack(stacked)
