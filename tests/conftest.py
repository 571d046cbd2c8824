"""Shared fixtures: databases (SQLite file, fresh PostgreSQL database), settings, a live service, mesh bytes.

Reuse guide (each fixture's docstring has the details):

- ``backend``: parametrises a test over ``"sqlite"`` and ``"postgres"`` (the latter marked ``postgres`` and
  skipped with a reason when no server answers on 127.0.0.1:5432).
- ``make_database(backend) -> url``: a fresh, uniquely named database (``sparseshape_test_<hex>`` on
  PostgreSQL, a new file on SQLite), dropped at the end of the session. Nothing is migrated yet.
- ``make_settings(backend, **overrides) -> Settings``: settings on a fresh database and data directory,
  migrated to head, with fast test defaults (K-SVD ``max_iter=50``, short lease and poll, one query process).
- ``live_service(settings, workers=N) -> LiveService``: ``uvicorn`` in a subprocess on a free port plus N
  ``python -m workers`` subprocesses, stopped at teardown. ``LiveService`` has an ``httpx.Client``
  (``.client``), ``upload()``, ``wait_status()``, ``start_worker()``, ``kill_worker()``.
- ``worker_command(runner=None)``: the command line of one worker process; with ``runner``
  (``"module:function"``) the worker runs that stub for describe jobs (``tests/workers/run_worker.py``).
- ``mesh_bytes(kind, variant=0, fmt="off") -> bytes`` and ``SHAPE_CLASSES``: small procedural meshes
  (sphere / torus / capsule) whose top-1 retrieval separates by class with the real describe.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import trimesh

from app.settings import Settings

ROOT = Path(__file__).resolve().parent.parent
SUMNER_DIR = ROOT.parent / "shared" / "data" / "sumner_poses"
PG_HOST_URL = os.environ.get("SPARSESHAPE_TEST_PG", "postgresql+psycopg://{user}@127.0.0.1:5432/{db}")

# ---- procedural meshes ---------------------------------------------------------------------------

SHAPE_CLASSES = ("sphere", "torus", "capsule")


def procedural_mesh(kind: str, variant: int = 0) -> trimesh.Trimesh:
    """A small closed mesh of class ``kind``; variants differ in resolution, proportions and seeded noise.

    variant 0 and 1 are database-like; variant >= 2 are noisy queries. All under ~650 vertices.
    """
    rng = np.random.default_rng(1000 * SHAPE_CLASSES.index(kind) + variant)
    if kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=3 if variant == 1 else 2)
    elif kind == "torus":
        minor = 0.3 + 0.05 * (variant % 2)
        mesh = trimesh.creation.torus(
            1.0, minor, major_sections=32 + 4 * variant, minor_sections=12 + 2 * (variant % 2)
        )
    elif kind == "capsule":
        count = 16 + 2 * variant
        mesh = trimesh.creation.capsule(height=2.0 + 0.1 * variant, radius=0.5, count=[count, count])
    else:
        raise ValueError(f"unknown procedural kind {kind!r}; known: {SHAPE_CLASSES}")
    noise = 0.0 if variant == 0 else 0.005
    if noise:
        mesh = mesh.copy()
        mesh.vertices = mesh.vertices + rng.normal(0.0, noise, mesh.vertices.shape)
    return mesh


def mesh_bytes(kind: str, variant: int = 0, fmt: str = "off") -> bytes:
    """``procedural_mesh(kind, variant)`` exported as ``fmt`` (off, obj, ply, stl)."""
    exported = procedural_mesh(kind, variant).export(file_type=fmt)
    return exported if isinstance(exported, bytes) else exported.encode()


# ---- databases -----------------------------------------------------------------------------------


def _pg_admin_url() -> str | None:
    import sqlalchemy as sa

    for user in ("postgres", "root"):
        url = PG_HOST_URL.format(user=user, db="postgres")
        try:
            engine = sa.create_engine(url, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 3})
            with engine.connect() as connection:
                connection.execute(sa.text("SELECT 1"))
            engine.dispose()
            return url
        except Exception:
            continue
    return None


@pytest.fixture(scope="session")
def pg_admin_url() -> str:
    """The maintenance-database URL (user ``postgres`` or ``root``); skips when PostgreSQL is not there."""
    url = _pg_admin_url()
    if url is None:
        pytest.skip("PostgreSQL is not reachable on 127.0.0.1:5432 (trust auth, user postgres or root)")
    return url


@pytest.fixture(scope="session")
def make_database(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Callable]:
    """Factory: ``make_database(backend) -> url``, a fresh empty database (PostgreSQL: dropped at the end)."""
    import sqlalchemy as sa

    created: list[tuple[str, str]] = []

    def make(backend: str) -> str:
        if backend == "sqlite":
            return f"sqlite:///{tmp_path_factory.mktemp('sqlite') / 'sparseshape.db'}"
        admin = request.getfixturevalue("pg_admin_url")
        name = f"sparseshape_test_{uuid.uuid4().hex[:12]}"
        engine = sa.create_engine(admin, isolation_level="AUTOCOMMIT")
        with engine.connect() as connection:
            connection.execute(sa.text(f'CREATE DATABASE "{name}"'))
        engine.dispose()
        created.append((admin, name))
        return admin.rsplit("/", 1)[0] + f"/{name}"

    yield make
    for admin, name in created:
        engine = sa.create_engine(admin, isolation_level="AUTOCOMMIT")
        with engine.connect() as connection:
            connection.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        engine.dispose()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def backend(request: pytest.FixtureRequest) -> str:
    """``"sqlite"`` or ``"postgres"``: a test using this runs once on each."""
    return request.param


TEST_DEFAULTS: dict[str, Any] = {
    "ksvd_max_iter": 50,
    "job_lease_s": 10.0,
    "job_poll_s": 0.1,
    "job_backoff_s": 0.2,
    "index_refresh_s": 0.2,
    # the API's linker off: a test sees the fused ranking until it relinks (tests/api/test_diffused_search.py)
    "relink_interval_s": 0.0,
    "query_pool_size": 1,
    "log_level": "WARNING",
}


@pytest.fixture(scope="session")
def make_settings(
    make_database: Callable, tmp_path_factory: pytest.TempPathFactory
) -> Callable[..., Settings]:
    """Factory: ``make_settings(backend, migrate=True, **overrides)``: Settings, fresh database + data."""

    def make(backend: str, migrate: bool = True, **overrides: Any) -> Settings:
        from app.store.migrate import upgrade

        values = {**TEST_DEFAULTS, **overrides}
        settings = Settings(
            database_url=make_database(backend), data_dir=tmp_path_factory.mktemp("data"), **values
        )
        if migrate:
            upgrade(settings)
        return settings

    return make


@pytest.fixture
def settings(backend: str, make_settings: Callable[..., Settings]) -> Settings:
    """Migrated settings on a fresh database of ``backend``."""
    return make_settings(backend)


def settings_env(settings: Settings) -> dict[str, str]:
    """The environment that makes a subprocess read exactly ``settings`` (plus one BLAS thread)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPARSESHAPE_")} | settings.environment()
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        env[name] = "1"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def worker_command(runner: str | None = None) -> list[str]:
    """One worker process: ``python -m workers``, or with ``runner`` (``"module:function"``) the same worker
    running that function for describe jobs (``python -m tests.workers.run_worker``)."""
    if runner is None:
        return [sys.executable, "-m", "workers", "--concurrency", "1"]
    return [sys.executable, "-m", "tests.workers.run_worker", "--runner", runner]


# ---- live service --------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@dataclass
class LiveService:
    """A running API (uvicorn subprocess) and its worker subprocesses, sharing ``settings``."""

    settings: Settings
    base_url: str
    api: subprocess.Popen[bytes]
    workers: list[subprocess.Popen[bytes]] = field(default_factory=list)
    client: httpx.Client = field(init=False)

    def __post_init__(self) -> None:
        self.client = httpx.Client(base_url=self.base_url, timeout=120)

    def start_worker(
        self, runner: str | None = None, env: dict[str, str] | None = None, **overrides: Any
    ) -> subprocess.Popen[bytes]:
        """Start one worker process (``worker_command(runner)``); ``env`` is added to its environment and
        ``overrides`` replace settings fields for it only."""
        settings = self.settings.model_copy(update=overrides) if overrides else self.settings
        process = subprocess.Popen(
            worker_command(runner), env={**settings_env(settings), **(env or {})}, cwd=ROOT
        )
        self.workers.append(process)
        return process

    def kill_worker(self, process: subprocess.Popen[bytes]) -> None:
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=10)

    def upload(self, data: bytes, filename: str = "mesh.off", **form: str) -> httpx.Response:
        return self.client.post("/v1/shapes", files={"file": (filename, data)}, data=form)

    def upload_classes(self, variants: tuple[int, ...], timeout: float = 240.0) -> list[int]:
        """Each of SHAPE_CLASSES in each of ``variants``, labelled by class; waits until all are ready."""
        ids = []
        for kind in SHAPE_CLASSES:
            for variant in variants:
                response = self.upload(mesh_bytes(kind, variant), f"{kind}{variant}.off", label=kind)
                assert response.status_code == 202, response.text
                ids.append(response.json()["id"])
        self.wait_status(ids, "ready", timeout=timeout)
        return ids

    def search(
        self, data: bytes, filename: str = "query.off", params: dict | None = None, **form: Any
    ) -> httpx.Response:
        return self.client.post("/v1/search", files={"file": (filename, data)}, data=form, params=params)

    def wait_status(self, shape_ids: list[int], status: str = "ready", timeout: float = 60.0) -> list[dict]:
        """Poll until every shape has ``status`` (fails fast if one ends ``failed`` unexpectedly)."""
        deadline = time.monotonic() + timeout
        while True:
            records = [self.client.get(f"/v1/shapes/{i}").json() for i in shape_ids]
            if all(r["status"] == status for r in records):
                return records
            failed = [r for r in records if r["status"] == "failed" and status != "failed"]
            assert not failed, f"shapes failed: {[(r['id'], r['error']) for r in failed]}"
            if time.monotonic() > deadline:
                raise AssertionError(
                    f"timed out waiting for {status}: {[(r['id'], r['status']) for r in records]}"
                )
            time.sleep(0.1)

    def stop(self) -> None:
        self.client.close()
        for process in [*self.workers, self.api]:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        for process in [*self.workers, self.api]:
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def start_api(settings: Settings, port: int) -> subprocess.Popen:
    """The API alone: uvicorn on ``port`` in a subprocess reading exactly ``settings``."""
    command = [sys.executable, "-m", "uvicorn", "--factory", "app.main:create_app",
               "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"]
    return subprocess.Popen(command, env=settings_env(settings), cwd=ROOT)


def start_service(settings: Settings, workers: int = 1, ready_timeout: float = 60.0) -> LiveService:
    """Start uvicorn on a free port and ``workers`` worker processes; returns once ``/readyz`` answers 200."""
    port = free_port()
    api = start_api(settings, port)
    service = LiveService(settings, f"http://127.0.0.1:{port}", api)
    for _ in range(workers):
        service.start_worker()
    deadline = time.monotonic() + ready_timeout
    while True:
        if api.poll() is not None:
            service.stop()
            raise RuntimeError(f"uvicorn exited with {api.returncode}")
        try:
            if service.client.get("/readyz", timeout=2).status_code == 200:
                return service
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            service.stop()
            raise RuntimeError("the API did not become ready")
        time.sleep(0.1)


@pytest.fixture
def live_service() -> Iterator[Callable[..., LiveService]]:
    """Factory: ``live_service(settings, workers=1) -> LiveService``; all of it is stopped at teardown."""
    started: list[LiveService] = []

    def start(settings: Settings, workers: int = 1) -> LiveService:
        service = start_service(settings, workers)
        started.append(service)
        return service

    yield start
    for service in started:
        service.stop()


@pytest.fixture(scope="session")
def _migrated_engines() -> Iterator[dict[str, Any]]:

    engines: dict[str, Any] = {}
    yield engines
    for engine in engines.values():
        engine.dispose()


@pytest.fixture
def db_session(backend: str, make_settings: Callable[..., Settings], _migrated_engines: dict[str, Any]):
    """A Session on a migrated database of ``backend`` (one per session), rolled back after the test.

    The test may commit: commits become SAVEPOINT releases inside an outer transaction that is rolled back
    (SQLAlchemy's "join into an external transaction" recipe; on SQLite it relies on the explicit-BEGIN
    recipe in ``app.store.db``). For repository tests; tests needing several connections use ``settings``.
    """
    from sqlalchemy.orm import Session

    from app.store.db import make_engine

    if backend not in _migrated_engines:
        _migrated_engines[backend] = make_engine(make_settings(backend))
    connection = _migrated_engines[backend].connect()
    outer = connection.begin()
    session = Session(bind=connection, join_transaction_mode="create_savepoint", expire_on_commit=False)
    try:
        yield session
    finally:
        session.close()
        outer.rollback()
        connection.close()
