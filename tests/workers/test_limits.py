"""A worker's memory ceiling and time budget fail that job with the reason; the worker goes on (issue 16)."""

from __future__ import annotations

import time

import pytest

from tests.conftest import mesh_bytes


@pytest.mark.parametrize("backend", ["sqlite"])
def test_a_job_over_the_ceiling_or_the_budget_fails_and_the_worker_goes_on(make_settings, live_service, backend):
    settings = make_settings(backend, job_memory_mb=3000, job_timeout_s=4.0, job_max_attempts=3)
    service = live_service(settings, workers=0)
    worker = service.start_worker("tests.workers.limit_runner:by_name", env={"SPARSESHAPE_TEST_ALLOCATE_MB": "6000"})
    ids = {}
    for name, kind in (("allocate", "sphere"), ("sleep", "torus"), ("normal", "capsule")):
        response = service.upload(mesh_bytes(kind), filename=f"{name}.off", name=name)
        assert response.status_code == 202, response.text
        ids[name] = response.json()["id"]
    started = time.monotonic()
    failed = service.wait_status([ids["allocate"], ids["sleep"]], status="failed", timeout=60)
    assert "needs more than 3000 MB (SPARSESHAPE_JOB_MEMORY_MB)" in failed[0]["error"]
    assert "longer than 4 s (SPARSESHAPE_JOB_TIMEOUT_S)" in failed[1]["error"]
    service.wait_status([ids["normal"]], timeout=90)
    assert time.monotonic() - started < 90
    assert worker.poll() is None  # the same worker process did all three
    jobs = [service.client.get(f"/v1/shapes/{i}").json() for i in ids.values()]
    assert [j["status"] for j in jobs] == ["failed", "failed", "ready"]
