"""Malformed and hostile uploads (``tests/reliability/hostile.py``) against a live API and worker.

Each gets a 4xx, or (for repairable input) is accepted and ends ``ready`` or ``failed`` with a reason; there
is never a 5xx; the API and the worker stay up; the store has no partial rows afterwards.
"""

from __future__ import annotations

import uuid

import pytest

from tests.conftest import mesh_bytes, start_service
from tests.reliability.checks import assert_consistent, assert_up, wait_terminal
from tests.reliability.hostile import CORPUS, MAX_UPLOAD, TRAVERSAL_NAMES


@pytest.fixture(scope="module", params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def service(request, make_settings):
    settings = make_settings(request.param, max_upload_bytes=MAX_UPLOAD)
    live = start_service(settings, workers=1)
    yield live
    live.stop()


def test_corpus_is_large_enough():
    assert len(CORPUS) >= 40
    assert len({case.name for case in CORPUS}) == len(CORPUS)


def test_every_hostile_upload_gets_a_4xx_or_a_reasoned_outcome(service):
    problems, accepted, table = [], {}, []
    for case in CORPUS:
        response = service.client.post(
            "/v1/shapes", files={"file": (case.filename, case.data)}, data=case.form, timeout=120
        )
        code = response.status_code
        body = response.json()
        table.append((case.name, code, body.get("detail") or body.get("status")))
        if code >= 500:
            problems.append(f"{case.name}: {code} {body}")
        elif 400 <= code < 500:
            if set(body) != {"error", "detail"} or not body["detail"]:
                problems.append(f"{case.name}: {code} without a clear error body: {body}")
        elif case.expect == "reject":
            problems.append(f"{case.name}: expected a 4xx, got {code} {body.get('status')}")
        elif code == 202:
            accepted[body["id"]] = case.name
        assert service.api.poll() is None, f"the API died on {case.name}"
    for name, code, detail in table:
        print(f"{code}  {name}: {detail}")
    assert not problems, "\n".join(problems)
    records = wait_terminal(service.client, list(accepted), timeout=180)
    for shape_id, record in records.items():
        if record["status"] == "failed":
            assert record["error"], f"{accepted[shape_id]} failed without a reason"
        print(f"accepted {accepted[shape_id]}: {record['status']} {record['error'] or ''}")
    assert all(worker.poll() is None for worker in service.workers), "a worker died"
    assert_up(service.client)
    # the service still does its job after all that
    fine = service.upload(mesh_bytes("capsule", 0), "after.off")
    assert fine.status_code in (200, 202), fine.text
    service.wait_status([fine.json()["id"]], "ready", timeout=120)
    assert_consistent(service.settings)


def _multipart(filename: str, size: int, boundary: str) -> tuple[bytes, bytes]:
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="{filename}"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    return head, f"\r\n--{boundary}--\r\n".encode()


@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_oversized_body_is_refused_while_streaming(service, chunked):
    boundary = uuid.uuid4().hex
    head, tail = _multipart("big.off", MAX_UPLOAD * 2, boundary)
    headers = {"Content-Type": f"multipart/form-data; boundary={boundary}"}
    sent = 0

    def body():
        nonlocal sent
        yield head
        block = b"0 0 0\n" * (1 << 16)
        while sent < MAX_UPLOAD * 2:
            sent += len(block)
            yield block
        yield tail

    if chunked:
        content = body()
    else:
        content = b"".join(body())
    try:
        response = service.client.post("/v1/shapes", content=content, headers=headers, timeout=60)
    except (OSError, Exception) as exc:  # the server may close the connection once it has answered
        pytest.fail(f"no response to an oversized body: {type(exc).__name__}: {exc}")
    assert response.status_code == 413, response.text
    assert response.json()["error"] == "PayloadTooLarge"
    assert_up(service.client)


def test_path_traversal_file_names_never_reach_the_filesystem(service):
    data_dir = service.settings.data_dir.resolve()
    before = {p for p in data_dir.parent.rglob("*")}
    for i, name in enumerate(TRAVERSAL_NAMES):
        response = service.upload(mesh_bytes("sphere", 20 + i), name)
        assert response.status_code == 202, (name, response.text)
        stored = response.json()["filename"]
        assert "/" not in stored and "\\" not in stored and not stored.startswith(".")
        assert all(ch.isprintable() for ch in stored) and len(stored) <= 255, stored
        download = service.client.get(f"/v1/shapes/{response.json()['id']}/file")
        assert download.status_code == 200 and download.content == mesh_bytes("sphere", 20 + i)
        assert "attachment" in download.headers["content-disposition"]
    created = {p for p in data_dir.parent.rglob("*")} - before
    outside = [p for p in created if data_dir not in p.resolve().parents and p.resolve() != data_dir]
    assert not outside, outside
    assert_up(service.client)


@pytest.mark.parametrize("top_k", ["0", "-1", "101", "1000000", "abc", "1e3"])
def test_search_top_k_out_of_bounds_is_422(service, top_k):
    response = service.search(mesh_bytes("torus", 2), top_k=top_k)
    assert response.status_code == 422, response.text
    assert response.json()["error"] in ("ValidationError", "InvalidInput")


@pytest.mark.parametrize("case", [c for c in CORPUS if c.expect == "reject" and not c.form][:12], ids=lambda c: c.name)
def test_hostile_queries_are_rejected_by_search(service, case):
    response = service.search(case.data, case.filename)
    assert 400 <= response.status_code < 500, (case.name, response.status_code, response.text)
