"""The Python client against a scripted transport: requests it sends, typed results, errors, paging, PLY."""

from __future__ import annotations

import json
import subprocess
import sys

import httpx
import numpy as np
import pytest
import trimesh

from sparseshape_client import ApiError, Client, Match, SearchResult, Shape, WaitTimeout, mesh_to_ply

RECORD = {
    "id": 7,
    "name": "torus",
    "label": "ring",
    "metadata": {},
    "sha256": "ab" * 32,
    "filename": "torus.off",
    "format": "off",
    "status": "queued",
    "error": None,
    "thumbnail_url": None,
    "created_at": "2026-01-01T00:00:00.000Z",
    "updated_at": "2026-01-01T00:00:00.000Z",
    "some_future_field": 1,
}


def make_client(handler) -> Client:
    return Client("http://api.test/", api_key="k3y", transport=httpx.MockTransport(handler))


def test_upload_sends_multipart_with_label_and_key_and_returns_a_typed_shape(tmp_path):
    seen = {}

    def handler(request: httpx.Request) -> httpx.Response:
        seen["auth"] = request.headers.get("authorization")
        seen["body"] = request.read()
        seen["url"] = str(request.url)
        return httpx.Response(202, json=RECORD)

    path = tmp_path / "torus.off"
    path.write_bytes(b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    with make_client(handler) as client:
        shape = client.upload(path, label="ring", metadata={"source": "test"})
    assert seen["url"] == "http://api.test/v1/shapes"
    assert seen["auth"] == "Bearer k3y"
    assert b'name="label"\r\n\r\nring' in seen["body"]
    assert b'filename="torus.off"' in seen["body"]
    assert b'{"source": "test"}' in seen["body"]
    assert isinstance(shape, Shape) and shape.id == 7 and shape.status == "queued" and not shape.duplicate
    assert shape.raw["some_future_field"] == 1


def test_duplicate_upload_is_flagged():
    with make_client(lambda r: httpx.Response(200, json={**RECORD, "duplicate": True})) as client:
        assert client.upload(b"OFF\n", filename="x.off").duplicate is True


def test_raw_bytes_need_a_filename():
    with (
        make_client(lambda r: httpx.Response(202, json=RECORD)) as client,
        pytest.raises(ValueError, match="filename"),
    ):
        client.upload(b"OFF\n")


@pytest.mark.parametrize(
    ("response", "error", "detail"),
    [
        (
            httpx.Response(422, json={"error": "InvalidMeshError", "detail": "mesh has no faces"}),
            "InvalidMeshError",
            "mesh has no faces",
        ),
        (
            httpx.Response(413, json={"error": "PayloadTooLarge", "detail": "over 100 bytes"}),
            "PayloadTooLarge",
            "over 100 bytes",
        ),
        (
            httpx.Response(422, json={"detail": [{"loc": ["body", "top_k"], "msg": "not an int"}]}),
            "Unprocessable Entity",
            "top_k: not an int",
        ),
        (httpx.Response(502, text="<html>Bad gateway</html>"), "Bad Gateway", "<html>Bad gateway</html>"),
    ],
)
def test_errors_carry_the_api_error_and_detail(response, error, detail):
    with make_client(lambda r: response) as client, pytest.raises(ApiError) as caught:
        client.get(1)
    assert (caught.value.status_code, caught.value.error, caught.value.detail) == (
        response.status_code,
        error,
        detail,
    )
    assert detail in str(caught.value)


def test_list_follows_cursors_and_passes_filters():
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        params = dict(request.url.params)
        calls.append(params)
        if "cursor" not in params:
            return httpx.Response(
                200, json={"items": [{**RECORD, "id": 1}, {**RECORD, "id": 2}], "next_cursor": "2"}
            )
        return httpx.Response(200, json={"items": [{**RECORD, "id": 3}], "next_cursor": None})

    with make_client(handler) as client:
        ids = [s.id for s in client.list(label="ring", status="ready", page_size=2)]
    assert ids == [1, 2, 3]
    assert calls[0] == {"limit": "2", "label": "ring", "status": "ready"}
    assert calls[1]["cursor"] == "2"


def test_find_by_sha256_filters_by_the_hash_and_returns_the_shape_or_none():
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(dict(request.url.params))
        return httpx.Response(200, json={"items": [RECORD], "next_cursor": None})

    with make_client(handler) as client:
        assert client.find_by_sha256("ab" * 32).id == 7
    assert seen[0]["sha256"] == "ab" * 32
    with make_client(lambda r: httpx.Response(200, json={"items": [], "next_cursor": None})) as client:
        assert client.find_by_sha256("cd" * 32) is None


def test_wait_polls_until_done_and_times_out():
    states = iter(["queued", "processing", "ready"])
    with make_client(lambda r: httpx.Response(200, json={**RECORD, "status": next(states)})) as client:
        assert client.wait(7, timeout=5, poll_interval=0.01).status == "ready"
    with (
        make_client(lambda r: httpx.Response(200, json=RECORD)) as client,
        pytest.raises(WaitTimeout) as caught,
    ):
        client.wait(7, timeout=0.05, poll_interval=0.01)
    assert caught.value.shape.status == "queued"


SEARCH = {
    "matches": [
        {"rank": 1, "shape_id": 3, "name": "a", "label": "x", "distance": 0.01, "thumbnail_url": None},
        {"rank": 2, "shape_id": 1, "name": "b", "label": None, "distance": 0.02, "thumbnail_url": None},
    ],
    "query": {"vertices": 3, "descriptors": 3, "boundary_vertices_excluded": 0},
    "database_size": 2,
    "params_version": "p1",
    "timing_ms": {"describe": 1.0, "score": 0.1, "total": 1.2},
}


def test_search_with_a_vertices_faces_pair_sends_ply_and_parses_matches():
    seen = {}

    def handler(request: httpx.Request) -> httpx.Response:
        seen["body"] = request.read()
        seen["params"] = dict(request.url.params)
        return httpx.Response(200, json={**SEARCH, "explain": {"shape_id": 3, "vertex_error": [0.1]}})

    mesh = trimesh.creation.icosahedron()
    with make_client(handler) as client:
        result = client.search((mesh.vertices, mesh.faces), top_k=2, label="x", explain=3)
    assert b'filename="query.ply"' in seen["body"] and b"format binary_little_endian" in seen["body"]
    assert b'name="top_k"\r\n\r\n2' in seen["body"] and b'name="label"\r\n\r\nx' in seen["body"]
    assert seen["params"] == {} and b'name="explain_shape_id"\r\n\r\n3' in seen["body"]
    assert isinstance(result, SearchResult)
    assert [m.shape_id for m in result.matches] == [3, 1]
    assert isinstance(result.matches[0], Match) and result.matches[0].distance == 0.01
    assert result.explain["shape_id"] == 3 and result.database_size == 2
    assert result.to_json()["params_version"] == "p1"


def test_search_accepts_an_object_with_vertices_and_faces():
    mesh = trimesh.creation.box()
    with make_client(lambda r: httpx.Response(200, json=SEARCH)) as client:
        assert len(client.search(mesh).matches) == 2  # trimesh.Trimesh, like sparseshape.Mesh, has both


def test_mesh_to_ply_round_trips_through_trimesh():
    mesh = trimesh.creation.torus(1.0, 0.3, major_sections=12, minor_sections=6)
    loaded = trimesh.load(
        trimesh.util.wrap_as_stream(mesh_to_ply(mesh.vertices, mesh.faces)), file_type="ply", process=False
    )
    np.testing.assert_allclose(loaded.vertices, mesh.vertices)
    np.testing.assert_array_equal(loaded.faces, mesh.faces)


@pytest.mark.parametrize(
    ("vertices", "faces", "message"),
    [
        (np.zeros((3, 2)), np.array([[0, 1, 2]]), "vertices"),
        (np.zeros((3, 3)), np.array([[0, 1, 3]]), r"\[0, 3\)"),
    ],
)
def test_mesh_to_ply_refuses_bad_arrays(vertices, faces, message):
    with pytest.raises(ValueError, match=message):
        mesh_to_ply(vertices, faces)


def test_health_reads_healthz_and_readyz():
    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path == "/healthz":
            return httpx.Response(200, json={"status": "ok"})
        return httpx.Response(503, json={"error": "MigrationsPending", "detail": "run sparseshape migrate"})

    with make_client(handler) as client:
        health = client.health()
    assert health.ok and health.ready is False and health.ready_body["error"] == "MigrationsPending"


def test_importing_the_core_does_not_import_the_client_or_httpx():
    names = ("sparseshape_client", "httpx")
    code = f"import sys, sparseshape; print(json.dumps([m in sys.modules for m in {names!r}]))"
    out = subprocess.run(
        [sys.executable, "-c", "import json; " + code], capture_output=True, text=True, check=True
    )
    assert json.loads(out.stdout) == [False, False]


# ---- issue 15: bytes without a name, explain=top, update_shape ----------------------------------------------


def test_search_with_raw_bytes_needs_no_filename_and_sends_a_name_the_api_sniffs():
    seen = {}

    def handler(request: httpx.Request) -> httpx.Response:
        seen["body"] = request.read()
        return httpx.Response(200, json=SEARCH)

    with make_client(handler) as client:
        result = client.search(b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", top_k=2)
        assert [m.shape_id for m in result.matches] == [3, 1]
        assert b'filename="query"\r\n' in seen["body"]  # no extension: the API detects the format itself
        client.search(b"ply\n", filename="q.ply")
        assert b'filename="q.ply"' in seen["body"]


@pytest.mark.parametrize(
    ("explain", "field"), [("top", b'name="explain"\r\n\r\ntop'), (5, b'name="explain_shape_id"\r\n\r\n5')]
)
def test_search_explain_sends_top_or_a_shape_id_by_name(explain, field):
    seen = {}

    def handler(request: httpx.Request) -> httpx.Response:
        seen["body"], seen["params"] = request.read(), dict(request.url.params)
        return httpx.Response(200, json=SEARCH)

    with make_client(handler) as client:
        client.search(b"OFF\n", explain=explain)
    assert field in seen["body"] and seen["params"] == {}


@pytest.mark.parametrize("explain", [True, "best", "1"])
def test_search_explain_that_is_neither_top_nor_an_id_is_refused_before_sending(explain):
    with make_client(lambda r: httpx.Response(500)) as client, pytest.raises(ValueError, match="'top'"):
        client.search(b"OFF\n", explain=explain)


def test_update_shape_patches_only_the_given_fields():
    sent = []

    def handler(request: httpx.Request) -> httpx.Response:
        sent.append((request.method, request.url.path, json.loads(request.read())))
        return httpx.Response(200, json={**RECORD, "label": "lion"})

    with make_client(handler) as client:
        shape = client.update_shape(7, label="lion")
        client.update_shape(7, label=None, metadata={"a": 1})
        client.update_shape(7, name="leo")
        with pytest.raises(ValueError, match="at least one"):
            client.update_shape(7)
    assert isinstance(shape, Shape) and shape.label == "lion"
    assert sent == [
        ("PATCH", "/v1/shapes/7", {"label": "lion"}),
        ("PATCH", "/v1/shapes/7", {"label": None, "metadata": {"a": 1}}),
        ("PATCH", "/v1/shapes/7", {"name": "leo"}),
    ]


def test_a_duplicate_upload_carries_the_note():
    note = "the same content is already stored as shape 7, so nothing was changed"
    with make_client(lambda r: httpx.Response(200, json={**RECORD, "duplicate": True, "note": note})) as client:
        shape = client.upload(b"OFF\n", filename="x.off", label="lion")
    assert shape.duplicate and shape.note == note


def test_similar_passes_label():
    seen = {}

    def handler(request: httpx.Request) -> httpx.Response:
        seen["params"] = dict(request.url.params)
        return httpx.Response(200, json=SEARCH)

    with make_client(handler) as client:
        client.similar(3, top_k=2, label="cat")
    assert seen["params"] == {"top_k": "2", "label": "cat"}
