"""The evaluation's disk cache: every stage keyed by the parameters and the source code it reads, nothing more.

A K-SVD-only change (iterations, sparsity, the coding used for scoring) must not recompute descriptors, cuts or
baseline features, and a change to a descriptor parameter must. So each stage has its own key:

===================  ==============================================================================================
stage                key
===================  ==============================================================================================
cuts                 mesh sha256, kind, strength, targets, holes, cut seed; source of ``CUT_CODE``
descriptors          the above (queries) or the mesh sha256 (database); `descriptor_fields` of Params;
                     source of ``DESCRIPTOR_CODE``
baselines            the above; ``Params.laplacian``; source of ``BASELINE_CODE``
versions             mesh sha256; the descriptors' key; ``Params.augment``; source of ``VERSION_CODE``
dictionaries         mesh sha256; the full ``Params.version``; source of ``DICTIONARY_CODE``
distributions        mesh sha256 (database shapes) or the cut (queries); source of ``DISTRIBUTION_CODE`` (the shape
                     distribution has no parameter); a version's also the versions' key
===================  ==============================================================================================

Every Params field is in exactly one of ``DESCRIPTOR_FIELDS``, ``DICTIONARY_FIELDS`` and ``LABEL_FIELDS``
(tests/evaluation/test_cache.py fails on a field that is in none). A field nobody classified yet is treated as a
descriptor field, so forgetting one costs a recomputation, never a stale result.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, fields
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from sparseshape.pipeline import ALGORITHM_REVISION, Params

# Bump when the cached content of a stage changes meaning in a way the hashed source does not show.
CACHE_REVISION = 2

# What `sparseshape.pipeline.describe_query` reads (the spectrum, the I-HKS times, the boundary exclusion, capping,
# which pieces of a query are described).
DESCRIPTOR_FIELDS = (
    "n_eigenpairs",
    "n_times",
    "signature",
    "time_window",
    "boundary_rings",
    "laplacian",
    "cap_holes",
    "cap_fairing",
    "cap_rings",
    "min_piece_share",
    "bridge_share",
    "max_descriptors",
)
# What only K-SVD (`pipeline.learn_dictionary`), the partial versions it learns from beside a shape's own
# descriptors (`pipeline.version_descriptors`, keyed in their own stage) or scoring reads. n_atoms is also
# describe_query's lower bound on usable descriptors; the evaluation applies that bound itself to cached
# descriptors (`tasks.enough_descriptors`).
DICTIONARY_FIELDS = (
    "n_atoms",
    "sparsity",
    "max_iter",
    "tolerance",
    "seed",
    "ksvd_coding",
    "ksvd_replacement",
    "coding",
    "augment",
    "augment_share",
)
# Names only: never change a result.
LABEL_FIELDS = ("preset",)

# Source files (relative to the `sparseshape` package) each stage's results are computed by.
_CUT_MODULES = ("errors.py", "mesh.py", "incomplete.py")
_SPECTRUM_MODULES = ("errors.py", "mesh.py", "spectrum.py", "descriptors.py")
CUT_CODE = _CUT_MODULES
DESCRIPTOR_CODE = (
    *_SPECTRUM_MODULES,
    "capping.py",
    "bridging.py",
    "sampling.py",
    "pieces.py",
    "pipeline.py",
    "evaluation/tasks.py",
)
BASELINE_CODE = (*_SPECTRUM_MODULES, "bof.py", "evaluation/baselines.py", "evaluation/tasks.py")
VERSION_CODE = (*DESCRIPTOR_CODE, *_CUT_MODULES, "budget.py")
DISTRIBUTION_CODE = ("errors.py", "mesh.py", "distribution.py", "evaluation/distributions.py")
DICTIONARY_CODE = (*VERSION_CODE, "sparse.py", "_kernels.py")
# Everything above: the core digest printed in a report's Software line.
CODE_MODULES = tuple(
    dict.fromkeys(
        (*CUT_CODE, *DESCRIPTOR_CODE, *BASELINE_CODE, *DICTIONARY_CODE, "similarity.py", "ranking.py",
         "covariance.py", "levels.py", "evaluation/scoring.py", *DISTRIBUTION_CODE)
    )
)


def unclassified_fields() -> list[str]:
    """Params fields in none of ``DESCRIPTOR_FIELDS``, ``DICTIONARY_FIELDS``, ``LABEL_FIELDS``."""
    known = {*DESCRIPTOR_FIELDS, *DICTIONARY_FIELDS, *LABEL_FIELDS}
    return [f.name for f in fields(Params) if f.name not in known]


def descriptor_fields() -> tuple[str, ...]:
    """The Params fields descriptors are keyed by: ``DESCRIPTOR_FIELDS`` plus any field not classified yet."""
    return (*DESCRIPTOR_FIELDS, *unclassified_fields())


def descriptor_key(params: Params) -> str:
    """Short hash of what a descriptor depends on: `descriptor_fields`, the algorithm revision, the code."""
    values = {name: getattr(params, name) for name in descriptor_fields()}
    return "d-" + _digest([values, ALGORITHM_REVISION, code_digest(DESCRIPTOR_CODE)])[:12]


def baseline_key(params: Params) -> str:
    """Short hash of what the baselines' spectral features depend on: the Laplacian and the code."""
    return "b-" + _digest([params.laplacian, code_digest(BASELINE_CODE)])[:12]


def version_key(params: Params, version_draw: int = 0) -> str:
    """Short hash of what a shape's partial versions' descriptors depend on: the descriptors' key, the versions
    asked for (``Params.augment``), their draw (`sparseshape.pipeline.partial_versions`; draw 0 keys as before
    draws existed) and the code that cuts and describes them."""
    draw = [version_draw] if version_draw else []
    return "v-" + _digest([descriptor_key(params), params.augment, code_digest(VERSION_CODE), *draw])[:12]


def dictionary_key(params: Params, version_draw: int = 0) -> str:
    """Short hash of what a dictionary depends on: every parameter (``Params.version``), the versions' draw it
    learned from (none for draw 0) and the code."""
    draw = f"-draw{version_draw}" if version_draw else ""
    return f"{params.version}{draw}-" + _digest([code_digest(DICTIONARY_CODE)])[:8]


@dataclass(frozen=True)
class StageKeys:
    """The keys of one run's stages, taken once in the parent process at the start (so a source file edited
    while the run goes on cannot give the workers other keys than the parent's)."""

    descriptors: str
    baselines: str
    dictionaries: str
    cuts: str
    versions: str
    version_draw: int = 0  # which draw of the partial versions the database learns from (`partial_versions`)
    distributions: str = ""

    @classmethod
    def of(cls, params: Params, version_draw: int = 0) -> StageKeys:
        return cls(descriptor_key(params), baseline_key(params), dictionary_key(params, version_draw),
                   code_digest(CUT_CODE), version_key(params, version_draw), version_draw,
                   "g-" + code_digest(DISTRIBUTION_CODE)[:12])


def cut_key(
    keys: StageKeys, sha256: str, kind: str, strength: int, targets: tuple[float, ...], n_holes: int, cut_seed: int
) -> str:
    """Identity of one incomplete query: which mesh, how it was cut, and the code that cut it."""
    return _digest([sha256, kind, strength, list(targets), n_holes, cut_seed, keys.cuts])[:32]


def entry_key(*parts: object) -> str:
    """The file name of one cache entry: a hash of its stage key and what it is of."""
    return _digest(list(map(str, parts)))[:32]


@cache
def code_digest(modules: tuple[str, ...] = CODE_MODULES) -> str:
    """Short sha256 of the source of `modules` (paths relative to the `sparseshape` package); cached per process."""
    package = Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    for name in modules:
        file = package / name
        if file.is_file():
            digest.update(name.encode() + b"\0" + file.read_bytes())
    return f"code-{digest.hexdigest()[:12]}"


def cache_file(root: str | None, stage: str, key: str) -> Path | None:
    """Where a stage's entry lives (None when caching is off)."""
    if root is None:
        return None
    return Path(root) / f"c{CACHE_REVISION}" / stage / f"{key}.npz"


def load(file: Path | None) -> dict[str, Any] | None:
    """A cached entry, or None when there is none (or it is torn)."""
    if file is None or not file.is_file():
        return None
    try:
        with np.load(file, allow_pickle=False) as data:
            return {k: (data[k].item() if data[k].ndim == 0 else data[k]) for k in data.files}
    except (OSError, ValueError, EOFError):  # a torn or foreign file: recompute
        return None


def save(file: Path | None, values: dict[str, Any]) -> None:
    """Write an entry atomically (a temporary file renamed into place), so a reader never sees half of it."""
    if file is None:
        return
    file.parent.mkdir(parents=True, exist_ok=True)
    temporary = file.with_name(f"{file.stem}.{os.getpid()}.tmp.npz")
    np.savez(temporary, **{k: np.asarray(v) for k, v in values.items()})  # type: ignore[arg-type]
    os.replace(temporary, file)


def _digest(value: object) -> str:
    return hashlib.sha256(json.dumps([CACHE_REVISION, value], sort_keys=True, default=str).encode()).hexdigest()
