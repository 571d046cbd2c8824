"""Complete queries are ranked by eq. 9 fused with the HKS bag-of-features, Shape-DNA and the covariance of the
shape's descriptors; partial queries by eq. 9 fused with the covariance, shape distribution and the bag-of-features of
their capped surface (each to the nearer of a candidate's own and its partial version's); libraries with shapes stored
before the histogram existed, by eq. 9 alone; shapes stored before Shape-DNA or the covariance existed, by the
fusion without it. Through real HTTP (a live uvicorn and a worker), on SQLite.

The expected order is recomputed here from what the service stored: each shape's histogram, Shape-DNA and
covariance (``dictionaries.bof``, ``dictionaries.shape_dna``, ``dictionaries.covariance``), the query's own (the
same functions on the same cleaned mesh), and the eq. 9 distances the response reports.
"""

import time

import numpy as np
import sqlalchemy as sa

from app.services.compute import describe_upload
from app.store.models import utcnow
from sparseshape import describe_query, load_mesh
from sparseshape.bof import N_SHAPE_DNA, global_descriptors, l1_distances, partial_l1_distances, shape_dna_distances
from sparseshape.covariance import covariance_distances, covariance_length, log_covariance, partial_distances
from sparseshape.distribution import (
    N_BINS,
    angle_distance_histogram,
    distribution_distances,
    partial_distribution_distances,
)
from sparseshape.levels import as_stored
from sparseshape.ranking import PRESET_RANKINGS, fuse
from tests.conftest import SHAPE_CLASSES, mesh_bytes, procedural_mesh


def _with_a_hole(kind: str, variant: int) -> bytes:
    mesh = procedural_mesh(kind, variant)
    centre = mesh.vertices[0]
    keep = np.linalg.norm(mesh.triangles_center - centre, axis=1) > 0.35
    exported = mesh.submesh([np.flatnonzero(keep)], append=True).export(file_type="off")
    return exported.encode() if isinstance(exported, str) else exported


def _stored(engine: sa.Engine, column: str, dtype: type = np.float32) -> dict[int, np.ndarray | None]:
    with engine.connect() as connection:
        rows = connection.execute(sa.text(f"SELECT shape_id, {column} AS v FROM dictionaries")).all()
    return {int(r.shape_id): None if r.v is None else np.frombuffer(r.v, dtype=dtype) for r in rows}


def test_complete_queries_are_fused_and_partial_ones_raw(make_settings, live_service):
    settings = make_settings("sqlite")
    service = live_service(settings)
    ids = []
    for kind in SHAPE_CLASSES:
        for variant in (0, 1):
            response = service.upload(mesh_bytes(kind, variant), f"{kind}{variant}.off", label=kind)
            assert response.status_code == 202, response.text
            ids.append(response.json()["id"])
    # an open stored shape (a scan with a hole): a candidate of complete queries like any other, so it has its
    # global descriptors too; without them no complete query would be fused
    response = service.upload(_with_a_hole("sphere", 3), "open-sphere.off", label="sphere")
    assert response.status_code == 202, response.text
    ids.append(response.json()["id"])
    service.wait_status(ids, "ready", timeout=180)
    assert service.client.get(f"/v1/shapes/{ids[-1]}").json()["boundary_vertices_excluded"] > 0
    engine = sa.create_engine(settings.resolved_database_url)
    stored, dnas, covs = _stored(engine, "bof"), _stored(engine, "shape_dna"), _stored(engine, "covariance")
    assert all(stored[i] is not None and stored[i].shape == (64,) for i in ids)  # open or closed: all have one
    assert all(dnas[i] is not None and dnas[i].shape == (N_SHAPE_DNA,) for i in ids)
    params = settings.params()
    assert all(covs[i] is not None and covs[i].shape == (covariance_length(params.n_times),) for i in ids)
    distributions = _stored(engine, "distribution", np.uint8)
    assert all(distributions[i] is not None and distributions[i].shape == (N_BINS,) for i in ids)
    ranking = PRESET_RANKINGS["robust"]
    assert ranking.fusion > 0 and ranking.dna_fusion > 0 and ranking.covariance_fusion > 0
    assert ranking.distribution_fusion > 0
    assert ranking.partial_covariance_fusion > 0

    query = mesh_bytes("torus", 2)
    body = _search_all(service, query, len(ids))
    # no shape linked yet (`sparseshape relink`, tests/api/test_diffused_search.py): fused, not walked
    assert body["ranking"] == "fused" and "sparseshape relink" in body["ranking_reason"]
    order = [m["shape_id"] for m in body["matches"]]
    distances = np.array([m["distance"] for m in body["matches"]])
    query_mesh = load_mesh(query, "off")
    own = global_descriptors(query_mesh)
    own_cov = log_covariance(describe_query(query_mesh, params).descriptors)
    own_d2 = angle_distance_histogram(query_mesh.vertices, query_mesh.faces)
    bof = l1_distances(as_stored(own.histogram), as_stored(np.stack([stored[i] for i in order])))  # as levels
    dna = shape_dna_distances(own.shape_dna, np.stack([dnas[i] for i in order]))[0]
    cov = covariance_distances(own_cov, np.stack([covs[i] for i in order]))
    distribution = distribution_distances(own_d2, np.stack([distributions[i] for i in order]))
    also = [(dna, ranking.dna_fusion), (cov, ranking.covariance_fusion), (distribution, ranking.distribution_fusion)]
    fused = fuse(distances, bof, ranking.fusion, also=also, scale=ranking.fusion_scale)
    expected = np.array(order)[np.lexsort((order, fused))]
    assert order == expected.tolist()
    assert body["matches"][0]["label"] == "torus"

    similar = service.client.get(f"/v1/shapes/{ids[0]}/similar", params={"top_k": 3}).json()
    assert similar["ranking"] == "fused"

    # a partial query: fused with the covariance, shape distribution and the histogram of its capped surface, each to
    # the nearer of each candidate's own and its version's
    holed = _with_a_hole("sphere", 2)
    partial = _search_all(service, holed, len(ids))
    assert partial["query"]["boundary_vertices_excluded"] > 0
    assert partial["ranking"] == "fused" and partial["ranking_reason"] is None
    versions = _stored(engine, "version_covariance")
    assert all(versions[i] is not None and versions[i].shape == covs[i].shape for i in ids)  # each has a version
    version_distributions = _stored(engine, "version_distribution", np.uint8)
    assert all(version_distributions[i] is not None and version_distributions[i].shape == (N_BINS,) for i in ids)
    version_bofs = _stored(engine, "version_bof")
    assert all(version_bofs[i] is not None and version_bofs[i].shape == (64,) for i in ids)
    order = [m["shape_id"] for m in partial["matches"]]
    distances = np.array([m["distance"] for m in partial["matches"]])
    described = describe_upload(holed, "off", params)
    cov = partial_distances(described.covariance, np.stack([covs[i] for i in order]),
                            np.stack([versions[i] for i in order]))
    distribution = partial_distribution_distances(described.distribution, np.stack([distributions[i] for i in order]),
                              np.stack([version_distributions[i] for i in order]))
    capped = describe_query(load_mesh(holed, "off"), params).capped_features
    assert described.bof is not None and np.array_equal(described.bof, as_stored(capped.histogram))
    bof = partial_l1_distances(described.bof, as_stored(np.stack([stored[i] for i in order])),
                               as_stored(np.stack([version_bofs[i] for i in order])))
    also = [(distribution, ranking.partial_distribution_fusion), (bof, ranking.partial_bof_fusion)]
    fused = fuse(distances, cov, ranking.partial_covariance_fusion, also=also, scale=ranking.fusion_scale)
    assert order == np.array(order)[np.lexsort((order, fused))].tolist()
    without_bof = fuse(distances, cov, ranking.partial_covariance_fusion, also=also[:1], scale=ranking.fusion_scale)
    assert not np.allclose(fused, without_bof)  # the histogram's row counted

    # a shape stored before Shape-DNA: the complete query is fused without it (the rest a quarter each), and says
    # why; then one stored before the covariance too (a third each), then before the shape distribution too: eq. 9 and
    # the histogram a half each, robust's first fusion
    for column, shape_id, expected_weights, wanted in (("shape_dna", ids[2], (0.25, 0.25, 0.25), "Shape-DNA"),
                                                       ("covariance", ids[3], (1 / 3, 0, 1 / 3), "covariance"),
                                                       ("distribution", ids[4], (0.5, 0, 0), "shape distribution")):
        with engine.begin() as connection:
            connection.execute(sa.text(f"UPDATE dictionaries SET {column} = NULL WHERE shape_id = :id"),
                               {"id": shape_id})
            touch = sa.text("UPDATE shapes SET updated_at = :now WHERE id = :id")  # so that the index re-reads it
            connection.execute(touch, {"id": shape_id, "now": utcnow()})
        deadline = time.monotonic() + 10
        while wanted not in ((body := _search_all(service, query, len(ids)))["ranking_reason"] or ""):
            assert time.monotonic() < deadline, "the index did not pick up the change"
            time.sleep(0.2)
        assert body["ranking"] == "fused" and "reindex" in body["ranking_reason"]
        order = [m["shape_id"] for m in body["matches"]]
        distances = np.array([m["distance"] for m in body["matches"]])
        bof = l1_distances(as_stored(own.histogram), as_stored(np.stack([stored[i] for i in order])))
        bof_weight, cov_weight, d2_weight = expected_weights
        also = []
        if cov_weight:
            also.append((covariance_distances(own_cov, np.stack([covs[i] for i in order])), cov_weight))
        if d2_weight:
            also.append((distribution_distances(own_d2, np.stack([distributions[i] for i in order])), d2_weight))
        fused = fuse(distances, bof, bof_weight, also=also, scale=ranking.fusion_scale)
        assert order == np.array(order)[np.lexsort((order, fused))].tolist()

    # a shape stored before the histogram too: the complete query falls back to eq. 9, and says why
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


def test_shape_dna_and_the_covariance_decide_between_candidates_that_eq9_and_the_histogram_tie():
    """The ranking step alone: candidates equal in eq. 9 and in bag-of-features distance are told apart by
    Shape-DNA, and by the covariance; without one of them for some candidate the fusion leaves it out and says
    so."""
    from types import SimpleNamespace

    from app.services.queries import QueryInfo
    from app.services.search import QueryGlobals, _ranking_scores
    from app.store.index import IndexSnapshot, no_links

    n = 3
    histograms = np.full((n, 64), 255, dtype=np.uint8)  # flat, as levels (sparseshape.levels)
    weyl = (4 * np.pi * np.arange(1, N_SHAPE_DNA + 1)).astype(np.float32)
    dnas = np.stack([weyl * 1.5, weyl * 1.01, weyl * 2.0])  # the query's is weyl: candidate 1 is nearest
    covariances = np.zeros((n, covariance_length(10)), np.float32)
    covariances[:, 0] = [0.5, 0.5, 0.1]  # the query's is 0: candidate 2 is nearest
    candidates = IndexSnapshot(
        np.arange(1, n + 1), np.zeros((n, 10, 12), np.float32), np.array(["a"] * n, dtype=object),
        np.zeros(n, bool), histograms, histograms.copy(), dnas, covariances, covariances.copy(),
        np.full((n, N_BINS), 7, np.uint8), np.full((n, N_BINS), 7, np.uint8), *no_links(n),
    )
    distances = np.array([0.1, 0.1, 0.1])
    services = SimpleNamespace(params=SimpleNamespace(preset="robust"))
    query = QueryInfo(vertices=10, faces=16, descriptors=10, boundary_vertices_excluded=0, components_removed=0,
                      area=1.0)
    own_cov = np.zeros(covariance_length(10), np.float32)

    def rank(query_covariance=own_cov):
        own = QueryGlobals(np.full(64, 1 / 64), weyl, query_covariance, candidates.distribution[0])
        return _ranking_scores(services, candidates, distances, np.arange(n), query, own)

    scores, ranking, reason = rank()
    assert ranking == "fused" and "relink" in reason  # none linked: not walked
    without_covariance, _, reason = rank(query_covariance=None)  # none for the query: Shape-DNA decides
    assert "covariance" in reason and int(np.argmin(without_covariance)) == 1
    assert not np.allclose(scores, without_covariance)  # the covariance counted when there was one
    candidates.shape_dna[1] = np.nan
    scores, ranking, reason = rank()  # no Shape-DNA for candidate 1: the covariance decides
    assert ranking == "fused" and "Shape-DNA" in reason and int(np.argmin(scores)) == 2
    scores, _, reason = rank(query_covariance=None)  # neither: nothing tells them apart
    assert "Shape-DNA or a descriptor covariance" in reason and np.allclose(scores, scores[0])
    candidates.distribution[2] = 0  # candidate 2 stored before the shape distribution: fused without it, and said so
    _, ranking, reason = rank()
    assert ranking == "fused" and "shape distribution" in reason
    too_small = _ranking_scores(services, candidates, distances, np.arange(n), query, QueryGlobals())
    assert too_small[1] == "raw" and "10 vertices, fewer than the 32" in too_small[2]  # it says why
    stored = query.model_copy(update={"shape_id": 7})  # /similar of a shape stored before they existed
    without_own = _ranking_scores(services, candidates, distances, np.arange(n), stored, QueryGlobals())
    assert without_own[1] == "raw" and "reindex" in without_own[2]


def test_a_partial_query_is_fused_with_the_nearer_of_each_candidates_own_and_version_covariance():
    """The ranking step alone, for a query with a boundary: candidates equal in eq. 9 are told apart by the
    covariance, each by the nearer of its own and its partial version's; a candidate without the version's is
    compared by its own (and the reason says so); one without any covariance leaves the query raw."""
    from types import SimpleNamespace

    from app.services.queries import QueryInfo
    from app.services.search import QueryGlobals, _ranking_scores
    from app.store.index import IndexSnapshot, no_links

    n, length = 3, covariance_length(10)
    own = np.zeros((n, length), np.float16)
    own[:, 0] = [0.9, 0.5, 0.3]  # the query's is 0: by their own, candidate 2 is nearest
    versions = own.copy()
    versions[0, 0] = 0.1  # candidate 0's version is nearer still
    candidates = IndexSnapshot(
        np.arange(1, n + 1), np.zeros((n, 10, 12), np.float32), np.array(["a"] * n, dtype=object),
        np.zeros(n, bool), np.full((n, 64), 255, np.uint8), np.full((n, 64), 255, np.uint8),
        np.ones((n, N_SHAPE_DNA), np.float32), own, versions, np.full((n, N_BINS), 7, np.uint8),
        np.full((n, N_BINS), 7, np.uint8), *no_links(n),
    )
    distances = np.array([0.1, 0.1, 0.1])
    services = SimpleNamespace(params=SimpleNamespace(preset="robust"))
    query = QueryInfo(vertices=10, faces=16, descriptors=10, boundary_vertices_excluded=4, components_removed=0,
                      area=1.0)
    query_distribution = np.full(N_BINS, 7, np.uint8)  # every candidate's: the shape distribution ties them

    def rank(query_covariance=np.zeros(length, np.float32), distribution=query_distribution, bof=np.full(64, 1 / 64)):
        return _ranking_scores(services, candidates, distances, np.arange(n), query,
                               QueryGlobals(bof=bof, covariance=query_covariance, distribution=distribution))

    scores, ranking, reason = rank()
    assert ranking == "fused" and reason is None and int(np.argmin(scores)) == 0
    candidates.version_covariance[0] = np.nan  # stored before the version's covariance: by its own
    scores, ranking, reason = rank()
    assert ranking == "fused" and "partial version" in reason and int(np.argmin(scores)) == 2
    # the shape distribution tells them apart too: candidate 1's version is the query's, the others' are far
    candidates.version_distribution[[0, 2]] = np.eye(N_BINS, dtype=np.uint8)[0] * 255
    candidates.distribution[[0, 2]] = np.eye(N_BINS, dtype=np.uint8)[0] * 255
    scores, ranking, reason = rank(query_covariance=None)  # no covariance for the query: the distribution alone decides
    assert ranking == "fused" and "covariance" in reason and int(np.argmin(scores)) == 1
    candidates.version_distribution[1] = 0  # stored before the version's: by its own (the same as the query's)
    scores, ranking, reason = rank(query_covariance=None)
    assert "partial version's shape distribution" in reason and int(np.argmin(scores)) == 1
    scores, ranking, reason = rank(query_covariance=None, distribution=None, bof=None)
    assert ranking == "raw" and "covariance" in reason and "shape distribution" in reason and "capped surface" in reason
    candidates.covariance[1] = np.nan
    scores, ranking, reason = rank(distribution=None, bof=None)
    assert ranking == "raw" and "reindex" in reason


def test_a_partial_query_is_fused_with_the_bag_of_features_of_the_nearer_version():
    """Candidates equal in eq. 9, the covariance and shape distribution are told apart by the bag-of-features of the
    query's capped surface, each by the nearer of its own histogram and its partial version's; a candidate without the
    version's is compared by its own and the reason says so; a query without one (a stored shape's partial
    /similar) is fused without it."""
    from types import SimpleNamespace

    from app.services.queries import QueryInfo
    from app.services.search import QueryGlobals, _ranking_scores
    from app.store.index import IndexSnapshot, no_links
    from sparseshape.levels import as_stored, histogram_levels

    n, length = 3, covariance_length(10)
    rng = np.random.default_rng(3)
    words = rng.dirichlet(np.ones(64), size=4)  # the query's histogram is words[0]
    own = histogram_levels(words[[1, 2, 3]])
    versions = own.copy()
    versions[2] = histogram_levels(words[0] * 0.9 + words[3] * 0.1)  # candidate 2's version is the nearest
    candidates = IndexSnapshot(
        np.arange(1, n + 1), np.zeros((n, 10, 12), np.float32), np.array(["a"] * n, dtype=object),
        np.zeros(n, bool), own, versions, np.ones((n, N_SHAPE_DNA), np.float32),
        np.zeros((n, length), np.float16), np.zeros((n, length), np.float16), np.full((n, N_BINS), 7, np.uint8),
        np.full((n, N_BINS), 7, np.uint8), *no_links(n),
    )
    services = SimpleNamespace(params=SimpleNamespace(preset="robust"))
    query = QueryInfo(vertices=10, faces=16, descriptors=10, boundary_vertices_excluded=4, components_removed=0,
                      area=1.0)

    def rank(bof):
        own = QueryGlobals(bof=bof, covariance=np.zeros(length, np.float32), distribution=np.full(N_BINS, 7, np.uint8))
        return _ranking_scores(services, candidates, np.array([0.1, 0.1, 0.1]), np.arange(n), query, own)

    scores, ranking, reason = rank(as_stored(words[0]))
    assert ranking == "fused" and reason is None and int(np.argmin(scores)) == 2
    by_own = np.abs(as_stored(words[[1, 2, 3]]) - as_stored(words[0])).sum(axis=1)
    candidates.version_bof[2] = 0  # stored before the version's histogram: by its own
    scores, _, reason = rank(as_stored(words[0]))
    assert "partial version's bag-of-features" in reason and int(np.argmin(scores)) == int(np.argmin(by_own))
    scores, ranking, reason = rank(None)  # a partial /similar: fused without it
    assert ranking == "fused" and "capped surface" in reason and np.allclose(scores, scores[0])

