"""Tables of one run, with their 95 % intervals, computed from its per-query outcomes (the JSON's ``queries``).

A partial query's outcome is the rank of the first same-class database shape, per method, with the query's own
original left out (``rank``, the headline setting) and with it in the database (``rank_with_original``); Top-k
is ``0 < rank <= k``. A complete query (every database shape against the others) also carries its FT, ST, E and
DCG. Everything a report shows is a function of these records, so `sparseshape.evaluation.compare` can pair two
runs' records query by query.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from sparseshape.evaluation.intervals import RESAMPLES, bootstrap_interval, wilson_interval

# Leave-one-out first: the setting headline numbers are quoted in.
MODES = ("leave_one_out", "with_original")
PARTIAL = ("cuts", "holes", "balls")
KINDS = (*PARTIAL, "complete")
# What a run makes unless told: "balls" (holes carved in space, `sparseshape.incomplete`) is a check of how the
# method holds on another generator's holes, asked for by name.
DEFAULT_KINDS = ("cuts", "holes", "complete")
TOP_KS = (1, 3, 5)
COMPLETE_MEASURES = ("nn", "ft", "st", "e", "dcg")
# Measures of complete shapes given a bootstrap interval.
COMPLETE_INTERVALS = ("nn", "ft", "st")
POOLED = "all"


def query_id(file: str, kind: str, strength: int = 0, seed: int = 0) -> str:
    """The key two runs' queries are paired by: source shape, kind, strength and seed (complete: file and kind)."""
    return f"{file}|complete" if kind == "complete" else f"{file}|{kind}|{strength}|{seed}"


def rank_of(query: dict[str, Any], method: str, mode: str = "leave_one_out") -> int:
    """The first same-class rank of `query` under `method` in `mode` (complete queries: leave-one-out only)."""
    ranks = query["rank_with_original"] if mode == "with_original" and query["kind"] != "complete" else query["rank"]
    return int(ranks[method])


def hits(queries: Sequence[dict[str, Any]], method: str, k: int, mode: str = "leave_one_out") -> np.ndarray:
    """Bool array: whether each query has a same-class result in its first `k`."""
    ranks = np.array([rank_of(q, method, mode) for q in queries], dtype=np.int64)
    return (ranks > 0) & (ranks <= k)


def hit_rows(
    queries: Sequence[dict[str, Any]], method: str, kind: str, mode: str, strengths: Sequence[int]
) -> list[dict[str, Any]]:
    """Top-1/3/5 hit rates of one method on one kind's queries, per strength and pooled (``"all"``).

    Each row: ``strengths``, ``n_queries``, ``missing_rate`` (mean), and for each k ``top{k}`` (fraction),
    ``top{k}_hits`` (count) and ``top{k}_ci`` (Wilson 95 % interval).
    """
    of_kind = [q for q in queries if q["kind"] == kind]
    groups = [(str(s), [q for q in of_kind if q["strength"] == s]) for s in strengths]
    if len(strengths) > 1:
        groups.append((POOLED, of_kind))
    rows = []
    for name, members in groups:
        if not members:
            continue
        row: dict[str, Any] = {
            "strengths": name,
            "n_queries": len(members),
            "missing_rate": float(np.mean([q["missing_rate"] for q in members])),
        }
        for k in TOP_KS:
            count = int(hits(members, method, k, mode).sum())
            row[f"top{k}"] = count / len(members)
            row[f"top{k}_hits"] = count
            row[f"top{k}_ci"] = list(wilson_interval(count, len(members)))
        rows.append(row)
    return rows


def complete_row(
    queries: Sequence[dict[str, Any]], method: str, *, resamples: int = RESAMPLES, seed: int = 0
) -> dict[str, Any]:
    """NN/FT/ST/E/DCG of one method on the complete queries, with bootstrap intervals on NN, FT and ST."""
    members = [q for q in queries if q["kind"] == "complete"]
    values = complete_values(members, method)
    row: dict[str, Any] = {"n_queries": len(members)}
    for name in COMPLETE_MEASURES:
        finite = values[name][np.isfinite(values[name])]
        row[name] = float(finite.mean()) if len(finite) else float("nan")
    for name in COMPLETE_INTERVALS:
        row[f"{name}_ci"] = list(bootstrap_interval(values[name], resamples=resamples, seed=seed))
    return row


def precision_at_5(queries: Sequence[dict[str, Any]]) -> np.ndarray:
    """Per query, the share of ours' first five results (leave-one-out, the JSON's ``top5``) of its own class: a
    graded measure where Top-3 is at its ceiling (a query whose first hit is right but whose next four are wrong
    scores 0.2, not a full hit)."""
    return np.array([np.mean([label == q["class"] for label in q["top5"]]) for q in queries], dtype=np.float64)


def complete_values(queries: Sequence[dict[str, Any]], method: str) -> dict[str, np.ndarray]:
    """Per-query NN (rank 1), FT, ST, E, DCG of complete queries; NaN where a measure is undefined."""
    ranks = np.array([rank_of(q, method) for q in queries], dtype=np.int64)
    values = {"nn": (ranks == 1).astype(np.float64)}
    for name in COMPLETE_MEASURES[1:]:
        values[name] = np.array([_number(q[name][method]) for q in queries], dtype=np.float64)
    return values


def per_class(
    queries: Sequence[dict[str, Any]], kinds: Sequence[str], strengths: Sequence[int], method: str = "ours"
) -> dict[str, dict[str, dict[str, float]]]:
    """``{kind: {class: {strength: leave-one-out Top-3}}}`` of one method."""
    table: dict[str, dict[str, dict[str, float]]] = {}
    for kind in kinds:
        of_kind = [q for q in queries if q["kind"] == kind]
        table[kind] = {}
        for label in sorted({q["class"] for q in of_kind}):
            cells = {}
            for s in strengths:
                members = [q for q in of_kind if q["class"] == label and q["strength"] == s]
                if members:
                    cells[str(s)] = float(hits(members, method, 3).mean())
            table[kind][label] = cells
    return table


def missing_summary(
    queries: Sequence[dict[str, Any]], kinds: Sequence[str], strengths: Sequence[int]
) -> dict[str, dict[str, dict[str, float]]]:
    """Measured missing rate (eq. 10) per kind and strength: mean, min, max, n."""
    summary: dict[str, dict[str, dict[str, float]]] = {}
    for kind in kinds:
        summary[kind] = {}
        for s in strengths:
            values = np.array([q["missing_rate"] for q in queries if q["kind"] == kind and q["strength"] == s])
            if len(values):
                summary[kind][str(s)] = {
                    "mean": float(values.mean()),
                    "min": float(values.min()),
                    "max": float(values.max()),
                    "n": int(len(values)),
                }
    return summary


def pieces_summary(
    queries: Sequence[dict[str, Any]], kind: str, strengths: Sequence[int]
) -> dict[str, dict[str, float]]:
    """How many pieces the queries of one kind have, per strength, how many of them the core described, and how
    much area lies outside the largest."""
    summary: dict[str, dict[str, float]] = {}
    for s in strengths:
        members = [q for q in queries if q["kind"] == kind and q["strength"] == s]
        if not members:
            continue
        pieces = np.array([q["pieces"] for q in members])
        outside = np.array([q["outside_largest"] for q in members])
        described = np.array([q["described_pieces"] for q in members])
        summary[str(s)] = {
            "n": len(members),
            "several": int(np.sum(pieces > 1)),
            "mean_pieces": float(pieces.mean()),
            "max_pieces": int(pieces.max()),
            "mean_described_pieces": float(described.mean()),
            "mean_outside_largest": float(outside.mean()),
            "max_outside_largest": float(outside.max()),
        }
    return summary


def _number(value: object) -> float:
    return float("nan") if value is None else float(value)  # type: ignore[arg-type]
