"""A search whose query fell apart: the query child keeps every piece when the service's params ask for pieces
(`robust` joins a holed query's pieces, ``bridge_share``; ``min_piece_share`` describes them alone), and the
response's query info reports them; a connected query, and every search under `paper`, answers as before.

Pieces described alone have no preset, so that path is checked by calling the query child's function in-process
with params that opt in, and once through the real HTTP layer with the service's params set to opt in.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import trimesh
from fastapi.testclient import TestClient

from app.main import create_app
from app.services.compute import describe_upload, validate_mesh
from app.services.queries import MAX_LISTED_PIECES
from app.store.index import ShapeIndex
from sparseshape import PRESETS, InvalidMeshError
from tests.api.test_explain_by_handle import UPLOAD_QUERY_KEYS
from tests.api.test_explain_by_handle import _ready_shape as ready_shape
from tests.core.test_bridging import banded, capsule

PIECES = replace(PRESETS["paper"], min_piece_share=0.02)
BRIDGED = PRESETS["robust"]  # bridge_share=0.1
PIECE_KEYS = ["vertices", "faces", "area_share", "used", "descriptors", "reason"]


def off_bytes(*specs: tuple[int, float]) -> bytes:
    """Separate icospheres ``(subdivisions, radius)`` along x, as one OFF file."""
    parts, x = [], 0.0
    for subdivisions, radius in specs:
        x += radius
        parts.append(trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius).apply_translation([x, 0, 0]))
        x += radius + 1.0
    exported = trimesh.util.concatenate(parts).export(file_type="off")
    return exported.encode() if isinstance(exported, str) else exported


TWO_PIECES = off_bytes((3, 1.0), (3, 0.8))
WITH_SPECK = off_bytes((3, 1.0), (3, 0.8), (1, 0.3))  # the speck: 5 % of the area, 42 vertices


def test_the_query_child_describes_every_piece_when_the_params_ask():
    described = describe_upload(WITH_SPECK, "off", PIECES)
    info = described.info.model_dump(mode="json")
    assert [p["used"] for p in info["pieces"]] == [True, True, False]
    assert all(list(p) == PIECE_KEYS for p in info["pieces"])
    assert info["pieces"][2]["vertices"] == 42 and "eigenpairs" in info["pieces"][2]["reason"]
    assert [p["reason"] for p in info["pieces"][:2]] == [None, None]
    assert info["descriptors"] == sum(p["descriptors"] for p in info["pieces"]) == 2 * 642
    assert sum(p["area_share"] for p in info["pieces"]) == pytest.approx(1.0, abs=1e-5)
    # the mesh kept for explain is every piece, and the descriptors' vertices index it
    assert info["vertices"] == len(described.vertices) == 2 * 642 + 42 and info["components_removed"] == 0
    assert described.kept_vertices.max() < len(described.vertices)
    assert "pieces" in info["timings"]


def test_without_pieces_the_query_child_keeps_the_largest_and_answers_as_before():
    described = describe_upload(TWO_PIECES, "off", PRESETS["paper"])
    info = described.info.model_dump(mode="json")
    assert list(info) == UPLOAD_QUERY_KEYS
    assert info["vertices"] == len(described.vertices) == 642 and info["components_removed"] == 1
    for params in (PIECES, BRIDGED):
        connected = describe_upload(off_bytes((3, 1.0)), "off", params).info.model_dump(mode="json")
        assert list(connected) == UPLOAD_QUERY_KEYS  # one piece: no pieces in the response


def test_robust_leaves_a_closed_piece_out_with_its_reason():
    # two whole spheres: no hole cut the second off, so there is no loop to join it by
    described = describe_upload(TWO_PIECES, "off", PRESETS["robust"])
    info = described.info.model_dump(mode="json")
    assert [p["used"] for p in info["pieces"]] == [True, False]
    assert "no boundary loop" in info["pieces"][1]["reason"] and info["pieces"][1]["descriptors"] == 0
    assert info["descriptors"] == info["pieces"][0]["descriptors"] == 642  # closed: no boundary to exclude


def banded_capsule_bytes() -> bytes:
    """A capsule with a band cut from its middle, as one OFF file: two pieces, each with one boundary loop."""
    mesh = banded(capsule())
    exported = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(file_type="off")
    return exported.encode() if isinstance(exported, str) else exported


def test_the_query_child_joins_a_holed_querys_pieces_when_the_params_ask():
    described = describe_upload(banded_capsule_bytes(), "off", BRIDGED)
    info = described.info.model_dump(mode="json")
    assert [(p["used"], p["reason"]) for p in info["pieces"]] == [(True, None), (True, None)]
    assert all(p["descriptors"] > 0 for p in info["pieces"])
    assert info["descriptors"] == sum(p["descriptors"] for p in info["pieces"])
    assert "bridging" in info["timings"]
    # the mesh kept for explain is the pieces as uploaded, not the tube between them
    assert info["vertices"] == len(described.vertices) == sum(p["vertices"] for p in info["pieces"])
    assert described.kept_vertices.max() < len(described.vertices)


def test_a_query_of_many_specks_lists_its_largest_pieces_and_counts_the_rest():
    described = describe_upload(off_bytes((3, 1.0), *[(0, 0.05)] * 100), "off", BRIDGED)
    info = described.info.model_dump(mode="json")
    assert len(info["pieces"]) == MAX_LISTED_PIECES and info["pieces_not_listed"] == 101 - MAX_LISTED_PIECES
    assert [p["used"] for p in info["pieces"]] == [True] + [False] * (MAX_LISTED_PIECES - 1)
    assert info["pieces"][0]["vertices"] == 642 and info["descriptors"] == 642
    assert "pieces_not_listed" not in describe_upload(WITH_SPECK, "off", PIECES).info.model_dump(mode="json")


def test_validate_mesh_checks_the_minimum_on_the_piece_describe_holds_to_it():
    assert validate_mesh(TWO_PIECES, "off") == {"n_vertices": 642, "n_faces": 1280}
    assert validate_mesh(TWO_PIECES, "off", None, "pieces") == {"n_vertices": 2 * 642, "n_faces": 2 * 1280}
    crumbs = off_bytes((0, 1.0), (0, 0.9))  # 24 vertices in all, 12 in the largest piece
    with pytest.raises(InvalidMeshError, match="largest piece has 12 vertices"):
        validate_mesh(crumbs, "off", None, "pieces")
    with pytest.raises(InvalidMeshError, match="^the mesh has 12 vertices"):
        validate_mesh(crumbs, "off")


@pytest.fixture(scope="module")
def pieces_client(make_settings):
    with TestClient(create_app(make_settings("sqlite"))) as client:
        services = client.app.state.services
        services.params = replace(services.params, min_piece_share=0.02, bridge_share=None)  # pieces alone
        services.index = ShapeIndex(services.engine, services.params.version, min_interval_s=0.0)
        ids = [ready_shape(services, i, "a") for i in (1, 2)]  # of the params version set above
        services.index.refresh(force=True)
        yield client, ids


def test_a_search_with_a_two_piece_query_reports_its_pieces(pieces_client):
    client, ids = pieces_client
    searched = client.post("/v1/search", files={"file": ("q.off", WITH_SPECK)}, data={"top_k": "2"})
    assert searched.status_code == 200, searched.text
    body = searched.json()
    assert sorted(m["shape_id"] for m in body["matches"]) == sorted(ids)
    query = body["query"]
    assert list(query) == [*UPLOAD_QUERY_KEYS[:-1], "pieces", "timings"]
    assert [(p["vertices"], p["used"]) for p in query["pieces"]] == [(642, True), (642, True), (42, False)]
    assert query["descriptors"] == 2 * 642

    explained = client.get(f"/v1/search/{body['query_handle']}/explain/{ids[0]}").json()
    errors = explained["vertex_error"]
    assert len(errors) == len(explained["vertices"]) == query["vertices"] == 2 * 642 + 42
    assert sum(e is not None for e in errors) == 2 * 642  # the unused speck has no error, like the boundary

    connected = client.post("/v1/search", files={"file": ("q.off", off_bytes((3, 1.0)))}, data={"top_k": "2"})
    assert list(connected.json()["query"]) == UPLOAD_QUERY_KEYS
