"""Coarse-to-fine scoring behind the API (issue 14), in-process through the real HTTP layer: /v1/search, label
filters, /similar, top_k beyond the candidates and explain give the exhaustive answer, to the last bit; under the
threshold nothing changes; a ranking that ran out of candidates answers 503, never a short list."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from fastapi.testclient import TestClient

import sparseshape.cascade
from app.main import create_app
from app.store.repositories import ShapeRepository
from sparseshape import score_many
from sparseshape.cascade import CascadeParams
from sparseshape.similarity import top_k
from tests.api.generated_library import seed_library
from tests.conftest import SHAPE_CLASSES, mesh_bytes

PER_MESH = 40  # K-SVD dictionaries of random halves of each mesh's descriptors, beside its own
# narrows the 246-shape library for the ~160-480-descriptor procedural queries (S m + C n < S n)
NARROW = CascadeParams(exhaustive_up_to=0, sample=32, min_candidates=60, per_result=2)


@pytest.fixture(scope="module")
def app_client(make_settings):
    with TestClient(create_app(make_settings("sqlite", exhaustive_up_to=0))) as client:
        services = client.app.state.services
        seed_library(services, PER_MESH)
        services.index.refresh(force=True)
        yield client, services


@pytest.fixture
def cascades(app_client, monkeypatch):
    """The scorer narrowed as NARROW for the test; records every coarse_to_fine result it computes."""
    _, services = app_client
    seen = []
    real = sparseshape.cascade.coarse_to_fine

    def spy(*args, **kwargs):
        seen.append(real(*args, **kwargs))
        return seen[-1]

    monkeypatch.setattr(sparseshape.cascade, "coarse_to_fine", spy)
    monkeypatch.setattr(services.scorer, "cascade", NARROW)
    return seen


def _search(client, kind: str, **form):
    response = client.post("/v1/search", files={"file": ("q.off", mesh_bytes(kind, 2))}, data=form)
    assert response.status_code == 200, response.text
    return response.json()


def _exhaustive(services, descriptors, label=None, leave_out=None, k=10):
    """(ids, distances) of the exhaustive ranking of the index (with ``label``), ``leave_out`` dropped."""
    snapshot = services.index.snapshot().select(label=label)
    distances = score_many(snapshot.dictionaries, descriptors)
    keep = snapshot.ids != leave_out
    order = np.flatnonzero(keep)[top_k(distances[keep], snapshot.ids[keep], k)]
    return snapshot.ids[order].tolist(), distances[order].tolist()


def _ranking(body):
    # the library's shapes have no bag-of-features histogram, so every query is ranked by eq. 9 (docs/method.md §7)
    assert body["ranking"] == "raw", body.get("ranking_reason")
    return [m["shape_id"] for m in body["matches"]], [m["distance"] for m in body["matches"]]


@pytest.mark.parametrize("kind", SHAPE_CLASSES)
def test_search_by_upload_gives_the_exhaustive_top_k_to_the_last_bit(app_client, cascades, kind):
    client, services = app_client
    body = _search(client, kind, top_k="5")
    assert len(cascades) == 1 and not cascades[0].exhaustive
    assert cascades[0].positions.size < services.index.snapshot().size
    descriptors = services.queries.get(body["query_handle"]).descriptors
    assert _ranking(body) == _exhaustive(services, descriptors, k=5)
    assert body["database_size"] == services.index.snapshot().size


def test_the_index_keeps_one_label_string_per_label(app_client):
    _, services = app_client
    labels = services.index.snapshot().labels
    assert len({id(label) for label in labels}) == len(set(labels)) == len(SHAPE_CLASSES)


def test_a_label_filter_narrows_the_library_before_the_coarse_stage(app_client, cascades):
    client, services = app_client
    body = _search(client, "torus", top_k="5", label="capsule")
    assert {m["label"] for m in body["matches"]} == {"capsule"}
    capsules = services.index.snapshot().select(label="capsule").size
    assert cascades[0].size == capsules == body["database_size"]  # the coarse stage saw the capsules only
    descriptors = services.queries.get(body["query_handle"]).descriptors
    assert _ranking(body) == _exhaustive(services, descriptors, label="capsule", k=5)


def test_similar_leaves_the_shape_out_and_still_ranks_exactly(app_client, cascades):
    client, services = app_client
    snapshot = services.index.snapshot()
    for shape_id in (int(snapshot.ids[0]), int(snapshot.ids[-1])):
        response = client.get(f"/v1/shapes/{shape_id}/similar", params={"top_k": 5})
        assert response.status_code == 200, response.text
        body = response.json()
        assert not cascades[-1].exhaustive
        with services.reader() as session:
            key = ShapeRepository(session).get(shape_id).descriptors_key
        descriptors = services.blobs.get_arrays(key)["descriptors"]
        assert _ranking(body) == _exhaustive(services, descriptors, leave_out=shape_id, k=5)
        assert len(body["matches"]) == 5 and shape_id not in _ranking(body)[0]


def test_a_top_k_whose_candidates_cover_the_library_is_exhaustive(app_client, cascades, monkeypatch):
    client, services = app_client
    monkeypatch.setattr(services.scorer, "cascade", dataclasses.replace(NARROW, per_result=3))
    size = services.index.snapshot().size
    k = -(-size // 3)  # C = 3 k >= S
    assert k <= services.settings.top_k_max
    body = _search(client, "sphere", top_k=str(k))
    assert cascades[0].exhaustive and len(body["matches"]) == min(k, size)
    descriptors = services.queries.get(body["query_handle"]).descriptors
    assert _ranking(body) == _exhaustive(services, descriptors, k=k)


def test_explain_works_for_a_shape_outside_the_candidates(app_client, cascades):
    client, services = app_client
    body = _search(client, "torus", top_k="3")
    outside = np.setdiff1d(np.arange(services.index.snapshot().size), cascades[0].positions)
    assert outside.size
    shape_id = int(services.index.snapshot().ids[outside[0]])
    explained = client.get(f"/v1/search/{body['query_handle']}/explain/{shape_id}")
    assert explained.status_code == 200, explained.text
    errors = [e for e in explained.json()["vertex_error"] if e is not None]
    assert errors and all(e >= 0 for e in errors)


def test_under_the_threshold_the_ranking_is_the_exhaustive_one(app_client, cascades, monkeypatch):
    client, services = app_client
    monkeypatch.setattr(services.scorer, "cascade", CascadeParams())  # default: exhaustive up to 5,000
    body = _search(client, "capsule", top_k="10")
    assert cascades[0].exhaustive
    descriptors = services.queries.get(body["query_handle"]).descriptors
    assert _ranking(body) == _exhaustive(services, descriptors, k=10)


def test_a_ranking_that_runs_out_of_candidates_is_refused(app_client, cascades, monkeypatch):
    """Shapes deleted while the query was scored took most candidates with them: 503, not a short ranking."""
    client, services = app_client
    score = services.scorer.score
    removed = []

    def score_then_delete(*args, **kwargs):
        distances, seconds = score(*args, **kwargs)
        snapshot = services.index.snapshot()
        for i in np.flatnonzero(np.isfinite(distances))[2:]:  # leave two candidates: fewer than top_k
            removed.append(int(snapshot.ids[i]))
        for shape_id in removed:
            services.index.remove(shape_id)
        return distances, seconds

    monkeypatch.setattr(services.scorer, "score", score_then_delete)
    # the removed rows are still in the database: the app's refresh loop (every index_refresh_s) would read them
    # back between scoring and ranking, so the index is not polled until the request is answered
    index = services.index
    monkeypatch.setattr(index, "refresh", lambda force=False: index.snapshot())
    try:
        response = client.post("/v1/search", files={"file": ("q.off", mesh_bytes("sphere", 2))}, data={"top_k": "5"})
        assert response.status_code == 503, response.text
        assert "search again" in response.json()["detail"]
    finally:
        monkeypatch.undo()
        services.index.refresh(force=True)  # the rows are still in the database: read them back
    assert services.index.snapshot().size == 6 * (PER_MESH + 1)
