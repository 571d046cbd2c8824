"""Sharded scoring on Ray (``SPARSESHAPE_SCORING=ray``, issue 14 part 2), through the real HTTP layer: three shard
actors on a local Ray answer every search exactly as local scoring of the same database does (same ids, same
distances to the last bit, the same fused or raw ranking), with label filters, /similar and explain, coarse-to-fine
and exhaustive; a shard actor killed by its PID (mid-query, or just before one) is restarted and the query retried;
one that is gone for good answers 503 and /readyz names it.

One Ray (``ray.init(num_cpus=3)`` on this machine) for the module; two apps on the same SQLite database, one
scoring locally and one on the shards.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from sparseshape.cascade import CascadeParams
from sparseshape.sharding import plan_query
from tests.api.generated_library import seed_library
from tests.conftest import SHAPE_CLASSES, mesh_bytes, procedural_mesh

pytestmark = pytest.mark.slow

SHARDS = 3
PER_MESH = 15  # K-SVD dictionaries of random halves of each mesh's descriptors, beside its own: 96 shapes
# narrows the 96-shape library for the ~160-480-descriptor procedural queries (S m + C n < S n)
NARROW = CascadeParams(exhaustive_up_to=0, sample=32, min_candidates=30, per_result=2)


@pytest.fixture(scope="module")
def ray_cluster():
    import ray

    ray.init(num_cpus=SHARDS, include_dashboard=False, namespace="sparseshape-tests", log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def apps(make_settings, ray_cluster):
    """(local client, ray client): the same database, the same narrowed cascade, scored in-process or on the
    shards."""
    settings = make_settings("sqlite", exhaustive_up_to=0)
    sharded = settings.model_copy(update={"scoring": "ray", "ray_shards": SHARDS, "ray_shard_cpus": 1.0})
    with TestClient(create_app(settings)) as local, TestClient(create_app(sharded)) as ray:
        seed_library(local.app.state.services, PER_MESH, histograms=True)
        for client in (local, ray):
            client.app.state.services.scorer.cascade = NARROW
            client.app.state.services.index.refresh(force=True)
        _wait_ready(ray)
        yield local, ray


def _wait_ready(client, timeout: float = 120.0) -> list:
    """Poll /readyz until 200; the 503 bodies seen on the way."""
    seen, deadline = [], time.monotonic() + timeout
    while (response := client.get("/readyz")).status_code != 200:
        seen.append(response.json())
        assert response.status_code == 503 and response.json()["error"] == "ShardsNotLoaded", response.text
        assert time.monotonic() < deadline, f"the shards did not load: {response.text}"
        time.sleep(0.2)
    return seen


def _search(client, data: bytes, **form):
    response = client.post("/v1/search", files={"file": ("q.off", data)}, data=form)
    assert response.status_code == 200, response.text
    return response.json()


def _with_a_hole(kind: str, variant: int) -> bytes:
    mesh = procedural_mesh(kind, variant)
    keep = np.linalg.norm(mesh.triangles_center - mesh.vertices[0], axis=1) > 0.35
    exported = mesh.submesh([np.flatnonzero(keep)], append=True).export(file_type="off")
    return exported.encode() if isinstance(exported, str) else exported


def _same(local: dict, sharded: dict) -> None:
    """The same answer: every match (ids, order, distances to the last bit, names, labels), the ranking and the
    library size; only the timings differ."""
    assert sharded["matches"] == local["matches"]
    for key in ("ranking", "ranking_reason", "database_size"):
        assert sharded[key] == local[key], key
    assert sharded["matches"], "an empty ranking proves nothing"


def _shard_pids(client) -> list[int]:
    answers, problems = client.app.state.services.shards.status(timeout_s=30)
    assert not problems, problems
    return [a["pid"] for a in sorted(answers, key=lambda a: a["shard"])]


@pytest.mark.parametrize("kind", SHAPE_CLASSES)
def test_a_complete_query_gets_the_local_fused_ranking_bit_for_bit(apps, kind):
    local, ray = apps
    expected = _search(local, mesh_bytes(kind, 2), top_k="7")
    assert expected["ranking"] == "fused"
    got = _search(ray, mesh_bytes(kind, 2), top_k="7")
    _same(expected, got)
    descriptors = ray.app.state.services.queries.get(got["query_handle"]).descriptors
    assert not plan_query(descriptors, got["database_size"], 7, params=NARROW).plan.exhaustive  # coarse-to-fine


def test_a_partial_query_label_filters_and_explain_are_the_local_ones(apps):
    local, ray = apps
    query = _with_a_hole("torus", 2)
    for form in ({"top_k": "6"}, {"top_k": "4", "label": "capsule"}, {"top_k": "40", "label": "torus"},
                 {"top_k": "3", "explain": "top"}):
        expected = _search(local, query, **form)
        got = _search(ray, query, **form)
        # the library has histograms only (no covariance, no shape distribution, no version's histogram): fused with the
        # histogram of the query's capped surface against each candidate's own, and the reason says so
        assert expected["ranking"] == "fused" and "partial version's bag-of-features" in expected["ranking_reason"]
        _same(expected, got)
        if "label" in form:
            assert {m["label"] for m in got["matches"]} == {form["label"]}
        if "explain" in form:
            assert got["explain"] == expected["explain"] and got["explain"]["shape_id"] == got["matches"][0]["shape_id"]
    handle = got["query_handle"]
    shape_id = got["matches"][-1]["shape_id"]
    by_handle = ray.get(f"/v1/search/{handle}/explain/{shape_id}")
    assert by_handle.status_code == 200, by_handle.text
    assert by_handle.json() == local.get(f"/v1/search/{expected['query_handle']}/explain/{shape_id}").json()


def test_similar_leaves_the_shape_out_as_local_scoring_does(apps):
    local, ray = apps
    ids = local.app.state.services.index.snapshot().ids
    for shape_id, params in ((int(ids[0]), {"top_k": 5}), (int(ids[-1]), {"top_k": 5}),
                             (int(ids[40]), {"top_k": 8, "label": "sphere"})):
        expected = local.get(f"/v1/shapes/{shape_id}/similar", params=params).json()
        got = ray.get(f"/v1/shapes/{shape_id}/similar", params=params)
        assert got.status_code == 200, got.text
        _same(expected, got.json())
        assert shape_id not in [m["shape_id"] for m in got.json()["matches"]]


def test_under_the_threshold_the_shards_score_exhaustively_and_agree(apps):
    local, ray = apps
    for client in apps:
        client.app.state.services.scorer.cascade = CascadeParams()  # exhaustive up to 5,000 shapes
    try:
        for query in (mesh_bytes("capsule", 3), _with_a_hole("sphere", 2)):  # complete, then partial
            _same(_search(local, query, top_k="9"), _search(ray, query, top_k="9"))
    finally:
        for client in apps:
            client.app.state.services.scorer.cascade = NARROW


def test_a_shard_killed_by_its_pid_is_restarted_and_the_query_retried(apps):
    local, ray = apps
    query = mesh_bytes("sphere", 3)
    expected = _search(local, query, top_k="5")
    pids = _shard_pids(ray)
    # just before a query: the query reaches an actor that is dead or restarting
    os.kill(pids[0], signal.SIGKILL)
    _same(expected, _search(ray, query, top_k="5"))
    _wait_ready(ray)
    # mid-query: the shard is frozen, the query is sent to it, then its process is killed while it holds it
    os.kill(pids[1], signal.SIGSTOP)
    answer: dict = {}
    searching = threading.Thread(target=lambda: answer.update(_search(ray, query, top_k="5")))
    searching.start()
    time.sleep(1.0)
    os.kill(pids[1], signal.SIGKILL)
    searching.join(timeout=180)
    assert not searching.is_alive()
    _same(expected, answer)
    _wait_ready(ray)
    restarted = _shard_pids(ray)
    assert restarted[0] != pids[0] and restarted[1] != pids[1] and restarted[2] == pids[2]


def test_a_shard_gone_for_good_is_a_503_and_readyz_names_it(apps, ray_cluster):
    local, ray = apps
    shards = ray.app.state.services.shards
    ray_cluster.kill(shards.actors[1], no_restart=True)
    ready = ray.get("/readyz")
    assert ready.status_code == 503, ready.text
    assert ready.json()["error"] == "ShardsNotLoaded" and "shard 1:" in ready.json()["detail"]
    ray_cluster.kill(shards.actors[2], no_restart=True)
    refused = ray.post("/v1/search", files={"file": ("q.off", mesh_bytes("torus", 3))}, data={"top_k": "5"})
    assert refused.status_code == 503, refused.text
    assert "shard 2 of 3" in refused.json()["detail"] and "no partial ranking" in refused.json()["detail"]
    _wait_ready(ray)  # both were replaced by new actors, which load their slices
    query = mesh_bytes("torus", 3)
    _same(_search(local, query, top_k="5"), _search(ray, query, top_k="5"))


def test_local_scoring_never_imports_ray_and_ray_scoring_without_ray_says_what_to_install(make_settings, monkeypatch):
    import subprocess
    import sys

    code = ("import sys; from fastapi.testclient import TestClient; from app.main import create_app; "
            "from app.settings import Settings; import app.services.search, app.api.health; "
            "assert 'ray' not in sys.modules, 'ray imported'")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    from app.services.shards import NEEDS_RAY, ShardSet

    monkeypatch.setitem(sys.modules, "ray", None)  # as on a machine without Ray
    with pytest.raises(RuntimeError, match="pip install 'sparseshape\\[ray\\]'"):
        ShardSet.start(make_settings("sqlite", migrate=False, scoring="ray"))
    assert "SPARSESHAPE_SCORING=ray" in NEEDS_RAY


@pytest.mark.parametrize(("overrides", "message"), [({"ray_shards": 0}, "SPARSESHAPE_RAY_SHARDS"),
                                                    ({"ray_shard_cpus": 0}, "SPARSESHAPE_RAY_SHARD_CPUS"),
                                                    ({"scoring": "dask"}, "scoring")])
def test_bad_ray_settings_are_refused(overrides, message):
    from pydantic import ValidationError

    from app.settings import Settings

    with pytest.raises(ValidationError, match=message):
        Settings(**overrides)
