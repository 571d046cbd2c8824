"""Offline retrieval evaluation on a labelled folder: partial and complete queries, ours and two baselines, intervals.

A dataset folder holds ``labels.csv`` (columns ``file,class``; more columns are ignored) and ``meshes/`` (the
files named in ``file``). `run_evaluation`:

1. describes every mesh as a database shape (descriptors, K-SVD dictionary, the baselines' spectral features;
   each cached by what it depends on, `sparseshape.evaluation.cache`);
2. makes the queries of three kinds from every database shape (or a seeded ``queries_per_class`` of each class):
   ``cuts`` (parts cut from geodesic tips) and ``holes`` (`N_HOLES` holes punched, every remaining piece kept),
   each at strengths 1..3 (10 / 20 / 30 % of the area missing, `sparseshape.incomplete`), and
   ``complete`` (the shape itself against all the others);
3. ranks the database for every query with ours (sparse reconstruction error, eq. 9, every query described once
   and scored with ``score_many`` against the stacked dictionaries), HKS bag-of-features and Shape-DNA;
4. keeps each query's outcome (the rank of its first same-class result, with its own original left out and with
   it in the database), and computes from those the report's tables with 95 % intervals
   (`sparseshape.evaluation.measures`), optionally also versus sparsity T and dictionary size K.

This module imports only the numeric stack and threadpoolctl; rendering is `sparseshape.evaluation.report`, the
progress bar is the caller's (``progress`` callback), pairing two runs is `sparseshape.evaluation.compare`.
"""

from __future__ import annotations

import csv
import hashlib
import multiprocessing
import platform
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numba
import numpy as np
from scipy import sparse
from threadpoolctl import threadpool_limits

from sparseshape import bof, calibration
from sparseshape.covariance import covariance_distances, log_covariance, log_covariance_or_none
from sparseshape.distribution import distribution_distances, partial_distribution_distances
from sparseshape.evaluation import baselines, measures, metrics
from sparseshape.evaluation.cache import StageKeys, code_digest, dictionary_key
from sparseshape.evaluation.distributions import distribution_task, query_distribution_task, version_distribution_task
from sparseshape.evaluation.intervals import RESAMPLES
from sparseshape.evaluation.measures import DEFAULT_KINDS, KINDS, MODES, PARTIAL, query_id
from sparseshape.evaluation.report import METHODS, EvaluationReport
from sparseshape.evaluation.scoring import COVARIANCE, Scoring, score_task
from sparseshape.evaluation.tasks import (
    QueryJob,
    database_task,
    dictionary_task,
    query_task,
)
from sparseshape.incomplete import DEFAULT_TARGETS, N_HOLES, PARTIAL_KINDS
from sparseshape.levels import as_stored
from sparseshape.pipeline import Params
from sparseshape.ranking import (
    Ranking,
    calibrate,
    calibration_stats,
    diffused,
    expanded,
    fuse,
    library_graph,
    mutual_proximity,
    smoothed,
    symmetrised,
)

SWEEP_SPARSITIES = (1, 2, 3, 4, 6, 8)
SWEEP_ATOMS = (12, 24, 48)

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class _Shape:
    file: str
    label: str
    path: Path
    sha256: str


# A database shape and what `database_task` computed for it (descriptors, dictionary, baseline features...).
Described = tuple[_Shape, dict[str, Any]]


@dataclass(frozen=True)
class _Plan:
    """Which queries are made: from which sources, of which kinds and strengths, how cut, how intervals are drawn."""

    per_class: int | None  # None: every database shape is a source
    kinds: tuple[str, ...]
    strengths: tuple[int, ...]
    targets: tuple[float, ...]
    n_holes: int
    seed: int
    resamples: int

    @property
    def partial(self) -> tuple[str, ...]:
        return tuple(k for k in self.kinds if k in PARTIAL)


@dataclass(frozen=True)
class _SweepPlan:
    sparsities: Sequence[int]
    atoms: Sequence[int]
    n_classes: int | None
    max_iter: int | None


@dataclass
class _Sweep:
    """The sweep's settings, the database shapes it runs on and their stacked dictionaries per setting."""

    settings: list[tuple[int, int]]
    keep: list[int]  # database indices of the sweep's classes
    stacks: dict[str, np.ndarray]
    note: str
    records: dict[str, list[dict[str, Any]]] = field(default_factory=dict)


@dataclass
class _Run:
    """What every step of one evaluation shares: the pool, the parameters and stage keys, the cache and the log."""

    pool: Executor
    params: Params
    ranking: Ranking
    keys: StageKeys
    cache: str | None
    notify: Progress
    failures: list[dict[str, str]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)

    def map(self, fn: Callable[..., Any], tasks: list[tuple], stage: str) -> list[Any]:
        return _run(self.pool, fn, tasks, stage, self.notify)

    @contextmanager
    def timed(self, stage: str) -> Iterator[None]:
        started = time.perf_counter()
        yield
        self.timings[stage] = self.timings.get(stage, 0.0) + time.perf_counter() - started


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
    queries_per_class: int | None = None,
    kinds: Sequence[str] = DEFAULT_KINDS,
    strengths: Sequence[int] = (1, 2, 3),
    targets: Sequence[float] = DEFAULT_TARGETS,
    n_holes: int = N_HOLES,
    seed: int = 0,
    workers: int = 1,
    cache_dir: str | Path | None = ".eval-cache",
    resamples: int = RESAMPLES,
    sweep: bool = False,
    sweep_sparsities: Sequence[int] = SWEEP_SPARSITIES,
    sweep_atoms: Sequence[int] = SWEEP_ATOMS,
    sweep_classes: int | None = None,
    sweep_max_iter: int | None = None,
    ranking: Ranking | None = None,
    progress: Progress | None = None,
    version_draw: int = 0,
) -> EvaluationReport:
    """Evaluate retrieval on a labelled folder; see the module docstring for what is measured.

    Parameters
    ----------
    folder : str or Path
        Holds ``labels.csv`` and ``meshes/``.
    params : Params, optional
        The method's parameters (default: the ``paper`` preset). The baselines have their own fixed settings
        (`sparseshape.evaluation.baselines`).
    queries_per_class : int, optional
        Cut partial queries from this many (seeded) shapes per class only; default: from every shape.
    kinds : sequence of {"cuts", "holes", "balls", "complete"}
        The query kinds to make (default: cuts, holes and complete; ``"balls"``, holes carved in space, only when
        named).
    strengths, targets
        Partial queries' levels; ``targets[k-1]`` is strength k's missing rate.
    n_holes : int
        Holes punched per ``holes`` query.
    seed : int
        Chooses the query shapes (with `queries_per_class`), their cuts (with each source's file name), the
        baselines' vocabulary and the bootstrap resamples.
    workers : int
        Processes (each with BLAS and numba pinned to one thread); 1 runs everything in this process.
    cache_dir : str or Path or None
        Where descriptors, dictionaries, cuts and baseline features are kept between runs, each keyed by what it
        depends on (`sparseshape.evaluation.cache`); None disables caching.
    resamples : int
        Bootstrap resamples for the intervals of NN / FT / ST.
    sweep : bool
        Also measure hit rates for ``sparsity in sweep_sparsities`` (at ``params.n_atoms``) and ``n_atoms in
        sweep_atoms`` (at ``params.sparsity``): one more K-SVD per database shape per setting.
    sweep_classes : int, optional
        Run the sweep on a seeded subset of this many classes only.
    sweep_max_iter : int, optional
        K-SVD iterations in the sweep (default ``params.max_iter``), for every sweep setting.
    ranking : Ranking, optional
        How ours ranks (`sparseshape.ranking`; default: raw eq. 9). Calibration statistics come from the complete
        shapes' distance matrix, each query's own source and each dictionary's own shape left out (a library
        sample of every other shape, all of its descriptors).
    progress : callable, optional
        ``progress(stage, done, total)`` after each unit of work.
    version_draw : int
        With ``params.augment``: which draw of the database shapes' partial versions their dictionaries learn from
        (`sparseshape.pipeline.partial_versions`; 0, the default, is the service's). Every query of a run shares
        the library's draw, so the paired intervals cannot see its luck; runs with other draws measure it.

    Returns
    -------
    EvaluationReport
    """
    params = params or Params()
    folder = Path(folder)
    plan = _plan(queries_per_class, kinds, strengths, targets, n_holes, seed, resamples)
    started = time.perf_counter()
    rows = read_dataset(folder)
    shapes = [_Shape(file, label, folder / "meshes" / file, _sha256(folder / "meshes" / file)) for file, label in rows]
    code = code_digest()
    if version_draw < 0:
        raise ValueError(f"version_draw must be >= 0, got {version_draw}")
    keys = StageKeys.of(params, version_draw)
    with _executor(workers) as pool:
        ranking = ranking or Ranking()
        cache = None if cache_dir is None else str(cache_dir)
        run = _Run(pool, params, ranking, keys, cache, progress or _quiet)
        database = _describe_database(run, shapes)
        stack = np.stack([r["dictionary"] for _, r in database]).astype(np.float32)
        vocabulary = baselines.learn_vocabulary([r["hks"] for _, r in database], seed=seed)
        db_bof = np.stack([baselines.bag_of_features(r["hks"], vocabulary) for _, r in database])
        db_dna = np.stack([r["dna"] for _, r in database])
        db_covariance = np.stack([log_covariance(r["descriptors"]) for _, r in database])
        sweep_plan = _SweepPlan(sweep_sparsities, sweep_atoms, sweep_classes, sweep_max_iter)
        swept = _sweep_stacks(run, database, stack, sweep_plan, seed) if sweep else None
        scoring = _scoring(params, stack, swept, ranking.trim, *_partial_covariances(ranking, database, db_covariance))
        complete = library = None
        if "complete" in plan.kinds or ranking.calibration != "none" or ranking.expansion > 0 or (
            ranking.diffusion and ranking.diffusion_partial
        ) or ranking.partial_smoothing > 0:
            with run.timed("complete"):
                complete = _score(run, stack, [r["descriptors"] for _, r in database], "complete shapes")
        calibrator = _calibrator(run, stack, complete, [s.sha256 for s, _ in database])
        db_distributions = _distributions(run, database)  # read once: complete and partial queries fuse the same rows
        shipped = _shipped_bof(database, ranking)  # the same histograms for complete and partial queries
        if complete is not None:
            library = _complete_ranking(
                run, complete, db_dna, shipped if ranking.fuses(has_boundary=False) else None, calibrator,
                db_covariance,
                db_distributions if ranking.distribution_fusion > 0 else None,
            )
            if ranking.mutual_proximity:  # each row against the others, its own source left out of them
                library = np.stack([mutual_proximity(row, library, exclude=i) for i, row in enumerate(library)])
        records = _partial_queries(
            run, database, plan, scoring, vocabulary, (db_bof, db_dna), swept, calibrator, library, db_distributions,
            shipped,
        )
        if "complete" in plan.kinds:
            assert library is not None
            records += _complete_queries(run, database, library, db_bof, db_dna)
    run.timings["total"] = time.perf_counter() - started
    run.timings["describe_mean_per_shape"] = float(np.mean([r["seconds"] for _, r in database]))
    return _assemble_report(folder, run, database, records, plan, workers, swept=swept, code=code)


def _plan(
    per_class: int | None,
    kinds: Sequence[str],
    strengths: Sequence[int],
    targets: Sequence[float],
    n_holes: int,
    seed: int,
    resamples: int,
) -> _Plan:
    unknown = [k for k in kinds if k not in KINDS]
    if unknown or not kinds:
        raise ValueError(f"kinds must be a non-empty subset of {KINDS}, got {list(kinds)}")
    if per_class is not None and per_class < 1:
        raise ValueError(f"queries_per_class must be >= 1 (or None for every shape), got {per_class}")
    if any(not 1 <= s <= len(targets) for s in strengths) or not strengths:
        raise ValueError(f"strengths must lie in 1..{len(targets)}, got {list(strengths)}")
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    ordered = tuple(k for k in KINDS if k in kinds)
    return _Plan(per_class, ordered, tuple(sorted(set(strengths))), tuple(targets), n_holes, seed, resamples)


# ----------------------------------------------------------------------------------------------------
# the steps of `run_evaluation`, in order


def _describe_database(run: _Run, shapes: list[_Shape]) -> list[Described]:
    """Every mesh described as a database shape; a mesh that fails is a failure row, not an error."""
    with run.timed("database"):
        tasks = [(str(s.path), s.sha256, run.params, run.keys, run.cache) for s in shapes]
        results = run.map(database_task, tasks, "database shapes")
    database: list[Described] = []
    for shape, result in zip(shapes, results, strict=True):
        if "error" in result:
            run.failures.append({"file": shape.file, "stage": "database", "error": result["error"]})
        else:
            database.append((shape, result))
    if len(database) < 2:
        raise ValueError(f"only {len(database)} database shapes could be described; see failures: {run.failures}")
    return database


def _partial_covariances(
    ranking: Ranking, database: list[Described], covariances: np.ndarray
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """What a partial query's covariance row is measured against (`Scoring`): nothing where the ranking does not
    fuse partial queries with it; the shapes' own covariances under ``scope="all"``; their own and their partial
    versions' under ``partial_covariance_fusion`` (`sparseshape.covariance.partial_distances`)."""
    if ranking.partial_covariance_fusion > 0:
        versions = np.full(covariances.shape, np.nan, dtype=np.float32)
        for i, (_, r) in enumerate(database):
            vector = None if r["version_descriptors"] is None else log_covariance_or_none(r["version_descriptors"])
            if vector is not None:
                versions[i] = vector
        return covariances, versions
    if ranking.scope == "all" and ranking.covariance_fusion > 0:
        return covariances, None
    return None, None


def _scoring(
    params: Params,
    stack: np.ndarray,
    swept: _Sweep | None,
    trim: float,
    covariances: np.ndarray | None = None,
    version_covariances: np.ndarray | None = None,
) -> Scoring:
    """What every query is scored against: the run's dictionaries, and each sweep setting's."""
    stacks = {"ours": stack}
    sparsity = {"ours": params.sparsity}
    if swept is not None:
        for n_atoms, t in swept.settings:
            name = _sweep_name(n_atoms, t)
            stacks[name], sparsity[name] = swept.stacks[name], t
    return Scoring(stacks=stacks, sparsity=sparsity, coding=params.coding, trim=trim, covariances=covariances,
                   version_covariances=version_covariances)


def _partial_queries(
    run: _Run,
    database: list[Described],
    plan: _Plan,
    scoring: Scoring,
    vocabulary: baselines.Vocabulary,
    db_features: tuple[np.ndarray, np.ndarray],
    swept: _Sweep | None,
    calibrator: Calibrator | None,
    library: np.ndarray | None = None,
    db_distributions: np.ndarray | None = None,
    shipped_bof: np.ndarray | None = None,
) -> list[dict[str, Any]]:
    """Cut, describe and score every partial query; one outcome record per query that worked. ``library`` is
    how each database shape ranks the others (`_complete_ranking`), which query expansion needs; ``db_distributions``
    the database shapes' shape distributions (`_distributions`), which ``partial_distribution_fusion`` needs;
    ``shipped_bof`` their histograms as the index holds them (`_shipped_bof`), which ``partial_bof_fusion`` needs."""
    if not plan.partial:
        return []
    sources = _choose_sources([s.label for s, _ in database], plan.per_class, plan.seed)
    jobs = [(i, kind) for kind in plan.partial for i in sources]
    tasks = [
        (_job(database[i][0], kind, plan), run.params, run.keys, run.cache, scoring, vocabulary) for i, kind in jobs
    ]
    with run.timed("partial queries"):
        results = run.map(query_task, tasks, "partial queries")
    partial_distributions = _partial_distributions(run, database, db_distributions, [task[0] for task in tasks])
    versions = _PartialGlobals.of(database, run.ranking, shipped_bof)
    labels = np.array([s.label for s, _ in database])
    walks = run.ranking.diffusion > 0 and run.ranking.diffusion_partial
    smooths = run.ranking.partial_smoothing > 0
    graph = None
    if (walks or smooths) and library is not None:
        graph = library_graph(library, run.ranking.diffusion or 5)
    records = []
    for position, ((i, kind), levels) in enumerate(zip(jobs, results, strict=True)):
        shape = database[i][0]
        for level in levels:
            if "error" in level:
                stage = f"{kind} strength {level['strength']}"
                run.failures.append({"file": shape.file, "stage": stage, "error": level["error"]})
                continue
            ours = level["distances"]["ours"]
            bof = baselines.l1_distances(level["bof"], db_features[0])[0]
            dna = baselines.shape_dna_distances(level["dna"], db_features[1])[0]
            if run.ranking.calibrates(has_boundary=True):
                assert calibrator is not None
                ours = calibrator(ours, i)
            covariance = level["distances"].get(COVARIANCE)
            if run.ranking.scope == "all" and run.ranking.fuses(has_boundary=True):  # as for complete queries
                also = _global_rows(run.ranking, dna, covariance)
                ours = fuse(ours, bof, run.ranking.fusion, exclude=i, also=also, scale=run.ranking.fusion_scale)
            elif run.ranking.fuses(has_boundary=True):  # the covariance and distribution, each to the nearer version
                rows = _partial_rows(run.ranking, covariance, partial_distributions, position, level["strength"])
                rows += versions.rows(run.ranking, level)
                # the source stays among the candidates the rows are scaled over, as in a service that holds it
                # and a leave-one-out check that drops it from the ranking only (bench.service_parity, issue 13)
                (first, weight), rest = rows[0], rows[1:]
                ours = fuse(ours, first, weight, also=rest, scale=run.ranking.fusion_scale)
            if run.ranking.expansion > 0:
                assert library is not None
                ours = expanded(ours, library, run.ranking.expansion, run.ranking.expansion_weight, exclude=i)
            if graph is not None and smooths:  # the source left out: its own original is not a neighbour to vote
                ours = smoothed(ours, graph, run.ranking.partial_smoothing, exclude=i)
            if graph is not None and walks:
                ours = _diffused(run.ranking, ours, graph, i)
            distances = {"ours": ours, "hks_bof": bof, "shape_dna": dna}
            records.append(_partial_record(shape, kind, level, plan, distances, labels, i))
            if swept is not None:
                _sweep_record(swept, labels, shape, kind, level, i)
    if not records:
        raise ValueError(f"no partial query could be made; see failures: {run.failures}")
    return records


@dataclass(frozen=True)
class _PartialGlobals:
    """The HKS bag-of-features histograms and Shape-DNA a partial query's rows under ``partial_bof_fusion`` and
    ``partial_dna_fusion`` are measured with: the database shapes' own and their partial versions' (NaN rows where
    none), the histograms rounded to levels as the service's index holds them (`sparseshape.levels`)."""

    own_bof: np.ndarray | None = None
    version_bof: np.ndarray | None = None
    own_dna: np.ndarray | None = None
    version_dna: np.ndarray | None = None

    @classmethod
    def of(cls, database: list[Described], ranking: Ranking, own_bof: np.ndarray | None) -> _PartialGlobals:
        """``own_bof``: the database shapes' histograms as `_shipped_bof` gives them."""
        if ranking.partial_bof_fusion == 0 and ranking.partial_dna_fusion == 0:
            return cls()
        assert own_bof is not None
        own_dna = np.stack([r["dna"] for _, r in database]).astype(np.float16)
        versions = as_stored(_rows_or_nan([r["version_bof"] for _, r in database], own_bof.shape[1]))
        return cls(own_bof, versions, own_dna, _rows_or_nan([r["version_dna"] for _, r in database], own_dna.shape[1]))

    def rows(self, ranking: Ranking, level: dict[str, Any]) -> list[tuple[np.ndarray, float]]:
        """A partial query's BoF and Shape-DNA rows with their weights; a query without a capped surface's
        features (nothing was capped) has none."""
        rows = []
        if ranking.partial_bof_fusion > 0 and level["capped_bof"] is not None:
            assert self.own_bof is not None and self.version_bof is not None
            row = bof.partial_l1_distances(as_stored(level["capped_bof"]), self.own_bof, self.version_bof)
            rows.append((row, ranking.partial_bof_fusion))
        if ranking.partial_dna_fusion > 0 and level["capped_dna"] is not None:
            assert self.own_dna is not None and self.version_dna is not None
            row = bof.partial_shape_dna_distances(level["capped_dna"], self.own_dna, self.version_dna)
            rows.append((row, ranking.partial_dna_fusion))
        return rows


def _rows_or_nan(rows: list[np.ndarray | None], width: int) -> np.ndarray:
    out = np.full((len(rows), width), np.nan, dtype=np.float64)
    for i, row in enumerate(rows):
        if row is not None:
            out[i] = row
    return out


@dataclass(frozen=True)
class _PartialDistributions:
    """The shape distributions a partial query's shape-distribution row is measured with: the database shapes' own and
    their versions' (zero rows where none), and each job's queries, one per strength (None where none)."""

    own: np.ndarray
    versions: np.ndarray
    queries: list[list[np.ndarray | None]]
    strengths: tuple[int, ...]


def _partial_distributions(
    run: _Run, database: list[Described], own: np.ndarray | None, jobs: list[QueryJob]
) -> _PartialDistributions | None:
    """What `_partial_rows` needs for ``partial_distribution_fusion`` (None without it): ``own``, the database shapes'
    shape distributions, beside their versions' and the queries'."""
    if run.ranking.partial_distribution_fusion == 0 or not jobs:
        return None
    assert own is not None
    tasks = [(str(s.path), s.sha256, run.params, run.keys, run.cache) for s, _ in database]
    versions = np.stack(run.map(version_distribution_task, tasks, "shape distributions of the versions"))
    queries = run.map(query_distribution_task, [(job, run.keys, run.cache) for job in jobs],
                      "shape distributions of the partial queries")
    return _PartialDistributions(own, versions, queries, jobs[0].strengths)


def _partial_rows(
    ranking: Ranking, covariance: np.ndarray | None, distribution: _PartialDistributions | None, job: int, strength: int
) -> list[tuple[np.ndarray, float]]:
    """The rows a partial query's eq. 9 row is fused with under ``scope="complete"``, each with its weight: the
    covariance and the shape-distribution distance, each to the nearer of the candidate's own and its partial
    version's."""
    rows = []
    if ranking.partial_covariance_fusion > 0:
        if covariance is None:
            raise ValueError("partial_covariance_fusion needs the covariance distances of the query")
        rows.append((covariance, ranking.partial_covariance_fusion))
    if ranking.partial_distribution_fusion > 0:
        assert distribution is not None
        query = distribution.queries[job][distribution.strengths.index(strength)]
        if query is None:
            raise ValueError("partial_distribution_fusion needs the shape distribution of every partial query")
        distances = partial_distribution_distances(query, distribution.own, distribution.versions)
        rows.append((distances, ranking.partial_distribution_fusion))
    return rows


def _job(shape: _Shape, kind: str, plan: _Plan) -> QueryJob:
    return QueryJob(
        path=str(shape.path),
        sha256=shape.sha256,
        kind=kind,
        strengths=plan.strengths,
        targets=plan.targets,
        n_holes=plan.n_holes,
        cut_seed=cut_seed(plan.seed, shape.file),
    )


def _partial_record(
    shape: _Shape,
    kind: str,
    level: dict[str, Any],
    plan: _Plan,
    distances: dict[str, np.ndarray],
    labels: np.ndarray,
    source: int,
) -> dict[str, Any]:
    """One partial query's outcome, as the JSON keeps it (see `sparseshape.evaluation.measures`)."""
    strength = int(level["strength"])
    order = _ranking(distances["ours"], source)
    return {
        "id": query_id(shape.file, kind, strength, plan.seed),
        "file": shape.file,
        "sha256": shape.sha256,
        "class": shape.label,
        "kind": kind,
        "strength": strength,
        "target": plan.targets[strength - 1],
        "seed": plan.seed,
        "cut_seed": cut_seed(plan.seed, shape.file),
        "missing_rate": float(level["missing_rate"]),
        "pieces": int(level["pieces"]),
        "outside_largest": round(float(level["outside_largest"]), 6),
        "n_vertices": int(level["n_vertices"]),
        "described_pieces": int(level["described_pieces"]),
        "n_descriptors": int(level["n_descriptors"]),
        "boundary_excluded": int(level["boundary_excluded"]),
        "rank": {m: first_hit_rank(distances[m], labels, shape.label, source) for m in METHODS},
        "rank_with_original": {m: first_hit_rank(distances[m], labels, shape.label, None) for m in METHODS},
        "top5": labels[order[:5]].tolist(),
    }


def _shipped_bof(database: list[Described], ranking: Ranking) -> np.ndarray | None:
    """HKS-BoF histograms of the database under the vocabulary the service ships (`sparseshape.bof`), which is
    what the service fuses complete queries with, and partial ones under ``partial_bof_fusion`` (the HKS-BoF
    baseline learns its words from the library); None where the ranking fuses neither."""
    if not ranking.fuses(has_boundary=False) and ranking.partial_bof_fusion == 0 and ranking.partial_dna_fusion == 0:
        return None
    vocabulary = bof.load_vocabulary()
    # rounded to levels, as the service's index holds them (a /similar query's own histogram comes from there too)
    return as_stored(np.stack([bof.bag_of_features(r["hks"], vocabulary) for _, r in database]))


def _complete_ranking(
    run: _Run,
    complete: np.ndarray,
    db_dna: np.ndarray,
    shipped_bof: np.ndarray | None = None,
    calibrator: Calibrator | None = None,
    covariances: np.ndarray | None = None,
    distributions: np.ndarray | None = None,
) -> np.ndarray:
    """How each database shape, as a complete query, ranks the others under ``run.ranking`` before any query
    expansion: row i, lower is nearer; the diagonal means nothing. ``covariances``: the shapes'
    `sparseshape.covariance.log_covariance` rows, which a ranking with ``covariance_fusion`` fuses;
    ``distributions`` their shape distributions (`_distributions`), which one with ``distribution_fusion`` fuses."""
    ours = symmetrised(complete) if run.ranking.symmetric else complete
    if run.ranking.calibrates(has_boundary=False):
        assert calibrator is not None
        ours = np.stack([calibrator(row, i) for i, row in enumerate(complete)])
    if shipped_bof is not None:
        held = db_dna.astype(np.float16)  # as the service's index holds them (the Shape-DNA baseline: float64)
        dna = baselines.shape_dna_distances(held, held)
        fused_with = baselines.l1_distances(shipped_bof, shipped_bof)
        between = distribution = None
        if covariances is not None and run.ranking.covariance_fusion > 0:
            between = np.stack([covariance_distances(c, covariances) for c in covariances])
        if distributions is not None:
            distribution = np.stack([distribution_distances(h, distributions) for h in distributions])
        ours = np.stack([
            fuse(row, fused_with[i], run.ranking.fusion, i, scale=run.ranking.fusion_scale,
                 also=_global_rows(run.ranking, dna[i], None if between is None else between[i],
                                   None if distribution is None else distribution[i]))
            for i, row in enumerate(ours)
        ])
    return ours


def _global_rows(
    ranking: Ranking, dna: np.ndarray, covariance: np.ndarray | None, distribution: np.ndarray | None = None
) -> list[tuple[np.ndarray, float]]:
    """The Shape-DNA, covariance and shape distribution rows a query's eq. 9 row is fused with beside the
    bag-of-features (`fuse`'s ``also``), each with its weight, where the ranking gives it one."""
    rows = [(dna, ranking.dna_fusion)] if ranking.dna_fusion > 0 else []
    if ranking.covariance_fusion > 0:
        if covariance is None:
            raise ValueError("covariance_fusion needs the covariance distances of the query")
        rows.append((covariance, ranking.covariance_fusion))
    if ranking.distribution_fusion > 0:
        if distribution is None:
            raise ValueError("distribution_fusion needs the shape-distribution distances of the query")
        rows.append((distribution, ranking.distribution_fusion))
    return rows


def _distributions(run: _Run, database: list[Described]) -> np.ndarray | None:
    """The database shapes' shape distributions (`sparseshape.distribution`) where the ranking fuses some query with
    them, else None. A shape without one (no area) would leave a NaN row; the evaluation's shapes all have one, so
    it raises instead of ranking on a partial fusion."""
    if run.ranking.distribution_fusion == 0 and run.ranking.partial_distribution_fusion == 0:
        return None
    tasks = [(str(s.path), s.sha256, run.keys.distributions, run.cache) for s, _ in database]
    histograms = run.map(distribution_task, tasks, "shape distributions")
    missing = [s.file for (s, _), h in zip(database, histograms, strict=True) if h is None]
    if missing:
        raise ValueError(f"no shape distribution for {missing[:5]}")
    return np.stack(histograms)


def _complete_queries(
    run: _Run, database: list[Described], library: np.ndarray, db_bof: np.ndarray, db_dna: np.ndarray
) -> list[dict[str, Any]]:
    """Every database shape against all the others (itself left out): one outcome record each. ``library`` is
    `_complete_ranking`'s matrix."""
    labels = [s.label for s, _ in database]
    ours = library
    if run.ranking.expansion > 0:
        k, weight = run.ranking.expansion, run.ranking.expansion_weight
        ours = np.stack([expanded(row, library, k, weight, exclude=i) for i, row in enumerate(library)])
    if run.ranking.diffusion > 0:
        graph = library_graph(library, run.ranking.diffusion)
        ours = np.stack([_diffused(run.ranking, row, graph, i) for i, row in enumerate(ours)])
    dna = baselines.shape_dna_distances(db_dna, db_dna)
    distances = {"ours": ours, "hks_bof": baselines.l1_distances(db_bof, db_bof), "shape_dna": dna}
    outcomes = {}
    for method, matrix in distances.items():
        rankings = metrics.rank_labels(matrix, labels, np.eye(len(labels), dtype=bool))
        outcomes[method] = metrics.per_query_measures(metrics.relevance(rankings, labels))
    records = []
    for i, (shape, _) in enumerate(database):
        order = _ranking(distances["ours"][i], i)
        record: dict[str, Any] = {
            "id": query_id(shape.file, "complete"),
            "file": shape.file,
            "sha256": shape.sha256,
            "class": shape.label,
            "kind": "complete",
            "strength": 0,
            "rank": {m: int(outcomes[m]["rank"][i]) for m in METHODS},
        }
        for name in measures.COMPLETE_MEASURES[1:]:
            record[name] = {m: _finite_or_none(outcomes[m][name][i]) for m in METHODS}
        record["top5"] = [labels[j] for j in order[:5]]
        records.append(record)
    return records


def _diffused(ranking: Ranking, distances: np.ndarray, graph: sparse.csr_matrix, source: int) -> np.ndarray:
    """``distances`` re-ranked by `diffused` over the library's ``graph`` (`library_graph`), the query's
    ``source`` masked out of the walk: the graph a service holds, whose stored shapes' links were chosen with the
    source among them (as the fused rows are scaled with it, `bench.service_parity`)."""
    return diffused(distances, graph, ranking.diffusion, ranking.diffusion_alpha, ranking.diffusion_blend,
                    exclude=source, normalisation=ranking.diffusion_normalisation)


# A query's distances (S,) and the database index of its source -> its calibrated distances
Calibrator = Callable[[np.ndarray, int], np.ndarray]


def _calibrator(
    run: _Run, stack: np.ndarray, complete: np.ndarray | None, hashes: Sequence[str]
) -> Calibrator | None:
    """How a query's distances are calibrated under ``run.ranking`` (`sparseshape.ranking`), None when they are
    not: against library shapes (``sample="library"``: the complete shapes' distances to each dictionary, the
    ``sample_shapes`` first by content hash, that dictionary's own shape and the query's source left out), or
    against the fixed procedural sample (``"procedural"``, `sparseshape.calibration`)."""
    ranking = run.ranking
    if ranking.calibration == "none":
        return None
    if ranking.sample == "procedural":
        with run.timed("calibration sample"):
            sample = calibration.calibration_sample(run.params)
            shift, scale = calibration.dictionary_calibration(
                stack, sample, run.params.sparsity, ranking.calibration
            )
        return lambda row, source: calibrate(row, shift, scale)
    assert complete is not None
    return library_calibrator(complete, hashes, ranking)


def library_calibrator(complete: np.ndarray, hashes: Sequence[str], ranking: Ranking) -> Calibrator:
    """Calibration against library shapes: the complete shapes' distances to each dictionary (``complete[i, j]``:
    shape i's descriptors under dictionary j), only the ``ranking.sample_shapes`` first by content hash
    (`sparseshape.calibration.library_sample`), each dictionary's own shape and the query's source left out."""
    outside = np.ones(len(complete), dtype=bool)
    outside[calibration.library_sample(hashes, ranking.sample_shapes)] = False
    masked = complete.astype(np.float64, copy=True)  # what every query's sample leaves out, once
    np.fill_diagonal(masked, np.nan)
    masked[outside, :] = np.nan

    def against_library(row: np.ndarray, source: int) -> np.ndarray:
        sample = masked.copy()
        sample[source, :] = np.nan
        shift, scale = calibration_stats(sample, ranking.calibration, ranking.csls_k)
        return calibrate(row, shift, scale)

    return against_library


def _score(run: _Run, stack: np.ndarray, descriptor_sets: list[np.ndarray], stage: str) -> np.ndarray:
    chunk = max(1, min(8, len(descriptor_sets) // 16 or 1))
    tasks = [
        (stack, descriptor_sets[i : i + chunk], run.params.sparsity, run.params.coding)
        for i in range(0, len(descriptor_sets), chunk)
    ]
    return np.vstack(run.map(score_task, tasks, stage))


# ----------------------------------------------------------------------------------------------------
# the sweep (Table 7 / Fig. 8): other K-SVD settings, scored in the same query tasks


def _sweep_stacks(
    run: _Run, database: list[Described], stack: np.ndarray, plan: _SweepPlan, seed: int
) -> _Sweep:
    """Dictionaries of the sweep's classes for every setting (K, T): the run's own where nothing changes."""
    labels, note = _sweep_classes(database, plan.n_classes, seed)
    max_iter = plan.max_iter or run.params.max_iter
    if max_iter != run.params.max_iter:
        note += f", K-SVD {max_iter} iterations for every setting (the main tables use {run.params.max_iter})"
    keep = [i for i, (s, _) in enumerate(database) if s.label in labels]
    settings = _sweep_settings(run.params, plan.sparsities, plan.atoms)
    stacks = {}
    with run.timed("sweep dictionaries"):
        for n_atoms, sparsity in settings:
            varied = replace(run.params, n_atoms=n_atoms, sparsity=sparsity, max_iter=max_iter)
            if varied.version == run.params.version:
                stacks[_sweep_name(n_atoms, sparsity)] = stack[keep]
                continue
            key = dictionary_key(varied)
            tasks = [(database[i][1]["descriptors"], varied, key, run.cache, database[i][0].sha256) for i in keep]
            learned = run.map(dictionary_task, tasks, f"sweep K={n_atoms} T={sparsity}")
            stacks[_sweep_name(n_atoms, sparsity)] = np.stack(learned).astype(np.float32)
    return _Sweep(settings=settings, keep=keep, stacks=stacks, note=note)


def _sweep_record(
    swept: _Sweep, labels: np.ndarray, shape: _Shape, kind: str, level: dict[str, Any], source: int
) -> None:
    """The sweep's outcomes of one partial query (only ours; only on the sweep's classes)."""
    if source not in swept.keep:
        return
    sub_labels = labels[swept.keep]
    position = swept.keep.index(source)
    for name in swept.stacks:
        row = level["distances"][name]
        swept.records.setdefault(name, []).append(
            {
                "kind": kind,
                "strength": int(level["strength"]),
                "missing_rate": float(level["missing_rate"]),
                "rank": {"ours": first_hit_rank(row, sub_labels, shape.label, position)},
                "rank_with_original": {"ours": first_hit_rank(row, sub_labels, shape.label, None)},
            }
        )


def _sweep_rows(swept: _Sweep | None, plan: _Plan) -> list[dict[str, Any]]:
    if swept is None:
        return []
    rows = []
    for n_atoms, sparsity in swept.settings:
        records = swept.records.get(_sweep_name(n_atoms, sparsity), [])
        hits = {
            kind: {mode: measures.hit_rows(records, "ours", kind, mode, plan.strengths) for mode in MODES}
            for kind in plan.partial
        }
        rows.append({"n_atoms": n_atoms, "sparsity": sparsity, "rows": hits})
    return rows


def _sweep_name(n_atoms: int, sparsity: int) -> str:
    return f"K{n_atoms}T{sparsity}"


def _sweep_classes(database: list[Described], n_classes: int | None, seed: int) -> tuple[list[str], str]:
    """The classes the sweep runs on (all, or a seeded subset of ``n_classes``) and the note saying which."""
    labels = sorted({s.label for s, _ in database})
    if n_classes is None or n_classes >= len(labels):
        return labels, "on the whole database"
    rng = np.random.default_rng([seed, 7])
    chosen = sorted(rng.choice(labels, size=n_classes, replace=False).tolist())
    return chosen, f"on {n_classes} of {len(labels)} classes ({', '.join(chosen)})"


def _sweep_settings(params: Params, sparsities: Sequence[int], atoms: Sequence[int]) -> list[tuple[int, int]]:
    """``(n_atoms, sparsity)`` pairs: each sparsity at ``params.n_atoms``, then each size at ``params.sparsity``."""
    settings = [(params.n_atoms, t) for t in sparsities if t <= min(params.n_atoms, params.n_times)]
    settings += [(k, params.sparsity) for k in atoms if (k, params.sparsity) not in settings]
    return settings


# ----------------------------------------------------------------------------------------------------
# the report


def _assemble_report(
    folder: Path,
    run: _Run,
    database: list[Described],
    records: list[dict[str, Any]],
    plan: _Plan,
    workers: int,
    *,
    swept: _Sweep | None,
    code: str,
) -> EvaluationReport:
    """The report: settings, the per-query outcomes and every table computed from them."""
    classes: dict[str, int] = {}
    for shape, _ in database:
        classes[shape.label] = classes.get(shape.label, 0) + 1
    complete = "complete" in plan.kinds
    return EvaluationReport(
        dataset=folder.resolve().name,
        folder=str(folder),
        n_shapes=len(database),
        classes=classes,
        params=run.params.as_dict(),
        params_version=run.params.version,
        cache_keys={
            "descriptors": run.keys.descriptors,
            "baselines": run.keys.baselines,
            "dictionaries": run.keys.dictionaries,
            "cuts": run.keys.cuts,
        },
        settings=_settings(plan, records, workers, run.ranking, run.keys.version_draw),
        missing_rates=measures.missing_summary(records, plan.partial, plan.strengths),
        pieces={kind: measures.pieces_summary(records, kind, plan.strengths) for kind in plan.partial},
        hit_rates={
            method: {
                kind: {mode: measures.hit_rows(records, method, kind, mode, plan.strengths) for mode in MODES}
                for kind in plan.partial
            }
            for method in METHODS
        },
        complete={
            method: measures.complete_row(records, method, resamples=plan.resamples, seed=plan.seed)
            for method in METHODS
        }
        if complete
        else {},
        per_class=measures.per_class(records, plan.partial, plan.strengths),
        sweep=_sweep_rows(swept, plan),
        sweep_note=swept.note if swept else "not run",
        queries=records,
        failures=run.failures,
        timings=run.timings,
        versions=dict(software_versions(), core=code),
        created=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    )


def _settings(
    plan: _Plan, records: list[dict[str, Any]], workers: int, ranking: Ranking, version_draw: int = 0
) -> dict[str, Any]:
    sources = sorted({q["file"] for q in records if q["kind"] in PARTIAL})
    return {
        "sources": "every shape" if plan.per_class is None else f"{plan.per_class} shape(s) per class, seeded",
        "queries_per_class": plan.per_class,
        "n_sources": len(sources),
        "kinds": list(plan.kinds),
        "n_queries": {kind: sum(q["kind"] == kind for q in records) for kind in plan.kinds},
        "strengths": list(plan.strengths),
        "targets": list(plan.targets),
        "n_holes": plan.n_holes,
        "cut_styles": {kind: PARTIAL_KINDS[kind] for kind in plan.partial},
        "seed": plan.seed,
        "version_draw": version_draw,
        "ranking": asdict(ranking),
        "workers": workers,
        "headline": "leave_one_out",
        "intervals": {
            "hit_rates": "Wilson score, 95 %",
            "complete": f"percentile bootstrap over queries, 95 %, {plan.resamples} resamples, seed {plan.seed}",
        },
        "hks_bof": {
            "times": baselines.HKS_TIMES.tolist(),
            "eigenpairs": baselines.N_EIGENPAIRS,
            "words": baselines.N_WORDS,
            "assignment": "soft (Gaussian, sigma = median nearest-word distance), L1 distance",
            "scale": "unit surface area",
        },
        "shape_dna": {"eigenvalues": baselines.N_SHAPE_DNA, "distance": "Euclidean, Weyl-normalised"},
    }


def _quiet(stage: str, done: int, total: int) -> None:
    """The progress callback when the caller gives none."""


# ----------------------------------------------------------------------------------------------------
# ranks and seeds


def first_hit_rank(distances: np.ndarray, labels: np.ndarray, label: str, exclude: int | None) -> int:
    """1-based rank of the first database shape of class `label` (-1 if none), database index `exclude` left out."""
    order = _ranking(distances, exclude)
    found = np.flatnonzero(labels[order] == label)
    return int(found[0]) + 1 if len(found) else -1


def _ranking(distances: np.ndarray, exclude: int | None) -> np.ndarray:
    """Database indices by increasing distance (ties in database order), `exclude` left out."""
    order = np.argsort(distances, kind="stable")
    return order if exclude is None else order[order != exclude]


def _choose_sources(labels: list[str], per_class: int | None, seed: int) -> list[int]:
    """Database shapes to cut queries from: all, or `per_class` per class, seeded, in database order."""
    if per_class is None:
        return list(range(len(labels)))
    rng = np.random.default_rng(seed)
    chosen: list[int] = []
    for label in sorted(set(labels)):
        members = [i for i, value in enumerate(labels) if value == label]
        chosen += rng.choice(members, size=min(per_class, len(members)), replace=False).tolist()
    return sorted(int(i) for i in chosen)


def cut_seed(seed: int, file: str) -> int:
    """The cut seed of one source, from the run's seed and the file's name.

    Not from the shape's position, so that a query is the same query in every run with this seed whichever other
    shapes are in it (a failed database shape, a `queries_per_class` run): what pairs two runs' queries.
    """
    name = int.from_bytes(hashlib.sha256(file.encode()).digest()[:4], "little")
    return int(np.random.SeedSequence([seed, name]).generate_state(1)[0])


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ----------------------------------------------------------------------------------------------------
# workers


def _one_thread_per_child() -> None:
    """Process initializer: one BLAS/OpenMP thread and one numba thread in each worker process.

    Through the libraries, with no environment writes: unpickling this function has already imported numpy and
    scipy, so BLAS has read its thread variables (once, at load) and only threadpoolctl can still limit it.
    numba's `set_num_threads` is per thread, and a pool child runs its initializer and all its tasks on its main
    thread; it goes first because it starts numba's threading layer, which may load an OpenMP runtime that
    threadpoolctl then limits too.
    """
    numba.set_num_threads(1)
    threadpool_limits(1)


class _Inline(Executor):
    """An executor that runs each call at once in this process (``workers=1``)."""

    def submit(self, fn, /, *args, **kwargs):  # type: ignore[override]
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller through the future
            future.set_exception(exc)
        return future


def _executor(workers: int) -> Executor:
    if workers <= 1:
        return _Inline()
    # The children limit their pools in `_one_thread_per_child` and nothing writes an environment variable:
    # setting NUMBA_NUM_THREADS in this process's environment instead would make numba raise at its next compile
    # here once its threads have started.
    return ProcessPoolExecutor(
        max_workers=workers, mp_context=multiprocessing.get_context("spawn"), initializer=_one_thread_per_child
    )


def _run(pool: Executor, fn: Callable[..., Any], tasks: list[tuple], stage: str, notify: Progress) -> list[Any]:
    futures = [pool.submit(fn, *task) for task in tasks]
    notify(stage, 0, len(futures))
    results: list[Any] = [None] * len(futures)
    pending = dict(enumerate(futures))
    done_count = 0
    while pending:
        finished, _ = wait(list(pending.values()), return_when=FIRST_COMPLETED)
        for index in [i for i, f in pending.items() if f in finished]:
            results[index] = pending.pop(index).result()
            done_count += 1
            notify(stage, done_count, len(futures))
    return results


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
