"""The compute budget in the service (SPARSESHAPE_VERTEX_BUDGET): a query over it is described simplified and its
search says so; a stored shape over it is described simplified by the worker, its record says so, and the
original file is still what is served. A mesh within the budget answers as before, byte for byte. In-process,
through the real HTTP layer, with a budget tiny enough for a 642-vertex mesh."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient

from app.errors import PayloadTooLarge
from app.main import create_app
from app.mesh_files import MeshLimits
from app.services.compute import describe_upload
from app.store.db import transaction
from app.store.jobs import claim_job
from sparseshape import PRESETS
from tests.api.test_explain_by_handle import UPLOAD_QUERY_KEYS
from tests.api.test_explain_by_handle import _ready_shape as ready_shape
from workers.context import JobContext
from workers.describe import run_describe_job

BUDGET = 300
ICOSPHERE = trimesh.creation.icosphere(subdivisions=3).export(file_type="off").encode()  # 642 vertices


def test_a_query_over_the_budget_is_described_simplified_and_says_from_what():
    described = describe_upload(ICOSPHERE, "off", PRESETS["robust"], MeshLimits(10**6, 10**6, BUDGET))
    info = described.info.model_dump(mode="json")
    assert info["simplified_from_vertices"] == 642 and info["vertices"] <= BUDGET
    assert len(described.vertices) == info["vertices"] and described.kept_vertices.max() < info["vertices"]
    assert "simplify" in info["timings"]
    assert info["boundary_vertices_excluded"] == 0 and described.bof is not None  # the fused histogram: of it too


def test_a_query_within_the_budget_is_described_as_before_byte_for_byte():
    before = describe_upload(ICOSPHERE, "off", PRESETS["robust"], MeshLimits(10**6, 10**6))
    for budget in (642, 10_000):
        after = describe_upload(ICOSPHERE, "off", PRESETS["robust"], MeshLimits(10**6, 10**6, budget))
        assert list(after.info.model_dump(mode="json")) == UPLOAD_QUERY_KEYS
        assert after.descriptors.tobytes() == before.descriptors.tobytes()
        assert after.vertices.tobytes() == before.vertices.tobytes() and after.bof.tobytes() == before.bof.tobytes()


def test_the_vertex_limit_still_applies_before_the_budget():
    with pytest.raises(PayloadTooLarge, match="642"):
        describe_upload(ICOSPHERE, "off", PRESETS["robust"], MeshLimits(600, 10**6, BUDGET))


@pytest.fixture(scope="module")
def budget_client(make_settings):
    settings = make_settings("sqlite", vertex_budget=BUDGET)
    with TestClient(create_app(settings)) as client:
        yield client, settings


def test_a_search_over_the_budget_reports_the_simplification(budget_client):
    client, _ = budget_client
    services = client.app.state.services
    ready_shape(services, 1, "a")
    services.index.refresh(force=True)
    searched = client.post("/v1/search", files={"file": ("q.off", ICOSPHERE)}, data={"top_k": "1"})
    assert searched.status_code == 200, searched.text
    query = searched.json()["query"]
    assert list(query) == [*UPLOAD_QUERY_KEYS, "simplified_from_vertices"]
    assert query["simplified_from_vertices"] == 642 and query["vertices"] <= BUDGET
    small = trimesh.creation.icosphere(subdivisions=2).export(file_type="off").encode()  # 162 vertices
    assert list(client.post("/v1/search", files={"file": ("s.off", small)}).json()["query"]) == UPLOAD_QUERY_KEYS


def test_a_stored_shape_over_the_budget_is_described_simplified_and_its_record_says_so(make_settings):
    settings = make_settings("sqlite", vertex_budget=BUDGET)
    with TestClient(create_app(settings)) as client:
        _describe_a_stored_shape(client, settings)


def _describe_a_stored_shape(client: TestClient, settings) -> None:
    services = client.app.state.services
    uploaded = client.post("/v1/shapes", files={"file": ("big.off", ICOSPHERE)})
    assert uploaded.status_code == 202, uploaded.text
    assert uploaded.json()["simplified_from_vertices"] is None  # not described yet
    shape_id = uploaded.json()["id"]
    with transaction(services.writer) as session:  # the job a worker would claim: the upload's
        job = claim_job(session, "test-worker", 60.0, 3)
    assert job is not None and job.shape_id == shape_id
    run_describe_job(JobContext(settings, services.engine, services.blobs, services.writer), job)

    record = client.get(f"/v1/shapes/{shape_id}").json()
    assert record["status"] == "ready", record
    assert record["simplified_from_vertices"] == 642 and record["n_vertices"] <= BUDGET
    assert "simplify" in record["timings"]
    assert client.get(f"/v1/shapes/{shape_id}/file").content == ICOSPHERE  # the original, as uploaded
    mesh = client.get(f"/v1/shapes/{shape_id}/mesh").json()  # the mesh that was described
    assert len(mesh["vertices"]) == record["n_vertices"]
    descriptors = services.blobs.get_arrays(_descriptors_key(services, shape_id))
    assert int(np.max(descriptors["kept_vertices"])) < record["n_vertices"]


def _descriptors_key(services, shape_id: int) -> str:
    from app.store.models import Shape

    with services.reader() as session:
        return session.get(Shape, shape_id).descriptors_key
