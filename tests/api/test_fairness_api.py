"""Fairness and the query processes' limits through a live API (issue 16): 429 with Retry-After per client,
413 with the reason for a query over its memory ceiling or time budget, rejections counted in /metrics."""

from __future__ import annotations

import re

import trimesh

from tests.conftest import mesh_bytes

KEY = "ssk_fairtest_0123456789abcdef"


def big_query() -> bytes:
    """40,962 vertices: seconds to describe, hundreds of MB more than a small query."""
    return trimesh.creation.icosphere(subdivisions=6).export(file_type="off").encode()


def rejections(service, reason: str) -> float:
    text = service.client.get("/metrics").text
    match = re.search(rf'^sparseshape_rejections_total\{{reason="{reason}"\}} (\S+)$', text, re.M)
    assert match, text
    return float(match.group(1))


def test_a_client_over_its_rate_gets_429_and_others_do_not(make_settings, live_service):
    # one token per 50 s: the fourth search and the forged one are refused even if a loaded machine takes many
    # seconds for the first searches (at 0.2 a second, 5 s of them refilled a token and the test failed)
    settings = make_settings("sqlite", client_rate_per_s=0.02, client_burst=3, api_keys=[KEY])
    service = live_service(settings, workers=0)
    query = mesh_bytes("sphere", 2)
    assert [service.search(query).status_code for _ in range(3)] == [200, 200, 200]
    refused = service.search(query)
    assert refused.status_code == 429
    assert refused.json()["error"] == "TooManyRequests" and "a second" in refused.json()["detail"]
    assert 1 <= int(refused.headers["retry-after"]) <= 50
    forged = service.client.post(
        "/v1/search", files={"file": ("q.off", query)}, headers={"Authorization": "Bearer ssk_forged_x"}
    )
    assert forged.status_code == 429  # an unknown key is no new client: still this address
    keyed = service.client.post(
        "/v1/search", files={"file": ("q.off", query)}, headers={"Authorization": f"Bearer {KEY}"}
    )
    assert keyed.status_code == 200  # a valid key is its own client
    assert service.client.get(f"/v1/shapes/{1}").status_code == 404  # reads are not counted
    assert rejections(service, "client_rate") == 2
    assert rejections(service, "query_memory") == 0


def test_a_query_over_the_memory_ceiling_or_the_time_budget_is_413(make_settings, live_service):
    # the compute budget off: it would simplify the big query to a size that fits (tests/api/test_vertex_budget.py)
    settings = make_settings("sqlite", query_memory_mb=900, query_timeout_s=60, vertex_budget=0)
    service = live_service(settings, workers=0)
    small = mesh_bytes("torus", 2)
    assert service.search(small).status_code == 200  # a small query fits under the ceiling
    refused = service.search(big_query())
    assert refused.status_code == 413, refused.text
    assert refused.json()["error"] == "OverBudget"
    assert "needs more than 900 MB to describe" in refused.json()["detail"]
    assert service.search(small).status_code == 200  # the pool replaced its child
    assert rejections(service, "query_memory") == 1


def test_a_query_over_the_time_budget_is_413_and_the_next_one_is_served(make_settings, live_service):
    service = live_service(make_settings("sqlite", query_timeout_s=2.0, vertex_budget=0), workers=0)
    refused = service.search(big_query())
    assert refused.status_code == 413, refused.text
    assert "took longer than 2 s to describe" in refused.json()["detail"]
    assert service.search(mesh_bytes("torus", 2)).status_code == 200
    assert rejections(service, "query_time") == 1
