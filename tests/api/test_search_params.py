"""One convention for the parameters of every query endpoint (``app.api.params``): ``top_k``, ``label``,
``explain`` and ``explain_shape_id`` as a form field or in the query string, a 422 naming both places when they
disagree; ``explain=top`` for the best match, ``explain_shape_id`` for a given shape, the old ``explain=<id>``
still working and marked deprecated. In-process through the real HTTP layer, on shapes written as a worker
would (no worker needed); each search describes the query in the query child."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from tests.api.test_explain_by_handle import _ready_shape
from tests.conftest import mesh_bytes

QUERY = mesh_bytes("torus", 2)


@pytest.fixture(scope="module")
def app_client(make_settings):
    with TestClient(create_app(make_settings("sqlite"))) as client:
        services = client.app.state.services
        ids = [_ready_shape(services, i, label) for i, label in ((11, "a"), (12, "b"), (13, "a"), (14, "b"))]
        services.index.refresh(force=True)
        yield client, ids


def _search(client, params=None, **form):
    return client.post("/v1/search", files={"file": ("q.off", QUERY)}, data=form, params=params)


def _ok(response) -> dict:
    assert response.status_code == 200, response.text
    return response.json()


def test_top_k_and_label_in_the_query_string_are_applied(app_client):
    client, ids = app_client
    body = _ok(_search(client, params={"top_k": 1, "label": "b"}))
    assert len(body["matches"]) == 1 and body["matches"][0]["label"] == "b", body["matches"]
    assert body["database_size"] == 2  # the label filter, not only the cut to top_k

    by_form = _ok(_search(client, top_k="1", label="b"))
    assert [m["shape_id"] for m in by_form["matches"]] == [m["shape_id"] for m in body["matches"]]
    both = _ok(_search(client, params={"top_k": 1}, top_k="1", label="b"))  # the same value twice: fine
    assert len(both["matches"]) == 1


@pytest.mark.parametrize(
    ("params", "form", "name"),
    [
        ({"top_k": 1}, {"top_k": "2"}, "top_k"),
        ({"label": "a"}, {"label": "b"}, "label"),
        ({"explain": "top"}, {"explain": "3"}, "explain"),
        ({"explain_shape_id": 1}, {"explain_shape_id": "2"}, "explain_shape_id"),
    ],
)
def test_a_parameter_given_in_both_places_with_different_values_is_a_422_naming_both(
    app_client, params, form, name
):
    client, _ = app_client
    response = _search(client, params=params, **form)
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert name in detail and "form field" in detail and "query string" in detail, detail


def test_similar_takes_its_parameters_in_the_query_string(app_client):
    client, ids = app_client
    body = _ok(client.get(f"/v1/shapes/{ids[0]}/similar", params={"top_k": 1, "label": "a"}))
    assert [m["shape_id"] for m in body["matches"]] == [ids[2]]  # the other "a"; the shape itself left out
    assert client.get(f"/v1/shapes/{ids[0]}/similar", params={"top_k": 0}).status_code == 422


@pytest.mark.parametrize("place", ["form", "query"])
def test_explain_top_explains_the_best_match_in_either_place(app_client, place):
    client, _ = app_client
    response = _search(client, top_k="3") if place == "form" else _search(client, params={"top_k": 3})
    plain = _ok(response)
    assert plain["explain"] is None
    if place == "form":
        body = _ok(_search(client, top_k="3", explain="top"))
    else:
        body = _ok(_search(client, params={"top_k": 3, "explain": "top"}))
    assert body["explain"]["shape_id"] == body["matches"][0]["shape_id"]
    assert len(body["explain"]["vertex_error"]) == len(body["explain"]["vertices"]) == body["query"]["vertices"]


def test_explain_top_with_a_label_explains_the_best_match_of_that_label(app_client):
    client, _ = app_client
    body = _ok(_search(client, params={"explain": "top", "label": "b"}))
    assert body["matches"][0]["label"] == "b" and body["explain"]["shape_id"] == body["matches"][0]["shape_id"]


@pytest.mark.parametrize("place", ["form", "query"])
def test_explain_shape_id_explains_that_shape_not_the_top_match(app_client, place):
    client, ids = app_client
    top = _ok(_search(client))["matches"][0]["shape_id"]
    other = next(i for i in ids if i != top)
    if place == "form":
        body = _ok(_search(client, explain_shape_id=str(other)))
    else:
        body = _ok(_search(client, params={"explain_shape_id": other}))
    assert body["explain"]["shape_id"] == other
    missing = _search(client, params={"explain_shape_id": 987654})
    assert missing.status_code == 404 and "not searchable" in missing.json()["detail"]


def test_the_old_explain_shape_id_form_still_works(app_client):
    client, ids = app_client
    assert _ok(_search(client, params={"explain": ids[1]}))["explain"]["shape_id"] == ids[1]
    assert _ok(_search(client, explain=str(ids[1])))["explain"]["shape_id"] == ids[1]
    agreeing = _ok(_search(client, params={"explain": ids[1], "explain_shape_id": ids[1]}))
    assert agreeing["explain"]["shape_id"] == ids[1]


@pytest.mark.parametrize("value", ["true", "1.5", "yes", "-3", "0"])
def test_explain_that_is_neither_top_nor_a_shape_id_is_a_422_saying_what_it_takes(app_client, value):
    client, _ = app_client
    response = _search(client, params={"explain": value})
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert "'top'" in detail and "explain_shape_id" in detail and repr(value) in detail, detail


def test_explain_and_explain_shape_id_naming_different_shapes_is_a_422(app_client):
    client, ids = app_client
    for params in ({"explain": "top", "explain_shape_id": ids[0]}, {"explain": ids[1], "explain_shape_id": ids[0]}):
        response = _search(client, params=params)
        assert response.status_code == 422 and "give one of them" in response.json()["detail"], response.text


def test_openapi_documents_both_places_and_deprecates_the_shape_id_form_of_explain(app_client):
    client, _ = app_client
    schema = client.get("/openapi.json").json()
    operation = schema["paths"]["/v1/search"]["post"]
    in_query = {p["name"]: p for p in operation["parameters"] if p["in"] == "query"}
    body_ref = operation["requestBody"]["content"]["multipart/form-data"]["schema"]["$ref"]
    in_form = schema["components"]["schemas"][body_ref.rsplit("/", 1)[-1]]["properties"]
    names = {"top_k", "label", "explain", "explain_shape_id"}
    assert names <= set(in_query) and names <= set(in_form)
    for explain in (in_query["explain"]["schema"], in_form["explain"]):
        top, shape_id = explain["anyOf"]
        assert top["enum"] == ["top"] and not top.get("deprecated")
        assert shape_id["type"] == "integer" and shape_id["deprecated"] is True
    assert "explain_shape_id" in in_query["explain"]["description"]
    similar = schema["paths"]["/v1/shapes/{shape_id}/similar"]["get"]["parameters"]
    assert {"top_k", "label"} <= {p["name"] for p in similar if p["in"] == "query"}
