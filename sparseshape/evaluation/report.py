"""What one evaluation measured (`EvaluationReport`) and its three renderings: Markdown, a PNG plot and JSON.

matplotlib is imported inside `write_plot` only, so reading or rendering a report as text never loads it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np

METHODS = ("ours", "hks_bof", "shape_dna")
METHOD_NAMES = {"ours": "Ours", "hks_bof": "HKS-BoF", "shape_dna": "Shape-DNA"}
# The JSON layout: 2 has three query kinds, intervals and per-query pairing keys (1: the 15-queries protocol).
FORMAT = 2

_KIND_NAMES = {
    "cuts": "cuts (parts removed)",
    "holes": "holes (every piece kept)",
    "balls": "balls carved in space (every piece kept)",
}
# The misses table lists this many queries; the rest are counted in one last row (they are all in the JSON).
_MISSES_SHOWN = 40


@dataclass
class EvaluationReport:
    """Everything one evaluation measured; plain data, so ``as_dict`` is its JSON.

    ``queries`` holds one outcome per query (see `sparseshape.evaluation.measures`): its pairing ``id`` (source
    file, kind, strength, seed), the rank of the first same-class result per method (``rank``: own original left
    out; ``rank_with_original``), and for complete queries FT/ST/E/DCG. ``hit_rates[method][kind][mode]`` is a list
    of rows ``{"strengths": "1" | ... | "all", "n_queries", "missing_rate", "top{k}", "top{k}_hits",
    "top{k}_ci"}``; ``complete[method]`` holds NN/FT/ST/E/DCG and ``{nn,ft,st}_ci``.
    """

    dataset: str
    folder: str
    n_shapes: int
    classes: dict[str, int]
    params: dict[str, Any]
    params_version: str
    cache_keys: dict[str, str]
    settings: dict[str, Any]
    missing_rates: dict[str, dict[str, dict[str, float]]]
    pieces: dict[str, dict[str, dict[str, float]]]
    hit_rates: dict[str, dict[str, dict[str, list[dict[str, Any]]]]]
    complete: dict[str, dict[str, Any]]
    per_class: dict[str, dict[str, dict[str, float]]]
    sweep: list[dict[str, Any]]
    sweep_note: str
    queries: list[dict[str, Any]]
    failures: list[dict[str, str]]
    timings: dict[str, float]
    versions: dict[str, str]
    command: str = ""
    created: str = ""
    notes: list[str] = field(default_factory=list)
    format: int = FORMAT

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvaluationReport:
        """The report of a JSON dict; raises ValueError for another layout (an earlier protocol's file)."""
        if data.get("format") != FORMAT:
            raise ValueError(
                f"a report of layout {data.get('format', 1)}, not {FORMAT}: written by the earlier protocol "
                "(15 queries per strength, no intervals, no pairing keys); rerun `sparseshape evaluate` for it"
            )
        return cls(**data)

    @property
    def partial_kinds(self) -> list[str]:
        return [k for k in self.settings["kinds"] if k != "complete"]


# ----------------------------------------------------------------------------------------------------
# Markdown


def render_markdown(report: EvaluationReport, heading_level: int = 2) -> str:
    """The report as Markdown: leave-one-out hit rates first (with intervals), then everything else."""
    h = "#" * heading_level
    lines = [
        *_summary(report, h),
        *_top3_table(report, h, "leave_one_out"),
        *_top1_top5_table(report, h),
        *_complete_table(report, h),
        *_top3_table(report, h, "with_original"),
        *_pieces_table(report, h),
        *_per_class_table(report, h),
        *_sweep_tables(report, h),
        *_misses_table(report, h),
        *_failures(report, h),
        *_footer(report),
    ]
    return "\n".join(lines)


def format_rate(value: float | None, interval: list[float] | tuple[float, float] | None) -> str:
    """A hit rate in percent with its interval: ``94 [88–97]``; ``–`` when undefined."""
    if not _finite(value):
        return "–"
    return f"{100 * value:.0f}" + _bracket([100 * x for x in interval] if _interval(interval) else None, "{:.0f}")


def format_mean(value: float | None, interval: list[float] | tuple[float, float] | None) -> str:
    """A mean in [0, 1] with three decimals and its interval: ``0.957 [0.894–1.000]``."""
    if not _finite(value):
        return "–"
    return f"{value:.3f}" + _bracket(list(interval) if _interval(interval) else None, "{:.3f}")


def _bracket(interval: list[float] | None, style: str) -> str:
    return "" if interval is None else f" [{style.format(interval[0])}–{style.format(interval[1])}]"


def _summary(report: EvaluationReport, h: str) -> list[str]:
    settings = report.settings
    counts = ", ".join(f"{n} {kind}" for kind, n in settings["n_queries"].items())
    targets = " / ".join(f"{100 * t:.0f}" for t in settings["targets"])
    lines = [f"{h} `{report.dataset}`: {report.n_shapes} shapes, {len(report.classes)} classes", ""]
    if report.command:
        lines.append(f"Command: `{report.command}`  ")
    lines.append(
        f"Created {report.created}; preset `{report.params.get('preset')}`, params version "
        f"`{report.params_version}` (descriptors cached as `{report.cache_keys['descriptors']}`); queries from "
        f"{settings['sources']} ({settings['n_sources']} sources): {counts}; strengths "
        f"{', '.join(map(str, settings['strengths']))} = {targets} % missing, {settings['n_holes']} holes per "
        f"`holes` or `balls` query, seed {settings['seed']}; total {report.timings.get('total', 0) / 60:.1f} min with "
        f"{settings['workers']} worker(s)."
    )
    missing = "; ".join(
        f"{kind} "
        + ", ".join(f"{s}: {100 * v['mean']:.1f}% ({100 * v['min']:.1f}–{100 * v['max']:.1f})" for s, v in rows.items())
        for kind, rows in report.missing_rates.items()
    )
    if missing:
        lines += ["", f"Missing rate (eq. 10) per strength, mean (min–max): {missing}."]
    return [*lines, ""]


def _top3_table(report: EvaluationReport, h: str, mode: str) -> list[str]:
    if not report.partial_kinds:
        return []
    title = (
        "Top-3 hit rate in % [95 % Wilson interval], each query's own original left out (headline)"
        if mode == "leave_one_out"
        else "Top-3 hit rate in % [95 % Wilson interval], originals in the database (paper's Dataset 2)"
    )
    lines = [f"{h}# {title}", ""]
    lines.append("| kind | strength | missing | " + " | ".join(METHOD_NAMES[m] for m in METHODS) + " | queries |")
    lines.append("|---|---|---|" + "---|" * len(METHODS) + "---|")
    for kind in report.partial_kinds:
        for row in report.hit_rates["ours"][kind][mode]:
            cells = [_cell(report, m, kind, mode, row["strengths"], 3) for m in METHODS]
            lines.append(
                f"| {kind} | {row['strengths']} | {100 * row['missing_rate']:.1f}% | "
                + " | ".join(cells)
                + f" | {row['n_queries']} |"
            )
    return [*lines, ""]


def _top1_top5_table(report: EvaluationReport, h: str) -> list[str]:
    if not report.partial_kinds:
        return []
    lines = [f"{h}# Top-1 and Top-5 hit rates in % [95 % Wilson interval], leave-one-out", ""]
    header = [f"{METHOD_NAMES[m]} Top-{k}" for m in METHODS for k in (1, 5)]
    lines.append("| kind | strength | " + " | ".join(header) + " |")
    lines.append("|---|---|" + "---|" * len(header))
    for kind in report.partial_kinds:
        for row in report.hit_rates["ours"][kind]["leave_one_out"]:
            cells = [_cell(report, m, kind, "leave_one_out", row["strengths"], k) for m in METHODS for k in (1, 5)]
            lines.append(f"| {kind} | {row['strengths']} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def _complete_table(report: EvaluationReport, h: str) -> list[str]:
    if not report.complete:
        return []
    lines = [
        f"{h}# Complete shapes: each queries all the others (paper's Table 4), [95 % bootstrap interval]",
        "",
        "| method | NN | FT | ST | E | DCG | queries |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in METHODS:
        s = report.complete[m]
        cells = [format_mean(s[k], s.get(f"{k}_ci")) for k in ("nn", "ft", "st")]
        cells += [f"{s[k]:.3f}" if _finite(s[k]) else "–" for k in ("e", "dcg")]
        lines.append(f"| {METHOD_NAMES[m]} | " + " | ".join(cells) + f" | {s['n_queries']} |")
    return [*lines, ""]


def _pieces_table(report: EvaluationReport, h: str) -> list[str]:
    lines: list[str] = []
    for kind in ("holes", "balls"):
        if report.pieces.get(kind):
            lines += _kind_pieces_table(report, h, kind)
    return lines


def _kind_pieces_table(report: EvaluationReport, h: str, kind: str) -> list[str]:
    pieces = report.pieces[kind]
    lines = [
        f"{h}# {kind.capitalize()}: pieces per query (all passed to `describe_query`; `min_piece_share` = "
        f"{report.params.get('min_piece_share')} and `bridge_share` = {report.params.get('bridge_share')} "
        "decide which it describes)",
        "",
        "| strength | queries | with > 1 piece | mean pieces | max pieces | mean pieces described "
        "| mean / max area outside the largest |",
        "|---|---|---|---|---|---|---|",
    ]
    for s, v in pieces.items():
        lines.append(
            f"| {s} | {v['n']} | {v['several']} | {v['mean_pieces']:.2f} | {v['max_pieces']} | "
            f"{v['mean_described_pieces']:.2f} | "
            f"{100 * v['mean_outside_largest']:.1f}% / {100 * v['max_outside_largest']:.1f}% |"
        )
    return [*lines, ""]


def _per_class_table(report: EvaluationReport, h: str) -> list[str]:
    if not report.per_class:
        return []
    strengths = [str(s) for s in report.settings["strengths"]]
    kinds = [k for k in report.partial_kinds if report.per_class.get(k)]
    if not kinds:
        return []
    columns = [(k, s) for k in kinds for s in strengths]
    lines = [
        f"{h}# Ours per class: leave-one-out Top-3 in % by kind and strength",
        "",
        "| class | " + " | ".join(f"{k} {s}" for k, s in columns) + " |",
        "|---|" + "---|" * len(columns),
    ]
    labels = sorted({label for k in kinds for label in report.per_class[k]})
    for label in labels:
        cells = [_pct(report.per_class[k].get(label, {}).get(s)) for k, s in columns]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def _sweep_tables(report: EvaluationReport, h: str) -> list[str]:
    if not report.sweep:
        return []
    lines = [
        f"{h}# Sweep: ours' leave-one-out Top-3 in % [95 %] vs sparsity T and dictionary size K",
        "",
        f"Sweep {report.sweep_note}.",
        "",
    ]
    first = report.sweep[0]["rows"]
    columns = [(kind, r["strengths"]) for kind in first for r in first[kind]["leave_one_out"]]
    lines.append("| K | T | " + " | ".join(f"{k} {s}" for k, s in columns) + " |")
    lines.append("|---|---|" + "---|" * len(columns))
    for entry in report.sweep:
        cells = []
        for kind, name in columns:
            row = _row_for(entry["rows"][kind]["leave_one_out"], name)
            cells.append("–" if row is None else format_rate(row["top3"], row["top3_ci"]))
        lines.append(f"| {entry['n_atoms']} | {entry['sparsity']} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def _misses_table(report: EvaluationReport, h: str) -> list[str]:
    worst = [q for q in report.queries if q["kind"] != "complete" and not 0 < q["rank"]["ours"] <= 3]
    if not worst:
        return []
    lines = [
        f"{h}# Ours' leave-one-out misses (first same-class result below rank 3)",
        "",
        "| query source | class | kind | strength | missing | pieces | first hit (ours / HKS-BoF / Shape-DNA) "
        "| ours top 5 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    ordered = sorted(worst, key=lambda q: (q["kind"], q["class"], q["strength"], q["file"]))
    for q in ordered[:_MISSES_SHOWN]:
        ranks = " / ".join(str(q["rank"][m]) for m in METHODS)
        lines.append(
            f"| {q['file']} | {q['class']} | {q['kind']} | {q['strength']} | {100 * q['missing_rate']:.1f}% | "
            f"{q['pieces']} | {ranks} | {', '.join(q['top5'])} |"
        )
    if len(worst) > _MISSES_SHOWN:
        lines.append(f"| … {len(worst) - _MISSES_SHOWN} more in the JSON | | | | | | | |")
    return [*lines, ""]


def _failures(report: EvaluationReport, h: str) -> list[str]:
    if not report.failures:
        return []
    return [f"{h}# Failures", "", *(f"- `{f['file']}` ({f['stage']}): {f['error']}" for f in report.failures), ""]


def _footer(report: EvaluationReport) -> list[str]:
    timings = ", ".join(f"{k} {v:.0f} s" for k, v in report.timings.items() if k != "describe_mean_per_shape")
    keys = ", ".join(f"{k} `{v}`" for k, v in report.cache_keys.items())
    return [
        *(f"- {note}" for note in report.notes),
        f"Timings: {timings}; describing one database shape took "
        f"{report.timings.get('describe_mean_per_shape', 0):.1f} s on average. Cache keys: {keys}.",
        "",
        "Software: " + ", ".join(f"{k} {v}" for k, v in report.versions.items()) + ".",
        "",
    ]


def _cell(report: EvaluationReport, method: str, kind: str, mode: str, name: str, k: int) -> str:
    row = _row_for(report.hit_rates[method][kind][mode], name)
    return "–" if row is None else format_rate(row[f"top{k}"], row[f"top{k}_ci"])


def _pct(value: float | None) -> str:
    return f"{100 * value:.0f}" if _finite(value) else "–"


def _finite(value: object) -> TypeGuard[float]:
    return isinstance(value, (int, float)) and math.isfinite(value)


def _interval(value: object) -> TypeGuard[list[float] | tuple[float, float]]:
    return isinstance(value, (list, tuple)) and len(value) == 2 and all(_finite(x) for x in value)


def _row_for(rows: list[dict[str, Any]], name: str) -> dict[str, Any] | None:
    return next((r for r in rows if r["strengths"] == name), None)


# ----------------------------------------------------------------------------------------------------
# plot and JSON


def write_plot(reports: Iterable[EvaluationReport], path: str | Path) -> None:
    """PNG: leave-one-out Top-3 hit rate vs missing area per method, with 95 % intervals; one row per report."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    reports = [r for r in reports if r.partial_kinds]
    if not reports:
        return
    columns = max(len(r.partial_kinds) for r in reports)
    figure, axes = plt.subplots(len(reports), columns, figsize=(5 * columns, 3.6 * len(reports)), squeeze=False)
    colours = {"ours": "tab:red", "hks_bof": "tab:blue", "shape_dna": "tab:green"}
    for row, report in zip(axes, reports, strict=True):
        for ax, kind in zip(row, report.partial_kinds, strict=False):
            for offset, method in zip((-0.3, 0.0, 0.3), METHODS, strict=True):
                single = [r for r in report.hit_rates[method][kind]["leave_one_out"] if r["strengths"] != "all"]
                x = np.array([100 * r["missing_rate"] for r in single]) + offset
                y = np.array([100 * r["top3"] for r in single])
                ci = np.array([[100 * r["top3_ci"][0], 100 * r["top3_ci"][1]] for r in single]).reshape(-1, 2)
                ax.errorbar(
                    x, y, yerr=[y - ci[:, 0], ci[:, 1] - y], fmt="-o", color=colours[method], capsize=3,
                    label=f"{METHOD_NAMES[method]} Top-3",
                )
            ax.set_ylim(0, 102)
            ax.set_xlabel("missing area (%)")
            ax.set_ylabel("leave-one-out Top-3 (%)")
            ax.set_title(f"{report.dataset}: {_KIND_NAMES.get(kind, kind)}")
            ax.grid(alpha=0.3)
        for ax in row[len(report.partial_kinds) :]:
            ax.set_visible(False)
    axes[0][0].legend(fontsize=7, loc="lower left")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def save_json(report: EvaluationReport, path: str | Path) -> None:
    Path(path).write_text(json.dumps(_no_nan(report.as_dict()), indent=1, default=_json_default) + "\n")


def load_json(path: str | Path) -> EvaluationReport:
    """A report written by `save_json`; ValueError for a file of an earlier layout."""
    return EvaluationReport.from_dict(json.loads(Path(path).read_text()))


def _no_nan(value: Any) -> Any:
    """NaN (an undefined rate or interval) as JSON null, not the non-standard ``NaN`` token."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _no_nan(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_no_nan(v) for v in value]
    return value


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return _no_nan(value.item())
    if isinstance(value, np.ndarray):
        return _no_nan(value.tolist())
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
