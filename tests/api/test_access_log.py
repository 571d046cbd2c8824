"""Each request is logged once, by the service's own access line (request id, status, duration), however the API
is started: `sparseshape serve` (uvicorn without its logging config) or `uvicorn --factory` (with it)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.conftest import ROOT, free_port, settings_env

pytestmark = pytest.mark.slow


def _access_lines(command: list[str], env: dict[str, str], port: int, log: Path) -> list[dict]:
    with open(log, "wb") as stderr:
        server = subprocess.Popen(command, env=env, cwd=ROOT, stderr=stderr, stdout=subprocess.DEVNULL)
        try:
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as client:
                deadline = time.monotonic() + 60
                while True:
                    assert server.poll() is None, log.read_text()
                    try:
                        if client.get("/readyz").status_code == 200:
                            break
                    except httpx.TransportError:
                        pass
                    assert time.monotonic() < deadline, "the API did not become ready"
                    time.sleep(0.2)
                assert client.get("/v1/shapes", headers={"X-Request-ID": "probe-1"}).status_code == 200
        finally:
            server.send_signal(signal.SIGINT)
            try:
                server.wait(timeout=30)
            finally:
                if server.poll() is None:
                    server.kill()
    entries = [json.loads(line) for line in log.read_text().splitlines() if line.startswith("{")]
    return [e for e in entries if e.get("request_id") == "probe-1" and e["logger"].endswith("access")]


def test_serve_logs_each_request_once(tmp_path: Path):
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPARSESHAPE_")} | {
        "SPARSESHAPE_DATA_DIR": str(tmp_path / "data"),
        "SPARSESHAPE_LOG_LEVEL": "INFO",
    }
    command = [str(Path(sys.executable).parent / "sparseshape"), "serve", "--port", str(port), "--workers", "0"]
    lines = _access_lines(command, env, port, tmp_path / "serve.log")
    assert [e["logger"] for e in lines] == ["sparseshape.access"], lines
    assert lines[0]["status"] == 200 and "duration_ms" in lines[0]


def test_uvicorn_factory_logs_each_request_once(make_settings, tmp_path: Path):
    port = free_port()
    settings = make_settings("sqlite", log_level="INFO")
    command = [sys.executable, "-m", "uvicorn", "--factory", "app.main:create_app", "--port", str(port)]
    lines = _access_lines(command, settings_env(settings), port, tmp_path / "uvicorn.log")
    assert [e["logger"] for e in lines] == ["sparseshape.access"], lines
