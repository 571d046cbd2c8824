"""Complete queries under the robust preset are re-ranked by a walk over the library's neighbour links, which
`sparseshape relink` stores: each shape's nearest others under its own /similar ranking. Through real HTTP (a live
uvicorn and a worker) and the real CLI, on SQLite and PostgreSQL.

The expected order is recomputed here from what the service stored and reported: the fused order of each shape's
/similar before the relink (its links must be that order's first shapes), and the upload's fused scores from the
stored global descriptors walked over the stored links by the core's `diffused` (the evaluation's function).
"""

import time

import numpy as np
import sqlalchemy as sa

from sparseshape import describe_query, load_mesh
from sparseshape.bof import global_descriptors, l1_distances, shape_dna_distances
from sparseshape.covariance import covariance_distances, log_covariance
from sparseshape.distribution import angle_distance_histogram, distribution_distances
from sparseshape.levels import as_stored
from sparseshape.ranking import PRESET_RANKINGS, affinity_levels, diffused, fuse, links_graph
from tests.api.test_fused_search import _stored
from tests.conftest import mesh_bytes
from tests.reliability.test_backup import cli

RANKING = PRESET_RANKINGS["robust"]


def _links(engine: sa.Engine) -> dict[int, tuple[list[int], np.ndarray] | None]:
    out: dict[int, tuple[list[int], np.ndarray] | None] = {}
    for shape_id, blob in _stored(engine, "links", np.uint8).items():
        if blob is None:
            out[shape_id] = None
            continue
        k = blob.size // 12
        raw = blob.tobytes()
        out[shape_id] = (np.frombuffer(raw, np.int64, count=k).tolist(), np.frombuffer(raw, np.float32, offset=8 * k))
    return out


def _search(service, data: bytes, n: int) -> dict:  # type: ignore[no-untyped-def]
    response = service.search(data, top_k=n)
    assert response.status_code == 200, response.text
    return response.json()


def test_relink_stores_each_shapes_nearest_and_complete_queries_walk_them(backend, make_settings, live_service):
    settings = make_settings(backend)
    service = live_service(settings)
    ids = service.upload_classes((0, 1, 2))
    n, k = len(ids), RANKING.diffusion
    assert k == 5

    # not linked yet: fused, and the reason says what to run
    fused_orders = {}
    for shape_id in ids:
        similar = service.client.get(f"/v1/shapes/{shape_id}/similar", params={"top_k": n - 1}).json()
        assert similar["ranking"] == "fused" and "sparseshape relink" in similar["ranking_reason"]
        fused_orders[shape_id] = [m["shape_id"] for m in similar["matches"]]

    done = cli(settings, "relink")
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"{n} shape(s) linked" in done.stdout
    engine = sa.create_engine(settings.resolved_database_url)
    links = _links(engine)
    for shape_id in ids:  # each shape's links: the first k of its own fused /similar order, strongest first
        linked = links[shape_id]
        assert linked is not None
        neighbours, affinities = linked
        assert neighbours == fused_orders[shape_id][:k]
        assert affinities[0] == 1.0 and np.all(np.diff(affinities) <= 0) and np.all(affinities > 0)
    again = cli(settings, "relink")  # resumable: nothing left to link
    assert again.returncode == 0 and "0 shape(s) linked" in again.stdout

    query = mesh_bytes("torus", 3)
    deadline = time.monotonic() + 10
    while (body := _search(service, query, n))["ranking"] != "diffused":  # the index reads the links at a poll
        assert time.monotonic() < deadline, "the index did not pick up the links"
        time.sleep(0.2)
    assert body["ranking_reason"] is None
    order = [m["shape_id"] for m in body["matches"]]
    distances = np.array([m["distance"] for m in body["matches"]])
    params = settings.params()
    mesh = load_mesh(query, "off")
    own = global_descriptors(mesh)
    stored = {c: _stored(engine, c) for c in ("bof", "shape_dna", "covariance")}
    distributions = _stored(engine, "distribution", np.uint8)
    also = [
        (shape_dna_distances(own.shape_dna, np.stack([stored["shape_dna"][i] for i in order]))[0], RANKING.dna_fusion),
        (covariance_distances(log_covariance(describe_query(mesh, params).descriptors),
                              np.stack([stored["covariance"][i] for i in order])), RANKING.covariance_fusion),
        (distribution_distances(angle_distance_histogram(mesh.vertices, mesh.faces),
                                np.stack([distributions[i] for i in order])), RANKING.distribution_fusion),
    ]
    bof = l1_distances(as_stored(own.histogram), as_stored(np.stack([stored["bof"][i] for i in order])))  # levels
    fused = fuse(distances, bof, RANKING.fusion, also=also, scale=RANKING.fusion_scale)
    at = {shape_id: position for position, shape_id in enumerate(order)}
    neighbours = np.array([[at[j] for j in links[i][0]] for i in order])
    affinities = affinity_levels(np.stack([links[i][1] for i in order])) / 255  # as the index holds them
    walked = diffused(fused, links_graph(neighbours, affinities), k, RANKING.diffusion_alpha, RANKING.diffusion_blend)
    assert order == np.array(order)[np.lexsort((order, walked))].tolist()

    # a shape stored after the relink: ranked by its fused rank alone, and the reason names it
    response = service.upload(mesh_bytes("sphere", 3), "sphere3.off", label="sphere")
    assert response.status_code == 202, response.text
    service.wait_status([response.json()["id"]], "ready", timeout=120)
    deadline = time.monotonic() + 10
    while len((body := _search(service, query, n + 1))["matches"]) != n + 1 or body["ranking_reason"] is None:
        assert time.monotonic() < deadline, "the index did not pick up the new shape"
        time.sleep(0.2)
    assert body["ranking"] == "diffused" and f"1 of the {n + 1} candidates are not linked" in body["ranking_reason"]
    assert "sparseshape_index_unlinked 1.0" in service.client.get("/metrics").text  # what an operator watches
    engine.dispose()


def test_the_api_links_new_shapes_by_itself(make_settings, live_service):
    """SPARSESHAPE_RELINK_INTERVAL_S (on by default, off in the other tests): no relink to run."""
    settings = make_settings("sqlite", relink_interval_s=0.3)
    service = live_service(settings)
    ids = service.upload_classes((0, 1))
    query = mesh_bytes("capsule", 3)
    deadline = time.monotonic() + 30
    while (body := _search(service, query, len(ids)))["ranking_reason"] is not None or len(body["matches"]) < 6:
        assert time.monotonic() < deadline, f"not linked in time: {body['ranking_reason']}"
        time.sleep(0.3)
    assert body["ranking"] == "diffused"
    engine = sa.create_engine(settings.resolved_database_url)
    links = _links(engine)
    engine.dispose()
    # each linked to the shapes stored when it was (all of them once the library grew by a quarter)
    assert all(links[i] is not None and 1 <= len(links[i][0]) <= RANKING.diffusion for i in ids)


def test_the_linker_links_new_shapes_and_all_of_them_again_each_time_the_library_doubles(monkeypatch):
    """`Linker.step`'s policy alone: which passes it asks `relink` for as a library grows."""
    from types import SimpleNamespace

    from app.services import links

    calls = []
    monkeypatch.setattr(links, "relink", lambda services, everything, batch, stop: calls.append(everything)
                        or links.RelinkReport(0, 0))
    state = SimpleNamespace(size=0, linked=np.zeros(0, dtype=bool))
    services = SimpleNamespace(index=SimpleNamespace(snapshot=lambda: state),
                               settings=SimpleNamespace(relink_all_up_to=8))
    linker = links.Linker(services)

    def grow(size, linked):
        state.size, state.linked = size, np.arange(size) < linked
        return linker.step()

    grow(0, 0)
    assert calls == []  # an empty library: nothing
    grow(2, 0)
    assert calls == [False] and linker.full_size == 2  # the first shapes: linked as new ones
    grow(3, 2)
    grow(3, 3)  # all linked, not doubled: nothing to do
    assert calls == [False, False]
    grow(4, 3)
    assert calls == [False, False, True] and linker.full_size == 4  # doubled since 2: every shape again
    grow(9, 4)
    assert calls[-1] is False and linker.full_size == 4  # doubled, but above relink_all_up_to: the new ones only
    restarted = links.Linker(services)  # an API started on a linked library takes it as the last full pass
    state.size, state.linked = 9, np.ones(9, dtype=bool)
    restarted.step()
    assert restarted.full_size == 9 and calls[-1] is False and len(calls) == 4
