"""The shape distributions the fusion reads (`sparseshape.distribution`), run in worker processes: of every
database shape, of its partial version, and of every partial query.

Apart from `sparseshape.evaluation.tasks` on purpose: the cache keys descriptors by the source of the modules that
compute them (`sparseshape.evaluation.cache`), and a global descriptor added to the fusion must not re-describe. A
partial query's cut is made again here (the cache keeps a cut's statistics, not its mesh), by the same generator
with the same seed as `tasks.query_task`'s.
"""

from __future__ import annotations

import numpy as np

from sparseshape.distribution import N_BINS, distribution_or_none
from sparseshape.errors import ShapeError
from sparseshape.evaluation.cache import StageKeys, cache_file, cut_key, entry_key, load, save
from sparseshape.evaluation.tasks import QueryJob, _Levels
from sparseshape.mesh import load_mesh
from sparseshape.pipeline import Params, partial_versions


def distribution_task(path: str, sha256: str, key: str, cache: str | None) -> np.ndarray | None:
    """The shape distribution of the mesh at ``path`` as the database task loads it, or None where it has none."""
    file = cache_file(cache, "distributions", entry_key(key, sha256))
    stored = load(file)
    if stored is not None:
        return None if stored["distribution"].size == 0 else stored["distribution"]
    try:
        mesh = load_mesh(path)
        histogram = distribution_or_none(mesh.vertices, mesh.faces)
    except ShapeError:
        histogram = None
    save(file, {"distribution": np.zeros(0, dtype=np.uint8) if histogram is None else histogram})
    return histogram


def version_distribution_task(path: str, sha256: str, params: Params, keys: StageKeys, cache: str | None) -> np.ndarray:
    """The shape distribution of the partial version of the shape at ``path`` that its dictionary learns from
    (`sparseshape.pipeline.partial_versions`, the first; the run's draw): a zero row where it has none."""
    file = cache_file(cache, "version-distributions", entry_key(keys.versions, keys.distributions, sha256))
    stored = load(file)
    if stored is not None:
        return stored["distribution"]
    histogram = None
    try:
        versions = partial_versions(load_mesh(path), params, keys.version_draw)
        histogram = distribution_or_none(versions[0].vertices, versions[0].faces) if versions else None
    except ShapeError:
        pass
    row = np.zeros(N_BINS, dtype=np.uint8) if histogram is None else histogram
    save(file, {"distribution": row})
    return row


def query_distribution_task(job: QueryJob, keys: StageKeys, cache: str | None) -> list[np.ndarray | None]:
    """The shape distribution of each strength of one source's partial queries, every piece of the cut (as uploaded to
    the service), in ``job.strengths`` order; None where the cut fails or has none."""
    levels = _Levels(job)
    out: list[np.ndarray | None] = []
    for strength in job.strengths:
        cut_id = cut_key(keys, job.sha256, job.kind, strength, job.targets, job.n_holes, job.cut_seed)
        file = cache_file(cache, "query-distributions", entry_key(keys.distributions, cut_id))
        stored = load(file)
        if stored is None:
            try:
                cut = levels.get(strength).query_mesh(keep="pieces")
                histogram = distribution_or_none(cut.vertices, cut.faces)
            except ShapeError:
                histogram = None
            stored = {"distribution": np.zeros(0, dtype=np.uint8) if histogram is None else histogram}
            save(file, stored)
        out.append(None if stored["distribution"].size == 0 else stored["distribution"])
    return out
