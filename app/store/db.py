"""Engine and session construction: SQLite (WAL, busy timeout, explicit BEGIN) or PostgreSQL."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker

from app.settings import Settings


def make_engine(settings: Settings, *, pool_size: int | None = None) -> Engine:
    """The engine for ``settings``; SQLite gets WAL, a busy timeout and the pysqlite ``BEGIN`` recipe."""
    url = settings.resolved_database_url
    if url.startswith("sqlite"):
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})
        _configure_sqlite(engine, settings.sqlite_busy_timeout_ms)
        return engine
    kwargs = {} if pool_size is None else {"pool_size": pool_size}
    return create_engine(url, pool_pre_ping=True, **kwargs)


def _configure_sqlite(engine: Engine, busy_timeout_ms: int) -> None:
    # pysqlite's own transaction handling defers BEGIN until a DML statement and never emits it for SELECT,
    # which breaks SAVEPOINT/rollback isolation. SQLAlchemy's documented recipe: disable it and emit BEGIN
    # ourselves. Writers ask for BEGIN IMMEDIATE (execution option ``sqlite_begin``) so a transaction that
    # reads before it writes waits on busy_timeout instead of failing with SQLITE_BUSY on lock upgrade.
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection, _record):  # type: ignore[no-untyped-def]
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
        cursor.execute("PRAGMA foreign_keys=ON")
        # FULL: in WAL mode NORMAL may lose the last commits on power loss, and a 202 promises the upload's row
        # is durable; commits here are few (uploads, job transitions), so the extra fsync is cheap
        cursor.execute("PRAGMA synchronous=FULL")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn):  # type: ignore[no-untyped-def]
        mode = conn.get_execution_options().get("sqlite_begin", "")
        conn.exec_driver_sql(f"BEGIN {mode}".strip())


def session_factory(engine: Engine, *, write: bool = False) -> sessionmaker[Session]:
    """A session factory; ``write=True`` takes the SQLite write lock at BEGIN (no effect on PostgreSQL)."""
    bind = engine.execution_options(sqlite_begin="IMMEDIATE") if write else engine
    return sessionmaker(bind=bind, expire_on_commit=False)


@contextmanager
def transaction(factory: sessionmaker[Session]) -> Iterator[Session]:
    """One unit of work outside a request: commit on success, roll back on any exception."""
    session = factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()
