"""Two runs on the same queries, compared query by query (`sparseshape evaluate compare`), and the rule for a default.

Queries are paired by their ``id`` (source file, kind, strength, seed; complete queries by file), and a pair
counts only when both runs saw the same query: the same mesh (sha256) and, for a partial query, the same cut
(missing rate). Per set (one pair of runs) and pooled over all sets, for every kind × strength, the difference
B − A of a measure gets a 95 % interval from the paired data (`sparseshape.evaluation.intervals`):

* Top-k (partial queries) and NN (complete): Newcombe's hybrid score interval for paired proportions, with the
  discordant counts (queries only A hits, only B hits) it rests on;
* FT (complete): the paired percentile bootstrap over queries, stratified by set when pooled;
* precision among ours' first five results (partial queries, leave-one-out, ``p@5``): the same bootstrap. A
  graded measure for a set whose Top-3 is at its ceiling; shown, not read by the rule.

The rule (issue 13): **a default changes only when it is better on the pooled queries of both sets and not worse
beyond the interval on either set.** Here "better" is read as better beyond the interval too — the pooled
difference's interval lies above zero —, since a point estimate alone is what let an earlier default through;
"not worse" is checked on each set's pooled partial queries and on its complete NN and FT, and "better" on the
same three measures pooled over the sets: a change that only touches complete queries (issue 13's fusion) is
judged on them, one that only touches partial queries on those.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from sparseshape.evaluation import measures
from sparseshape.evaluation.intervals import (
    RESAMPLES,
    PairedDifference,
    paired_bootstrap_difference,
    paired_proportion_difference,
)
from sparseshape.evaluation.report import METHOD_NAMES, EvaluationReport

ADOPT = "adopt"
NO_CHANGE = "no change"
# Two paired partial queries are the same cut when their missing rates agree this closely.
_SAME_CUT = 1e-9
# What the "not worse beyond the interval" condition looks at on each set: (kind, strength, measure).
_GUARDED = (("partial", "all", "top"), ("complete", "-", "nn"), ("complete", "-", "ft"))


@dataclass(frozen=True)
class ComparisonRow:
    """One measure of B against A on one group of paired queries."""

    set: str
    kind: str  # "cuts", "holes", "partial" (both pooled) or "complete"
    strength: str  # "1", "2", "3", "all"; "-" for complete queries
    measure: str  # "top3" (or top1/top5), "p@5", "nn", "ft"
    first: float
    second: float
    difference: PairedDifference


@dataclass
class Comparison:
    """Every row of a comparison, the verdict of the rule and why."""

    sets: list[str]
    first: list[str]
    second: list[str]
    method: str
    mode: str
    k: int
    rows: list[ComparisonRow]
    verdict: str
    reason: str
    notes: list[str] = field(default_factory=list)
    intervals: dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def compare_runs(
    pairs: Sequence[tuple[EvaluationReport, EvaluationReport]],
    *,
    method: str = "ours",
    mode: str = "leave_one_out",
    k: int = 3,
    resamples: int = RESAMPLES,
    seed: int = 0,
) -> Comparison:
    """Compare run B with run A on each set's paired queries and pooled over the sets; apply the rule.

    Parameters
    ----------
    pairs : sequence of (EvaluationReport, EvaluationReport)
        ``(A, B)`` per set (data set): A is the current default, B the candidate. Each pair must share queries.
    method : str
        Whose outcomes are compared (a key of ``METHOD_NAMES``); the same in both runs.
    mode : {"leave_one_out", "with_original"}
        Partial queries' setting; complete queries always leave themselves out.
    k : int
        Top-k of partial queries.
    resamples, seed
        The paired bootstrap (FT).

    Raises
    ------
    ValueError
        No pairs, an unknown method or mode, or a pair with no query in common.
    """
    if not pairs:
        raise ValueError("need at least one pair of runs (A, B)")
    if method not in METHOD_NAMES:
        raise ValueError(f"method must be one of {tuple(METHOD_NAMES)}, got {method!r}")
    if mode not in measures.MODES:
        raise ValueError(f"mode must be one of {measures.MODES}, got {mode!r}")
    notes: list[str] = []
    names = _set_names(pairs)
    matched = [_match(a, b, name, notes) for (a, b), name in zip(pairs, names, strict=True)]
    rows: list[ComparisonRow] = []
    how = _How(method, mode, k, resamples, seed)
    for name, (firsts, seconds) in zip(names, matched, strict=True):
        rows += _rows(name, firsts, seconds, np.zeros(len(firsts), dtype=np.int64), how)
    if len(pairs) > 1:
        strata = np.concatenate([np.full(len(f), i) for i, (f, _) in enumerate(matched)])
        pooled_first = [q for f, _ in matched for q in f]
        pooled_second = [q for _, s in matched for q in s]
        rows += _rows(f"pooled ({len(pairs)} sets)", pooled_first, pooled_second, strata, how)
    verdict, reason = _verdict(rows, names, k)
    return Comparison(
        sets=names,
        first=[a.dataset for a, _ in pairs],
        second=[b.dataset for _, b in pairs],
        method=method,
        mode=mode,
        k=k,
        rows=rows,
        verdict=verdict,
        reason=reason,
        notes=notes,
        intervals={
            f"top{k}, nn": "Newcombe (1998) hybrid score interval for paired proportions (method 10), 95 %",
            "ft, p@5": f"paired percentile bootstrap over queries, 95 %, {resamples} resamples, seed {seed}, "
            "stratified by set when pooled",
        },
    )


def render_comparison(comparison: Comparison) -> str:
    """The comparison as Markdown: one table (B − A with intervals) and the verdict line."""
    c = comparison
    lines = [
        f"Paired comparison of {METHOD_NAMES[c.method]} ({c.mode.replace('_', '-')}): B − A with 95 % intervals",
        "",
        *(f"- set `{s}`: A = `{a}`, B = `{b}`" for s, a, b in zip(c.sets, c.first, c.second, strict=True)),
        *(f"- {measure}: {method}" for measure, method in c.intervals.items()),
        *(f"- note: {note}" for note in c.notes),
        "",
        "| set | kind | strength | measure | queries | A | B | B − A [95 %] | A only / B only |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in c.rows:
        d = row.difference
        counts = f"{d.first_only} / {d.second_only}" if d.first_only >= 0 else ""
        lines.append(
            f"| {row.set} | {row.kind} | {row.strength} | {row.measure} | {d.n} | {_value(row.first, row.measure)} "
            f"| {_value(row.second, row.measure)} | {_difference(d, row.measure)} | {counts} |"
        )
    return "\n".join([*lines, "", f"verdict: {c.verdict} — {c.reason}", ""])


# ----------------------------------------------------------------------------------------------------
# pairing


def _set_names(pairs: Sequence[tuple[EvaluationReport, EvaluationReport]]) -> list[str]:
    """A name per set: the data set folder's name (numbered if two pairs come from the same folder)."""
    names: list[str] = []
    for a, _ in pairs:
        base = a.folder.rstrip("/").split("/")[-1] or a.dataset
        name, copy = base, 2
        while name in names:
            name, copy = f"{base}#{copy}", copy + 1
        names.append(name)
    return names


def _match(
    first: EvaluationReport, second: EvaluationReport, name: str, notes: list[str]
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The queries both runs made, in A's order, as two aligned lists; what did not pair goes into `notes`."""
    by_id = {q["id"]: q for q in second.queries}
    firsts, seconds, differ = [], [], 0
    for q in first.queries:
        other = by_id.get(q["id"])
        if other is None:
            continue
        if other["sha256"] != q["sha256"] or (
            q["kind"] != "complete" and abs(other["missing_rate"] - q["missing_rate"]) > _SAME_CUT
        ):
            differ += 1
            continue
        firsts.append(q)
        seconds.append(other)
    only_first = len(first.queries) - len(firsts) - differ
    only_second = len(second.queries) - len(seconds) - differ
    if not firsts:
        raise ValueError(f"set {name}: runs {first.dataset} and {second.dataset} have no query in common")
    if differ:
        notes.append(f"{name}: {differ} queries with the same id are different cuts or meshes; left out")
    if only_first or only_second:
        notes.append(f"{name}: {only_first} queries only in A, {only_second} only in B; left out")
    return firsts, seconds


# ----------------------------------------------------------------------------------------------------
# rows


@dataclass(frozen=True)
class _How:
    """What is compared: whose outcomes, in which setting, Top-k, and the bootstrap's draws."""

    method: str
    mode: str
    k: int
    resamples: int
    seed: int


def _rows(
    name: str,
    firsts: list[dict[str, Any]],
    seconds: list[dict[str, Any]],
    strata: np.ndarray,
    how: _How,
) -> list[ComparisonRow]:
    """The rows of one group of paired queries (one set, or all sets pooled with `strata` telling them apart)."""
    method, mode, k = how.method, how.mode, how.k
    rows = []
    partial = [i for i, q in enumerate(firsts) if q["kind"] != "complete"]
    kinds = [kind for kind in measures.PARTIAL if any(firsts[i]["kind"] == kind for i in partial)]
    strengths = sorted({int(firsts[i]["strength"]) for i in partial})
    groups = []
    for kind in kinds:
        of_kind = [i for i in partial if firsts[i]["kind"] == kind]
        groups += [(kind, str(s), [i for i in of_kind if firsts[i]["strength"] == s]) for s in strengths]
        groups.append((kind, "all", of_kind))
    if kinds:  # every partial query: the row the rule reads
        groups.append(("partial", "all", partial))
    for kind, strength, index in groups:
        if not index:
            continue
        a = measures.hits([firsts[i] for i in index], method, k, mode)
        b = measures.hits([seconds[i] for i in index], method, k, mode)
        difference = paired_proportion_difference(a, b)
        rows.append(ComparisonRow(name, kind, strength, f"top{k}", float(a.mean()), float(b.mean()), difference))
    graded = method == "ours" and mode == "leave_one_out"
    if graded and partial and all("top5" in firsts[i] and "top5" in seconds[i] for i in partial):
        a_p5 = measures.precision_at_5([firsts[i] for i in partial])
        b_p5 = measures.precision_at_5([seconds[i] for i in partial])
        p5 = paired_bootstrap_difference(a_p5, b_p5, strata=strata[partial], resamples=how.resamples, seed=how.seed)
        rows.append(ComparisonRow(name, "partial", "all", "p@5", float(a_p5.mean()), float(b_p5.mean()), p5))
    complete = [i for i, q in enumerate(firsts) if q["kind"] == "complete"]
    if complete:
        a_values = measures.complete_values([firsts[i] for i in complete], method)
        b_values = measures.complete_values([seconds[i] for i in complete], method)
        nn = paired_proportion_difference(a_values["nn"] > 0, b_values["nn"] > 0)
        rows.append(
            ComparisonRow(name, "complete", "-", "nn", float(a_values["nn"].mean()), float(b_values["nn"].mean()), nn)
        )
        ft = paired_bootstrap_difference(
            a_values["ft"], b_values["ft"], strata=strata[complete], resamples=how.resamples, seed=how.seed
        )
        rows.append(
            ComparisonRow(name, "complete", "-", "ft", _nanmean(a_values["ft"]), _nanmean(b_values["ft"]), ft)
        )
    return rows


def _verdict(rows: list[ComparisonRow], names: list[str], k: int) -> tuple[str, str]:
    """The rule: better beyond the interval on the pooled queries, and not worse beyond it on any set."""
    guarded = {(kind, strength, f"top{k}" if measure == "top" else measure) for kind, strength, measure in _GUARDED}
    worse = [
        r for r in rows if r.set in names and (r.kind, r.strength, r.measure) in guarded and r.difference.high < 0
    ]
    if worse:
        where = "; ".join(f"{r.set} {r.kind} {r.measure} {_difference(r.difference, r.measure)}" for r in worse)
        return NO_CHANGE, f"B is worse beyond the interval on {where}"
    if len(names) < 2:
        return NO_CHANGE, "the rule needs the pooled queries of two sets; give a pair of runs from a second set"
    pooled = [r for r in rows if r.set not in names and (r.kind, r.strength, r.measure) in guarded]
    if not pooled:
        return NO_CHANGE, "no paired queries to compare"
    better = [r for r in pooled if r.difference.low > 0]
    if better:
        shown = "; ".join(f"{r.kind} {r.measure} {_difference(r.difference, r.measure)}" for r in better)
        return ADOPT, f"B is better beyond the interval on the pooled queries ({shown}) and worse beyond it nowhere"
    shown = "; ".join(f"{r.kind} {r.measure} {_difference(r.difference, r.measure)}" for r in pooled)
    return NO_CHANGE, f"B is not better beyond the interval on the pooled queries ({shown})"


def _value(value: float, measure: str) -> str:
    if not np.isfinite(value):
        return "–"
    return f"{100 * value:.1f}" if _in_points(measure) else f"{value:.3f}"


def _difference(d: PairedDifference, measure: str) -> str:
    if not np.isfinite(d.estimate):
        return "–"
    if _in_points(measure):
        return f"{100 * d.estimate:+.1f} [{100 * d.low:+.1f}, {100 * d.high:+.1f}] pts"
    return f"{d.estimate:+.3f} [{d.low:+.3f}, {d.high:+.3f}]"


def _in_points(measure: str) -> bool:
    """Hit rates and precisions are shown in percentage points; NN and FT as fractions."""
    return measure.startswith(("top", "p@"))


def _nanmean(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if len(finite) else float("nan")
