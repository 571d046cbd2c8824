"""Complete queries are ranked by eq. 9 fused with the HKS bag-of-features; partial queries, and libraries with shapes
stored before the histogram existed, by eq. 9 alone. Through real HTTP (a live uvicorn and a worker), on SQLite.

The expected order is recomputed here from what the service stored: each shape's histogram (``dictionaries.bof``),
the query's own (the same function on the same cleaned mesh), and the eq. 9 distances the response reports.
"""

import time

import numpy as np
import sqlalchemy as sa

from app.store.models import utcnow
from sparseshape import load_mesh
from sparseshape.bof import global_features, l1_distances
from sparseshape.ranking import fuse
from tests.conftest import SHAPE_CLASSES, mesh_bytes, procedural_mesh


def _with_a_hole(kind: str, variant: int) -> bytes:
    mesh = procedural_mesh(kind, variant)
    centre = mesh.vertices[0]
    keep = np.linalg.norm(mesh.triangles_center - centre, axis=1) > 0.35
    exported = mesh.submesh([np.flatnonzero(keep)], append=True).export(file_type="off")
    return exported.encode() if isinstance(exported, str) else exported


def _stored_histograms(engine: sa.Engine) -> dict[int, np.ndarray | None]:
    with engine.connect() as connection:
        rows = connection.execute(sa.text("SELECT shape_id, bof FROM dictionaries")).all()
    return {int(r.shape_id): None if r.bof is None else np.frombuffer(r.bof, dtype=np.float32) for r in rows}


def test_complete_queries_are_fused_and_partial_ones_raw(make_settings, live_service):
    settings = make_settings("sqlite")
    service = live_service(settings)
    ids = []
    for kind in SHAPE_CLASSES:
        for variant in (0, 1):
            response = service.upload(mesh_bytes(kind, variant), f"{kind}{variant}.off", label=kind)
            assert response.status_code == 202, response.text
            ids.append(response.json()["id"])
    service.wait_status(ids, "ready", timeout=180)
    engine = sa.create_engine(settings.resolved_database_url)
    stored = _stored_histograms(engine)
    assert all(stored[i] is not None and stored[i].shape == (64,) for i in ids)  # closed shapes: all have one

    query = mesh_bytes("torus", 2)
    body = _search_all(service, query, len(ids))
    assert body["ranking"] == "fused" and body["ranking_reason"] is None
    order = [m["shape_id"] for m in body["matches"]]
    distances = np.array([m["distance"] for m in body["matches"]])
    own = global_features(load_mesh(query, "off"))
    fused = fuse(distances, l1_distances(own, np.stack([stored[i] for i in order])), 0.5)
    expected = np.array(order)[np.lexsort((order, fused))]
    assert order == expected.tolist()
    assert body["matches"][0]["label"] == "torus"

    similar = service.client.get(f"/v1/shapes/{ids[0]}/similar", params={"top_k": 3}).json()
    assert similar["ranking"] == "fused"

    partial = _search_all(service, _with_a_hole("sphere", 2), len(ids))
    assert partial["query"]["boundary_vertices_excluded"] > 0
    assert partial["ranking"] == "raw" and "boundary" in partial["ranking_reason"]
    raw = [m["distance"] for m in partial["matches"]]
    assert raw == sorted(raw)

    # a shape stored before the column (no histogram): the complete query falls back to eq. 9, and says why
    with engine.begin() as connection:
        connection.execute(sa.text("UPDATE dictionaries SET bof = NULL WHERE shape_id = :id"), {"id": ids[1]})
        touch = sa.text("UPDATE shapes SET updated_at = :now WHERE id = :id")  # so that the index re-reads it
        connection.execute(touch, {"id": ids[1], "now": utcnow()})
    engine.dispose()
    deadline = time.monotonic() + 10
    while (body := _search_all(service, query, len(ids)))["ranking"] == "fused":
        assert time.monotonic() < deadline, "the index did not pick up the change"
        time.sleep(0.2)
    assert body["ranking"] == "raw" and "reindex" in body["ranking_reason"]
    raw = [m["distance"] for m in body["matches"]]
    assert raw == sorted(raw)


def _search_all(service, data: bytes, n: int) -> dict:
    response = service.search(data, top_k=n)
    assert response.status_code == 200, response.text
    body = response.json()
    assert len(body["matches"]) == n
    return body
