"""Issue 16's scenario at CI size: one client keeps posting the largest allowed query while another posts small
ones, and a worker is given a mesh at the vertex limit.

The small client's searches must all be answered (no 5xx), and the service's memory stay under a ceiling; the
latencies are printed (``-s``), never asserted (docs/reliability.md has the measured figures and the bench).

The query pool and the per-client rules are the defaults (SPARSESHAPE_QUERY_POOL_SIZE, _CLIENT_MAX_INFLIGHT), so
that defaults under which one client can hold every query process fail here: the small client would then wait
behind a big describe for each of its searches and get a handful answered in the run, not one every half second.
The big query is over the compute budget (SPARSESHAPE_VERTEX_BUDGET, set below the vertex limit to keep the test
short), and its search must say it was simplified.
"""

from __future__ import annotations

import time

import pytest

from app.settings import Settings
from tests.conftest import SHAPE_CLASSES, mesh_bytes
from tests.reliability.scenario import run_scenario, torus_bytes

BIG_KEY, SMALL_KEY = "ssk_bigclient_0123456789abcdef", "ssk_smallclient_0123456789abcdef"
MAX_VERTICES = 20_000
VERTEX_BUDGET = 10_000  # the big query and the big shape are described simplified, at half their size
MEMORY_CEILING_MB = 4_000  # API + 2 query children + 1 worker; measured peak in docs/reliability.md
JOB_TIMEOUT_S = 120.0


@pytest.mark.slow  # about 65 s: 25 s of load, then the shape at the vertex limit
def test_small_queries_keep_answering_while_a_client_posts_the_largest_ones(make_settings, live_service):
    defaults = Settings()
    settings = make_settings(
        "sqlite",
        max_vertices=MAX_VERTICES,
        max_faces=2 * MAX_VERTICES,
        vertex_budget=VERTEX_BUDGET,
        query_pool_size=defaults.query_pool_size,  # make_settings' own default is one process
        client_max_inflight=defaults.client_max_inflight,
        client_max_queued=4,
        api_keys=[BIG_KEY, SMALL_KEY],
        job_timeout_s=JOB_TIMEOUT_S,
        query_timeout_s=120.0,
    )
    assert settings.client_max_inflight < settings.query_pool_size  # one client never holds every process
    service = live_service(settings, workers=1)
    big = torus_bytes(MAX_VERTICES)
    auth = {"Authorization": f"Bearer {BIG_KEY}"}
    over = service.client.post("/v1/search", files={"file": ("q.off", torus_bytes(MAX_VERTICES + 200))}, headers=auth)
    assert over.status_code == 413  # one past the limit is refused before parsing

    # the worker gets a mesh at the vertex limit first, then small shapes: they must keep flowing
    uploads = [service.client.post("/v1/shapes", files={"file": ("big.off", big)}, headers=auth)]
    uploads += [
        service.client.post("/v1/shapes", files={"file": (f"{k}.off", mesh_bytes(k, 0))}, headers=auth)
        for k in SHAPE_CLASSES
    ]
    assert [u.status_code for u in uploads] == [202] * 4, [u.text for u in uploads]
    big_id, *small_ids = [u.json()["id"] for u in uploads]
    queued_at = time.monotonic()

    result = run_scenario(
        service.base_url,
        big=big,
        small=mesh_bytes("sphere", 2),
        seconds=25.0,
        service_pids=[service.api.pid, *[w.pid for w in service.workers]],
        big_headers={"Authorization": f"Bearer {BIG_KEY}"},
        small_headers={"Authorization": f"Bearer {SMALL_KEY}"},
    )
    print(
        f"\nfairness scenario (pool {settings.query_pool_size}, {settings.client_max_inflight} in flight per client, "
        f"budget {VERTEX_BUDGET}): {result.summary()}"
    )
    assert all(status < 500 for status in [*result.small_statuses, *result.big_statuses])
    assert set(result.small_statuses) == {200} and len(result.small_latencies_s) >= 10
    assert result.big_statuses[200] >= 1
    assert result.big_queries and all(q.get("simplified_from_vertices", 0) > q["vertices"] for q in result.big_queries)
    assert all(q["vertices"] <= VERTEX_BUDGET for q in result.big_queries)
    assert result.peak_rss_mb < MEMORY_CEILING_MB

    service.wait_status(small_ids, timeout=JOB_TIMEOUT_S)
    deadline = queued_at + JOB_TIMEOUT_S + 30
    while (record := service.client.get(f"/v1/shapes/{big_id}").json())["status"] not in ("ready", "failed"):
        assert time.monotonic() < deadline, record
        time.sleep(0.5)
    assert record["status"] == "ready" or record["error"], record  # finished, or failed with the reason
    if record["status"] == "ready":
        assert record["simplified_from_vertices"] > record["n_vertices"], record
    print(f"shape at the vertex limit: {record['status']} after {time.monotonic() - queued_at:.0f} s")
