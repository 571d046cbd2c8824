"""Offline retrieval evaluation (``sparseshape evaluate``): three query kinds, baselines, intervals, comparisons."""

# Outside the pure core: it pins thread pools (threadpoolctl) and plots (matplotlib, inside `write_plot`). It imports
# the core and the numeric stack only, and nothing in the core imports it (tests/core/test_purity.py).

from sparseshape.evaluation.cache import code_digest
from sparseshape.evaluation.compare import Comparison, compare_runs, render_comparison
from sparseshape.evaluation.measures import DEFAULT_KINDS, KINDS, MODES
from sparseshape.evaluation.report import (
    METHOD_NAMES,
    METHODS,
    EvaluationReport,
    load_json,
    render_markdown,
    save_json,
    write_plot,
)
from sparseshape.evaluation.run import read_dataset, run_evaluation, software_versions

__all__ = [
    "DEFAULT_KINDS",
    "KINDS",
    "METHODS",
    "METHOD_NAMES",
    "MODES",
    "Comparison",
    "EvaluationReport",
    "code_digest",
    "compare_runs",
    "load_json",
    "read_dataset",
    "render_comparison",
    "render_markdown",
    "run_evaluation",
    "save_json",
    "software_versions",
    "write_plot",
]
