"""bench.service_parity: a small evaluation, then the same queries through a live service over HTTP.

The evaluation and the service share the core but not the path to it (upload parsing, the service's cleaning and
vertex budget, its index, its fusion of complete queries): on generated creatures every query's leave-one-out
first hit and top-5 classes must come out the same both ways.
"""

import json
from dataclasses import replace

import pytest

from bench import service_parity
from sparseshape import PRESETS
from sparseshape import evaluation as engine
from tests.core.shapes import make_creature_dataset

FAST_ROBUST = replace(PRESETS["robust"], max_iter=10)


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    """A creature set and the JSON of its evaluation (every kind, strengths 1 and 2)."""
    root = tmp_path_factory.mktemp("parity")
    # three shapes a class: with two (six candidates) the median and MAD the fused rows are scaled by rest on so few
    # values that float noise between the two paths flipped a near tie
    make_creature_dataset(root / "creatures", per_class=3, subdivisions=2)
    report = engine.run_evaluation(root / "creatures", FAST_ROBUST, strengths=(1, 2), cache_dir=None, resamples=50)
    engine.save_json(report, root / "evaluation.json")
    return root / "creatures", root / "evaluation.json"


def test_the_service_ranks_the_evaluations_queries_as_the_evaluation_does(evaluated, tmp_path, capsys):
    folder, evaluation = evaluated
    status = service_parity.main(
        [str(folder), "--evaluation", str(evaluation), "--workers", "1", "--concurrency", "1",
         "--format", "obj", "--out", str(tmp_path / "parity.json")]
    )

    printed = capsys.readouterr().out
    assert status == 0, printed
    # 9 sources: cuts and holes at two strengths, and each complete shape
    assert "0 of 45 queries differ" in printed
    assert "| complete | 0 | 9 |" in printed


def test_a_disagreement_is_reported_not_hidden():
    same = service_parity.Paired("a|cuts|1|0", "a", "cuts", 1, 2, 2, ("x", "y"), ("x", "y"))
    assert service_parity.agree(same)
    assert not service_parity.agree(replace(same, service_rank=4))
    assert not service_parity.agree(replace(same, service_top5=("y", "x")))
    rows = service_parity.summary([same, replace(same, id="b", service_rank=4)])
    cuts = next(r for r in rows if r["strength"] == "1")
    assert (cuts["identical_ranks"], cuts["evaluation_only"], cuts["service_only"]) == (1, 1, 0)


def test_a_service_under_other_parameters_is_refused_before_the_set_is_ingested(evaluated, tmp_path):
    folder, evaluation = evaluated
    other = json.loads(evaluation.read_text())
    other["params"]["max_iter"] = 11  # the service starts with these; the JSON's version stays the run's
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(SystemExit, match="describes under"):
        service_parity.main([str(folder), "--evaluation", str(tmp_path / "other.json"), "--workers", "1"])
