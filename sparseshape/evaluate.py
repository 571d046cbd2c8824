"""Offline retrieval evaluation on a labelled folder: the paper's tables for ours and the two baselines.

A dataset folder holds ``labels.csv`` (columns ``file,class``; more columns are ignored) and ``meshes/`` (the
files named in ``file``). `run_evaluation` describes every mesh as a database shape (cached on disk by the
file's sha256 and ``Params.version``), cuts incomplete queries from a seeded choice of shapes
(``queries_per_class`` per class, strengths 1..3, see `sparseshape.incomplete`), ranks the database for every
query with ours (sparse reconstruction error, eq. 9), HKS bag-of-features and Shape-DNA, and measures:

* Top-3 / Top-5 hit rates per strength and cumulatively (the paper's Table 2 rows "1, <= 2, <= 3"), with the
  query's own complete version in the database (the paper's Dataset 2) and without it ("leave-one-out", the
  paper's Dataset 3 situation);
* complete-shape retrieval, every database shape querying the others: NN, FT, ST, E, DCG (Table 4);
* optionally, hit rates versus sparsity T and dictionary size K (Table 7, Fig. 8).

This module imports only the numeric stack; rendering the plot imports matplotlib inside `write_plot`, and the
progress bar is the caller's (``progress`` callback).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import platform
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from sparseshape import baselines, metrics
from sparseshape.errors import ShapeError
from sparseshape.incomplete import DEFAULT_TARGETS, make_incomplete
from sparseshape.mesh import load_mesh
from sparseshape.pipeline import Params, describe, describe_query

# Bump when the cached content of a stage changes meaning (cuts, baseline features, file layout).
CACHE_REVISION = 1
# Core modules whose source is hashed into the cache key: editing any of them (a solver fix, say) invalidates
# cached descriptors and dictionaries even when Params.version, which only tracks parameters, is unchanged.
CODE_MODULES = (
    "mesh",
    "spectrum",
    "descriptors",
    "capping",
    "pipeline",
    "sparse",
    "incomplete",
    "baselines",
    "evaluate",
)
METHODS = ("ours", "hks_bof", "shape_dna")
METHOD_NAMES = {"ours": "Ours", "hks_bof": "HKS-BoF", "shape_dna": "Shape-DNA"}
MODES = ("with_original", "leave_one_out")
TOP_KS = (3, 5)
SWEEP_SPARSITIES = (1, 2, 3, 4, 6, 8)
SWEEP_ATOMS = (12, 24, 48)

Progress = Callable[[str, int, int], None]


@dataclass
class EvaluationReport:
    """Everything one evaluation measured; plain data, so ``as_dict`` is its JSON.

    ``incomplete[method][mode]`` is a list of rows ``{"strengths": "1" | "<=2" ..., "top3", "top5",
    "n_queries", "missing_rate"}``; ``complete[method]`` holds NN/FT/ST/E/DCG; ``sweep`` is a list of
    ``{"n_atoms", "sparsity", "rows": {mode: [...]}}``; ``queries`` has one entry per incomplete query
    with the rank of the first same-class result for every method and mode.
    """

    dataset: str
    folder: str
    n_shapes: int
    classes: dict[str, int]
    params: dict[str, Any]
    params_version: str
    settings: dict[str, Any]
    missing_rates: dict[str, dict[str, float]]
    incomplete: dict[str, dict[str, list[dict[str, Any]]]]
    per_class: dict[str, dict[str, float]]
    complete: dict[str, dict[str, float]]
    sweep: list[dict[str, Any]]
    sweep_note: str
    queries: list[dict[str, Any]]
    failures: list[dict[str, str]]
    timings: dict[str, float]
    versions: dict[str, str]
    command: str = ""
    created: str = ""
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvaluationReport:
        return cls(**data)


@dataclass(frozen=True)
class _Shape:
    file: str
    label: str
    path: Path
    sha256: str


def read_dataset(folder: str | Path) -> list[tuple[str, str]]:
    """``(file, class)`` rows of ``folder/labels.csv``; raises ValueError on a missing column or file."""
    folder = Path(folder)
    labels = folder / "labels.csv"
    if not labels.is_file():
        raise ValueError(f"{labels} does not exist: a dataset folder needs labels.csv (file,class) and meshes/")
    with labels.open(newline="") as handle:
        reader = csv.DictReader(handle)
        if reader.fieldnames is None or not {"file", "class"} <= set(reader.fieldnames):
            raise ValueError(f"{labels} must have the columns file,class; found {reader.fieldnames}")
        rows = [(row["file"].strip(), row["class"].strip()) for row in reader if row["file"].strip()]
    missing = [file for file, _ in rows if not (folder / "meshes" / file).is_file()]
    if missing:
        raise ValueError(f"{len(missing)} meshes named in {labels} are missing from meshes/, e.g. {missing[0]}")
    if not rows:
        raise ValueError(f"{labels} lists no meshes")
    return rows


def run_evaluation(
    folder: str | Path,
    params: Params | None = None,
    *,
    queries_per_class: int = 3,
    strengths: Sequence[int] = (1, 2, 3),
    targets: Sequence[float] = DEFAULT_TARGETS,
    style: str = "parts",
    seed: int = 0,
    workers: int = 1,
    cache_dir: str | Path | None = ".eval-cache",
    sweep: bool = True,
    sweep_sparsities: Sequence[int] = SWEEP_SPARSITIES,
    sweep_atoms: Sequence[int] = SWEEP_ATOMS,
    sweep_classes: int | None = None,
    sweep_max_iter: int | None = None,
    complete: bool = True,
    progress: Progress | None = None,
) -> EvaluationReport:
    """Evaluate retrieval on a labelled folder; see the module docstring for what is measured.

    Parameters
    ----------
    folder : str or Path
        Holds ``labels.csv`` and ``meshes/``.
    params : Params, optional
        The method's parameters (default: the ``paper`` preset). The baselines have their own fixed settings
        (`sparseshape.baselines`).
    queries_per_class : int
        Complete shapes per class (seeded choice) from which incomplete queries are cut, one per strength.
    strengths, targets, style
        Passed to `sparseshape.incomplete.make_incomplete`; ``targets[k-1]`` is strength k's missing rate.
    seed : int
        Chooses the query shapes and their cuts.
    workers : int
        Processes (each with BLAS and numba pinned to one thread); 1 runs everything in this process.
    cache_dir : str or Path or None
        Where descriptors, dictionaries, cuts and baseline features are kept between runs (keyed by the mesh
        file's sha256 and the parameters' version); None disables caching.
    sweep : bool
        Also measure hit rates for ``sparsity in sweep_sparsities`` (at ``params.n_atoms``) and ``n_atoms in
        sweep_atoms`` (at ``params.sparsity``): one more K-SVD per database shape per setting.
    sweep_classes : int, optional
        Run the sweep on a seeded subset of this many classes only (database and queries), to save time.
    sweep_max_iter : int, optional
        K-SVD iterations in the sweep (default ``params.max_iter``); every sweep setting, the default one
        included, is then trained with it, so the sweep's rows stay comparable with each other.
    complete : bool
        Also measure complete-shape retrieval (every database shape as a query).
    progress : callable, optional
        ``progress(stage, done, total)`` after each unit of work.

    Returns
    -------
    EvaluationReport
    """
    params = params or Params()
    folder = Path(folder)
    started_all = time.perf_counter()
    notify = progress or (lambda stage, done, total: None)
    cache = Path(cache_dir) if cache_dir is not None else None
    rows = read_dataset(folder)
    shapes = [_Shape(file, label, folder / "meshes" / file, _sha256(folder / "meshes" / file)) for file, label in rows]
    timings: dict[str, float] = {}
    failures: list[dict[str, str]] = []
    code = code_digest()
    if cache is not None:
        cache = cache / code

    with _executor(workers) as pool:
        # 1. database
        started = time.perf_counter()
        tasks = [(str(s.path), params, _str(cache), s.sha256) for s in shapes]
        results = _run(pool, _database_task, tasks, "database", notify)
        timings["database"] = time.perf_counter() - started
        database: list[tuple[_Shape, dict[str, Any]]] = []
        for shape, result in zip(shapes, results, strict=True):
            if "error" in result:
                failures.append({"file": shape.file, "stage": "database", "error": result["error"]})
            else:
                database.append((shape, result))
        if len(database) < 2:
            raise ValueError(f"only {len(database)} database shapes could be described; see failures: {failures}")
        db_labels = [s.label for s, _ in database]
        dictionaries = np.stack([r["dictionary"] for _, r in database]).astype(np.float32)

        # 2. incomplete queries
        started = time.perf_counter()
        sources = _choose_sources(db_labels, queries_per_class, seed)
        query_tasks = [
            (
                str(database[i][0].path),
                params,
                _str(cache),
                database[i][0].sha256,
                tuple(strengths),
                tuple(targets),
                style,
                _cut_seed(seed, i),
            )
            for i in sources
        ]
        query_results = _run(pool, _query_task, query_tasks, "queries", notify)
        queries: list[dict[str, Any]] = []
        for i, result in zip(sources, query_results, strict=True):
            shape = database[i][0]
            if "error" in result:
                failures.append({"file": shape.file, "stage": "queries", "error": result["error"]})
                continue
            for cut in result["cuts"]:
                if "error" in cut:
                    failures.append(
                        {
                            "file": shape.file,
                            "stage": f"query strength {cut['strength']}",
                            "error": cut["error"],
                        }
                    )
                    continue
                queries.append(dict(cut, source=i, file=shape.file, label=shape.label))
        timings["queries"] = time.perf_counter() - started
        if not queries:
            raise ValueError(f"no incomplete query could be made; see failures: {failures}")

        # 3. distances
        started = time.perf_counter()
        distances = {
            "ours": _score(pool, dictionaries, [q["descriptors"] for q in queries], params, "scoring queries", notify)
        }
        vocabulary = baselines.learn_vocabulary([r["hks"] for _, r in database], seed=seed)
        db_bof = np.stack([baselines.bag_of_features(r["hks"], vocabulary) for _, r in database])
        db_dna = np.stack([r["dna"] for _, r in database])
        query_bof = np.stack([baselines.bag_of_features(q["hks"], vocabulary) for q in queries])
        distances["hks_bof"] = baselines.l1_distances(query_bof, db_bof)
        distances["shape_dna"] = baselines.shape_dna_distances(np.stack([q["dna"] for q in queries]), db_dna)
        timings["scoring"] = time.perf_counter() - started

        query_labels = [q["label"] for q in queries]
        query_strengths = np.array([q["strength"] for q in queries])
        leave_out = np.zeros((len(queries), len(database)), dtype=bool)
        leave_out[np.arange(len(queries)), [q["source"] for q in queries]] = True
        missing = np.array([q["missing_rate"] for q in queries])
        incomplete = {
            method: {
                mode: _hit_rows(
                    distances[method],
                    db_labels,
                    query_labels,
                    query_strengths,
                    missing,
                    leave_out if mode == "leave_one_out" else None,
                    strengths,
                )
                for mode in MODES
            }
            for method in METHODS
        }
        per_class = _per_class(distances["ours"], db_labels, query_labels, query_strengths, leave_out, strengths)
        query_details = _query_details(queries, distances, db_labels, leave_out, database)

        # 4. complete shapes
        complete_scores: dict[str, dict[str, float]] = {}
        if complete:
            started = time.perf_counter()
            own = _score(pool, dictionaries, [r["descriptors"] for _, r in database], params, "complete", notify)
            complete_scores["ours"] = metrics.retrieval_scores(own, db_labels).as_dict()
            complete_scores["hks_bof"] = metrics.retrieval_scores(
                baselines.l1_distances(db_bof, db_bof), db_labels
            ).as_dict()
            complete_scores["shape_dna"] = metrics.retrieval_scores(
                baselines.shape_dna_distances(db_dna, db_dna), db_labels
            ).as_dict()
            timings["complete"] = time.perf_counter() - started

        # 5. sweep
        sweep_rows: list[dict[str, Any]] = []
        sweep_note = "not run"
        if sweep:
            started = time.perf_counter()
            sweep_rows, sweep_note = _sweep(
                pool,
                params,
                database,
                queries,
                query_labels,
                query_strengths,
                missing,
                strengths,
                sweep_sparsities,
                sweep_atoms,
                sweep_classes,
                sweep_max_iter,
                seed,
                cache,
                notify,
            )
            timings["sweep"] = time.perf_counter() - started

    timings["total"] = time.perf_counter() - started_all
    timings["describe_mean_per_shape"] = float(np.mean([r["seconds"] for _, r in database]))
    classes: dict[str, int] = {}
    for label in db_labels:
        classes[label] = classes.get(label, 0) + 1
    return EvaluationReport(
        dataset=folder.resolve().name,
        folder=str(folder),
        n_shapes=len(database),
        classes=classes,
        params=params.as_dict(),
        params_version=params.version,
        settings={
            "queries_per_class": queries_per_class,
            "n_queries": len(queries),
            "strengths": list(strengths),
            "targets": list(targets),
            "style": style,
            "seed": seed,
            "workers": workers,
            "hks_bof": {
                "times": baselines.HKS_TIMES.tolist(),
                "eigenpairs": baselines.N_EIGENPAIRS,
                "words": baselines.N_WORDS,
                "assignment": "soft (Gaussian, sigma = median nearest-word distance), L1 distance",
                "scale": "unit surface area",
            },
            "shape_dna": {"eigenvalues": baselines.N_SHAPE_DNA, "distance": "Euclidean, Weyl-normalised"},
        },
        missing_rates=_missing_summary(query_strengths, missing, strengths),
        incomplete=incomplete,
        per_class=per_class,
        complete=complete_scores,
        sweep=sweep_rows,
        sweep_note=sweep_note,
        queries=query_details,
        failures=failures,
        timings=timings,
        versions=dict(software_versions(), core=code),
        created=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    )


# ----------------------------------------------------------------------------------------------------
# workers


def _limit_threads() -> None:
    """Process initializer: one BLAS thread and one numba thread per worker process."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(name, "1")  # this child's own environment, before numba starts its threads
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:  # threadpoolctl is a service dependency; without it only numba is limited
        pass
    import numba

    numba.set_num_threads(1)


class _Inline(Executor):
    """An executor that runs each call at once in this process (``workers=1``)."""

    def submit(self, fn, /, *args, **kwargs):  # type: ignore[override]
        from concurrent.futures import Future

        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller through the future
            future.set_exception(exc)
        return future


def _executor(workers: int) -> Executor:
    if workers <= 1:
        return _Inline()
    import multiprocessing

    # The children limit their pools in `_limit_threads`; setting NUMBA_NUM_THREADS in this process's environment
    # instead would make numba raise at its next compile here once its threads have started.
    return ProcessPoolExecutor(
        max_workers=workers, mp_context=multiprocessing.get_context("spawn"), initializer=_limit_threads
    )


def _run(pool: Executor, fn: Callable[..., Any], tasks: list[tuple], stage: str, notify: Progress) -> list[Any]:
    futures = [pool.submit(fn, *task) for task in tasks]
    notify(stage, 0, len(futures))
    results: list[Any] = [None] * len(futures)
    pending = dict(enumerate(futures))
    done_count = 0
    from concurrent.futures import FIRST_COMPLETED, wait

    while pending:
        finished, _ = wait(list(pending.values()), return_when=FIRST_COMPLETED)
        for index in [i for i, f in pending.items() if f in finished]:
            results[index] = pending.pop(index).result()
            done_count += 1
            notify(stage, done_count, len(futures))
    return results


def _database_task(path: str, params: Params, cache: str | None, sha: str) -> dict[str, Any]:
    file = _cache_file(cache, params.version, "database", sha)
    cached = _load(file)
    if cached is not None:
        return cached
    started = time.perf_counter()
    try:
        mesh = load_mesh(path)
        description = describe(mesh, params)
        features = baselines.spectral_features(mesh, params.laplacian)
    except ShapeError as exc:
        return {"error": exc.message}
    result = {
        "descriptors": description.descriptors,
        "dictionary": description.dictionary,
        "hks": features.hks,
        "dna": features.shape_dna,
        "n_vertices": mesh.n_vertices,
        "ksvd_iterations": description.ksvd_iterations or 0,
        "seconds": time.perf_counter() - started,
    }
    _save(file, result)
    return result


def _query_task(
    path: str,
    params: Params,
    cache: str | None,
    sha: str,
    strengths: tuple[int, ...],
    targets: tuple[float, ...],
    style: str,
    cut_seed: int,
) -> dict[str, Any]:
    try:
        mesh = load_mesh(path)
    except ShapeError as exc:
        return {"error": exc.message}
    cuts = []
    for strength in strengths:
        key = _key(sha, strength, targets, style, cut_seed)
        file = _cache_file(cache, params.version, "queries", key)
        cached = _load(file)
        if cached is not None:
            cuts.append(cached)
            continue
        try:
            cut = make_incomplete(mesh, strength, seed=cut_seed, style=style, targets=targets)
            description = describe_query(cut.mesh, params)
            features = baselines.spectral_features(cut.mesh, params.laplacian)
        except ShapeError as exc:
            cuts.append({"strength": strength, "error": exc.message})
            continue
        result = {
            "strength": strength,
            "missing_rate": cut.missing_rate,
            "descriptors": description.descriptors,
            "hks": features.hks,
            "dna": features.shape_dna,
            "n_vertices": cut.mesh.n_vertices,
            "boundary_excluded": description.boundary_vertices_excluded,
        }
        _save(file, result)
        cuts.append(result)
    return {"cuts": cuts}


def _dictionary_task(descriptors: np.ndarray, params: Params, cache: str | None, sha: str) -> np.ndarray:
    """The dictionary `describe` would learn from these descriptors under `params` (same K-SVD call)."""
    from sparseshape.sparse import ksvd

    file = _cache_file(cache, params.version, "dictionaries", sha)
    cached = _load(file)
    if cached is not None:
        return cached["dictionary"]
    learned = ksvd(
        np.asarray(descriptors, dtype=np.float64),
        n_atoms=params.n_atoms,
        sparsity=params.sparsity,
        max_iter=params.max_iter,
        tol=params.tolerance,
        seed=params.seed,
    )
    dictionary = np.asarray(learned.dictionary, dtype=np.float32)
    _save(file, {"dictionary": dictionary})
    return dictionary


def _score_task(dictionaries: np.ndarray, descriptor_sets: list[np.ndarray], sparsity: int, coding: str) -> np.ndarray:
    """Rows of eq. 9 distances: one per descriptor set, one column per dictionary."""
    if coding == "exact":
        from sparseshape.similarity import distance

        return np.array(
            [[distance(D, d, sparsity, exact=True) for D in dictionaries] for d in descriptor_sets],
            dtype=np.float64,
        )
    from sparseshape.similarity import score_many

    return np.stack([score_many(dictionaries, d, sparsity) for d in descriptor_sets])


def _score(
    pool: Executor,
    dictionaries: np.ndarray,
    descriptor_sets: list[np.ndarray],
    params: Params,
    stage: str,
    notify: Progress,
) -> np.ndarray:
    chunk = max(1, min(8, len(descriptor_sets) // 16 or 1))
    tasks = [
        (dictionaries, descriptor_sets[i : i + chunk], params.sparsity, params.coding)
        for i in range(0, len(descriptor_sets), chunk)
    ]
    return np.vstack(_run(pool, _score_task, tasks, stage, notify))


# ----------------------------------------------------------------------------------------------------
# measures


def _hit_rows(
    distances: np.ndarray,
    db_labels: list[str],
    query_labels: list[str],
    query_strengths: np.ndarray,
    missing: np.ndarray,
    exclude: np.ndarray | None,
    strengths: Sequence[int],
) -> list[dict[str, Any]]:
    rankings = metrics.rank_labels(distances, db_labels, exclude)
    rows = []
    groups = [(str(s), query_strengths == s) for s in strengths]
    groups += [(f"<={s}", query_strengths <= s) for s in strengths if s > min(strengths)]
    for name, mask in groups:
        index = np.flatnonzero(mask)
        if not len(index):
            continue
        picked = [rankings[i] for i in index]
        labels = [query_labels[i] for i in index]
        row: dict[str, Any] = {"strengths": name, "n_queries": int(len(index))}
        for k in TOP_KS:
            row[f"top{k}"] = metrics.top_k_hit_rate(picked, labels, k)
        row["missing_rate"] = float(np.mean(missing[index]))
        rows.append(row)
    return rows


def _per_class(
    distances: np.ndarray,
    db_labels: list[str],
    query_labels: list[str],
    query_strengths: np.ndarray,
    leave_out: np.ndarray,
    strengths: Sequence[int],
) -> dict[str, dict[str, float]]:
    """Ours, leave-one-out Top-3 per class and strength."""
    rankings = metrics.rank_labels(distances, db_labels, leave_out)
    table: dict[str, dict[str, float]] = {}
    for label in sorted(set(query_labels)):
        table[label] = {}
        for s in strengths:
            index = [i for i, q in enumerate(query_labels) if q == label and query_strengths[i] == s]
            if index:
                table[label][str(s)] = metrics.top_k_hit_rate([rankings[i] for i in index], [label] * len(index), 3)
    return table


def _first_hit_rank(distances: np.ndarray, db_labels: list[str], label: str, exclude: np.ndarray | None) -> int:
    order = np.argsort(distances, kind="stable")
    if exclude is not None:
        order = order[~exclude[order]]
    hits = np.flatnonzero(np.asarray(db_labels)[order] == label)
    return int(hits[0]) + 1 if len(hits) else -1


def _query_details(
    queries: list[dict[str, Any]],
    distances: dict[str, np.ndarray],
    db_labels: list[str],
    leave_out: np.ndarray,
    database: list[tuple[_Shape, dict[str, Any]]],
) -> list[dict[str, Any]]:
    details = []
    for i, q in enumerate(queries):
        entry: dict[str, Any] = {
            "file": q["file"],
            "class": q["label"],
            "strength": int(q["strength"]),
            "missing_rate": round(float(q["missing_rate"]), 4),
            "n_vertices": int(q["n_vertices"]),
        }
        for method in METHODS:
            entry[f"{method}_rank"] = _first_hit_rank(distances[method][i], db_labels, q["label"], None)
            entry[f"{method}_rank_loo"] = _first_hit_rank(distances[method][i], db_labels, q["label"], leave_out[i])
        order = np.argsort(distances["ours"][i], kind="stable")
        order = order[~leave_out[i][order]]
        entry["ours_top5_loo"] = [database[j][0].label for j in order[:5]]
        details.append(entry)
    return details


def _missing_summary(
    query_strengths: np.ndarray, missing: np.ndarray, strengths: Sequence[int]
) -> dict[str, dict[str, float]]:
    summary = {}
    for s in strengths:
        values = missing[query_strengths == s]
        if len(values):
            summary[str(s)] = {
                "mean": float(values.mean()),
                "min": float(values.min()),
                "max": float(values.max()),
                "n": int(len(values)),
            }
    return summary


def _sweep(
    pool: Executor,
    params: Params,
    database: list[tuple[_Shape, dict[str, Any]]],
    queries: list[dict[str, Any]],
    query_labels: list[str],
    query_strengths: np.ndarray,
    missing: np.ndarray,
    strengths: Sequence[int],
    sparsities: Sequence[int],
    atoms: Sequence[int],
    n_classes: int | None,
    max_iter: int | None,
    seed: int,
    cache: Path | None,
    notify: Progress,
) -> tuple[list[dict[str, Any]], str]:
    labels = sorted({s.label for s, _ in database})
    if n_classes is not None and n_classes < len(labels):
        rng = np.random.default_rng([seed, 7])
        labels = sorted(rng.choice(labels, size=n_classes, replace=False).tolist())
        note = f"on {n_classes} of {len({s.label for s, _ in database})} classes ({', '.join(labels)})"
    else:
        note = "on the whole database"
    max_iter = max_iter or params.max_iter
    if max_iter != params.max_iter:
        note += f", K-SVD {max_iter} iterations for every setting (the main tables use {params.max_iter})"
    keep_db = [i for i, (s, _) in enumerate(database) if s.label in labels]
    keep_q = [i for i, q in enumerate(queries) if q["label"] in labels]
    settings = [(params.n_atoms, t) for t in sparsities if t <= min(params.n_atoms, params.n_times)]
    settings += [(k, params.sparsity) for k in atoms if (k, params.sparsity) not in settings]
    rows = []
    db_labels = [database[i][0].label for i in keep_db]
    leave_out = np.zeros((len(keep_q), len(keep_db)), dtype=bool)
    position = {db: j for j, db in enumerate(keep_db)}
    for row, qi in enumerate(keep_q):
        leave_out[row, position[queries[qi]["source"]]] = True
    for n_atoms, sparsity in settings:
        varied = replace(params, n_atoms=n_atoms, sparsity=sparsity, max_iter=max_iter)
        if varied.version == params.version:
            dictionaries = np.stack([database[i][1]["dictionary"] for i in keep_db])
        else:
            tasks = [(database[i][1]["descriptors"], varied, _str(cache), database[i][0].sha256) for i in keep_db]
            dictionaries = np.stack(_run(pool, _dictionary_task, tasks, f"sweep K={n_atoms} T={sparsity}", notify))
        distances = _score(
            pool,
            dictionaries.astype(np.float32),
            [queries[i]["descriptors"] for i in keep_q],
            varied,
            f"sweep scoring K={n_atoms} T={sparsity}",
            notify,
        )
        labels_q = [query_labels[i] for i in keep_q]
        rows.append(
            {
                "n_atoms": n_atoms,
                "sparsity": sparsity,
                "rows": {
                    mode: _hit_rows(
                        distances,
                        db_labels,
                        labels_q,
                        query_strengths[keep_q],
                        missing[keep_q],
                        leave_out if mode == "leave_one_out" else None,
                        strengths,
                    )
                    for mode in MODES
                },
            }
        )
    return rows, note


# ----------------------------------------------------------------------------------------------------
# helpers


def _choose_sources(labels: list[str], per_class: int, seed: int) -> list[int]:
    """Database shapes to cut queries from: `per_class` per class, seeded, in database order."""
    rng = np.random.default_rng(seed)
    chosen: list[int] = []
    for label in sorted(set(labels)):
        members = [i for i, value in enumerate(labels) if value == label]
        chosen += rng.choice(members, size=min(per_class, len(members)), replace=False).tolist()
    return sorted(int(i) for i in chosen)


def _cut_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _key(*parts: object) -> str:
    return hashlib.sha256(json.dumps([CACHE_REVISION, *map(str, parts)]).encode()).hexdigest()[:32]


def _str(path: Path | None) -> str | None:
    return None if path is None else str(path)


def _cache_file(cache: str | None, version: str, stage: str, key: str) -> Path | None:
    if cache is None:
        return None
    return Path(cache) / f"c{CACHE_REVISION}" / version / stage / f"{key}.npz"


def _load(file: Path | None) -> dict[str, Any] | None:
    if file is None or not file.is_file():
        return None
    try:
        with np.load(file, allow_pickle=False) as data:
            return {k: (data[k].item() if data[k].ndim == 0 else data[k]) for k in data.files}
    except (OSError, ValueError):  # a torn or foreign file: recompute
        return None


def _save(file: Path | None, values: dict[str, Any]) -> None:
    if file is None:
        return
    file.parent.mkdir(parents=True, exist_ok=True)
    temporary = file.with_name(f"{file.stem}.{os.getpid()}.tmp.npz")
    np.savez(temporary, **{k: np.asarray(v) for k, v in values.items()})  # type: ignore[arg-type]
    os.replace(temporary, file)


def code_digest() -> str:
    """Short sha256 of the source of the core modules that produce cached results (``CODE_MODULES``)."""
    package = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for name in CODE_MODULES:
        file = package / f"{name}.py"
        if file.is_file():
            digest.update(name.encode() + b"\0" + file.read_bytes())
    return f"code-{digest.hexdigest()[:12]}"


def software_versions() -> dict[str, str]:
    """Versions of Python and of the numeric stack, for the report."""
    import importlib.metadata as metadata

    versions = {"python": platform.python_version(), "platform": platform.platform(), "core": code_digest()}
    for package in ("sparseshape", "numpy", "scipy", "trimesh", "numba", "robust-laplacian"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = "not installed"
    return versions


# ----------------------------------------------------------------------------------------------------
# rendering


def _pct(value: float | None) -> str:
    return "–" if value is None or not np.isfinite(value) else f"{100 * value:.0f}%"


def _hits(row: dict[str, Any] | None) -> str:
    return "–" if row is None else f"{_pct(row['top3'])} / {_pct(row['top5'])}"


def _row_for(rows: list[dict[str, Any]], name: str) -> dict[str, Any] | None:
    return next((r for r in rows if r["strengths"] == name), None)


def render_markdown(report: EvaluationReport, heading_level: int = 2) -> str:
    """The report as Markdown: the paper's table layout plus per-class results, the sweep and the settings."""
    h = "#" * heading_level
    lines: list[str] = []
    add = lines.append
    add(f"{h} `{report.dataset}`: {report.n_shapes} shapes, {len(report.classes)} classes")
    add("")
    if report.command:
        add(f"Command: `{report.command}`  ")
    add(
        f"Created {report.created}; preset `{report.params.get('preset')}`, params version "
        f"`{report.params_version}`; {report.settings['n_queries']} incomplete queries "
        f"({report.settings['queries_per_class']} shapes per class, strengths "
        f"{', '.join(map(str, report.settings['strengths']))}, style `{report.settings['style']}`, seed "
        f"{report.settings['seed']}); total {report.timings.get('total', 0) / 60:.1f} min with "
        f"{report.settings['workers']} worker(s)."
    )
    add("")
    add(
        "Missing rate (eq. 10) per strength: "
        + ", ".join(
            f"{s}: mean {100 * v['mean']:.1f}% (min {100 * v['min']:.1f}, max {100 * v['max']:.1f})"
            for s, v in report.missing_rates.items()
        )
        + "."
    )
    add("")
    titles = {
        "with_original": "Top-3 / Top-5 hit rates, incomplete queries, complete originals in the database "
        "(paper's Dataset 2, Table 2)",
        "leave_one_out": "Top-3 / Top-5 hit rates, incomplete queries, each query's own original left out "
        "(leave-one-out, paper's Dataset 3 setting)",
    }
    for mode in MODES:
        add(f"{h}# {titles[mode]}")
        add("")
        add("| strength | missing | " + " | ".join(METHOD_NAMES[m] for m in METHODS) + " | queries |")
        add("|---|---|" + "---|" * len(METHODS) + "---|")
        for row in report.incomplete["ours"][mode]:
            name = row["strengths"]
            cells = [_hits(_row_for(report.incomplete[m][mode], name)) for m in METHODS]
            label = name.replace("<=", "≤ ")
            add(f"| {label} | {100 * row['missing_rate']:.1f}% | " + " | ".join(cells) + f" | {row['n_queries']} |")
        add("")
    if report.complete:
        add(f"{h}# Complete-shape retrieval (each database shape queries the others; paper's Table 4)")
        add("")
        add("| method | NN | FT | ST | E | DCG |")
        add("|---|---|---|---|---|---|")
        for m in METHODS:
            s = report.complete[m]
            add(
                f"| {METHOD_NAMES[m]} | " + " | ".join(f"{s[key]:.4f}" for key in ("nn", "ft", "st", "e", "dcg")) + " |"
            )
        add("")
    if report.per_class:
        strengths = [str(s) for s in report.settings["strengths"]]
        add(f"{h}# Ours per class: leave-one-out Top-3 by strength")
        add("")
        add("| class | " + " | ".join(f"strength {s}" for s in strengths) + " |")
        add("|---|" + "---|" * len(strengths))
        for label, values in report.per_class.items():
            add(f"| {label} | " + " | ".join(_pct(values.get(s)) for s in strengths) + " |")
        add("")
    if report.sweep:
        add(f"{h}# Sweep: Top-3 / Top-5 (originals in the database) vs sparsity T and dictionary size K")
        add("")
        add(f"Sweep {report.sweep_note}.")
        add("")
        names = [r["strengths"] for r in report.sweep[0]["rows"]["with_original"]]
        for mode in MODES:
            add(f"{'with originals' if mode == 'with_original' else 'leave-one-out'}:")
            add("")
            add("| K | T | " + " | ".join(n.replace("<=", "≤ ") for n in names) + " |")
            add("|---|---|" + "---|" * len(names))
            for entry in report.sweep:
                cells = [_hits(_row_for(entry["rows"][mode], n)) for n in names]
                add(f"| {entry['n_atoms']} | {entry['sparsity']} | " + " | ".join(cells) + " |")
            add("")
    worst = [q for q in report.queries if q["ours_rank_loo"] > 3]
    if worst:
        add(f"{h}# Ours' leave-one-out misses (first same-class result below rank 3)")
        add("")
        add("| query source | class | strength | missing | first hit (ours / HKS-BoF / Shape-DNA) | ours top 5 |")
        add("|---|---|---|---|---|---|")
        for q in sorted(worst, key=lambda q: (q["class"], q["strength"]))[:40]:
            add(
                f"| {q['file']} | {q['class']} | {q['strength']} | {100 * q['missing_rate']:.1f}% | "
                f"{q['ours_rank_loo']} / {q['hks_bof_rank_loo']} / {q['shape_dna_rank_loo']} | "
                f"{', '.join(q['ours_top5_loo'])} |"
            )
        if len(worst) > 40:
            add(f"| … {len(worst) - 40} more in the JSON | | | | | |")
        add("")
    if report.failures:
        add(f"{h}# Failures")
        add("")
        for f in report.failures:
            add(f"- `{f['file']}` ({f['stage']}): {f['error']}")
        add("")
    for note in report.notes:
        add(f"- {note}")
    add(
        "Timings: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in report.timings.items() if k != "describe_mean_per_shape")
        + "; describing one database shape took "
        + f"{report.timings.get('describe_mean_per_shape', 0):.1f} s on average."
    )
    add("")
    add("Software: " + ", ".join(f"{k} {v}" for k, v in report.versions.items()) + ".")
    add("")
    return "\n".join(lines)


def write_plot(reports: Iterable[EvaluationReport], path: str | Path) -> None:
    """PNG: Top-3 (solid) and Top-5 (dashed) hit rate vs strength per method; a row of panels per dataset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    reports = list(reports)
    figure, axes = plt.subplots(len(reports), 2, figsize=(10, 3.6 * len(reports)), squeeze=False)
    colours = {"ours": "tab:red", "hks_bof": "tab:blue", "shape_dna": "tab:green"}
    for row, report in zip(axes, reports, strict=True):
        for ax, mode in zip(row, MODES, strict=True):
            for method in METHODS:
                single = [r for r in report.incomplete[method][mode] if not r["strengths"].startswith("<=")]
                x = [100 * r["missing_rate"] for r in single]
                ax.plot(
                    x,
                    [100 * r["top3"] for r in single],
                    "-o",
                    color=colours[method],
                    label=f"{METHOD_NAMES[method]} Top-3",
                )
                ax.plot(
                    x,
                    [100 * r["top5"] for r in single],
                    "--",
                    color=colours[method],
                    alpha=0.6,
                    label=f"{METHOD_NAMES[method]} Top-5",
                )
            ax.set_ylim(0, 102)
            ax.set_xlabel("missing area (%), strengths 1-3")
            ax.set_ylabel("hit rate (%)")
            ax.set_title(f"{report.dataset}: {'originals in database' if mode == 'with_original' else 'leave-one-out'}")
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="lower left")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def save_json(report: EvaluationReport, path: str | Path) -> None:
    Path(path).write_text(json.dumps(report.as_dict(), indent=1, default=_json_default) + "\n")


def load_json(path: str | Path) -> EvaluationReport:
    return EvaluationReport.from_dict(json.loads(Path(path).read_text()))


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
