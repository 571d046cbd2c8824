"""The CLI (ingest / search / status) and the Python client against a live service with a real worker."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from app.cli import app
from sparseshape_client import ApiError, Client
from tests.conftest import procedural_mesh
from tests.e2e.conftest import write_mesh

pytestmark = pytest.mark.slow
runner = CliRunner()


def invoke(*args: str):
    return runner.invoke(app, list(args), catch_exceptions=False)


def test_ingest_twice_uploads_nothing_the_second_time(e2e_service, tmp_path: Path):
    folder = tmp_path / "library"
    write_mesh(folder, "sphere", "sphere", 0)
    write_mesh(folder / "rings", "torus", "torus", 0, fmt="ply")
    write_mesh(folder, "capsule", "capsule", 0, fmt="obj")
    (folder / "readme.txt").write_text("not a mesh, not walked")
    labels = tmp_path / "labels.csv"
    labels.write_text("file,label\nsphere.off,round\nrings/torus.ply,ring\ncapsule,pill\n")

    first = invoke(
        "ingest",
        str(folder),
        "--labels",
        str(labels),
        "--api",
        e2e_service.base_url,
        "--wait",
        "--concurrency",
        "2",
    )
    assert first.exit_code == 0, first.output
    assert re.search(r"uploaded\s+3", first.stdout), first.stdout
    with Client(e2e_service.base_url) as client:
        stored = {s.name: s for s in client.list()}
    assert {n: s.label for n, s in stored.items()} == {"sphere": "round", "torus": "ring", "capsule": "pill"}
    assert {s.status for s in stored.values()} == {"ready"}

    second = invoke("ingest", str(folder), "--labels", str(labels), "--api", e2e_service.base_url)
    assert second.exit_code == 0, second.output
    assert re.search(r"uploaded\s+0", second.stdout), second.stdout
    assert re.search(r"skipped \(already stored\)\s+3", second.stdout), second.stdout
    with Client(e2e_service.base_url) as client:
        assert len(list(client.list())) == 3


def test_ingest_reports_failures_with_reasons_and_exits_non_zero(e2e_service, tmp_path: Path):
    folder = tmp_path / "mixed"
    write_mesh(folder, "sphere-again", "sphere", 0)  # same bytes as an earlier upload: a skip, not a failure
    (folder / "broken.off").write_text("OFF\nnot a mesh at all\n")
    result = invoke("ingest", str(folder), "--api", e2e_service.base_url)
    assert result.exit_code == 1, result.output
    assert "broken.off" in result.stdout and "422" in result.stdout, result.stdout


def test_search_json_parses_and_ranks_the_same_class_first(e2e_service, tmp_path: Path):
    query = write_mesh(tmp_path, "query", "torus", 2)
    result = invoke("search", str(query), "--json", "--top-k", "3", "--api", e2e_service.base_url)
    assert result.exit_code == 0, result.output
    body = json.loads(result.stdout)
    assert [m["rank"] for m in body["matches"]] == [1, 2, 3]
    assert body["matches"][0]["name"] == "torus"
    distances = [m["distance"] for m in body["matches"]]
    assert body["ranking"] == "fused" or distances == sorted(distances)  # fused: ordered by the fusion

    table = invoke("search", str(query), "--top-k", "2", "--api", e2e_service.base_url)
    assert table.exit_code == 0 and "torus" in table.stdout and "rank" in table.stdout


def test_status_shows_counts_and_health(e2e_service):
    result = invoke("status", "--api", e2e_service.base_url)
    assert result.exit_code == 0, result.output
    assert "ready" in result.stdout and "queue depth" in result.stdout


def test_unreachable_service_is_one_clear_line(tmp_path: Path):
    result = invoke("status", "--api", "http://127.0.0.1:9")
    assert result.exit_code == 2
    assert "cannot reach the service" in result.stderr


def wait_until_idle(client: Client, timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while any(s.status in ("queued", "processing") for s in client.list()):
        if time.monotonic() > deadline:
            raise AssertionError(f"shapes still pending after {timeout:.0f} s")
        time.sleep(0.5)


def test_client_round_trip(e2e_service, tmp_path: Path):
    path = write_mesh(tmp_path, "capsule-long", "capsule", 1, fmt="stl")
    with Client(e2e_service.base_url, timeout=120) as client:
        assert client.health().ok
        shape = client.upload(
            path, label="pill", name="long capsule", metadata={"source": "e2e"}, wait=True, timeout=180
        )
        assert shape.status == "ready", shape.error
        assert (shape.name, shape.label, shape.metadata) == ("long capsule", "pill", {"source": "e2e"})
        again = client.upload(path)
        assert again.duplicate and again.id == shape.id
        assert client.get(shape.id).sha256 == shape.sha256
        assert shape.id in {s.id for s in client.list(label="pill")}
        assert client.file(shape.id) == path.read_bytes()
        vertices, faces = client.mesh(shape.id)
        assert vertices.shape[1] == 3 and faces.shape[1] == 3 and faces.max() < len(vertices)

        # a query given as arrays (sent as PLY) and as bytes; the same class comes first. Other tests of this
        # module share the service: wait until nothing is pending, so both searches see the same library.
        wait_until_idle(client)
        query = procedural_mesh("capsule", 3)
        by_arrays = client.search((np.asarray(query.vertices), np.asarray(query.faces)), top_k=3)
        assert by_arrays.matches[0].label == "pill"
        by_bytes = client.search(
            trimesh.exchange.off.export_off(query).encode(), filename="q.off", top_k=3, explain=shape.id
        )
        # OFF text rounds the coordinates, so near-tied distances may swap; the class still comes first
        assert by_bytes.matches[0].label == "pill"
        assert len(by_bytes.matches) == len(by_arrays.matches) == min(3, by_arrays.database_size)
        assert len(by_bytes.explain["vertex_error"]) == len(by_bytes.explain["vertices"])
        similar = client.similar(shape.id, top_k=2)
        assert shape.id not in [m.shape_id for m in similar.matches]

        client.delete(shape.id)
        with pytest.raises(ApiError) as missing:
            client.get(shape.id)
        assert missing.value.status_code == 404 and missing.value.error == "NotFound"
        with pytest.raises(ApiError) as bad:
            client.upload(b"OFF\nnope\n", filename="bad.off")
        assert bad.value.status_code == 422 and bad.value.detail
