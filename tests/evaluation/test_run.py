"""A small end-to-end evaluation on procedural creatures: three kinds of queries, intervals, caching, pairing."""

import hashlib
import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from sparseshape import Params, describe, load_mesh
from sparseshape import evaluation as engine
from sparseshape.distribution import partial_distribution_distances
from sparseshape.evaluation import run as run_module
from sparseshape.evaluation import tasks
from sparseshape.evaluation.cache import StageKeys, cache_file, entry_key, load
from sparseshape.evaluation.report import FORMAT
from sparseshape.evaluation.scoring import Scoring
from sparseshape.incomplete import make_incomplete
from sparseshape.mesh import vertex_components
from sparseshape.ranking import Ranking, library_graph, mutual_proximity
from tests.core.shapes import make_creature_dataset
from tests.core.test_incomplete import thin_tube

FAST = Params(max_iter=30)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("creatures")
    make_creature_dataset(folder, per_class=3, subdivisions=3)
    return folder


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def report(dataset, cache):
    return engine.run_evaluation(dataset, FAST, cache_dir=cache, resamples=300)


def test_every_shape_is_a_source_of_every_kind(report):
    assert report.n_shapes == 9 and set(report.classes) == {"quadruped", "biped", "tripod"}
    assert report.settings["n_queries"] == {"cuts": 27, "holes": 27, "complete": 9}  # 9 sources x 3 strengths
    ids = [q["id"] for q in report.queries]
    assert len(ids) == len(set(ids)) == 63
    assert {q["id"] for q in report.queries if q["kind"] == "complete"} == {
        f"{q['file']}|complete" for q in report.queries if q["kind"] == "cuts"
    }
    assert not report.failures


def test_rates_come_with_intervals_that_hold_them(report):
    for method in engine.METHODS:
        for kind in ("cuts", "holes"):
            for mode in engine.MODES:
                rows = report.hit_rates[method][kind][mode]
                assert [r["strengths"] for r in rows] == ["1", "2", "3", "all"]
                for row in rows:
                    for k in (1, 3, 5):
                        low, high = row[f"top{k}_ci"]
                        assert low <= row[f"top{k}"] <= high
                        assert row[f"top{k}"] == row[f"top{k}_hits"] / row["n_queries"]
        complete = report.complete[method]
        for name in ("nn", "ft", "st"):
            low, high = complete[f"{name}_ci"]
            assert low <= complete[name] <= high
    # ours finds the easy creatures: every complete shape's neighbour, nearly every lightly cut one
    assert report.complete["ours"]["nn"] == 1.0
    assert report.hit_rates["ours"]["cuts"]["leave_one_out"][0]["top3"] >= 8 / 9


def test_per_query_outcomes(report):
    for kind, target in (("cuts", 0.1), ("holes", 0.1)):
        first = [q for q in report.queries if q["kind"] == kind and q["strength"] == 1]
        assert all(abs(q["missing_rate"] - target) <= 0.02 for q in first)
    holes = [q for q in report.queries if q["kind"] == "holes"]
    assert all(q["pieces"] >= 1 and 0 <= q["outside_largest"] < 1 for q in holes)
    assert all(q["pieces"] == 1 for q in report.queries if q["kind"] == "cuts")
    for q in report.queries:
        assert set(q["rank"]) == set(engine.METHODS)
        # leaving the own original out can only push the first same-class hit down
        if q["kind"] != "complete":
            assert all(q["rank_with_original"][m] <= q["rank"][m] for m in engine.METHODS)
    assert report.pieces["holes"]["3"]["n"] == 9


def test_markdown_json_plot_and_compare(report, tmp_path):
    text = engine.render_markdown(report)
    assert "Wilson interval" in text and "| cuts | 1 |" in text and "| holes | all |" in text
    assert "bootstrap interval" in text and "pieces per query" in text
    engine.save_json(report, tmp_path / "r.json")
    again = engine.load_json(tmp_path / "r.json")
    assert again.format == FORMAT and again.hit_rates == json.loads(json.dumps(report.hit_rates))
    engine.write_plot([report, again], tmp_path / "r.png")
    assert (tmp_path / "r.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    comparison = engine.compare_runs([(again, again), (again, again)])
    assert comparison.verdict == "no change"
    assert max(r.difference.n for r in comparison.rows) == 2 * 54


def test_an_earlier_layout_is_refused_with_a_reason(tmp_path):
    (tmp_path / "old.json").write_text(json.dumps({"dataset": "x", "queries": []}))
    with pytest.raises(ValueError, match="earlier protocol"):
        engine.load_json(tmp_path / "old.json")


def test_a_ksvd_only_change_reuses_descriptors_and_cuts(report, dataset, cache):
    stages = ("descriptors", "query-descriptors", "cuts", "query-baselines", "dictionaries")
    before = {stage: len(list(cache.rglob(f"{stage}/*.npz"))) for stage in stages}
    again = engine.run_evaluation(dataset, FAST, cache_dir=cache, resamples=300)
    assert again.hit_rates == report.hit_rates and again.complete == report.complete
    other = engine.run_evaluation(dataset, Params(max_iter=20), cache_dir=cache, resamples=300)
    after = {stage: len(list(cache.rglob(f"{stage}/*.npz"))) for stage in stages}
    assert after["dictionaries"] == before["dictionaries"] + 9  # only the dictionaries were learned again
    assert {s: after[s] for s in stages[:4]} == {s: before[s] for s in stages[:4]}
    assert other.cache_keys["descriptors"] == report.cache_keys["descriptors"]
    assert other.cache_keys["dictionaries"] != report.cache_keys["dictionaries"]
    for method in ("hks_bof", "shape_dna"):  # the baselines saw the very same queries
        assert [q["rank"][method] for q in other.queries] == [q["rank"][method] for q in report.queries]


def test_augmented_dictionaries_and_query_expansion_re_rank_the_same_queries(report, dataset, cache):
    stages = ("descriptors", "query-descriptors", "version-descriptors", "dictionaries")
    before = {stage: len(list(cache.rglob(f"{stage}/*.npz"))) for stage in stages}
    augmented_params = replace(FAST, augment="holes:1")
    augmented = engine.run_evaluation(
        dataset, augmented_params, kinds=("holes", "complete"), strengths=(1,), cache_dir=cache, resamples=100,
        ranking=Ranking(expansion=2),
    )
    after = {stage: len(list(cache.rglob(f"{stage}/*.npz"))) for stage in stages}
    assert augmented.params["augment"] == "holes:1"
    assert augmented.settings["ranking"]["expansion"] == 2
    # the core's partial versions of each library shape, cached once each, and one dictionary learned from them
    # and the shape's own descriptors (reused); no query is described afresh
    assert after["version-descriptors"] == before["version-descriptors"] + 9
    assert after["dictionaries"] == before["dictionaries"] + 9
    assert after["descriptors"] == before["descriptors"]
    assert after["query-descriptors"] == before["query-descriptors"]
    full = {q["id"]: q for q in report.queries}
    for q in augmented.queries:  # the same queries; the baselines rank them as before
        assert q["rank"]["hks_bof"] == full[q["id"]]["rank"]["hks_bof"]
    # the dictionary the evaluation scored with is the one `describe` gives a worker for the same file
    shape = sorted((dataset / "meshes").iterdir())[0]
    key = entry_key(StageKeys.of(augmented_params).dictionaries, hashlib.sha256(shape.read_bytes()).hexdigest())
    cached = load(cache_file(str(cache), "dictionaries", key))
    described = describe(load_mesh(shape), augmented_params)
    assert "versions" in described.timings
    np.testing.assert_array_equal(cached["dictionary"], described.dictionary)


def test_complete_queries_fused_with_d2_alone_rank_as_its_distances_and_describe_nothing_again(report, dataset, cache):
    from sparseshape.distribution import angle_distance_histogram, distribution_distances

    stages = ("descriptors", "dictionaries", "distributions")
    before = {stage: len(list(cache.rglob(f"{stage}/*.npz"))) for stage in stages}
    run = dict(kinds=("complete",), cache_dir=cache, resamples=100, ranking=Ranking(distribution_fusion=1.0))
    alone = engine.run_evaluation(dataset, FAST, **run)
    after = {stage: len(list(cache.rglob(f"{stage}/*.npz"))) for stage in stages}
    assert after == {**before, "distributions": before["distributions"] + 9}  # one histogram a shape, nothing else
    meshes = sorted((dataset / "meshes").iterdir())
    files = [q["file"] for q in alone.queries]
    histograms = {f.name: angle_distance_histogram(load_mesh(f).vertices, load_mesh(f).faces) for f in meshes}
    labels = {q["file"]: q["class"] for q in alone.queries}
    for q in alone.queries:  # ours is the distribution alone (weight 1): its first same-class rank is its own
        distances = distribution_distances(histograms[q["file"]], np.stack([histograms[f] for f in files]))
        order = [files[i] for i in np.lexsort((np.arange(len(files)), distances)) if files[i] != q["file"]]
        assert q["rank"]["ours"] == 1 + [labels[f] for f in order].index(q["class"])
    again = engine.run_evaluation(dataset, FAST, **run)
    assert len(list(cache.rglob("distributions/*.npz"))) == after["distributions"]  # read back, not redrawn
    assert [q["rank"] for q in again.queries] == [q["rank"] for q in alone.queries]


def test_partial_queries_fused_with_d2_alone_rank_by_d2_and_not_the_dictionaries(dataset, cache, monkeypatch):
    """With ``partial_distribution_fusion = 1`` eq. 9 weighs nothing: every partial query ranks as its
    shape-distribution row (to the nearer of each shape's own histogram and its version's) does, and two runs whose
    dictionaries differ rank alike, from one shape distribution per query, per library shape and per library shape's
    version."""
    rows: list[np.ndarray] = []

    def recorded(*args):
        rows.append(partial_distribution_distances(*args))
        return rows[-1]

    monkeypatch.setattr(run_module, "partial_distribution_distances", recorded)
    params = replace(FAST, augment="holes:1")
    run = dict(kinds=("holes",), strengths=(1,), cache_dir=cache, resamples=100,
               ranking=Ranking(partial_distribution_fusion=1.0))
    first = engine.run_evaluation(dataset, params, **run)
    files = [file for file, _ in run_module.read_dataset(dataset)]
    labels = np.array([label for _, label in run_module.read_dataset(dataset)])
    assert len(rows) == len(first.queries) == 9
    for query, row in zip(first.queries, rows, strict=True):  # scored in the order they are recorded
        expected = run_module.first_hit_rank(row, labels, query["class"], exclude=files.index(query["file"]))
        assert query["rank"]["ours"] == expected
    counts = {stage: len(list(cache.rglob(f"{stage}/*.npz")))
              for stage in ("query-distributions", "version-distributions")}
    assert counts == {"query-distributions": 9, "version-distributions": 9}
    other = engine.run_evaluation(dataset, replace(params, max_iter=10), **run)
    assert [q["rank"]["ours"] for q in other.queries] == [q["rank"]["ours"] for q in first.queries]
    assert {stage: len(list(cache.rglob(f"{stage}/*.npz"))) for stage in counts} == counts  # read back


def test_another_draw_of_versions_re_learns_dictionaries_only(dataset, cache):
    params = replace(FAST, augment="holes:1")
    run = dict(kinds=("holes",), strengths=(1,), cache_dir=cache, resamples=100)
    first = engine.run_evaluation(dataset, params, **run)
    stages = ("descriptors", "query-descriptors", "version-descriptors", "dictionaries")
    before = {stage: len(list(cache.rglob(f"{stage}/*.npz"))) for stage in stages}
    other = engine.run_evaluation(dataset, params, version_draw=1, **run)
    after = {stage: len(list(cache.rglob(f"{stage}/*.npz"))) for stage in stages}
    assert (first.settings["version_draw"], other.settings["version_draw"]) == (0, 1)
    assert after["version-descriptors"] == before["version-descriptors"] + 9  # another cut of each library shape
    assert after["dictionaries"] == before["dictionaries"] + 9
    assert after["descriptors"] == before["descriptors"] and after["query-descriptors"] == before["query-descriptors"]
    assert [q["id"] for q in other.queries] == [q["id"] for q in first.queries]  # the same queries, to pair
    with pytest.raises(ValueError, match="version_draw"):
        engine.run_evaluation(dataset, params, version_draw=-1, **run)


def test_a_subset_run_pairs_with_the_full_run(report, dataset, cache):
    subset = engine.run_evaluation(
        dataset, FAST, queries_per_class=1, kinds=("holes",), strengths=(2,), cache_dir=cache, resamples=100
    )
    assert subset.settings["n_queries"] == {"holes": 3}
    full = {q["id"]: q for q in report.queries}
    for q in subset.queries:  # the same cut of the same source: same id, same missing rate, same outcome
        assert full[q["id"]]["missing_rate"] == q["missing_rate"]
        assert full[q["id"]]["rank"] == q["rank"]
    comparison = engine.compare_runs([(subset, report)])
    assert comparison.rows[0].difference.n == 3 and comparison.rows[0].difference.estimate == 0


def test_holes_queries_reach_the_core_with_every_piece(tmp_path, monkeypatch):
    tube = thin_tube()
    path = tmp_path / "tube.off"
    trimesh.Trimesh(tube.vertices, tube.faces, process=False).export(path)
    seen = []
    real = tasks.describe_query

    def recording(mesh, params):
        seen.append((mesh.n_faces, vertex_components(mesh.faces, mesh.n_vertices)[0]))
        return real(mesh, params)

    monkeypatch.setattr(tasks, "describe_query", recording)
    job = tasks.QueryJob(str(path), "sha", "holes", (3,), (0.1, 0.2, 0.3), 4, 0)
    scoring = Scoring({"ours": np.eye(10, 12, dtype=np.float32)[None]}, {"ours": 2}, "greedy")
    vocabulary = engine.baselines.learn_vocabulary([np.random.default_rng(0).random((100, 6))], n_words=8)
    for params, described in ((FAST, 1), (replace(FAST, min_piece_share=0.01), None)):
        seen.clear()
        (level,) = tasks.query_task(job, params, StageKeys.of(params), None, scoring, vocabulary)
        cut = make_incomplete(tube, 3, seed=0, style="holes")
        assert level["pieces"] == cut.n_pieces >= 2
        # describe_query gets every piece, and its own rule (min_piece_share) picks the ones it describes
        assert seen == [(len(cut.faces), cut.n_pieces)]
        if described is not None:
            assert level["described_pieces"] == described
        else:
            assert level["described_pieces"] > 1


@pytest.mark.slow
def test_two_workers_give_the_same_numbers(report, dataset):
    parallel = engine.run_evaluation(
        dataset, FAST, kinds=("cuts", "complete"), cache_dir=None, workers=2, resamples=300
    )
    assert parallel.hit_rates["ours"]["cuts"] == report.hit_rates["ours"]["cuts"]
    assert parallel.complete == report.complete


def test_bad_folder_and_arguments_raise(tmp_path, dataset):
    with pytest.raises(ValueError, match="labels.csv"):
        engine.run_evaluation(tmp_path)
    (tmp_path / "labels.csv").write_text("name,label\nx.off,a\n")
    with pytest.raises(ValueError, match="columns file,class"):
        engine.read_dataset(tmp_path)
    (tmp_path / "labels.csv").write_text("file,class\nx.off,a\n")
    with pytest.raises(ValueError, match="missing from meshes"):
        engine.read_dataset(tmp_path)
    with pytest.raises(ValueError, match="kinds must be"):
        engine.run_evaluation(dataset, kinds=("slices",))
    with pytest.raises(ValueError, match="strengths must"):
        engine.run_evaluation(dataset, strengths=(4,))


def test_importing_the_engine_loads_no_plotting_or_terminal_package():
    code = "import sys, sparseshape.evaluation\nprint([m for m in ('matplotlib', 'rich', 'typer') if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def _cli():
    typer = pytest.importorskip("typer")
    from app.cli.evaluate import register

    app = typer.Typer()
    register(app)

    @app.command("noop")  # a second command keeps typer from collapsing the app into the one command
    def _noop() -> None:
        pass

    return app


def test_cli_writes_the_report_and_compares_two_runs(dataset, tmp_path):
    from typer.testing import CliRunner

    app = _cli()
    out = tmp_path / "docs"
    out.mkdir()
    (out / "evaluation.md").write_text("# Retrieval evaluation\n\nHand-written analysis stays.\n")
    (out / "evaluation-old.json").write_text(json.dumps({"dataset": "old"}))  # the earlier protocol's file
    args = ["evaluate", str(dataset), "--out", str(out), "--queries-per-class", "1", "--max-iter", "20"]
    args += ["--kinds", "cuts,complete", "--no-cache", "--name", "creatures", "--resamples", "100"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    text = (out / "evaluation.md").read_text()
    assert "Hand-written analysis stays." in text and "<!-- evaluation:creatures:begin -->" in text
    data = json.loads((out / "evaluation-creatures.json").read_text())
    assert data["params"]["max_iter"] == 20 and data["settings"]["n_queries"] == {"cuts": 9, "complete": 9}
    assert (out / "evaluation.png").exists() and (out / "evaluation-creatures.png").exists()
    # a rerun replaces the section instead of appending a second one
    assert CliRunner().invoke(app, args).exit_code == 0
    assert (out / "evaluation.md").read_text().count("<!-- evaluation:creatures:begin -->") == 1

    run = str(out / "evaluation-creatures.json")
    compared = CliRunner().invoke(app, ["evaluate", "compare", run, run, run, run, "--json", str(tmp_path / "c.json")])
    assert compared.exit_code == 0, compared.output
    assert "verdict: no change" in compared.output and "| pooled (2 sets) | cuts | 1 | top3 |" in compared.output
    assert json.loads((tmp_path / "c.json").read_text())["verdict"] == "no change"
    odd = CliRunner().invoke(app, ["evaluate", "compare", run])
    assert odd.exit_code != 0 and "in pairs" in " ".join(odd.output.replace("│", " ").split())
    old = CliRunner().invoke(app, ["evaluate", "compare", run, str(out / "evaluation-old.json")])
    assert old.exit_code != 0 and "earlier protocol" in " ".join(old.output.replace("│", " ").split())
    listed = CliRunner().invoke(app, ["evaluate", "--help"])
    assert "run" in listed.output and "compare" in listed.output


def test_the_sweep_scores_the_same_queries_with_other_dictionaries(report, dataset, cache):
    swept = engine.run_evaluation(
        dataset, FAST, kinds=("cuts",), cache_dir=cache, sweep=True, sweep_sparsities=(1, 2), sweep_atoms=(12, 24),
        resamples=100,
    )
    assert [(s["n_atoms"], s["sparsity"]) for s in swept.sweep] == [(12, 1), (12, 2), (24, 2)]
    # the run's own setting (K = 12, T = 2) is the run's own dictionaries: the same hit rates
    own = next(s for s in swept.sweep if (s["n_atoms"], s["sparsity"]) == (12, 2))
    assert own["rows"]["cuts"]["leave_one_out"] == report.hit_rates["ours"]["cuts"]["leave_one_out"]
    assert "| 24 | 2 |" in engine.render_markdown(swept)


def test_without_min_piece_share_a_query_in_pieces_is_described_as_its_largest_piece():
    # the evaluation always hands every piece to describe_query; the service cleans to the largest piece when
    # min_piece_share is None: both must give the same descriptors, so the numbers hold for the service's queries
    cut = make_incomplete(thin_tube(), 3, seed=0, style="holes")
    assert cut.n_pieces >= 2
    pieces = tasks.describe_query(cut.query_mesh(keep="pieces"), FAST)
    largest = tasks.describe_query(cut.query_mesh(keep="largest"), FAST)
    np.testing.assert_array_equal(pieces.descriptors, largest.descriptors)


def test_set_parses_a_none_defaulted_field_as_its_declared_type():
    typer = pytest.importorskip("typer")
    from app.cli.evaluate import _with_overrides

    params = _with_overrides(Params(), ["max_descriptors=1000", "min_piece_share=0.02"])
    assert params.max_descriptors == 1000 and isinstance(params.max_descriptors, int)  # farthest_point_subset needs int
    assert params.min_piece_share == 0.02
    assert _with_overrides(params, ["max_descriptors=none"]).max_descriptors is None
    augmented = _with_overrides(params, ["augment=cuts:2,holes:1"])
    assert augmented.augment == "cuts:2,holes:1"
    assert _with_overrides(augmented, ["augment=none"]).augment is None
    with pytest.raises(typer.BadParameter, match="KIND:STRENGTH"):
        _with_overrides(params, ["augment=holes:4"])


def test_balls_are_a_kind_made_only_when_named(dataset, cache, report):
    assert "balls" not in report.settings["kinds"]  # the default run: cuts, holes, complete
    balls = engine.run_evaluation(
        dataset, FAST, kinds=("balls",), queries_per_class=1, strengths=(2,), cache_dir=cache, resamples=50
    )
    assert balls.settings["kinds"] == ["balls"] and balls.settings["cut_styles"] == {"balls": "balls"}
    assert [q["kind"] for q in balls.queries] == ["balls"] * 3
    assert all(abs(q["missing_rate"] - 0.2) <= 0.005 for q in balls.queries)
    rows = balls.hit_rates["ours"]["balls"]["leave_one_out"]
    assert [r["strengths"] for r in rows] == ["2"] and rows[0]["n_queries"] == 3  # one strength: no "all" row
    assert "# Balls: pieces per query" in engine.render_markdown(balls)


def test_diffusion_re_ranks_over_one_library_graph(report, dataset, cache, monkeypatch):
    """Blend 1 keeps each query's own ranking, so ours ranks as without diffusion; the graph is built once a
    kind of query, from the complete shapes' ranking, and by default only complete queries walk it."""
    run = dict(kinds=("holes", "complete"), strengths=(1,), cache_dir=cache, resamples=100)
    kept = engine.run_evaluation(
        dataset, FAST, **run, ranking=Ranking(diffusion=2, diffusion_partial=True, diffusion_blend=1.0)
    )
    ranks = {q["id"]: q["rank"]["ours"] for q in report.queries}
    assert [q["rank"]["ours"] for q in kept.queries] == [ranks[q["id"]] for q in kept.queries]
    built: list[int] = []

    def recorded(library, k):
        built.append(len(library))
        return library_graph(library, k)

    monkeypatch.setattr(run_module, "library_graph", recorded)
    walked = engine.run_evaluation(
        dataset, FAST, **run, ranking=Ranking(diffusion=2, diffusion_partial=True, diffusion_blend=0.0)
    )
    assert walked.settings["ranking"]["diffusion"] == 2
    assert built == [9, 9]  # partial queries, then complete ones
    assert all(1 <= q["rank"]["ours"] <= 8 for q in walked.queries)
    built.clear()
    complete_only = engine.run_evaluation(dataset, FAST, **run, ranking=Ranking(diffusion=2, diffusion_blend=0.0))
    assert built == [9]
    holes = [q for q in complete_only.queries if q["kind"] == "holes"]
    assert [q["rank"]["ours"] for q in holes] == [ranks[q["id"]] for q in holes]
    walked_complete = [q["rank"]["ours"] for q in walked.queries if q["kind"] == "complete"]
    assert [q["rank"]["ours"] for q in complete_only.queries if q["kind"] == "complete"] == walked_complete


def test_mutual_proximity_transforms_every_row_of_the_librarys_ranking(dataset, cache, monkeypatch):
    calls: list[int | None] = []

    def recorded(distances, library, exclude=None):
        calls.append(exclude)
        return mutual_proximity(distances, library, exclude)

    monkeypatch.setattr(run_module, "mutual_proximity", recorded)
    run = dict(kinds=("complete",), cache_dir=cache, resamples=100)
    report = engine.run_evaluation(dataset, FAST, **run, ranking=Ranking(mutual_proximity=True))
    assert sorted(calls) == list(range(9))  # each library shape's row, its own source left out of the columns
    assert report.settings["ranking"]["mutual_proximity"] is True
    assert all(1 <= q["rank"]["ours"] <= 8 for q in report.queries)
