"""Ctrl-C in a terminal: SIGINT reaches the whole foreground process group of ``sparseshape serve`` (the API,
its query children and the workers) at once. Everything stops, and nothing prints a traceback."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from tests.api.test_serve_cli import _newcomer_env, _processes_using
from tests.conftest import ROOT, free_port, mesh_bytes


def test_sigint_to_the_process_group_stops_serve_without_a_traceback(tmp_path):
    data_dir = tmp_path / "data"
    env = _newcomer_env(data_dir, SPARSESHAPE_KSVD_MAX_ITER="50", SPARSESHAPE_LOG_LEVEL="WARNING")
    port = free_port()
    script = Path(sys.executable).parent / "sparseshape"
    serve = subprocess.Popen(
        [str(script), "serve", "--port", str(port), "--workers", "1"],
        env=env,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, as a shell gives a foreground job
    )
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120) as client:
            deadline = time.monotonic() + 60
            while True:
                try:
                    if client.get("/readyz").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                assert serve.poll() is None and time.monotonic() < deadline, "serve did not become ready"
                time.sleep(0.2)
            # an upload is parsed in a query child: the child is up and idle, waiting for its next call; once the
            # worker has described it, the worker is past its start-up imports too (a running server, as a user
            # interrupts it)
            response = client.post("/v1/shapes", files={"file": ("s.off", mesh_bytes("sphere", 0))})
            assert response.status_code == 202, response.text
            shape_url = f"/v1/shapes/{response.json()['id']}"
            deadline = time.monotonic() + 120
            while client.get(shape_url).json()["status"] != "ready":
                assert time.monotonic() < deadline, client.get(shape_url).json()
                time.sleep(0.2)
        os.killpg(serve.pid, signal.SIGINT)
        out, err = serve.communicate(timeout=30)
    finally:
        if serve.poll() is None:
            os.killpg(serve.pid, signal.SIGKILL)
            serve.wait()
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert serve.returncode == 0, (serve.returncode, out, err)
    time.sleep(0.5)
    assert _processes_using(data_dir) == []  # no query child or worker left behind
