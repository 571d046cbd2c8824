"""``sparseshape backup PATH`` / ``sparseshape restore PATH``: the database and the blobs, consistent together."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    app.command("backup")(backup)
    app.command("restore")(restore)


def backup(path: Annotated[Path, typer.Argument(help="a new (or empty) directory for the backup")]) -> None:
    """Back up the database (SQLite online backup or pg_dump) and then the blobs into PATH."""
    from app.cli.server import settings_or_exit
    from app.store.backup import BackupError
    from app.store.backup import backup as run_backup

    settings = settings_or_exit()
    try:
        manifest = run_backup(settings, path)
    except BackupError as exc:
        typer.echo(f"sparseshape: {exc}", err=True)
        raise typer.Exit(1) from None
    typer.echo(
        f"backup written to {path}: {manifest.backend} database ({manifest.shapes} shapes), "
        f"{manifest.blobs} blobs ({manifest.blob_bytes / 1e6:.1f} MB)"
    )


def restore(
    path: Annotated[Path, typer.Argument(help="a directory written by `sparseshape backup`")],
    force: Annotated[bool, typer.Option("--force", help="replace a database or data directory in use")] = False,
) -> None:
    """Restore a backup into the configured database and data directory (stop the service first)."""
    from app.cli.server import settings_or_exit
    from app.store.backup import BackupError
    from app.store.backup import restore as run_restore

    settings = settings_or_exit()
    try:
        report = run_restore(settings, path, force=force)
    except BackupError as exc:
        typer.echo(f"sparseshape: {exc}", err=True)
        raise typer.Exit(1) from None
    typer.echo(f"restored {report.shapes} shapes and {report.blobs_copied} blobs from {path}")
    if report.shapes_missing_blobs:
        typer.echo(
            f"{report.shapes_missing_blobs} shapes name blobs the backup does not hold "
            "(deleted while it was taken?): see `sparseshape doctor`",
            err=True,
        )
        raise typer.Exit(1)
