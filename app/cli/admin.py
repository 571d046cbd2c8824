"""``sparseshape keys | requeue | doctor | reindex | relink``: operator commands that work on the database
directly."""

from __future__ import annotations

import json
import time
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

console = Console(soft_wrap=True)
keys_app = typer.Typer(help="API keys (hashed in the database; writes need one once any exists).")


def register(app: typer.Typer) -> None:
    app.add_typer(keys_app, name="keys")
    app.command("requeue")(requeue)
    app.command("doctor")(doctor)
    app.command("reindex")(reindex)
    app.command("relink")(relink)


def _services():  # type: ignore[no-untyped-def]
    from app.cli.server import settings_or_exit
    from app.store.db import make_engine, session_factory

    settings = settings_or_exit()
    engine = make_engine(settings)
    return settings, engine, session_factory(engine, write=True)


# ---- keys ------------------------------------------------------------------------------------------------


@keys_app.command("create")
def keys_create(name: Annotated[str, typer.Argument(help="who or what the key is for")]) -> None:
    """Create a key and print it once (only its salted SHA-256 is stored)."""
    from app.store.db import transaction
    from app.store.keys import ApiKeyRepository

    _, engine, writer = _services()
    with transaction(writer) as session:
        row, plaintext = ApiKeyRepository(session).create(name[:255])
        key_id = row.key_id
    engine.dispose()
    console.print(f"created key [bold]{key_id}[/] ({name}); it is shown only now:")
    typer.echo(plaintext)


@keys_app.command("revoke")
def keys_revoke(ident: Annotated[str, typer.Argument(help="the key id (from `keys list`), row id or key")]) -> None:
    """Revoke a key: requests with it then get 403."""
    from app.store.db import transaction
    from app.store.keys import ApiKeyRepository

    _, engine, writer = _services()
    with transaction(writer) as session:
        repo = ApiKeyRepository(session)
        row = repo.find(ident)
        if row is None:
            engine.dispose()
            console.print(f"[red]no key {ident!r}[/]")
            raise typer.Exit(1)
        repo.revoke(row)
        key_id = row.key_id
    engine.dispose()
    console.print(f"revoked key [bold]{key_id}[/]")


@keys_app.command("list")
def keys_list() -> None:
    """The keys: id, name, created, revoked (never the secret)."""
    from app.store.keys import ApiKeyRepository

    _, engine, writer = _services()
    with writer() as session:
        rows = [(r.id, r.key_id, r.name, r.created_at, r.revoked_at) for r in ApiKeyRepository(session).all()]
    engine.dispose()
    table = Table(show_edge=False, header_style="bold")
    for column in ("id", "key id", "name", "created (UTC)", "revoked (UTC)"):
        table.add_column(column)
    for row_id, key_id, name, created, revoked in rows:
        table.add_row(
            str(row_id), key_id, name, f"{created:%Y-%m-%d %H:%M}", f"{revoked:%Y-%m-%d %H:%M}" if revoked else ""
        )
    console.print(table if rows else "no keys: writes are open unless SPARSESHAPE_API_KEYS is set")


# ---- requeue ---------------------------------------------------------------------------------------------


def requeue(
    job_ids: Annotated[list[int] | None, typer.Argument(help="failed job ids (default: every failed job)")] = None,
) -> None:
    """Run failed jobs again (attempts reset; their shapes go back to queued)."""
    from app.store.db import transaction
    from app.store.jobs import requeue_failed

    _, engine, writer = _services()
    with transaction(writer) as session:
        ids = requeue_failed(session, list(job_ids) if job_ids else None)
    engine.dispose()
    console.print(f"requeued {len(ids)} failed job(s)" + (f": {', '.join(map(str, ids))}" if ids else ""))


# ---- doctor ----------------------------------------------------------------------------------------------


def doctor(
    repair: Annotated[bool, typer.Option("--repair", help="fix what was found (default: report only)")] = False,
    grace_s: Annotated[
        float, typer.Option(help="blobs/temp files younger than this are never orphans (uploads in flight)")
    ] = 3600.0,
    as_json: Annotated[bool, typer.Option("--json", help="print the report as JSON")] = False,
) -> None:
    """Check blob/row consistency: missing files or results, shapes without a job, orphan blobs."""
    from app.store.blobs import BlobStore
    from app.store.db import transaction
    from app.store.doctor import delete_orphans, examine

    settings, engine, writer = _services()
    blobs = BlobStore(settings.data_dir)
    with transaction(writer) as session:
        report = examine(session, blobs, repair=repair, grace_s=grace_s)
    deleted = 0
    if repair and report.orphan_blobs:
        with writer() as session:
            deleted = delete_orphans(blobs, report, session)
    engine.dispose()
    if as_json:
        typer.echo(json.dumps({**report.as_dict(), "orphan_blobs_deleted": deleted}))
        raise typer.Exit(1 if report.problems and not repair else 0)
    table = Table(show_edge=False, header_style="bold")
    table.add_column("check")
    table.add_column("found", justify="right")
    table.add_column("repair")
    actions = {
        "missing_file": "non-ready shapes marked failed",
        "missing_results": "describe job queued",
        "no_job": "describe job queued",
        "orphan_blobs": f"deleted ({deleted})",
        "stale_temp": "deleted",
    }
    for name, action in actions.items():
        found = len(getattr(report, name))
        table.add_row(name, str(found), action if (repair and found) else "")
    console.print(table)
    if report.problems and not repair:
        console.print("run [bold]sparseshape doctor --repair[/] to fix them")
        raise typer.Exit(1)
    console.print("[green]consistent[/]" if not report.problems else "[green]repaired[/]")


# ---- relink ----------------------------------------------------------------------------------------------


def relink(
    everything: Annotated[
        bool, typer.Option("--all", help="link every ready shape again (after the library grew), not only new ones")
    ] = False,
) -> None:
    """Store each ready shape's neighbour links (its nearest others under the complete ranking), which the robust
    preset's ranking of complete queries walks; one /similar search a shape. Until a shape is linked a search
    ranks it by its fused rank alone and says so in ``ranking_reason``. Run it after a batch of uploads (or
    `reindex`); ``--all`` now and then as the library grows. Resumable: a rerun links what is left."""
    from app.cli.server import settings_or_exit
    from app.services.container import build_services
    from app.services.links import relink as relink_shapes
    from sparseshape.ranking import PRESET_RANKINGS

    settings = settings_or_exit()
    if PRESET_RANKINGS[settings.preset].diffusion == 0:
        console.print(f"the {settings.preset} preset does not walk neighbour links: nothing to do")
        return
    # one query child (no upload is described here), scored in this process whatever SPARSESHAPE_SCORING says
    services = build_services(settings.model_copy(update={"query_pool_size": 1, "scoring": "local"}))
    columns = [TextColumn("linking"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()]
    try:
        with Progress(*columns, console=console) as bar:
            task = bar.add_task("relink", total=None)
            report = relink_shapes(services, everything=everything,
                                   progress=lambda done, total: bar.update(task, completed=done, total=total))
    finally:
        services.pool.shutdown()
        services.engine.dispose()
    console.print(f"relink: {report.linked} shape(s) linked under {services.params.version}"
                  + (f", {report.skipped} gone or re-described meanwhile" if report.skipped else ""))


# ---- reindex ---------------------------------------------------------------------------------------------


def reindex(
    preset: Annotated[str | None, typer.Option(help="target preset (default: SPARSESHAPE_PRESET)")] = None,
    include_failed: Annotated[bool, typer.Option(help="also retry shapes that failed")] = False,
    wait: Annotated[bool, typer.Option(help="wait for the workers and show progress")] = True,
    timeout_s: Annotated[float, typer.Option(help="give up waiting after this long")] = 24 * 3600.0,
) -> None:
    """Queue describe jobs for shapes whose params_version differs from the target, and wait for them. Under a
    preset that fuses complete queries, also for shapes at the target stored without a bag-of-features, a
    Shape-DNA, a descriptor covariance or a shape distribution (described before they existed, or open shapes
    described by an earlier version, which stored none for them): until then a complete query is ranked by eq. 9
    alone, or fused without the missing one. A missing covariance is first filled from the shape's stored
    descriptors and a missing shape distribution, its own or its partial version's, from its stored mesh (the
    version cut from it again), without a job; a missing partial version's covariance or bag-of-features needs the
    shape described again (its versions' descriptors are not stored).

    Resumable: a rerun skips shapes already at the target and waits on jobs already queued. The workers
    describe with their own SPARSESHAPE_PRESET, which must be the target; the API serves only dictionaries of
    its own params version.
    """
    from sqlalchemy import ColumnElement, or_, select

    from app.settings import _params
    from app.store.db import transaction
    from app.store.jobs import enqueue_describe
    from app.store.models import Dictionary, Shape, ShapeStatus
    from sparseshape.ranking import PRESET_RANKINGS

    settings, engine, writer = _services()
    if preset is not None and preset != settings.preset:
        console.print(
            f"[yellow]target preset {preset!r} differs from SPARSESHAPE_PRESET={settings.preset!r}: "
            "the workers must run with the target preset[/]"
        )
    try:
        params = _params(preset or settings.preset, settings.ksvd_max_iter)
        target = params.version
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--preset") from None
    statuses = [ShapeStatus.READY, ShapeStatus.QUEUED, ShapeStatus.PROCESSING]
    if include_failed:
        statuses.append(ShapeStatus.FAILED)
    stale = or_(Shape.params_version.is_(None), Shape.params_version != target)
    ranking = PRESET_RANKINGS[preset or settings.preset]
    if ranking.covariance_fusion > 0:
        filled = _fill_covariances(settings, writer, target)
        if filled:
            console.print(f"filled the descriptor covariance of {filled} shape(s) from their stored descriptors")
    if ranking.distribution_fusion > 0:
        filled = _fill_distribution(settings, writer, target)
        if filled:
            console.print(f"filled the shape distribution of {filled} shape(s) from their stored meshes")
    if ranking.partial_distribution_fusion > 0 and params.augment is not None:
        filled = _fill_version_distribution(settings, writer, target, params)
        if filled:
            console.print(f"filled the partial version's shape distribution of {filled} shape(s), each cut from "
                          "its stored mesh")
    if ranking.fuses(has_boundary=False):  # shapes stored without a global descriptor complete queries fuse with
        missing: ColumnElement[bool] = Dictionary.bof.is_(None)
        if ranking.dna_fusion > 0:
            missing = or_(missing, Dictionary.shape_dna.is_(None))
        if ranking.covariance_fusion > 0:
            missing = or_(missing, Dictionary.covariance.is_(None))
        if ranking.distribution_fusion > 0:
            missing = or_(missing, Dictionary.distribution.is_(None))
        if ranking.partial_covariance_fusion > 0 and params.augment is not None:  # versions are not stored: describe
            missing = or_(missing, Dictionary.version_covariance.is_(None))
        if ranking.partial_distribution_fusion > 0 and params.augment is not None:
            missing = or_(missing, Dictionary.version_distribution.is_(None))
        if ranking.partial_bof_fusion > 0 and params.augment is not None:
            missing = or_(missing, Dictionary.version_bof.is_(None))
        no_global = select(Dictionary.shape_id).where(Dictionary.params_version == target, missing)
        stale = or_(stale, Shape.id.in_(no_global))  # open ones too: any stored shape is a candidate
    with transaction(writer) as session:
        ids = list(session.scalars(select(Shape.id).where(stale, Shape.status.in_(statuses)).order_by(Shape.id)))
        jobs, queued = [], 0
        for shape_id in ids:
            job = enqueue_describe(session, shape_id)
            queued += job is not None
            jobs.append(job.id if job is not None else _active_job(session, shape_id))
    console.print(
        f"target params_version {target}: {len(ids)} shape(s) to re-describe, {queued} job(s) queued now, "
        f"{len(ids) - queued} already pending"
    )
    if not wait or not ids:
        engine.dispose()
        return
    ok = _wait_reindex(writer, [j for j in jobs if j is not None], ids, target, timeout_s)
    engine.dispose()
    if not ok:
        raise typer.Exit(1)


def _fill_covariances(settings, writer, target: str) -> int:  # type: ignore[no-untyped-def]
    """Give every ready shape at ``target`` stored without a descriptor covariance (described before it existed)
    the covariance of its stored descriptors (`sparseshape.covariance`): what its describe job would store, in
    about a millisecond (10,000 descriptors) instead of a describe job's eigen solves and K-SVD. Returns how many
    were filled (`_fill_from_blobs`)."""
    import numpy as np

    from app.store.models import Dictionary, Shape
    from sparseshape.covariance import log_covariance_or_none

    def covariance(arrays) -> bytes | None:  # type: ignore[no-untyped-def]
        vector = log_covariance_or_none(arrays["descriptors"])
        return None if vector is None else np.ascontiguousarray(vector, dtype=np.float32).tobytes()

    return _fill_from_blobs(settings, writer, target, Dictionary.covariance, Shape.descriptors_key, covariance)


def _fill_distribution(settings, writer, target: str) -> int:  # type: ignore[no-untyped-def]
    """Give every ready shape at ``target`` stored without a shape distribution (described before it existed, or
    before it was the angle–distance histogram) the shape distribution of its stored mesh (`sparseshape.distribution`,
    the mesh its describe job described, held as float32): about 40 ms a shape, no job. Returns how
    many were filled (`_fill_from_blobs`)."""
    from app.store.models import Dictionary, Shape
    from sparseshape.distribution import distribution_or_none

    def distribution(arrays) -> bytes | None:  # type: ignore[no-untyped-def]
        histogram = distribution_or_none(arrays["vertices"], arrays["faces"])
        return None if histogram is None else histogram.tobytes()

    return _fill_from_blobs(settings, writer, target, Dictionary.distribution, Shape.mesh_key, distribution)


def _fill_version_distribution(settings, writer, target: str, params) -> int:  # type: ignore[no-untyped-def]
    """Give every ready shape at ``target`` stored without its partial version's shape distribution the one
    `workers.describe.version_distribution` makes of its stored mesh: the version cut again (the mesh its describe
    job cut, held as float32, as `_fill_distribution` reads it), without eigen solves or K-SVD; an empty row for a
    shape that has none.
    Returns how many were filled (`_fill_from_blobs`)."""
    from app.store.models import Dictionary, Shape
    from sparseshape.errors import ShapeError
    from sparseshape.mesh import clean_mesh
    from workers.describe import version_distribution

    def of_version(arrays) -> bytes | None:  # type: ignore[no-untyped-def]
        try:
            histogram = version_distribution(clean_mesh(arrays["vertices"], arrays["faces"]), params)
        except ShapeError:
            return None  # left to be described again
        return None if histogram is None else histogram.tobytes()

    return _fill_from_blobs(settings, writer, target, Dictionary.version_distribution, Shape.mesh_key, of_version)


def _fill_from_blobs(settings, writer, target: str, column, blob_key, compute, batch: int = 500) -> int:  # type: ignore[no-untyped-def]
    """Fill the dictionaries' ``column`` where it is NULL, for ready shapes at ``target``, with ``compute`` of the
    arrays in the shape's ``blob_key`` blob (None: leave it). The shape's ``updated_at`` moves so that the indexes
    re-read it. Shapes whose blob cannot be read are left to be re-described. Returns how many were filled."""
    from zipfile import BadZipFile

    from sqlalchemy import select, update

    from app.store.blobs import BlobStore
    from app.store.db import transaction
    from app.store.models import Dictionary, Shape, ShapeStatus, utcnow

    blobs = BlobStore(settings.data_dir)
    filled, after = 0, 0
    while True:
        with transaction(writer) as session:
            rows = session.execute(
                select(Dictionary.id, Shape.id.label("shape_id"), blob_key.label("blob_key"))
                .join(Shape, Shape.id == Dictionary.shape_id)
                .where(Dictionary.params_version == target, column.is_(None),
                       Shape.params_version == target, Shape.status == ShapeStatus.READY,
                       blob_key.is_not(None), Dictionary.id > after)
                .order_by(Dictionary.id).limit(batch)
            ).all()
            if not rows:
                return filled
            for row in rows:
                try:
                    value = compute(blobs.get_arrays(row.blob_key))
                except (OSError, KeyError, ValueError, EOFError, BadZipFile):
                    continue  # a blob gone or torn: re-described like any shape without the column
                if value is None:
                    continue
                session.execute(update(Dictionary).where(Dictionary.id == row.id).values({column.key: value}))
                session.execute(update(Shape).where(Shape.id == row.shape_id).values(updated_at=utcnow()))
                filled += 1
            after = rows[-1].id


def _active_job(session, shape_id: int) -> int | None:  # type: ignore[no-untyped-def]
    from sqlalchemy import select

    from app.store.models import Job, JobStatus

    return session.scalar(
        select(Job.id).where(Job.shape_id == shape_id, Job.status.in_((JobStatus.QUEUED, JobStatus.RUNNING)))
    )


def _wait_reindex(writer, jobs: list[int], ids: list[int], target: str, timeout_s: float) -> bool:  # type: ignore[no-untyped-def]
    """Follow the describe jobs with a progress bar; then check every shape is at ``target``."""
    from sqlalchemy import select

    from app.store.models import Job, JobStatus, Shape, ShapeStatus

    deadline = time.monotonic() + timeout_s
    columns = [
        TextColumn("re-describing"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[note]}"),
    ]
    with Progress(*columns, console=console) as progress:
        task = progress.add_task("reindex", total=len(jobs), note="")
        while True:
            with writer() as session:
                states = list(session.scalars(select(Job.status).where(Job.id.in_(jobs))))
            finished = sum(1 for status in states if status in (JobStatus.DONE, JobStatus.FAILED))
            failed = sum(1 for status in states if status == JobStatus.FAILED)
            gone = len(jobs) - len(states)  # deleted with their shape
            progress.update(task, completed=finished + gone, note=f"{failed} failed" if failed else "")
            if finished + gone >= len(jobs) or time.monotonic() > deadline:
                break
            time.sleep(0.5)
    with writer() as session:
        rows = session.execute(select(Shape.status, Shape.params_version).where(Shape.id.in_(ids))).all()
    ready = sum(1 for status, version in rows if status == ShapeStatus.READY and version == target)
    failed_shapes = sum(1 for status, _ in rows if status == ShapeStatus.FAILED)
    other = sum(1 for status, version in rows if status == ShapeStatus.READY and version != target)
    pending = len(rows) - ready - failed_shapes - other
    console.print(
        f"reindex: {ready} ready at {target}, {failed_shapes} failed, {len(ids) - len(rows)} deleted meanwhile"
        + (f", {pending} still pending (rerun to keep waiting)" if pending else "")
    )
    if other:
        console.print(f"[red]{other} shape(s) are at another params_version: do the workers run this preset?[/]")
    return not other and not pending
