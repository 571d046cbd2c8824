"""`sparseshape evaluate`: offline retrieval evaluation of a labelled folder (Markdown, JSON, PNG), and `compare`.

``sparseshape evaluate DATASET_DIR [options]`` runs an evaluation (the ``run`` command, the group's default);
``sparseshape evaluate compare A.json B.json [A2.json B2.json ...]`` pairs two runs' queries per set and applies
the rule for changing a default.
"""

from __future__ import annotations

import re
import shlex
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from typer.core import TyperGroup

DOC_TITLE = "# Retrieval evaluation"
DOC_INTRO = (
    "Produced by `sparseshape evaluate` (see `sparseshape.evaluation`); each dataset's section between "
    "its markers "
    "is rewritten by the tool, everything outside them is kept."
)


class _RunByDefault(TyperGroup):
    """A group whose first argument, when it names no command, is the dataset of the default ``run`` command."""

    # ctx is typer's vendored click Context (typer._click), which typer exports under no public name
    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        if args and args[0] not in self.commands and args[0] not in ("--help", "-h"):
            args = ["run", *args]
        return super().parse_args(ctx, args)


evaluate_app = typer.Typer(
    cls=_RunByDefault,
    no_args_is_help=True,
    help="Evaluate retrieval on a labelled folder (`evaluate DATASET_DIR`), or compare two runs (`evaluate compare`).",
)


def register(app: typer.Typer) -> None:
    """Add the ``evaluate`` group (``run``, the default, and ``compare``) to the console script."""
    app.add_typer(evaluate_app, name="evaluate")


@evaluate_app.command("run")
def evaluate(
    dataset_dir: Annotated[Path, typer.Argument(help="Folder with labels.csv (file,class) and meshes/.")],
    out: Annotated[Path, typer.Option(help="Where evaluation.md, the JSON and the PNGs are written.")] = Path("docs"),
    workers: Annotated[int, typer.Option(min=1, help="Worker processes (one BLAS/numba thread each).")] = 1,
    queries_per_class: Annotated[
        int | None, typer.Option(min=1, help="Cut queries from this many (seeded) shapes per class; default: all.")
    ] = None,
    kinds: Annotated[
        str, typer.Option(help="Query kinds, comma-separated: cuts, holes, complete; balls (holes carved in space).")
    ] = "cuts,holes,complete",
    holes: Annotated[int, typer.Option(min=1, help="Holes punched per `holes` query.")] = 4,
    preset: Annotated[str, typer.Option(help="Parameter preset of the method (sparseshape.PRESETS).")] = "paper",
    max_iter: Annotated[int | None, typer.Option(help="Override the preset's K-SVD iterations.")] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Override one Params field, FIELD=VALUE (repeatable), e.g. --set ksvd_coding=greedy "
            "--set bridge_share=none --set augment=cuts:2 --set cap_holes=false ('none' for None).",
        ),
    ] = None,
    rank: Annotated[
        list[str] | None,
        typer.Option(
            "--rank",
            help="Override one field of how ours ranks (the preset's sparseshape.ranking.Ranking), FIELD=VALUE "
            "(repeatable), e.g. --rank fusion=0 --rank calibration=znorm --rank scope=all --rank trim=0.8.",
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seeds the query shapes, their cuts and the bootstrap.")] = 0,
    version_draw: Annotated[
        int,
        typer.Option(
            min=0,
            help="With Params.augment: another draw of the database's partial versions (0: the service's), to "
            "measure their luck, which every query of a run shares.",
        ),
    ] = 0,
    resamples: Annotated[int, typer.Option(min=1, help="Bootstrap resamples for NN/FT/ST intervals.")] = 2000,
    sweep: Annotated[bool, typer.Option("--sweep/--no-sweep", help="Sparsity / dictionary-size sweep.")] = False,
    sweep_subset: Annotated[
        int | None, typer.Option(min=2, help="Run the sweep on this many (seeded) classes only.")
    ] = None,
    sweep_max_iter: Annotated[int | None, typer.Option(min=1, help="K-SVD iterations in the sweep.")] = None,
    cache: Annotated[Path | None, typer.Option(help="Cache folder (each stage keyed by what it depends on).")] = Path(
        ".eval-cache"
    ),
    no_cache: Annotated[bool, typer.Option("--no-cache", help="Recompute everything, write nothing cached.")] = False,
    name: Annotated[
        str | None,
        typer.Option(help="Report name (default: the folder's name, plus '-PRESET' unless paper)."),
    ] = None,
) -> None:
    """Evaluate retrieval on DATASET_DIR: ours vs HKS-BoF vs Shape-DNA on cuts, holes and complete shapes."""
    from dataclasses import replace

    from rich.console import Console
    from rich.markdown import Markdown

    from sparseshape import PRESETS
    from sparseshape import evaluation as engine
    from sparseshape.ranking import PRESET_RANKINGS

    console = Console(stderr=True)
    if preset not in PRESETS:
        raise typer.BadParameter(
            f"unknown preset {preset!r}; known: {', '.join(sorted(PRESETS))}", param_hint="--preset"
        )
    chosen = [k.strip() for k in kinds.split(",") if k.strip()]
    if not chosen or any(k not in engine.KINDS for k in chosen):
        raise typer.BadParameter(f"kinds must be among {', '.join(engine.KINDS)}; got {kinds!r}", param_hint="--kinds")
    params = PRESETS[preset]
    if max_iter is not None:
        params = replace(params, max_iter=max_iter)
    params = _with_overrides(params, set_ or [])
    ranking = _with_overrides(PRESET_RANKINGS[preset], rank or [], option="--rank")
    try:
        engine.read_dataset(dataset_dir)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="DATASET_DIR") from exc

    with _progress_bar(console) as notify:
        report = engine.run_evaluation(
            dataset_dir,
            params,
            queries_per_class=queries_per_class,
            kinds=chosen,
            n_holes=holes,
            seed=seed,
            workers=workers,
            cache_dir=None if no_cache else cache,
            resamples=resamples,
            sweep=sweep,
            sweep_classes=sweep_subset,
            sweep_max_iter=sweep_max_iter,
            ranking=ranking,
            progress=notify,
            version_draw=version_draw,
        )
    report.command = "sparseshape " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    report_name = name or (report.dataset if preset == "paper" else f"{report.dataset}-{preset}")
    report.dataset = report_name

    out.mkdir(parents=True, exist_ok=True)
    engine.save_json(report, out / f"evaluation-{report_name}.json")
    section = engine.render_markdown(report)
    update_document(out / "evaluation.md", report_name, section)
    engine.write_plot([report], out / f"evaluation-{report_name}.png")
    engine.write_plot(_current_reports(out, console), out / "evaluation.png")
    Console().print(Markdown(section))
    console.print(
        f"wrote {out / 'evaluation.md'} (section {report_name!r}), {out / f'evaluation-{report_name}.json'}, "
        f"{out / 'evaluation.png'}"
    )


def _with_overrides(params: Any, assignments: list[str], option: str = "--set") -> Any:
    """``params`` (a dataclass) with each ``FIELD=VALUE`` applied, the value parsed as the field's current type."""
    from dataclasses import fields, replace
    from typing import get_args, get_type_hints

    known = {f.name for f in fields(params)} - {"preset"}
    hints = get_type_hints(type(params))
    changes: dict[str, Any] = {}
    for assignment in assignments:
        field_name, sep, text = assignment.partition("=")
        if not sep or field_name not in known:
            raise typer.BadParameter(
                f"{assignment!r}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(known))}", param_hint=option
            )
        current, allowed = getattr(params, field_name), get_args(hints[field_name])
        if text.lower() == "none" and type(None) in allowed:  # an optional field, at None or not
            changes[field_name] = None
            continue
        if current is None and int in allowed:  # an `int | None` field at None
            current = 0
        elif current is None and str in allowed:  # a `str | None` field at None (augment)
            current = ""
        changes[field_name] = _parse_value(text, current, field_name, option)
    if not changes:
        return params
    try:
        return replace(params, **changes)
    except ValueError as exc:  # Params and Ranking validate their own ranges
        raise typer.BadParameter(str(exc), param_hint=option) from exc


def _parse_value(text: str, current: Any, field_name: str, option: str = "--set") -> Any:
    if text.lower() == "none" and not isinstance(current, str):  # a str field's "none" is its value
        return None
    try:
        if isinstance(current, bool):
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError(text)
            return text.lower() in ("true", "1")
        if isinstance(current, int):
            return int(text)
        if isinstance(current, float) or current is None:  # None-defaulted fields are numbers (min_piece_share)
            return float(text)
    except ValueError:
        kind = type(current).__name__
        raise typer.BadParameter(f"{field_name}={text!r} is not a {kind}", param_hint=option) from None
    return text


@evaluate_app.command("compare")
def compare(
    runs: Annotated[
        list[Path],
        typer.Argument(help="Run JSON files in pairs, A then B, one pair per data set: A.json B.json [A2 B2 ...]."),
    ],
    method: Annotated[str, typer.Option(help="Whose outcomes to compare: ours, hks_bof or shape_dna.")] = "ours",
    with_original: Annotated[
        bool, typer.Option("--with-original", help="Partial queries with their originals in the database.")
    ] = False,
    top: Annotated[int, typer.Option(min=1, help="Top-k of partial queries.")] = 3,
    resamples: Annotated[int, typer.Option(min=1, help="Paired bootstrap resamples (FT).")] = 2000,
    seed: Annotated[int, typer.Option(help="Seeds the paired bootstrap.")] = 0,
    json_out: Annotated[Path | None, typer.Option("--json", help="Also write the comparison as JSON here.")] = None,
) -> None:
    """Compare run B with run A on the same queries, per set and pooled, and print the rule's verdict."""
    import json

    from sparseshape import evaluation as engine

    if len(runs) < 2 or len(runs) % 2:
        raise typer.BadParameter(f"give the runs in pairs (A B [A2 B2 ...]); got {len(runs)} files", param_hint="RUNS")
    try:
        reports = [engine.load_json(path) for path in runs]
        comparison = engine.compare_runs(
            list(zip(reports[::2], reports[1::2], strict=True)),
            method=method,
            mode="with_original" if with_original else "leave_one_out",
            k=top,
            resamples=resamples,
            seed=seed,
        )
    except (OSError, ValueError, KeyError) as exc:
        raise typer.BadParameter(str(exc), param_hint="RUNS") from exc
    typer.echo(engine.render_comparison(comparison))
    if json_out is not None:
        json_out.write_text(json.dumps(comparison.as_dict(), indent=1, default=float) + "\n")


def update_document(path: Path, name: str, section: str) -> None:
    """Replace (or append) the block between this report's markers in the Markdown document."""
    begin, end = f"<!-- evaluation:{name}:begin -->", f"<!-- evaluation:{name}:end -->"
    block = f"{begin}\n{section.rstrip()}\n{end}"
    text = path.read_text() if path.exists() else f"{DOC_TITLE}\n\n{DOC_INTRO}\n"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.DOTALL)
    if pattern.search(text):
        text = pattern.sub(lambda _: block, text)
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.write_text(text if text.endswith("\n") else text + "\n")


def _current_reports(out: Path, console) -> list:
    """The reports of this protocol in `out` (a JSON of the earlier layout is skipped, with a line saying so)."""
    from sparseshape import evaluation as engine

    reports = []
    for path in sorted(out.glob("evaluation-*.json")):
        try:
            reports.append(engine.load_json(path))
        except ValueError:
            console.print(f"left {path.name} out of evaluation.png: written by the earlier protocol")
    return reports


class _progress_bar:
    """Progress per stage, driven by the engine's ``progress(stage, done, total)``.

    A rich bar per stage on a terminal; otherwise (a log file) a line when a stage starts, at every tenth of it,
    and when it ends, each with the time since the run began.
    """

    def __init__(self, console) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

        self._console = console
        self._progress = Progress(
            TextColumn("{task.description:<28}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=console,
            disable=not console.is_terminal,
        )
        self._tasks: dict[str, TaskID] = {}
        self._logged: dict[str, int] = {}
        self._started = 0.0

    def __enter__(self):
        import time

        self._started = time.perf_counter()
        self._progress.__enter__()
        return self._update

    def __exit__(self, *exc) -> None:
        self._progress.__exit__(*exc)

    def _update(self, stage: str, done: int, total: int) -> None:
        if stage not in self._tasks:
            self._tasks[stage] = self._progress.add_task(stage, total=total)
        self._progress.update(self._tasks[stage], completed=done, total=total)
        if not self._console.is_terminal:
            self._log(stage, done, total)

    def _log(self, stage: str, done: int, total: int) -> None:
        import time

        tenth = 10 * done // max(total, 1)
        if self._logged.get(stage, -1) < tenth or done == 0:
            self._logged[stage] = tenth
            elapsed = time.perf_counter() - self._started
            self._console.print(f"[{elapsed:7.0f} s] {stage}: {done}/{total}", markup=False, highlight=False)
