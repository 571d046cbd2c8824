"""Backups that restore: a database snapshot plus the blobs it names, in one directory with a manifest.

``backup`` takes the database snapshot first (SQLite: the online backup API, consistent while the service
writes; PostgreSQL: ``pg_dump --format=custom``, one transaction), then copies the blobs. Blobs are content
addressed and written before the rows that name them are committed, so every blob the snapshot names is
already on disk when it is taken; blobs written later are extra (``sparseshape doctor --repair`` deletes them
after a restore). Only a shape deleted between the snapshot and the copy can lose its blobs: ``restore``
reports any named blob it does not find, as ``doctor`` does.

``restore`` refuses a data directory or database that holds shapes, keys or blobs unless ``force``; the
manifest must name the same kind of database (SQLite to SQLite, PostgreSQL to PostgreSQL).
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import subprocess
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import func, inspect, make_url, select
from sqlalchemy.orm import Session

from app.settings import Settings
from app.store.blobs import BlobStore
from app.store.db import make_engine
from app.store.doctor import examine
from app.store.models import ApiKey, Shape

MANIFEST = "manifest.json"
FORMAT = 1
SQLITE_FILE = "sparseshape.db"
PG_DUMP_FILE = "database.dump"


class BackupError(Exception):
    """A backup or restore that cannot be done as asked; the message says why and what to do."""


@dataclass(frozen=True)
class Manifest:
    format: int
    backend: str  # "sqlite" | "postgresql"
    database_file: str
    created_at: str
    shapes: int
    blobs: int
    blob_bytes: int


@dataclass(frozen=True)
class RestoreReport:
    manifest: Manifest
    shapes: int
    blobs_copied: int
    shapes_missing_blobs: int  # restored shapes naming a blob (or dictionary) the backup does not hold


def backup(settings: Settings, target: Path) -> Manifest:
    """Write a backup of ``settings``' database and blobs into ``target`` (absent or an empty directory)."""
    target = Path(target)
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise BackupError(f"{target} exists and is not an empty directory; choose a new path")
    target.mkdir(parents=True, exist_ok=True)
    backend = "sqlite" if settings.is_sqlite else "postgresql"
    database_file = SQLITE_FILE if settings.is_sqlite else PG_DUMP_FILE
    if settings.is_sqlite:
        _sqlite_snapshot(_sqlite_path(settings), target / database_file)
    else:
        _pg_dump(settings.resolved_database_url, target / database_file)
    blobs, size = _copy_blobs(BlobStore(settings.data_dir).root, target / "blobs")  # after the snapshot
    manifest = Manifest(
        format=FORMAT,
        backend=backend,
        database_file=database_file,
        created_at=datetime.now(UTC).isoformat(timespec="seconds"),
        shapes=_count_shapes(settings),
        blobs=blobs,
        blob_bytes=size,
    )
    (target / MANIFEST).write_text(json.dumps(asdict(manifest), indent=2) + "\n")  # last: marks it complete
    return manifest


def read_manifest(source: Path) -> Manifest:
    path = Path(source) / MANIFEST
    if not path.is_file():
        raise BackupError(f"{source} is not a complete backup: {MANIFEST} is missing")
    try:
        manifest = Manifest(**json.loads(path.read_text()))
    except (ValueError, TypeError) as exc:
        raise BackupError(f"{path} is not a sparseshape backup manifest: {exc}") from None
    if manifest.format != FORMAT:
        raise BackupError(f"backup format {manifest.format} is not supported (this version reads {FORMAT})")
    return manifest


def restore(settings: Settings, source: Path, *, force: bool = False) -> RestoreReport:
    """Restore the backup in ``source`` into ``settings``' database and data directory (the service stopped)."""
    source = Path(source)
    manifest = read_manifest(source)
    backend = "sqlite" if settings.is_sqlite else "postgresql"
    if manifest.backend != backend:
        raise BackupError(f"the backup is of a {manifest.backend} database; the target is {backend}")
    if not force:
        occupied = _occupied(settings)
        if occupied:
            raise BackupError(f"the target is not empty ({occupied}); restore with --force to replace it")
    if settings.is_sqlite:
        path = _sqlite_path(settings)
        path.parent.mkdir(parents=True, exist_ok=True)
        _sqlite_snapshot(source / manifest.database_file, path)
    else:
        _pg_restore(settings.resolved_database_url, source / manifest.database_file)
    blobs = BlobStore(settings.data_dir)
    copied, _ = _copy_blobs(source / "blobs", blobs.root)
    engine = make_engine(settings)
    try:
        with Session(engine) as session:
            report = examine(session, blobs, repair=False, grace_s=float("inf"))
            shapes = int(session.scalar(select(func.count()).select_from(Shape)) or 0)
    finally:
        engine.dispose()
    missing = len(report.missing_file) + len(report.missing_results)
    return RestoreReport(manifest=manifest, shapes=shapes, blobs_copied=copied, shapes_missing_blobs=missing)


# ---- database -------------------------------------------------------------------------------------------


def _sqlite_path(settings: Settings) -> Path:
    return Path(make_url(settings.resolved_database_url).database or "")


def _sqlite_snapshot(source: Path, target: Path) -> None:
    """Copy a SQLite database page by page with the online backup API (consistent under concurrent writers)."""
    if not source.is_file():
        raise BackupError(f"no SQLite database at {source}")
    reader = sqlite3.connect(f"file:{source}?mode=ro", uri=True)
    writer = sqlite3.connect(target)
    try:
        reader.backup(writer)
    finally:
        writer.close()
        reader.close()


def _libpq(url: str) -> tuple[str, dict[str, str]]:
    """A libpq URL for pg_dump/pg_restore (no driver, no password) and the environment with the password."""
    parsed = make_url(url)
    env = dict(os.environ)
    if parsed.password:
        env["PGPASSWORD"] = str(parsed.password)
    return parsed.set(drivername="postgresql", password=None).render_as_string(hide_password=False), env


def _run_pg(command: list[str], env: dict[str, str]) -> None:
    if shutil.which(command[0]) is None:
        raise BackupError(f"{command[0]} is not installed; PostgreSQL backups need the PostgreSQL client tools")
    done = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise BackupError(f"{command[0]} failed ({done.returncode}): {done.stderr.strip()[-2000:]}")


def _pg_dump(url: str, target: Path) -> None:
    libpq, env = _libpq(url)
    _run_pg(["pg_dump", "--format=custom", "--no-owner", "--no-privileges", f"--file={target}", libpq], env)


def _pg_restore(url: str, dump: Path) -> None:
    libpq, env = _libpq(url)
    # --clean --if-exists: a migrated but empty database (or, with --force, a used one) is replaced table by table
    _run_pg(
        ["pg_restore", "--clean", "--if-exists", "--no-owner", "--no-privileges", "--single-transaction",
         f"--dbname={libpq}", str(dump)],
        env,
    )


def _count_shapes(settings: Settings) -> int:
    engine = make_engine(settings)
    try:
        with engine.connect() as connection:
            return int(connection.execute(select(func.count()).select_from(Shape)).scalar() or 0)
    finally:
        engine.dispose()


def _occupied(settings: Settings) -> str:
    """What the target holds (shapes, keys, blobs), or "" when it is empty."""
    found = []
    blobs_root = Path(settings.data_dir) / "blobs"
    if blobs_root.is_dir() and any(p.is_file() for p in blobs_root.rglob("*")):
        found.append(f"blobs in {blobs_root}")
    if settings.is_sqlite and not _sqlite_path(settings).is_file():
        return ", ".join(found)
    engine = make_engine(settings)
    try:
        tables = set(inspect(engine).get_table_names())
        with engine.connect() as connection:
            for model, what in ((Shape, "shapes"), (ApiKey, "API keys")):
                if model.__tablename__ in tables:
                    count = connection.execute(select(func.count()).select_from(model)).scalar() or 0
                    if count:
                        found.append(f"{count} {what}")
    finally:
        engine.dispose()
    return ", ".join(found)


# ---- blobs ----------------------------------------------------------------------------------------------


def _copy_blobs(source: Path, target: Path) -> tuple[int, int]:
    """Copy every blob file (not ``.tmp-*`` leftovers of interrupted writes) that ``target`` lacks; returns the
    number and bytes of blobs in ``source``. Existing files are kept: a blob's name is its content's hash."""
    count = size = 0
    if not source.is_dir():
        return 0, 0
    for path in sorted(source.rglob("*")):
        if not path.is_file() or path.name.startswith(".tmp-"):
            continue
        destination = target / path.relative_to(source)
        count += 1
        size += path.stat().st_size
        if destination.exists():
            continue
        destination.parent.mkdir(parents=True, exist_ok=True)
        partial = destination.with_name(f".tmp-restore-{destination.name}")
        shutil.copyfile(path, partial)
        os.replace(partial, destination)
    return count, size
