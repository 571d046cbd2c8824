"""``sparseshape ingest | search | status``: commands that talk to a running service through the client."""

from __future__ import annotations

import contextlib
import csv
import json
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, NoReturn, TypeVar

import httpx
import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    Task,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table
from rich.text import Text

from sparseshape_client import ApiError, Client, Shape, WaitTimeout, file_sha256

MESH_SUFFIXES = frozenset({".off", ".obj", ".ply", ".stl", ".glb", ".gltf"})
DEFAULT_API = "http://127.0.0.1:8000"
STATUSES = ("queued", "processing", "ready", "failed")
# Transient answers an unattended ingestion job should ride out rather than record as failures.
RETRY_STATUS = frozenset({429, 502, 503, 504})
RETRIES = 3
# A labels CSV's header names its columns with one of these (the first one present wins).
FILE_COLUMNS = ("file", "path", "filename", "name")
LABEL_COLUMNS = ("label", "class")
# After Ctrl-C, uploads already sent get this long to finish; the rest are abandoned (their connections closed)
# and a rerun finds whatever the service stored.
INTERRUPT_GRACE_S = 1.5
EXIT_INTERRUPTED = 130  # 128 + SIGINT, what a shell reports for a command stopped by Ctrl-C

console = Console()
errors = Console(stderr=True)

ApiOption = Annotated[
    str, typer.Option("--api", envvar="SPARSESHAPE_API_URL", help="service root URL", show_default=True)
]
ApiKeyOption = Annotated[
    str | None,
    typer.Option("--api-key", envvar="SPARSESHAPE_API_KEY", help="API key for writes", show_default=False),
]


def register(app: typer.Typer) -> None:
    app.command("ingest")(ingest)
    app.command("search")(search)
    app.command("status")(status)
    app.command("update")(update)


# ----------------------------------------------------------------------------------------------------
# ingest


@dataclass
class Outcome:
    path: Path
    kind: str  # uploaded | skipped | failed
    shape: Shape | None = None
    reason: str = ""


def find_meshes(root: Path) -> list[Path]:
    """Mesh files under ``root`` (by suffix), sorted so reruns walk them in the same order."""
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)


def read_labels(path: Path) -> dict[str, str]:
    """The rows of a labels CSV, file key -> label (an empty label: the file is left unlabelled).

    The first row is a header when it names a column: the file column is ``file``, ``path``, ``filename`` or
    ``name``, the label column ``label`` or ``class`` (in any order, case-insensitive; with two columns one name is
    enough). Without a header every row is ``file,label``. Keys are matched by :func:`csv_key`.

    Raises
    ------
    ValueError
        The file cannot be read or decoded, a header of more than two columns names only one of the two, or a
        row is too short; the message holds the file and the row.
    """
    try:
        with open(path, newline="", encoding="utf-8-sig") as handle:
            rows = [row for row in csv.reader(handle) if row and any(cell.strip() for cell in row)]
    except OSError as exc:
        raise ValueError(f"cannot read the labels file {path}: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"cannot read the labels file {path} as UTF-8 CSV: {exc}") from None
    if not rows:
        return {}
    file_col, label_col, first_row = _label_columns(path, [cell.strip().lower() for cell in rows[0]])
    labels: dict[str, str] = {}
    for number, row in enumerate(rows[first_row:], start=first_row + 1):
        if len(row) <= max(file_col, label_col):
            raise ValueError(f"{path}:{number}: expected a file and a label, got {row!r}")
        labels[row[file_col].strip().replace("\\", "/")] = row[label_col].strip()
    return labels


def _label_columns(path: Path, header: list[str]) -> tuple[int, int, int]:
    """(file column, label column, first data row) of a labels CSV whose first row is ``header``."""
    file_col = next((header.index(n) for n in FILE_COLUMNS if n in header), None)
    label_col = next((header.index(n) for n in LABEL_COLUMNS if n in header), None)
    if file_col is None and label_col is None:
        return 0, 1, 0  # no header: `file,label` rows
    if len(header) == 2 and file_col is None and label_col is not None:  # one named column of two: the other
        file_col = 1 - label_col
    elif len(header) == 2 and label_col is None and file_col is not None:
        label_col = 1 - file_col
    if file_col is None or label_col is None or file_col == label_col:
        raise ValueError(
            f"{path}: the header {','.join(header)!r} needs a file column ({', '.join(FILE_COLUMNS)}) and a "
            f"label column ({', '.join(LABEL_COLUMNS)})"
        )
    return file_col, label_col, 1


def csv_key(path: Path, root: Path, labels: dict[str, str]) -> str | None:
    """The key of ``labels`` that names ``path``: its path relative to ``root`` (with or without the suffix), then
    its file name, then its stem."""
    relative = path.relative_to(root)
    for key in (relative.as_posix(), relative.with_suffix("").as_posix(), path.name, path.stem):
        if key in labels:
            return key
    return None


def label_for(path: Path, root: Path, labels: dict[str, str], from_dir: bool) -> str | None:
    key = csv_key(path, root, labels)
    if key is not None:
        return labels[key] or None
    if from_dir and path.parent != root:
        return path.parent.name
    return None


T = TypeVar("T")


def with_retries(call: Callable[[], T], retries: int = RETRIES) -> T:
    """Retry connection errors and 429/502/503/504 with backoff; anything else is raised at once."""
    for attempt in range(retries + 1):
        try:
            return call()
        except ApiError as exc:
            if exc.status_code not in RETRY_STATUS or attempt == retries:
                raise
        except httpx.TransportError:
            if attempt == retries:
                raise
        time.sleep(0.5 * 2**attempt)
    raise AssertionError("unreachable")


def describe_failure(exc: BaseException) -> str:
    if isinstance(exc, ApiError):
        return (
            f"{exc.status_code} {exc.error}: {exc.detail}" if exc.detail else f"{exc.status_code} {exc.error}"
        )
    if isinstance(exc, httpx.TransportError):
        return f"connection failed: {type(exc).__name__}: {exc}"
    if isinstance(exc, OSError):
        return f"could not read the file: {exc.strerror or exc}"
    return f"{type(exc).__name__}: {exc}"


class RateColumn(ProgressColumn):
    """Files per second over the task so far."""

    def render(self, task: Task) -> Text:
        speed = task.finished_speed or task.speed
        return Text("–/s" if speed is None else f"{speed:.1f}/s", style="progress.data.speed")


def _progress() -> Progress:
    return Progress(
        SpinnerColumn(),
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        RateColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        TimeElapsedColumn(),
        console=errors,
        transient=False,
    )


class SkipIndex:
    """Which content is stored: this run's uploads, then ``GET /v1/shapes?sha256=`` (none if nothing was stored)."""

    def __init__(self, client: Client) -> None:
        self.client = client
        self.known: dict[str, Shape] = {}
        self.lock = threading.Lock()
        probe = with_retries(lambda: next(iter(client.list(page_size=1)), None))
        # nothing stored when the run starts: only this run's own uploads can be skipped, no request per file
        self.mode = "empty" if probe is None else "filter"

    def find(self, sha256: str) -> Shape | None:
        with self.lock:
            if sha256 in self.known:
                return self.known[sha256]
        if self.mode == "filter":
            return with_retries(lambda: self.client.find_by_sha256(sha256))
        return None

    def add(self, shape: Shape) -> None:
        if shape.sha256:
            with self.lock:
                self.known[shape.sha256] = shape


def _ingest_one(
    client: Client,
    index: SkipIndex,
    path: Path,
    label: str | None,
    seen: dict[str, Path],
    lock: threading.Lock,
) -> Outcome:
    try:
        digest = file_sha256(path)
        with lock:  # the same content twice in one folder: the second copy is a skip, not a second upload
            if digest in seen:
                return Outcome(path, "skipped", reason=f"same content as {seen[digest].name}")
            seen[digest] = path
        stored = index.find(digest)
        if stored is not None:
            return Outcome(path, "skipped", shape=stored, reason="already stored")
        shape = with_retries(lambda: client.upload(path, label=label))
        index.add(shape)
        return Outcome(
            path,
            "skipped" if shape.duplicate else "uploaded",
            shape=shape,
            reason="already stored" if shape.duplicate else "",
        )
    except Exception as exc:  # one bad file must not stop a long unattended run
        return Outcome(path, "failed", reason=describe_failure(exc))


def ingest(
    directory: Annotated[Path, typer.Argument(help="folder to walk for OFF/OBJ/PLY/STL/GLB/GLTF files")],
    labels: Annotated[
        Path | None,
        typer.Option(
            "--labels",
            help="CSV of files and labels: a header naming a `file` (or path, filename, name) and a `label` (or "
            "class) column, or `file,label` rows; a file is named by its relative path, file name or stem",
        ),
    ] = None,
    allow_unlabelled: Annotated[
        bool,
        typer.Option("--allow-unlabelled", help="upload the files unlabelled when --labels names none of them"),
    ] = False,
    label_from_dir: Annotated[
        bool,
        typer.Option("--label-from-dir", help="label files by their parent folder when the CSV has none"),
    ] = False,
    api: ApiOption = DEFAULT_API,
    concurrency: Annotated[
        int, typer.Option("--concurrency", "-j", min=1, max=64, help="parallel uploads")
    ] = 4,
    wait: Annotated[
        bool,
        typer.Option("--wait", help="wait until every file's shape is processed, those stored before included"),
    ] = False,
    wait_timeout: Annotated[float, typer.Option(help="seconds to wait for processing with --wait")] = 3600.0,
    api_key: ApiKeyOption = None,
) -> None:
    """Upload every mesh under DIRECTORY, skipping stored content, so a rerun resumes where it stopped.

    Ctrl-C stops at once: uploads in flight get a moment to finish, the summary counts what was stored, and the
    exit status is 130.
    """
    if not directory.is_dir():
        raise typer.BadParameter(f"{directory} is not a directory", param_hint="DIRECTORY")
    try:
        label_map = read_labels(labels) if labels else {}
    except ValueError as exc:
        _refuse(str(exc))
    try:
        paths = find_meshes(directory)
    except KeyboardInterrupt:  # a large tree takes a while to walk
        errors.print("interrupted before uploading anything")
        raise typer.Exit(EXIT_INTERRUPTED) from None
    if not paths:
        errors.print(f"[yellow]no mesh files ({', '.join(sorted(MESH_SUFFIXES))}) under {directory}[/]")
        raise typer.Exit(0)
    file_labels = {p: label_for(p, directory, label_map, label_from_dir) for p in paths}
    _count_labels(file_labels, directory, labels, label_map, allow_unlabelled)

    outcomes: list[Outcome] = []
    mode, interrupted = "not checked", False
    with _client(api, api_key) as client:  # closing it drops the connections of uploads abandoned on Ctrl-C
        try:
            index = _connect(lambda: SkipIndex(client), api)
            mode = index.mode
            interrupted = _upload_all(client, index, file_labels, concurrency, outcomes)
            if wait and not interrupted:
                _wait_for_processing(client, outcomes, wait_timeout)
        except KeyboardInterrupt:
            interrupted = True
    _report(outcomes, mode, directory, not_done=len(paths) - len(outcomes) if interrupted else None)
    if interrupted:
        raise typer.Exit(EXIT_INTERRUPTED)
    if any(o.kind == "failed" for o in outcomes):
        raise typer.Exit(1)


def _refuse(message: str) -> NoReturn:
    """One line on stderr and exit status 2: the command was not run as given."""
    errors.print(f"[red]error:[/] {escape(message)}", soft_wrap=True)
    raise typer.Exit(2)


def _count_labels(
    file_labels: dict[Path, str | None],
    root: Path,
    labels_file: Path | None,
    label_map: dict[str, str],
    allow_unlabelled: bool,
) -> None:
    """Say how many files are labelled before uploading any; refuse when a labels file names none of them (a CSV
    written for another folder, or a folder one level off, would otherwise store every file unlabelled)."""
    total = len(file_labels)
    labelled = sum(label is not None for label in file_labels.values())
    note = ""
    if labels_file is not None:
        matched = {csv_key(path, root, label_map) for path in file_labels} - {None}
        if not matched and not allow_unlabelled:
            example = next(iter(file_labels)).relative_to(root).as_posix()
            first = f", its first row names {next(iter(label_map))!r}" if label_map else ", it has no rows"
            _refuse(
                f"{labels_file} names none of the {total} mesh files under {root} (a row names a file by its path "
                f"relative to {root}, its file name or its stem, e.g. {example!r}{first}); "
                "pass --allow-unlabelled to upload them unlabelled"
            )
        if len(label_map) > len(matched):
            note = f"; {len(label_map) - len(matched)} row(s) of {labels_file.name} name no file here"
    style = "yellow" if labels_file is not None and labelled < total else "dim"
    errors.print(
        f"[{style}]{escape(f'{total} mesh files under {root}: {labelled} labelled, {total - labelled} unlabelled')}"
        f"{escape(note)}[/]",
        soft_wrap=True,
    )


def _upload_all(
    client: Client,
    index: SkipIndex,
    file_labels: dict[Path, str | None],
    concurrency: int,
    outcomes: list[Outcome],
) -> bool:
    """Upload the files on ``concurrency`` threads, appending each file's outcome; True when Ctrl-C stopped it.

    Daemon threads taking files from a queue, not a ``ThreadPoolExecutor``: leaving an executor's ``with`` block
    (and the interpreter) waits for every file submitted to it, so Ctrl-C went on uploading the whole folder.
    Here Ctrl-C stops the threads from taking another file, gives the uploads in flight ``INTERRUPT_GRACE_S`` to
    finish and leaves the rest to the next run.
    """
    todo: queue.SimpleQueue[Path] = queue.SimpleQueue()
    for path in file_labels:
        todo.put(path)
    finished: queue.SimpleQueue[Outcome] = queue.SimpleQueue()
    stop = threading.Event()
    seen: dict[str, Path] = {}
    lock = threading.Lock()

    def take_files() -> None:
        while not stop.is_set():
            try:
                path = todo.get_nowait()
            except queue.Empty:
                return
            finished.put(_ingest_one(client, index, path, file_labels[path], seen, lock))

    threads = [
        threading.Thread(target=take_files, name=f"ingest-{i}", daemon=True)
        for i in range(min(concurrency, len(file_labels)))
    ]
    with _progress() as progress:
        task = progress.add_task("uploading", total=len(file_labels))
        try:
            for thread in threads:
                thread.start()
            while len(outcomes) < len(file_labels):
                try:
                    outcome = finished.get(timeout=0.2)  # a timed wait, so Ctrl-C is seen at once
                except queue.Empty:
                    continue
                outcomes.append(outcome)
                progress.advance(task)
        except KeyboardInterrupt:
            stop.set()
            progress.update(task, description="interrupted")
            _finish_in_flight(threads, finished, outcomes)
            return True
    return False


def _finish_in_flight(
    threads: list[threading.Thread], finished: queue.SimpleQueue[Outcome], outcomes: list[Outcome]
) -> None:
    deadline = time.monotonic() + INTERRUPT_GRACE_S
    with contextlib.suppress(KeyboardInterrupt):  # a second Ctrl-C: stop waiting at once
        while any(thread.is_alive() for thread in threads) and time.monotonic() < deadline:
            time.sleep(0.05)
    while True:
        try:
            outcomes.append(finished.get_nowait())
        except queue.Empty:
            return


def _wait_for_processing(client: Client, outcomes: list[Outcome], timeout: float) -> None:
    """Poll until the shape of every file is ready or failed: this run's uploads and the files skipped as already
    stored (after an interrupted run, most of those are still queued)."""
    pending: dict[int, list[Outcome]] = {}
    for outcome in outcomes:
        if outcome.kind == "failed" or outcome.shape is None:
            continue
        if outcome.shape.done:
            _settle([outcome], outcome.shape)
        else:
            pending.setdefault(outcome.shape.id, []).append(outcome)
    if not pending:
        return
    deadline = time.monotonic() + timeout
    with _progress() as progress:
        task = progress.add_task("processing", total=len(pending))
        while pending:
            for shape_id, group in list(pending.items()):
                try:
                    shape = with_retries(lambda sid=shape_id: client.get(sid))  # type: ignore[misc]
                except ApiError as exc:
                    for outcome in group:
                        outcome.kind, outcome.reason = "failed", describe_failure(exc)
                    pending.pop(shape_id)
                    progress.advance(task)
                    continue
                if shape.done:
                    _settle(group, shape)
                    pending.pop(shape_id)
                    progress.advance(task)
            if pending and time.monotonic() > deadline:
                for group in pending.values():
                    for outcome in group:
                        outcome.kind = "failed"
                        outcome.reason = (
                            f"still {outcome.shape.status if outcome.shape else '?'} after {timeout:g} s"
                        )
                return
            if pending:
                time.sleep(0.5)


def _settle(group: list[Outcome], shape: Shape) -> None:
    """Record a processed shape on the outcomes of its files; a failed one fails them, with the reason."""
    for outcome in group:
        outcome.shape = shape
        if shape.status == "failed":
            outcome.kind, outcome.reason = "failed", f"processing failed: {shape.error or 'no reason given'}"


def _report(outcomes: list[Outcome], mode: str, root: Path, not_done: int | None = None) -> None:
    """The summary table and the failures; ``not_done`` (after Ctrl-C) counts the files left to a rerun."""
    counts = {kind: sum(o.kind == kind for o in outcomes) for kind in ("uploaded", "skipped", "failed")}
    summary = Table(title="ingest summary", show_header=False, box=None, padding=(0, 2))
    summary.add_row("uploaded", f"[green]{counts['uploaded']}[/]")
    summary.add_row("skipped (already stored)", str(counts["skipped"]))
    summary.add_row("failed", f"[red]{counts['failed']}[/]" if counts["failed"] else "0")
    if not_done is not None:
        summary.add_row("not done (interrupted)", f"[yellow]{not_done}[/]")
    summary.add_row("[dim]duplicate check[/]", f"[dim]{mode}[/]")
    console.print(summary)
    failed = sorted((o for o in outcomes if o.kind == "failed"), key=lambda o: str(o.path))
    if failed:
        table = Table(title=f"{len(failed)} failed", title_style="bold red", show_lines=False)
        table.add_column("file", style="bold", overflow="fold")
        table.add_column("reason", overflow="fold")
        for outcome in failed:
            table.add_row(outcome.path.relative_to(root).as_posix(), outcome.reason)
        console.print(table)
    if not_done is not None:
        console.print("[yellow]interrupted:[/] run the same command again to resume (stored files are skipped)")


# ----------------------------------------------------------------------------------------------------
# search


def search(
    file: Annotated[
        Path,
        typer.Argument(
            help="query mesh (full or partial): OFF/OBJ/PLY/STL/GLB",
            exists=True,
            dir_okay=False,
            readable=True,
        ),
    ],
    top_k: Annotated[int, typer.Option("--top-k", "-k", min=1, max=100, help="number of matches")] = 10,
    label: Annotated[str | None, typer.Option("--label", help="only shapes with this label")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the API's JSON response unchanged")] = False,
    api: ApiOption = DEFAULT_API,
    api_key: ApiKeyOption = None,
) -> None:
    """Rank the stored shapes by how well each one's dictionary reconstructs FILE's descriptors."""
    with _client(api, api_key) as client:
        result = _connect(lambda: client.search(file, top_k=top_k, label=label), api)
    if as_json:
        sys.stdout.write(json.dumps(result.to_json(), indent=2) + "\n")
        return
    query = result.query
    timing = result.timing_ms
    console.print(
        f"[bold]{file.name}[/]: {query.get('vertices', '?')} vertices, "
        f"{query.get('descriptors', '?')} descriptors "
        f"({query.get('boundary_vertices_excluded', 0)} boundary vertices excluded) against "
        f"{result.database_size} shapes in {timing.get('total', 0):.0f} ms "
        f"(describe {timing.get('describe', 0):.0f} ms, score {timing.get('score', 0):.1f} ms)"
    )
    if not result.matches:
        console.print(
            "[yellow]no matches: no ready shapes" + (f" with label {label!r}" if label else "") + "[/]"
        )
        return
    table = Table(show_edge=False, header_style="bold")
    table.add_column("rank", justify="right")
    table.add_column("name")
    table.add_column("label")
    table.add_column("distance", justify="right")
    table.add_column("", min_width=12)
    table.add_column("id", justify="right", style="dim")
    worst = max(m.distance for m in result.matches) or 1.0
    for match in result.matches:
        bar = "█" * max(1, round(12 * match.distance / worst))
        table.add_row(
            str(match.rank),
            match.name or "",
            match.label or "",
            f"{match.distance:.5g}",
            f"[magenta]{bar}[/]",
            str(match.shape_id),
        )
    console.print(table)


# ----------------------------------------------------------------------------------------------------
# status


def status(api: ApiOption = DEFAULT_API, api_key: ApiKeyOption = None) -> None:
    """Health of the service, shapes by status, and the work queue depth."""
    with _client(api, api_key) as client:
        health = _connect(client.health, api)
        labels = _connect(client.labels, api)
        counts = _connect(lambda: _status_counts(client, labels), api)
    ok = health.ok and health.ready is not False
    state = "[green]up[/]" if health.ok else "[red]down[/]"
    readiness = {True: "[green]ready[/]", False: "[red]not ready[/]", None: "[dim]unknown[/]"}[health.ready]
    console.print(f"service {api}: {state}, {readiness}")
    if health.ready is False and health.ready_body:
        console.print(
            f"  [red]{health.ready_body.get('error', '')}: {health.ready_body.get('detail', '')}[/]"
        )
    table = Table(show_edge=False, header_style="bold")
    table.add_column("status")
    table.add_column("shapes", justify="right")
    styles = {"queued": "yellow", "processing": "cyan", "ready": "green", "failed": "red"}
    for name in STATUSES:
        table.add_row(f"[{styles[name]}]{name}[/]", str(counts[name]))
    table.add_row("[bold]total[/]", f"[bold]{sum(counts.values())}[/]")
    console.print(table)
    console.print(
        f"queue depth: [bold]{counts['queued'] + counts['processing']}[/] "
        f"({counts['queued']} queued, {counts['processing']} processing)"
    )
    if isinstance(labels, list) and labels:
        names = [
            f"{item.get('label') or '(none)'} {item.get('count')}"
            for item in labels
            if isinstance(item, dict)
        ]
        console.print("labels: " + ", ".join(names))
    if not ok:
        raise typer.Exit(1)


def _status_counts(client: Client, labels: object) -> dict[str, int]:
    """Shapes per status. ``ready`` comes from /v1/labels' per-label counts when it has them (one request);
    the other statuses, normally few, are counted by listing them."""
    counts = {name: _count(client, name) for name in STATUSES if name != "ready"}
    rows = labels if isinstance(labels, list) else []
    if rows and all(isinstance(r, dict) and isinstance(r.get("ready"), int) for r in rows):
        counts["ready"] = sum(r["ready"] for r in rows)
    else:
        counts["ready"] = _count(client, "ready")
    return {name: counts[name] for name in STATUSES}


def _count(client: Client, status_name: str) -> int:
    return sum(1 for _ in client.list(status=status_name, page_size=500))


# ----------------------------------------------------------------------------------------------------


def _client(api: str, api_key: str | None) -> Client:
    return Client(api, api_key=api_key, timeout=300.0)


def _connect(call: Callable[[], T], api: str) -> T:
    """Run a call; an API error or an unreachable service becomes one line and a non-zero exit."""
    try:
        return call()
    except ApiError as exc:
        errors.print(f"[red]error:[/] {describe_failure(exc)}")
        raise typer.Exit(1) from None
    except httpx.TransportError as exc:
        errors.print(
            f"[red]error:[/] cannot reach the service at {api} ({type(exc).__name__}: {exc}); "
            "is `sparseshape serve` running? (set --api or SPARSESHAPE_API_URL)"
        )
        raise typer.Exit(2) from None
    except WaitTimeout as exc:
        errors.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from None


# ----------------------------------------------------------------------------------------------------
# update


def update(
    shape_id: Annotated[int, typer.Argument(min=1, help="the shape's id (as `search` and `ingest` show it)")],
    label: Annotated[str | None, typer.Option("--label", help="the new label")] = None,
    clear_label: Annotated[bool, typer.Option("--clear-label", help="remove the label")] = False,
    name: Annotated[str | None, typer.Option("--name", help="the new name")] = None,
    metadata: Annotated[
        str | None, typer.Option("--metadata", help="a JSON object that replaces the stored metadata")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the API's JSON record unchanged")] = False,
    api: ApiOption = DEFAULT_API,
    api_key: ApiKeyOption = None,
) -> None:
    """Change a stored shape's label, name or metadata (a duplicate upload keeps the stored ones)."""
    if label is not None and clear_label:
        raise typer.BadParameter("give --label or --clear-label, not both", param_hint="--label")
    changes: dict[str, object] = {}
    if label is not None or clear_label:
        changes["label"] = label
    if name is not None:
        changes["name"] = name
    if metadata is not None:
        try:
            changes["metadata"] = json.loads(metadata)
        except json.JSONDecodeError as exc:
            raise typer.BadParameter(f"not JSON: {exc.msg} at position {exc.pos}", param_hint="--metadata") from None
    if not changes:
        raise typer.BadParameter("give --label, --clear-label, --name or --metadata", param_hint="SHAPE_ID")
    with _client(api, api_key) as client:
        shape = _connect(lambda: client.update_shape(shape_id, **changes), api)  # type: ignore[arg-type]
    if as_json:
        sys.stdout.write(json.dumps(shape.raw, indent=2) + "\n")
        return
    console.print(
        f"shape {shape.id} ({shape.status}): name {shape.name!r}, label {shape.label!r}, "
        f"metadata {json.dumps(shape.metadata or {})}",
        markup=False,
        highlight=False,
    )
