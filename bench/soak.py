"""Soak/load run: concurrent clients uploading and searching against the API + workers, on localhost only.

``python -m bench.soak`` starts its own API (uvicorn) and 2 worker processes on a fresh PostgreSQL database
(127.0.0.1:5432; SQLite with ``--sqlite``), runs 8 clients for 60 s, and prints a table: requests and errors
by kind, latency percentiles, ``/healthz`` p50/p99 sampled every 50 ms throughout, and uploaded vs stored
shape counts (then how long the workers took to drain the queue). ``--api URL`` runs against a service that
is already up. ``run_load`` is the loop itself; ``tests/reliability/test_load.py`` runs it bounded.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parent.parent


def soak_mesh(client: int, index: int) -> bytes:
    """A small distinct mesh per (client, index): an icosphere or torus with seeded bumps, as OFF."""
    rng = np.random.default_rng(1_000_003 * client + index)
    if index % 2:
        base = trimesh.creation.torus(1.0, 0.3 + 0.05 * rng.random(), major_sections=32, minor_sections=12)
    else:
        base = trimesh.creation.icosphere(subdivisions=2)
    vertices = base.vertices * (1 + 0.05 * rng.standard_normal((len(base.vertices), 1)))
    exported = trimesh.Trimesh(vertices, base.faces, process=False).export(file_type="off")
    return exported.encode() if isinstance(exported, str) else exported


@dataclass
class LoadResult:
    duration_s: float
    clients: int
    requests: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    errors: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    # 429s: the client's rate limit (`SPARSESHAPE_CLIENT_RATE_PER_S`) doing its job; the client waits Retry-After
    throttled: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    error_samples: list[str] = field(default_factory=list)
    latencies: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    health_ms: list[float] = field(default_factory=list)
    health_errors: int = 0
    uploaded_ids: set[int] = field(default_factory=set)

    @property
    def total_errors(self) -> int:
        return sum(self.errors.values()) + self.health_errors

    def percentile(self, values: list[float], q: float) -> float:
        return float(np.percentile(values, q)) if values else float("nan")


def run_load(
    base_url: str, *, clients: int = 8, duration_s: float = 60.0, api_key: str | None = None, seed: int = 0
) -> LoadResult:
    """``clients`` threads alternating upload / search / get for ``duration_s``; a prober times /healthz."""
    result = LoadResult(duration_s, clients)
    lock = threading.Lock()
    deadline = time.monotonic() + duration_s
    headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
    query = soak_mesh(10_000 + seed, 0)

    def record(kind: str, started: float, response: httpx.Response | None, error: str | None) -> None:
        with lock:
            result.requests[kind] += 1
            result.latencies[kind].append(time.perf_counter() - started)
            if error is not None:
                result.errors[kind] += 1
                if len(result.error_samples) < 20:
                    result.error_samples.append(f"{kind}: {error}")

    def client_loop(number: int) -> None:
        with httpx.Client(base_url=base_url, timeout=300, headers=headers) as client:
            index = 0
            while time.monotonic() < deadline:
                kind = ("upload", "search", "get")[index % 3]
                started = time.perf_counter()
                try:
                    if kind == "upload":
                        data = soak_mesh(seed * 1000 + number, index)
                        response = client.post("/v1/shapes", files={"file": (f"c{number}-{index}.off", data)})
                        if response.status_code in (200, 202):
                            with lock:
                                result.uploaded_ids.add(response.json()["id"])
                    elif kind == "search":
                        response = client.post("/v1/search", files={"file": ("q.off", query)}, data={"top_k": "5"})
                    else:
                        response = client.get("/v1/shapes", params={"limit": 20})
                    if response.status_code == 429:  # not an error: wait as told, then go on
                        with lock:
                            result.throttled[kind] += 1
                        time.sleep(_retry_after_s(response))
                        index += 1
                        continue
                    ok = response.status_code < 400
                    record(kind, started, response, None if ok else f"{response.status_code} {response.text[:200]}")
                except httpx.HTTPError as exc:
                    record(kind, started, None, f"{type(exc).__name__}: {exc}")
                index += 1

    def prober() -> None:
        with httpx.Client(base_url=base_url, timeout=10) as client:
            while time.monotonic() < deadline:
                started = time.perf_counter()
                try:
                    ok = client.get("/healthz").status_code == 200
                except httpx.HTTPError:
                    ok = False
                elapsed = (time.perf_counter() - started) * 1000
                with lock:
                    result.health_ms.append(elapsed)
                    result.health_errors += 0 if ok else 1
                time.sleep(0.05)

    threads = [threading.Thread(target=client_loop, args=(n,)) for n in range(clients)]
    threads.append(threading.Thread(target=prober))
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return result


def _retry_after_s(response: httpx.Response) -> float:
    """The wait a 429 asks for (its ``Retry-After``), at least 50 ms and at most 5 s."""
    try:
        wait = float(response.headers.get("Retry-After", "1"))
    except ValueError:
        wait = 1.0
    return min(max(wait, 0.05), 5.0)


def stored_count(base_url: str, api_key: str | None = None) -> tuple[int, dict[str, int]]:
    """Shapes the service lists, and their statuses (paged through GET /v1/shapes)."""
    statuses: dict[str, int] = defaultdict(int)
    cursor = None
    with httpx.Client(base_url=base_url, timeout=60) as client:
        while True:
            params = {"limit": 500, **({"cursor": cursor} if cursor else {})}
            page = client.get("/v1/shapes", params=params).json()
            for item in page["items"]:
                statuses[item["status"]] += 1
            cursor = page["next_cursor"]
            if not cursor:
                break
    return sum(statuses.values()), dict(statuses)


def wait_drained(base_url: str, timeout_s: float) -> float | None:
    """Seconds until no shape is queued or processing, or None past ``timeout_s``."""
    started = time.monotonic()
    while time.monotonic() - started < timeout_s:
        _, statuses = stored_count(base_url)
        if not statuses.get("queued") and not statuses.get("processing"):
            return time.monotonic() - started
        time.sleep(1.0)
    return None


def report(result: LoadResult, stored: int, statuses: dict[str, int], drained_s: float | None = -1.0) -> str:
    lines = [
        f"{result.clients} clients x {result.duration_s:.0f} s",
        f"{'kind':<8} {'requests':>9} {'errors':>7} {'429s':>6} {'p50 ms':>9} {'p99 ms':>9}",
    ]
    for kind in ("upload", "search", "get"):
        values = [v * 1000 for v in result.latencies.get(kind, [])]
        lines.append(
            f"{kind:<8} {result.requests.get(kind, 0):>9} {result.errors.get(kind, 0):>7} "
            f"{result.throttled.get(kind, 0):>6} {result.percentile(values, 50):>9.1f} "
            f"{result.percentile(values, 99):>9.1f}"
        )
    lines.append(
        f"{'healthz':<8} {len(result.health_ms):>9} {result.health_errors:>7} {'':>6} "
        f"{result.percentile(result.health_ms, 50):>9.1f} {result.percentile(result.health_ms, 99):>9.1f}"
    )
    lines.append(f"uploads accepted: {len(result.uploaded_ids)}; shapes stored: {stored} {statuses}")
    if drained_s is None or drained_s >= 0:
        lines.append(f"queue drained {drained_s:.1f} s after the load" if drained_s is not None else "not drained")
    lines.extend(f"error: {sample}" for sample in result.error_samples)
    return "\n".join(lines)


# ---- a self-contained service for `python -m bench.soak` ---------------------------------------------------


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _database(sqlite: bool, data_dir: Path) -> tuple[str, str | None]:
    if sqlite:
        return f"sqlite:///{data_dir / 'soak.db'}", None
    import sqlalchemy as sa

    admin = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
    name = f"sparseshape_soak_{uuid.uuid4().hex[:12]}"
    engine = sa.create_engine(admin, isolation_level="AUTOCOMMIT")
    with engine.connect() as connection:
        connection.execute(sa.text(f'CREATE DATABASE "{name}"'))
    engine.dispose()
    return f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}", name


def _drop(name: str) -> None:
    import sqlalchemy as sa

    engine = sa.create_engine("postgresql+psycopg://postgres@127.0.0.1:5432/postgres", isolation_level="AUTOCOMMIT")
    with engine.connect() as connection:
        connection.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    engine.dispose()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.soak", description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--api", help="an already running service (skips starting one)")
    parser.add_argument("--api-key", default=os.environ.get("SPARSESHAPE_API_KEY"))
    parser.add_argument("--sqlite", action="store_true", help="SQLite instead of PostgreSQL")
    parser.add_argument("--drain-timeout", type=float, default=600.0)
    args = parser.parse_args(argv)
    if args.api:
        result = run_load(args.api, clients=args.clients, duration_s=args.duration, api_key=args.api_key)
        stored, statuses = stored_count(args.api)
        print(report(result, stored, statuses, wait_drained(args.api, args.drain_timeout)))
        return 1 if result.total_errors else 0

    data_dir = Path(tempfile.mkdtemp(prefix="soak-"))
    url, dropped = _database(args.sqlite, data_dir)
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPARSESHAPE_")}
    env.update(
        SPARSESHAPE_DATABASE_URL=url,
        SPARSESHAPE_DATA_DIR=str(data_dir),
        SPARSESHAPE_LOG_LEVEL="WARNING",
        OMP_NUM_THREADS="1",
        NUMBA_NUM_THREADS="1",
        OPENBLAS_NUM_THREADS="1",
    )
    from app.settings import Settings
    from app.store.migrate import upgrade

    upgrade(Settings(database_url=url, data_dir=data_dir))
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    api = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "uvicorn",
            "--factory",
            "app.main:create_app",
            "--port",
            str(port),
            "--log-level",
            "warning",
        ],
        env=env,
        cwd=ROOT,
    )
    workers = subprocess.Popen([sys.executable, "-m", "workers", "--concurrency", str(args.workers)], env=env, cwd=ROOT)
    try:
        for _ in range(600):
            try:
                if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        result = run_load(base, clients=args.clients, duration_s=args.duration)
        accepted = len(result.uploaded_ids)
        stored, statuses = stored_count(base)
        print(report(result, stored, statuses), flush=True)
        drained = wait_drained(base, args.drain_timeout)
        _, final = stored_count(base)
        print(
            f"queue drained {drained:.1f} s after the load: {final}" if drained is not None else f"not drained: {final}"
        )
        return 1 if result.total_errors or accepted != stored else 0
    finally:
        for process in (workers, api):
            process.send_signal(signal.SIGTERM)
        for process in (workers, api):
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
        if dropped:
            _drop(dropped)


if __name__ == "__main__":
    raise SystemExit(main())
