"""The service end to end through real HTTP: a live uvicorn plus worker processes, on SQLite and PostgreSQL.

One service per backend for the module (starting one costs seconds on a small machine); tests that share it
upload distinct content and do not assume an empty database, except the ranking test, which runs first.
"""

import statistics
import threading
import time

import pytest

from tests.conftest import SHAPE_CLASSES, mesh_bytes, start_service

MAX_UPLOAD = 1_000_000


@pytest.fixture(scope="module", params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def service(request, make_settings):
    settings = make_settings(request.param, max_upload_bytes=MAX_UPLOAD)
    live = start_service(settings, workers=1)
    yield live
    live.stop()


@pytest.fixture(scope="module")
def database(service):
    """The six database shapes (two per class), uploaded once and described by the worker."""
    ids = {}
    for kind in SHAPE_CLASSES:
        for variant in (0, 1):
            response = service.upload(
                mesh_bytes(kind, variant),
                f"{kind}{variant}.off",
                label=kind,
                metadata=f'{{"variant": {variant}}}',
            )
            assert response.status_code == 202, response.text
            body = response.json()
            assert body["status"] == "queued" and body["duplicate"] is False and body["job_id"]
            ids[(kind, variant)] = body["id"]
    started = time.monotonic()
    service.wait_status(list(ids.values()), "ready", timeout=120)
    print(f"6 shapes described in {time.monotonic() - started:.1f} s")
    ready_at = time.monotonic()
    # a shape that became ready is searchable within about a second (the index polls every refresh interval)
    while service.search(mesh_bytes("sphere", 0), top_k=1).json()["database_size"] < len(ids):
        assert time.monotonic() - ready_at < 1.5, "ready shapes not searchable within a second"
        time.sleep(0.05)
    return ids


def test_upload_process_search_ranks_same_class_first(service, database):
    for kind in SHAPE_CLASSES:
        response = service.search(mesh_bytes(kind, 2), f"{kind}-query.off", top_k=5)
        assert response.status_code == 200, response.text
        body = response.json()
        distances = [m["distance"] for m in body["matches"]]
        # closed queries under the robust preset are fused with the bag-of-features (tests/api/test_fused_search.py)
        assert body["ranking"] == "fused" or distances == sorted(distances)
        assert [m["rank"] for m in body["matches"]] == list(range(1, len(distances) + 1))
        assert body["matches"][0]["label"] == kind, body["matches"]
        assert body["database_size"] >= 6 and body["params_version"]
        assert body["query"]["descriptors"] > 0 and "boundary_vertices_excluded" in body["query"]
        assert set(body["timing_ms"]) == {"describe", "score", "total"}
        print(kind, body["timing_ms"], [(m["label"], round(m["distance"], 5)) for m in body["matches"][:3]])


def test_search_label_filter_similar_and_explain(service, database):
    body = service.search(mesh_bytes("torus", 2), top_k=10, label="capsule").json()
    assert {m["label"] for m in body["matches"]} == {"capsule"}

    sphere = database[("sphere", 0)]
    similar = service.client.get(f"/v1/shapes/{sphere}/similar", params={"top_k": 3}).json()
    assert sphere not in [m["shape_id"] for m in similar["matches"]]
    library = service.search(mesh_bytes("sphere", 0), top_k=1).json()["database_size"]
    everything = service.client.get(f"/v1/shapes/{sphere}/similar", params={"top_k": 100}).json()
    # eq. 9 finds the other sphere. The fused order (robust, a closed shape) need not: a sphere's HKS is the same at
    # every vertex, so its histogram is one spike that the mesh's resolution moves (L1 1.33 of at most 2 between
    # these two spheres), and fused, a torus comes first here.
    assert similar["ranking"] == everything["ranking"] == "fused"
    assert min(everything["matches"], key=lambda m: m["distance"])["label"] == "sphere"
    assert everything["database_size"] == len(everything["matches"]) == library - 1  # all but the shape itself
    assert sphere not in [m["shape_id"] for m in everything["matches"]]
    spheres = service.client.get(f"/v1/shapes/{sphere}/similar", params={"top_k": 100, "label": "sphere"}).json()
    assert {m["label"] for m in spheres["matches"]} == {"sphere"} and sphere not in [
        m["shape_id"] for m in spheres["matches"]
    ]
    assert spheres["database_size"] == len(spheres["matches"])

    query = mesh_bytes("sphere", 2)
    explained = service.search(query, params={"explain": sphere}, top_k=3).json()
    explain = explained["explain"]
    assert explain["shape_id"] == sphere
    assert len(explain["vertex_error"]) == len(explain["vertices"]) == explained["query"]["vertices"]
    assert len(explain["faces"]) == explained["query"]["faces"]
    assert all(e is None or e >= 0 for e in explain["vertex_error"])
    missing = service.search(query, params={"explain": 10**9})
    assert missing.status_code == 404 and missing.json()["error"] == "NotFound"


def test_records_mesh_file_labels_thumbnail_and_jobs(service, database):
    shape_id = database[("torus", 0)]
    record = service.client.get(f"/v1/shapes/{shape_id}").json()
    assert record["status"] == "ready" and record["label"] == "torus" and record["metadata"] == {"variant": 0}
    assert record["n_descriptors"] > 0 and record["params_version"] and record["timings"]
    assert service.client.get(f"/v1/shapes/{shape_id}/file").content == mesh_bytes("torus", 0)

    mesh = service.client.get(f"/v1/shapes/{shape_id}/mesh").json()
    assert len(mesh["vertices"]) == record["n_vertices"] and len(mesh["faces"]) == record["n_faces"]

    thumbnail = service.client.get(f"/v1/shapes/{shape_id}/thumbnail.png")
    if record["thumbnail_url"] is None:
        assert thumbnail.status_code == 404
    else:
        assert thumbnail.status_code == 200 and thumbnail.content[:4] == b"\x89PNG"

    job = service.client.get(f"/v1/jobs/{record['job_id']}").json()
    assert job["status"] == "done" and job["shape_id"] == shape_id and job["attempts"] == 1

    labels = {row["label"]: row for row in service.client.get("/v1/labels").json()}
    assert all(labels[k]["count"] >= 2 and labels[k]["ready"] >= 2 for k in SHAPE_CLASSES)

    page = service.client.get("/v1/shapes", params={"limit": 4, "label": "torus"}).json()
    assert {item["label"] for item in page["items"]} == {"torus"}
    first = service.client.get("/v1/shapes", params={"limit": 2}).json()
    second = service.client.get("/v1/shapes", params={"limit": 2, "cursor": first["next_cursor"]}).json()
    assert first["next_cursor"] and first["items"][-1]["id"] < second["items"][0]["id"]
    assert service.client.get("/v1/shapes", params={"status": "ready"}).json()["items"]
    by_hash = service.client.get("/v1/shapes", params={"sha256": record["sha256"]}).json()["items"]
    assert [item["id"] for item in by_hash] == [shape_id]
    assert service.client.get("/v1/shapes", params={"sha256": "0" * 64}).json()["items"] == []


def test_duplicate_upload_returns_existing(service, database):
    response = service.upload(mesh_bytes("sphere", 0), "again.off", label="other")
    assert response.status_code == 200
    body = response.json()
    assert body["duplicate"] is True and body["id"] == database[("sphere", 0)] and body["label"] == "sphere"


def test_concurrent_identical_uploads_store_one_shape(service):
    from concurrent.futures import ThreadPoolExecutor

    data = mesh_bytes("capsule", 9)
    with ThreadPoolExecutor(4) as pool:
        responses = list(pool.map(lambda i: service.upload(data, f"same{i}.off"), range(4)))
    assert sorted(r.status_code for r in responses) == [200, 200, 200, 202]
    assert len({r.json()["id"] for r in responses}) == 1


def test_delete_removes_at_once(service, database):
    data = mesh_bytes("torus", 5)
    created = service.upload(data, "doomed.off", label="torus").json()
    service.wait_status([created["id"]])
    deadline = time.monotonic() + 5
    while created["id"] not in [m["shape_id"] for m in service.search(data, top_k=100).json()["matches"]]:
        assert time.monotonic() < deadline, "a ready shape must become searchable within about a second"
        time.sleep(0.2)

    assert service.client.delete(f"/v1/shapes/{created['id']}").status_code == 204
    matches = service.search(data, top_k=100).json()["matches"]
    assert created["id"] not in [m["shape_id"] for m in matches]
    for path in ("", "/file", "/mesh", "/similar"):
        assert service.client.get(f"/v1/shapes/{created['id']}{path}").status_code == 404
    assert service.client.delete(f"/v1/shapes/{created['id']}").status_code == 404
    again = service.upload(data, "doomed.off")  # its content is no longer known
    assert again.status_code == 202


def _error(response, status):
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error", "detail"} and body["detail"], body
    return body


def test_error_codes(service):
    big = b"OFF\n" + b"0" * (MAX_UPLOAD + 10)
    assert _error(service.upload(big, "big.off"), 413)["error"] == "PayloadTooLarge"
    huge = b"0" * (MAX_UPLOAD + 200_000)  # refused from Content-Length, before the body is read
    _error(service.upload(huge, "huge.off"), 413)
    _error(service.search(big, "big.off"), 413)

    def chunked():  # no Content-Length: the limit is enforced while the body streams in
        yield b'--b\r\nContent-Disposition: form-data; name="file"; filename="c.off"\r\n\r\n'
        for _ in range(20):
            yield b"0" * 100_000
        yield b"\r\n--b--\r\n"

    streamed = service.client.post(
        "/v1/shapes", content=chunked(), headers={"content-type": "multipart/form-data; boundary=b"}
    )
    assert _error(streamed, 413)["error"] == "PayloadTooLarge"

    _error(service.upload(b"\x00\x01garbage" * 10, "mesh.xyz"), 415)
    _error(service.upload(b"\x00\x01garbage" * 10, "noextension"), 415)

    assert (
        _error(service.upload(b"OFF\n3 1 0\n0 0 0\n1 0 0\n", "broken.off"), 422)["error"]
        == "InvalidMeshError"
    )
    _error(service.upload(b"not a mesh at all\x00\xff", "garbage.off"), 422)
    tiny = b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"  # readable, but too small to describe
    assert "at least" in _error(service.upload(tiny, "tiny.off"), 422)["detail"]
    _error(service.upload(mesh_bytes("capsule", 7), "m.off", metadata="{not json"), 422)
    _error(service.upload(mesh_bytes("capsule", 7), "m.off", metadata="[1, 2]"), 422)
    _error(service.client.post("/v1/shapes", data={"name": "no file"}), 422)
    _error(service.search(mesh_bytes("capsule", 7), top_k=0), 422)
    _error(service.search(mesh_bytes("capsule", 7), top_k=101), 422)
    _error(service.client.get("/v1/shapes", params={"cursor": "nope"}), 422)

    assert _error(service.client.get("/v1/shapes/987654"), 404)["error"] == "NotFound"
    _error(service.client.get("/v1/jobs/987654"), 404)
    _error(service.client.get("/v1/shapes/987654/thumbnail.png"), 404)
    _error(service.client.delete("/v1/shapes/987654"), 404)
    _error(service.client.get("/v1/no-such-route"), 404)
    # nothing above was stored
    assert not [
        s
        for s in service.client.get("/v1/shapes", params={"limit": 500}).json()["items"]
        if s["filename"] in ("broken.off", "garbage.off", "m.off", "big.off")
    ]


def test_healthz_stays_fast_while_searching(service, database):
    query = mesh_bytes("capsule", 3)
    stop = threading.Event()

    def searching():
        while not stop.is_set():
            service.search(query, top_k=3)

    threads = [threading.Thread(target=searching) for _ in range(3)]
    for thread in threads:
        thread.start()
    latencies = []
    try:
        time.sleep(0.3)
        for _ in range(30):
            started = time.perf_counter()
            assert service.client.get("/healthz").status_code == 200
            latencies.append(time.perf_counter() - started)
            time.sleep(0.03)
    finally:
        stop.set()
        for thread in threads:
            thread.join()
    print(
        f"/healthz under search load: median {statistics.median(latencies) * 1000:.1f} ms, "
        f"max {max(latencies) * 1000:.1f} ms"
    )
    assert statistics.median(latencies) < 0.1


def test_readyz_and_openapi(service):
    ready = service.client.get("/readyz").json()
    assert ready["status"] == "ready" and ready["revision"] == ready["head"]
    paths = service.client.get("/openapi.json").json()["paths"]
    assert {"/v1/shapes", "/v1/search", "/v1/shapes/{shape_id}/similar", "/v1/jobs/{job_id}"} <= set(paths)
