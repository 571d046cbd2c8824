"""A duplicate upload says what it did not apply (``note``), and ``PATCH /v1/shapes/{id}`` changes a shape's
label, name and metadata: validated as an upload's fields, guarded as uploads are, and seen at once by searches
with ``label=``. In-process through the real HTTP layer; the repository on SQLite and PostgreSQL."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.store.repositories import ShapeRepository
from tests.api.test_explain_by_handle import _ready_shape
from tests.conftest import mesh_bytes


@pytest.fixture(scope="module")
def app_client(make_settings):
    # a refresh interval far longer than the test: any label the index sees, it got from the PATCH itself
    settings = make_settings("sqlite", index_refresh_s=600.0, max_metadata_bytes=200, max_metadata_depth=3)
    with TestClient(create_app(settings)) as client:
        services = client.app.state.services
        ids = [_ready_shape(services, i, label) for i, label in ((21, "cat"), (22, "cat"), (23, "dog"))]
        services.index.refresh(force=True)
        yield client, ids


def _patch(client, shape_id, body, **kwargs):
    return client.patch(f"/v1/shapes/{shape_id}", json=body, **kwargs)


def test_a_duplicate_upload_with_another_label_says_the_stored_label_was_kept(app_client):
    client, _ = app_client
    data = mesh_bytes("capsule", 1)
    first = client.post("/v1/shapes", files={"file": ("c.off", data)}, data={"label": "cat", "name": "tom"})
    assert first.status_code == 202, first.text
    assert first.json()["note"] is None
    shape_id = first.json()["id"]

    same = client.post("/v1/shapes", files={"file": ("c.off", data)}, data={"label": "cat"}).json()
    assert same["duplicate"] is True and same["note"] is None  # nothing differs: nothing to say

    other = client.post(
        "/v1/shapes", files={"file": ("c.off", data)}, data={"label": "lion", "metadata": '{"a": 1}'}
    )
    assert other.status_code == 200, other.text
    body = other.json()
    assert body["duplicate"] is True and body["id"] == shape_id and body["label"] == "cat"
    note = body["note"]
    assert "'cat'" in note and "'lion'" in note and "metadata" in note and f"PATCH /v1/shapes/{shape_id}" in note
    assert "name" not in note  # not given this time
    assert client.get(f"/v1/shapes/{shape_id}").json()["label"] == "cat"


def test_patch_changes_label_name_and_metadata_and_keeps_what_is_left_out(app_client):
    client, ids = app_client
    before = client.get(f"/v1/shapes/{ids[0]}").json()
    changed = _patch(client, ids[0], {"label": "lion", "name": "leo", "metadata": {"source": "zoo"}})
    assert changed.status_code == 200, changed.text
    body = changed.json()
    assert (body["label"], body["name"], body["metadata"]) == ("lion", "leo", {"source": "zoo"})
    assert body["updated_at"] > before["updated_at"] and body["sha256"] == before["sha256"]
    assert client.get(f"/v1/shapes/{ids[0]}").json() == body

    only_label = _patch(client, ids[0], {"label": "cat"}).json()
    assert (only_label["label"], only_label["name"], only_label["metadata"]) == ("cat", "leo", {"source": "zoo"})
    cleared = _patch(client, ids[0], {"label": None, "metadata": None}).json()
    assert cleared["label"] is None and cleared["metadata"] == {} and cleared["name"] == "leo"
    assert _patch(client, ids[0], {"label": "", "name": "shape21"}).json()["label"] is None
    assert _patch(client, ids[0], {"label": "cat"}).status_code == 200


def test_searches_with_label_see_a_changed_label_at_once(app_client):
    client, ids = app_client

    def similar(label: str) -> list[int]:
        response = client.get(f"/v1/shapes/{ids[2]}/similar", params={"label": label, "top_k": 10})
        assert response.status_code == 200, response.text
        return [m["shape_id"] for m in response.json()["matches"]]

    assert ids[1] in similar("cat") and similar("tiger") == []
    assert _patch(client, ids[1], {"label": "tiger"}).status_code == 200
    assert similar("tiger") == [ids[1]] and ids[1] not in similar("cat")
    matches = client.get(f"/v1/shapes/{ids[2]}/similar", params={"label": "tiger"}).json()["matches"]
    assert matches[0]["label"] == "tiger"
    assert _patch(client, ids[1], {"name": "stripes"}).status_code == 200
    assert client.get(f"/v1/shapes/{ids[2]}/similar", params={"label": "tiger"}).json()["matches"][0]["name"] == (
        "stripes"
    )
    _patch(client, ids[1], {"label": "cat"})
    assert similar("tiger") == [] and ids[1] in similar("cat")


def test_patch_an_unknown_shape_is_404(app_client):
    client, _ = app_client
    response = _patch(client, 987654, {"label": "x"})
    assert response.status_code == 404 and response.json()["error"] == "NotFound"


@pytest.mark.parametrize(
    ("body", "words"),
    [
        ({}, "nothing to change"),
        ({"lable": "x"}, "lable"),
        ({"label": "x" * 256}, "label"),
        ({"label": "a\x07b"}, "control character"),
        ({"name": ""}, "name may not be empty"),
        ({"name": None}, "name may not be empty"),
        ({"metadata": [1, 2]}, "metadata"),
        ({"metadata": {"a": {"b": {"c": {"d": 1}}}}}, "nested 4 levels deep; the limit is 3"),
        ({"metadata": {"text": "x" * 300}}, "the limit is 200"),
        ({"metadata": {"text": "a\x00b"}}, "NUL"),
        ([{"label": "x"}], "dictionary"),
    ],
)
def test_patch_with_a_bad_body_is_a_422_saying_why(app_client, body, words):
    client, ids = app_client
    before = client.get(f"/v1/shapes/{ids[2]}").json()
    response = _patch(client, ids[2], body)
    assert response.status_code == 422, response.text
    assert set(response.json()) == {"error", "detail"} and words in response.json()["detail"], response.text
    assert client.get(f"/v1/shapes/{ids[2]}").json() == before


def test_patch_rejects_non_finite_numbers_and_a_body_that_is_not_json(app_client):
    client, ids = app_client
    nan = client.patch(
        f"/v1/shapes/{ids[2]}", content='{"metadata": {"x": NaN}}', headers={"Content-Type": "application/json"}
    )
    assert nan.status_code == 422 and "NaN" in nan.json()["detail"], nan.text
    form = client.patch(f"/v1/shapes/{ids[2]}", data={"label": "x"})
    assert form.status_code == 422, form.text
    deep = client.patch(
        f"/v1/shapes/{ids[2]}",
        content='{"metadata": ' + "[" * 5000 + "]" * 5000 + "}",
        headers={"Content-Type": "application/json"},
    )
    assert 400 <= deep.status_code < 500, deep.text  # never a 500


def test_patch_needs_a_key_when_keys_are_configured(make_settings):
    settings = make_settings("sqlite", api_keys=["s3cret"])
    with TestClient(create_app(settings)) as client:
        (shape_id,) = [_ready_shape(client.app.state.services, 31, "cat")]
        assert _patch(client, shape_id, {"label": "x"}).status_code == 401
        assert _patch(client, shape_id, {"label": "x"}, headers={"Authorization": "Bearer wrong"}).status_code == 401
        ok = _patch(client, shape_id, {"label": "x"}, headers={"Authorization": "Bearer s3cret"})
        assert ok.status_code == 200 and ok.json()["label"] == "x"


def test_openapi_documents_patch_with_its_errors(app_client):
    client, _ = app_client
    operation = client.get("/openapi.json").json()["paths"]["/v1/shapes/{shape_id}"]["patch"]
    assert {"200", "401", "403", "404", "422"} <= set(operation["responses"])
    assert "application/json" in operation["requestBody"]["content"]


@pytest.mark.parametrize("backend", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def test_repository_update_details_moves_updated_at_on_both_databases(db_session, backend):
    repo = ShapeRepository(db_session)
    shape, _ = repo.create_with_job(
        name="a", label="cat", sha256="cd" * 32, filename="a.off", format="off", size_bytes=1, file_key="0" * 64,
        metadata_={"k": 1},
    )
    db_session.commit()
    before = shape.updated_at
    repo.update_details(shape, label="lion", metadata_={"k": [1, 2]})
    db_session.commit()
    db_session.expire_all()
    stored = repo.get(shape.id)
    assert stored is not None and (stored.label, stored.metadata_, stored.name) == ("lion", {"k": [1, 2]}, "a")
    assert stored.updated_at > before
    with pytest.raises(ValueError, match="sha256"):
        repo.update_details(stored, sha256="ef" * 32)


def test_the_json_of_a_record_has_note(app_client):
    client, ids = app_client
    assert "note" in client.get(f"/v1/shapes/{ids[0]}").json()
    assert json.loads(json.dumps(client.get("/openapi.json").json()))["components"]["schemas"]["ShapeRecord"][
        "properties"
    ]["note"]


def test_a_shape_reported_ready_is_searchable_at_once(app_client):
    """Polling a shape until ``ready`` and searching at once finds it (the index polls only every refresh
    interval, 600 s here): reading a ready shape the index lacks brings this process's index up to date."""
    client, ids = app_client
    services = client.app.state.services
    fresh = _ready_shape(services, 24, "puma")  # ready in the database; the index has not polled since

    def pumas() -> list[int]:
        body = client.get(f"/v1/shapes/{ids[2]}/similar", params={"label": "puma"}).json()
        return [m["shape_id"] for m in body["matches"]]

    assert pumas() == []  # not polled yet: what a search right after "ready" used to see
    assert client.get(f"/v1/shapes/{fresh}").json()["status"] == "ready"
    assert pumas() == [fresh]

    listed = _ready_shape(services, 25, "lynx")
    assert listed in [s["id"] for s in client.get("/v1/shapes", params={"status": "ready"}).json()["items"]]
    body = client.get(f"/v1/shapes/{ids[2]}/similar", params={"label": "lynx"}).json()
    assert [m["shape_id"] for m in body["matches"]] == [listed]
