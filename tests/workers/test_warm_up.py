"""A worker warms the describe kernels before its first job, so the first shapes' stored timings are their own."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap

import pytest

from tests.conftest import ROOT, mesh_bytes, settings_env, worker_command

pytestmark = pytest.mark.slow

# In a fresh interpreter (this one may have compiled everything already): the numba dispatchers' compiled
# signatures after the warm-up, and whether describing the procedural meshes added any.
NOTHING_LEFT_TO_COMPILE = textwrap.dedent(
    """
    from app.runtime import prepare_compute_process
    prepare_compute_process()
    import json
    import numpy as np
    import sparseshape._kernels as kernels
    from app.settings import Settings
    from sparseshape import describe
    from sparseshape.mesh import clean_mesh
    from tests.conftest import SHAPE_CLASSES, procedural_mesh
    from workers.describe import warm_up

    def compiled():
        return {name: len(getattr(kernels, name).signatures) for name in dir(kernels)
                if hasattr(getattr(kernels, name), "signatures")}

    params = Settings(preset=PRESET, ksvd_max_iter=50).params()
    seconds = warm_up(params)
    after_warm_up = compiled()
    for kind in SHAPE_CLASSES:
        for variant in (0, 2):
            mesh = procedural_mesh(kind, variant)
            describe(clean_mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)), params)
    print(json.dumps({"seconds": seconds, "after_warm_up": after_warm_up, "after_jobs": compiled()}))
    """
)


@pytest.mark.parametrize("preset", ["paper", "robust"])
def test_after_the_warm_up_describing_compiles_no_kernel(preset: str):
    done = subprocess.run(
        [sys.executable, "-c", f"PRESET = {preset!r}\n" + NOTHING_LEFT_TO_COMPILE],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["seconds"] is not None
    assert sum(result["after_warm_up"].values()) > 0  # the K-SVD kernels were compiled (or loaded) by it
    assert result["after_jobs"] == result["after_warm_up"]


def test_the_worker_warms_up_before_it_claims_the_first_job(live_service, make_settings, tmp_path):
    settings = make_settings("sqlite")
    service = live_service(settings, workers=0)
    response = service.upload(mesh_bytes("torus", 0), filename="torus.off")
    assert response.status_code == 202, response.text
    shape_id = response.json()["id"]

    log = tmp_path / "worker.log"
    with open(log, "wb") as stderr:
        worker = subprocess.Popen(
            worker_command(), env=settings_env(settings.model_copy(update={"log_level": "INFO"})), cwd=ROOT,
            stderr=stderr,
        )
        try:
            (record,) = service.wait_status([shape_id], "ready", timeout=120)
        finally:
            worker.send_signal(signal.SIGTERM)
            worker.wait(timeout=30)
    messages = [json.loads(line)["message"] for line in log.read_text().splitlines() if line.startswith("{")]
    assert "kernels ready" in messages and "job claimed" in messages, messages
    assert messages.index("kernels ready") < messages.index("job claimed"), messages
    assert "ksvd" in record["timings"], record
