"""Paired comparison of two runs on synthetic outcomes: identical runs change nothing, a clear gain is adopted."""

import numpy as np
import pytest

from sparseshape.evaluation import EvaluationReport, compare_runs, render_comparison
from sparseshape.evaluation.measures import query_id

METHODS = ("ours", "hks_bof", "shape_dna")


def synthetic_run(folder, hit_rate, *, seed=0, n_sources=30, ft=0.6, missing=None):
    """A run's outcomes on `n_sources` shapes: cuts and holes at strengths 1-3, and complete queries."""
    rng = np.random.default_rng(seed)
    queries = []
    for i in range(n_sources):
        file = f"shape-{i:02d}.off"
        for kind in ("cuts", "holes"):
            for strength in (1, 2, 3):
                rank = 1 if rng.random() < hit_rate else 9
                queries.append(
                    {
                        "id": query_id(file, kind, strength, 0),
                        "file": file,
                        "sha256": f"sha-{i}",
                        "class": "a",
                        "kind": kind,
                        "strength": strength,
                        "missing_rate": missing if missing is not None else 0.1 * strength,
                        "rank": dict.fromkeys(METHODS, rank),
                        "rank_with_original": dict.fromkeys(METHODS, rank),
                    }
                )
        rank = 1 if rng.random() < hit_rate else 4
        measures = {name: dict.fromkeys(METHODS, ft) for name in ("ft", "st", "e", "dcg")}
        queries.append(
            {
                "id": query_id(file, "complete"),
                "file": file,
                "sha256": f"sha-{i}",
                "class": "a",
                "kind": "complete",
                "strength": 0,
                "rank": dict.fromkeys(METHODS, rank),
                **measures,
            }
        )
    return EvaluationReport(
        dataset=folder, folder=f"/data/{folder}", n_shapes=n_sources, classes={"a": n_sources}, params={},
        params_version="", cache_keys={}, settings={"kinds": ["cuts", "holes", "complete"]}, missing_rates={},
        pieces={}, hit_rates={}, complete={}, per_class={}, sweep=[], sweep_note="", queries=queries, failures=[],
        timings={}, versions={},
    )


def test_identical_runs_differ_by_zero_and_change_nothing():
    a1, a2 = synthetic_run("set1", 0.6, seed=1), synthetic_run("set2", 0.6, seed=2)
    comparison = compare_runs([(a1, a1), (a2, a2)])
    assert {r.set for r in comparison.rows} == {"set1", "set2", "pooled (2 sets)"}
    for row in comparison.rows:
        assert row.difference.estimate == 0.0
        assert row.difference.low <= 0.0 <= row.difference.high
    assert comparison.verdict == "no change"
    assert "verdict: no change" in render_comparison(comparison)


def test_a_candidate_better_on_both_sets_is_adopted():
    pairs = [
        (synthetic_run(name, 0.5, seed=s), synthetic_run(name, 1.0, seed=s + 10, ft=0.7))
        for name, s in (("set1", 1), ("set2", 2))
    ]
    comparison = compare_runs(pairs)
    pooled = next(r for r in comparison.rows if r.set.startswith("pooled") and r.kind == "partial")
    assert pooled.difference.n == 2 * 30 * 6 and pooled.difference.low > 0
    assert pooled.difference.first_only == 0 and pooled.difference.second_only > 0
    ft = next(r for r in comparison.rows if r.set == "set1" and r.measure == "ft")
    assert ft.difference.estimate == pytest.approx(0.1)
    assert comparison.verdict == "adopt", comparison.reason


def test_worse_beyond_the_interval_on_one_set_blocks_a_pooled_gain():
    big = [(synthetic_run("big", 0.4, seed=1, n_sources=120), synthetic_run("big", 1.0, seed=3, n_sources=120))]
    small = [(synthetic_run("small", 1.0, seed=2), synthetic_run("small", 0.3, seed=4))]
    comparison = compare_runs(big + small)
    pooled = next(r for r in comparison.rows if r.set.startswith("pooled") and r.kind == "partial")
    assert pooled.difference.low > 0  # better on the pooled queries...
    assert comparison.verdict == "no change" and "worse beyond the interval on small" in comparison.reason


def test_one_set_is_not_enough_for_the_rule():
    comparison = compare_runs([(synthetic_run("set1", 0.2, seed=1), synthetic_run("set1", 1.0, seed=2))])
    assert comparison.verdict == "no change" and "two sets" in comparison.reason


def test_only_the_same_queries_are_paired():
    a = synthetic_run("set1", 0.6, seed=1)
    other_cuts = synthetic_run("set1", 0.6, seed=1, missing=0.5)  # same ids, different cuts
    comparison = compare_runs([(a, other_cuts)])
    assert all(r.kind == "complete" for r in comparison.rows)
    assert any("different cuts" in note for note in comparison.notes)
    fewer = synthetic_run("set1", 0.6, seed=1, n_sources=20)
    comparison = compare_runs([(a, fewer)])
    assert max(r.difference.n for r in comparison.rows) == 20 * 6
    assert any("only in A" in note for note in comparison.notes)
    with pytest.raises(ValueError, match="no query in common"):
        compare_runs([(a, synthetic_run("set1", 0.6, n_sources=0))])


def test_bad_arguments_raise():
    a = synthetic_run("set1", 0.6)
    with pytest.raises(ValueError, match="at least one pair"):
        compare_runs([])
    with pytest.raises(ValueError, match="method must be"):
        compare_runs([(a, a)], method="nope")
    with pytest.raises(ValueError, match="mode must be"):
        compare_runs([(a, a)], mode="nope")


def test_a_gain_on_complete_queries_alone_is_adopted_and_named():
    # B changes only how complete queries rank (issue 13's fusion): its partial outcomes are A's, byte for byte
    pairs = []
    for name, seed in (("set1", 1), ("set2", 2)):
        a = synthetic_run(name, 0.6, seed=seed, ft=0.5)
        b = synthetic_run(name, 0.6, seed=seed, ft=0.8)
        pairs.append((a, b))
    comparison = compare_runs(pairs)
    assert comparison.verdict == "adopt", comparison.reason
    assert "complete ft" in comparison.reason and "partial" not in comparison.reason


def with_top5(run, same):
    """`run` with ours' first five results on every partial query: `same` of them of the query's class."""
    for q in run.queries:
        if q["kind"] != "complete":
            q["top5"] = [q["class"]] * same + ["other"] * (5 - same)
    return run


def test_precision_at_5_is_a_graded_row_the_rule_does_not_read():
    pairs = [
        (with_top5(synthetic_run(name, 0.6, seed=s), 2), with_top5(synthetic_run(name, 0.6, seed=s), 4))
        for name, s in (("set1", 1), ("set2", 2))
    ]
    comparison = compare_runs(pairs)
    graded = [r for r in comparison.rows if r.measure == "p@5"]
    assert [r.set for r in graded] == ["set1", "set2", "pooled (2 sets)"]
    for row in graded:  # Top-3 equal on every query, the next results better: only p@5 moves
        assert (row.first, row.second) == pytest.approx((0.4, 0.8))
        assert row.difference.estimate == pytest.approx(0.4) and row.difference.low == pytest.approx(0.4)
    assert comparison.verdict == "no change"
    assert "| p@5 | 360 | 40.0 | 80.0 | +40.0 [+40.0, +40.0] pts |" in render_comparison(comparison)


def test_precision_at_5_needs_every_query_to_carry_its_first_five():
    a, b = synthetic_run("set1", 0.6, seed=1), with_top5(synthetic_run("set1", 0.6, seed=1), 3)
    assert not [r for r in compare_runs([(a, b)]).rows if r.measure == "p@5"]
    assert not [r for r in compare_runs([(b, b)], method="hks_bof").rows if r.measure == "p@5"]
