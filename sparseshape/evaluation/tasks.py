"""The evaluation's units of work, run in worker processes: one database shape, or one source's partial queries.

Each task reads what it can from the cache (`sparseshape.evaluation.cache`, one key per stage) and computes and
stores the rest. A query is cut, then handed to the core with every piece: its vertices and faces through
``sparseshape.mesh.clean_mesh(keep="pieces")`` to `sparseshape.pipeline.describe_query`, which decides by
``Params.min_piece_share`` and ``Params.bridge_share`` which pieces are described, alone or joined (the largest
only when both are None), so the evaluation measures whatever the core does with a query in pieces. The
baselines, which assume one connected surface, get the largest piece. A query is scored at once against every
stack of dictionaries (`sparseshape.evaluation.scoring`), so only distance rows travel back.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from sparseshape import pipeline
from sparseshape.bof import GlobalFeatures
from sparseshape.errors import ShapeError
from sparseshape.evaluation import baselines
from sparseshape.evaluation.cache import StageKeys, cache_file, cut_key, entry_key, load, save
from sparseshape.evaluation.scoring import Scoring
from sparseshape.incomplete import PARTIAL_KINDS, IncompleteShape, incomplete_levels
from sparseshape.mesh import Mesh, load_mesh
from sparseshape.pipeline import Params, describe_query, training_descriptors, version_description


@dataclass(frozen=True)
class QueryJob:
    """One source shape and one partial kind: its strengths are cut in one pass (each from the one below)."""

    path: str
    sha256: str
    kind: str
    strengths: tuple[int, ...]
    targets: tuple[float, ...]
    n_holes: int
    cut_seed: int


def database_task(path: str, sha256: str, params: Params, keys: StageKeys, cache: str | None) -> dict[str, Any]:
    """Descriptors, dictionary and baseline features of one database shape (an ``error`` entry when it fails).

    The dictionary is `sparseshape.pipeline.describe`'s: learned from the shape's descriptors and, with
    ``params.augment``, those of its partial versions (`sparseshape.pipeline.version_descriptors`, cached).
    """
    loaded: list[Mesh] = []

    def mesh() -> Mesh:  # loaded once, and only by a stage the cache does not hold
        if not loaded:
            loaded.append(load_mesh(path))
        return loaded[0]

    try:
        described = load(cache_file(cache, "descriptors", entry_key(keys.descriptors, sha256)))
        if described is None:
            described = _describe(mesh(), params)
            save(cache_file(cache, "descriptors", entry_key(keys.descriptors, sha256)), described)
        problem = enough_descriptors(len(described["descriptors"]), params)
        if problem:
            return {"error": problem}
        training, version_rows, version_features = described["descriptors"], None, _features_entry(None)
        if params.augment is not None:
            file = cache_file(cache, "version-descriptors", entry_key(keys.versions, sha256))
            versions = load(file)
            if versions is None:
                rows, capped = version_description(mesh(), params, keys.version_draw)
                versions = {"descriptors": rows, **_features_entry(capped)}
                save(file, versions)
            version_features = versions
            version_rows = versions["descriptors"]
            training = training_descriptors(training, version_rows, params)
        learned = _learned(training, params, keys.dictionaries, cache, sha256)
        features = load(cache_file(cache, "baselines", entry_key(keys.baselines, sha256)))
        if features is None:
            features = _baseline_features(mesh(), params)
            save(cache_file(cache, "baselines", entry_key(keys.baselines, sha256)), features)
    except ShapeError as exc:
        return {"error": exc.message}
    return {
        "descriptors": described["descriptors"],
        "n_vertices": int(described["n_vertices"]),
        "dictionary": learned["dictionary"],
        "ksvd_iterations": int(learned["ksvd_iterations"]),
        "hks": features["hks"],
        "dna": features["dna"],
        "version_descriptors": version_rows,
        "version_bof": _present(version_features["capped_bof"]),
        "version_dna": _present(version_features["capped_dna"]),
        "seconds": float(described["seconds"]) + float(learned["seconds"]),
    }


def query_task(
    job: QueryJob,
    params: Params,
    keys: StageKeys,
    cache: str | None,
    scoring: Scoring,
    vocabulary: baselines.Vocabulary,
) -> list[dict[str, Any]]:
    """Every strength of one source and kind: cut, described, scored; one entry per strength (or its error)."""
    levels = _Levels(job)
    results = []
    for strength in job.strengths:
        cut_id = cut_key(keys, job.sha256, job.kind, strength, job.targets, job.n_holes, job.cut_seed)
        try:
            summary, described, features = _query_stages(levels, strength, cut_id, params, keys, cache)
        except ShapeError as exc:
            results.append({"strength": strength, "error": exc.message})
            continue
        problem = enough_descriptors(len(described["descriptors"]), params)
        if problem:
            results.append({"strength": strength, "error": problem})
            continue
        distances = scoring.partial_rows(described["descriptors"])
        results.append(
            {
                "strength": strength,
                **summary,
                "boundary_excluded": int(described["boundary_excluded"]),
                "n_descriptors": len(described["descriptors"]),
                "described_pieces": int(described["described_pieces"]),
                "distances": distances,
                "bof": baselines.bag_of_features(features["hks"], vocabulary),
                "dna": features["dna"],
                "capped_bof": _present(described["capped_bof"]),
                "capped_dna": _present(described["capped_dna"]),
            }
        )
    return results


def dictionary_task(descriptors: np.ndarray, params: Params, key: str, cache: str | None, sha256: str) -> np.ndarray:
    """The dictionary `describe` would learn from these descriptors under `params` (cached under `key`)."""
    return _learned(descriptors, params, key, cache, sha256)["dictionary"]


def learn_dictionary(descriptors: np.ndarray, params: Params) -> tuple[np.ndarray, int]:
    """`describe`'s dictionary of `describe_query`'s descriptors (`sparseshape.pipeline.learn_dictionary`), as
    ``(float32 dictionary, K-SVD iterations)``."""
    learned = pipeline.learn_dictionary(descriptors, params)
    return np.asarray(learned.dictionary, dtype=np.float32), int(learned.n_iter)


def enough_descriptors(count: int, params: Params) -> str | None:
    """`describe_query`'s refusal for fewer usable descriptors than atoms, applied to cached descriptors too.

    Descriptors are cached without ``n_atoms`` in the key (it does not change them), so the bound is checked here.
    """
    if count < params.n_atoms:
        return f"only {count} usable descriptors; at least {params.n_atoms} are needed (n_atoms)"
    return None


def _learned(descriptors: np.ndarray, params: Params, key: str, cache: str | None, sha256: str) -> dict[str, Any]:
    """The cached K-SVD result of one shape under `key` (a dictionary key), learned and stored when missing."""
    file = cache_file(cache, "dictionaries", entry_key(key, sha256))
    learned = load(file)
    if learned is None:
        started = time.perf_counter()
        dictionary, iterations = learn_dictionary(descriptors, params)
        learned = {"dictionary": dictionary, "ksvd_iterations": iterations, "seconds": time.perf_counter() - started}
        save(file, learned)
    return learned


class _Levels:
    """The cuts of one job, made on first use only (a fully cached job never loads its mesh)."""

    def __init__(self, job: QueryJob) -> None:
        self._job = job
        self._made: list[IncompleteShape] = []
        self._levels: Any = None
        self._error: ShapeError | None = None

    def get(self, strength: int) -> IncompleteShape:
        job = self._job
        if self._levels is None:
            mesh = load_mesh(job.path)
            self._levels = incomplete_levels(
                mesh,
                max(job.strengths),
                seed=job.cut_seed,
                style=PARTIAL_KINDS[job.kind],
                targets=job.targets,
                n_holes=job.n_holes,
            )
        while len(self._made) < strength:
            if self._error is not None:  # levels are nested: one that failed fails every level above it
                raise self._error
            try:
                self._made.append(next(self._levels))
            except ShapeError as exc:
                self._error = exc
                raise
        return self._made[strength - 1]


def _query_stages(
    levels: _Levels, strength: int, cut_id: str, params: Params, keys: StageKeys, cache: str | None
) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """The cut's summary, its descriptors and its baseline features: from the cache, or computed and stored."""
    files = {
        "cuts": cache_file(cache, "cuts", entry_key(keys.cuts, cut_id)),
        "baselines": cache_file(cache, "query-baselines", entry_key(keys.baselines, cut_id)),
    }
    summary, features = load(files["cuts"]), load(files["baselines"])
    described = query_descriptors(levels, strength, cut_id, params, keys, cache)
    if summary is None or features is None:
        cut = levels.get(strength)
        if summary is None:
            summary = {
                "missing_rate": cut.missing_rate,
                "pieces": cut.n_pieces,
                "outside_largest": cut.outside_largest,
                "n_vertices": len(cut.vertices),
            }
            save(files["cuts"], summary)
        if features is None:
            features = _baseline_features(cut.query_mesh(keep="largest"), params)
            save(files["baselines"], features)
    return summary, described, features


def query_descriptors(
    levels: _Levels, strength: int, cut_id: str, params: Params, keys: StageKeys, cache: str | None
) -> dict[str, Any]:
    """The cut's descriptors as `describe_query` gives them (every piece passed): from the cache, or described and
    stored."""
    file = cache_file(cache, "query-descriptors", entry_key(keys.descriptors, cut_id))
    described = load(file)
    if described is None:
        described = _describe(levels.get(strength).query_mesh(keep="pieces"), params)
        save(file, described)
    return described


def _describe(mesh: Mesh, params: Params) -> dict[str, Any]:
    started = time.perf_counter()
    query = describe_query(mesh, params)
    return {
        "descriptors": query.descriptors,
        "n_vertices": query.n_vertices,
        "boundary_excluded": query.boundary_vertices_excluded,
        "described_pieces": sum(piece.used for piece in query.pieces),
        "seconds": time.perf_counter() - started,
        **_features_entry(query.capped_features),
    }


def _features_entry(features: GlobalFeatures | None) -> dict[str, np.ndarray]:
    """A capped surface's histogram and Shape-DNA as the cache holds them: the histogram as computed (a fusion
    rounds it as the service's index does, `sparseshape.levels`), Shape-DNA rounded to float16 as the index holds
    it; empty arrays where there are none."""
    if features is None:
        return {"capped_bof": np.zeros(0, np.float32), "capped_dna": np.zeros(0, np.float16)}
    return {"capped_bof": features.histogram.astype(np.float32), "capped_dna": features.shape_dna.astype(np.float16)}


def _present(values: np.ndarray) -> np.ndarray | None:
    return None if values.size == 0 else values


def _baseline_features(mesh: Mesh, params: Params) -> dict[str, Any]:
    features = baselines.spectral_features(mesh, params.laplacian)
    return {"hks": features.hks, "dna": features.shape_dna}
