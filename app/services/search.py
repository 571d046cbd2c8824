"""Searches: rank the index against a query (an uploaded mesh, or a stored shape), and explain one match.

Describing an upload runs in a query child; scoring runs here, in the caller's thread, one call at a time
(``app.services.compute``). A search by upload keeps its description under a handle (``app.services.queries``)
so that a match can be explained later by ``explain_kept_query`` at the cost of one dictionary's scoring.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.errors import Conflict, NotFound, ServiceUnavailable
from app.mesh_files import check_mesh_file
from app.services import compute
from app.services.container import Services
from app.services.queries import DescribedQuery, QueryInfo
from app.store.index import IndexSnapshot
from app.store.models import Shape, ShapeStatus
from app.store.repositories import ShapeRepository
from sparseshape import similarity
from sparseshape.bof import MIN_SHAPE_DNA_VERTICES, l1_distances, partial_l1_distances, shape_dna_distances
from sparseshape.covariance import covariance_distances, partial_distances
from sparseshape.distribution import distribution_distances, partial_distribution_distances
from sparseshape.levels import level_histograms
from sparseshape.ranking import PRESET_RANKINGS, Ranking, diffused, fuse, links_graph, without

EXPIRED = "the query expired; search again"
EXPLAIN_TOP = "top"  # search_upload's explain: the best match
# what a ranking reason says of shapes not linked yet (`app.services.links`)
LINKED_SOON = "the API links new shapes every SPARSESHAPE_RELINK_INTERVAL_S seconds, `sparseshape relink` at once"


@dataclass(frozen=True)
class RankedShape:
    rank: int
    shape_id: int
    name: str
    label: str | None
    distance: float
    has_thumbnail: bool


@dataclass(frozen=True)
class Explanation:
    """Each query vertex's reconstruction error under one shape's dictionary (paper eq. 8).

    vertices : ndarray of shape (V, 3) -- the cleaned query mesh; faces : ndarray of shape (F, 3)
    vertex_error : ndarray of shape (V,), float64 -- NaN where no descriptor was kept (boundary and its ring)
    """

    shape_id: int
    vertices: np.ndarray
    faces: np.ndarray
    vertex_error: np.ndarray


@dataclass
class SearchResult:
    matches: list[RankedShape]
    query: QueryInfo
    database_size: int
    params_version: str
    timing_ms: dict[str, float]
    explain: Explanation | None = None
    query_handle: str | None = None
    # "fused" (eq. 9 with the global descriptors, `_ranking_scores`), "diffused" (fused, then walked over the
    # library's neighbour links) or "raw" (eq. 9 alone)
    ranking: str = "raw"
    ranking_reason: str | None = None  # why a query was ranked with less than its preset uses


def search_upload(
    services: Services,
    *,
    data: bytes,
    filename: str,
    top_k: int,
    label: str | None,
    explain: int | str | None,
    started: float | None = None,
) -> SearchResult:
    """Rank the searchable shapes (with ``label``, if given) by the mean reconstruction error of the uploaded
    query's descriptors (eq. 9); with ``explain`` (a shape id, or ``EXPLAIN_TOP``: the best match, if any), its
    per-vertex errors too.

    ``top_k`` and ``label`` are validated form values, ``filename`` harmless. The description is kept under the
    result's ``query_handle`` (None when it is too large to keep). ``NotFound`` when ``explain`` is not
    searchable, checked before the mesh is described. ``started`` (``time.perf_counter()``, default now) is when
    the request began: ``timing_ms["total"]`` counts from it.
    """
    started = time.perf_counter() if started is None else started
    fmt = check_mesh_file(filename, data, services.limits)
    full = services.index.refresh()
    explain_dictionary = None
    if isinstance(explain, int):
        full, explain_dictionary = _searchable_dictionary(services, full, explain)
    candidates = full.select(label=label or None)
    described: DescribedQuery = services.pool.run(
        compute.describe_upload, data, fmt, services.params, services.limits
    )
    distances, score_s = _score(
        services, full, candidates, described.descriptors, top_k, label or None,
        complete=described.info.boundary_vertices_excluded == 0,
    )
    explained = None
    if isinstance(explain, int) and explain_dictionary is not None:
        explained = _explain(services, described, explain, explain_dictionary)
    own = QueryGlobals(described.bof, described.shape_dna, described.covariance, described.distribution)
    result = _rank(
        services, candidates, distances, described.describe_s, score_s, top_k, described.info, started, own=own
    )
    if explain == EXPLAIN_TOP and result.matches:  # the best match is known only now
        best = result.matches[0].shape_id
        explained = _explain(services, described, best, candidates.dictionaries[candidates.position(best)])
    result.explain = explained
    result.query_handle = services.queries.put(described)
    return result


def search_similar(
    services: Services,
    session: Session,
    *,
    shape_id: int,
    top_k: int,
    label: str | None,
    started: float | None = None,
) -> SearchResult:
    """The same ranking with a stored shape's own descriptors as the query, the shape itself left out.

    ``NotFound`` for an unknown shape, ``Conflict`` for one that is not ready. The session is closed before
    scoring (no connection is held while the scorer is busy). ``started`` as for ``search_upload``.
    """
    started = time.perf_counter() if started is None else started
    similar = stored_query(services, session, shape_id, top_k, label)
    return _rank(services, similar.candidates, similar.distances, 0.0, similar.score_s, top_k, similar.info,
                 started, exclude_id=shape_id, own=similar.own)


@dataclass(frozen=True)
class StoredQuery:
    """A stored shape scored as a query (`stored_query`): what /similar ranks, and `app.services.links` links."""

    candidates: IndexSnapshot
    distances: np.ndarray
    score_s: float
    info: QueryInfo
    own: QueryGlobals


def stored_query(
    services: Services, session: Session, shape_id: int, top_k: int, label: str | None = None
) -> StoredQuery:
    """A stored shape's own descriptors scored against the index (with ``label``) for a top-``top_k`` of the
    others; ``NotFound`` for an unknown shape, ``Conflict`` for one that is not ready. Closes the session."""
    shape = ShapeRepository(session).get(shape_id)
    if shape is None:
        raise NotFound(f"shape {shape_id} not found")
    if shape.status != ShapeStatus.READY or not shape.descriptors_key:
        raise Conflict(f"shape {shape_id} is {shape.status}, not ready")
    descriptors = services.blobs.get_arrays(shape.descriptors_key)["descriptors"]
    info = QueryInfo.of_shape(shape, int(descriptors.shape[0]))
    complete = shape.boundary_vertices_excluded == 0
    session.close()
    # scored against the shape itself too, then left out of the ranking: excluding it first would copy the
    # whole index (46 MB at 100k shapes) for one row
    snapshot = services.index.refresh()
    candidates = snapshot.select(label=label or None)
    # top_k + 1: the shape itself is among the candidates and is dropped in _rank
    distances, score_s = _score(services, snapshot, candidates, descriptors, top_k + 1, label or None, complete)
    at = snapshot.position(shape_id)  # its stored histogram, also when another label leaves it out
    own = QueryGlobals()
    if at is not None:  # the covariance and shape distribution for partial queries too
        # a stored shape's histogram is of its surface as it is: none for its partial /similar (a partial
        # query's is of its capped surface)
        own = QueryGlobals(level_histograms(snapshot.bof[at]) if complete else None,
                           snapshot.shape_dna[at] if complete else None,
                           snapshot.covariance[at], snapshot.distribution[at])
    return StoredQuery(candidates, distances, score_s, info, own)


def explain_kept_query(services: Services, *, handle: str, shape_id: int) -> Explanation:
    """A kept query (``SearchResult.query_handle``) explained by one shape: no upload, no describe.

    ``NotFound`` when the handle is unknown to this process (expired, evicted, or made by another API process:
    search again with ``explain``), or when the shape is not searchable.
    """
    described = services.queries.get(handle)
    if described is None:
        raise NotFound(EXPIRED)
    _, dictionary = _searchable_dictionary(services, services.index.refresh(), shape_id)
    return _explain(services, described, shape_id, dictionary)


def _score(
    services: Services,
    snapshot: IndexSnapshot,
    candidates: IndexSnapshot,
    descriptors: np.ndarray,
    k: int,
    label: str | None,
    complete: bool,
) -> tuple[np.ndarray, float]:
    """Distances (S,) of ``candidates`` (``snapshot`` with ``label``) for a top-``k``, +inf where a row is not a
    candidate, and the seconds it took: in this process (`compute.Scorer`), or on the shard actors
    (``SPARSESHAPE_SCORING=ray``, `app.services.shards`), which give the same distances at the same rows. A
    query that the preset would fuse (``complete``) gets every scored row's distance from the shards, since the
    fusion standardises over all of them (`_ranking_scores`)."""
    if services.shards is None:
        return services.scorer.score(candidates.dictionaries, descriptors, services.params.sparsity, k)
    ranking = PRESET_RANKINGS[services.params.preset]
    return services.shards.score(
        snapshot, candidates, descriptors, services.params.sparsity, k, label=label,
        params=services.scorer.cascade, keep_all=ranking.fuses(has_boundary=not complete),
    )


def _searchable_dictionary(
    services: Services, snapshot: IndexSnapshot, shape_id: int
) -> tuple[IndexSnapshot, np.ndarray]:
    """The shape's dictionary (d, K) and the snapshot it was found in (refreshed once if needed)."""
    position = snapshot.position(shape_id)
    if position is None:  # it may have become ready since the last (rate-limited) refresh
        snapshot = services.index.refresh(force=True)
        position = snapshot.position(shape_id)
    if position is None:
        raise NotFound(f"shape {shape_id} is not searchable (unknown, not ready, or other parameters)")
    return snapshot, snapshot.dictionaries[position]


def _explain(services: Services, described: DescribedQuery, shape_id: int, dictionary: np.ndarray) -> Explanation:
    errors = services.scorer.errors(dictionary, described.descriptors, services.params.sparsity)
    vertex_error = np.full(described.vertices.shape[0], np.nan)
    vertex_error[described.kept_vertices] = errors
    return Explanation(shape_id, described.vertices, described.faces, vertex_error)


@dataclass(frozen=True)
class QueryGlobals:
    """A query's own global descriptors, what `_ranking_scores` fuses eq. 9 with; each None where it has none
    (the bag-of-features and Shape-DNA of a query with a boundary, a shape stored before one existed)."""

    bof: np.ndarray | None = None
    shape_dna: np.ndarray | None = None
    covariance: np.ndarray | None = None
    distribution: np.ndarray | None = None


def _rank(
    services: Services,
    candidates: IndexSnapshot,
    distances: np.ndarray,
    describe_s: float,
    score_s: float,
    k: int,
    query: QueryInfo,
    started: float,
    exclude_id: int | None = None,
    own: QueryGlobals | None = None,
) -> SearchResult:
    # a shape deleted while the query was computed must not come back (positions only: no copy of the index)
    eligible = np.isin(candidates.ids, services.index.snapshot().ids)
    if exclude_id is not None:
        eligible &= candidates.ids != exclude_id
    positions = np.flatnonzero(eligible)
    scores, ranking, reason = _ranking_scores(services, candidates, distances, positions, query, own or QueryGlobals())
    order = positions[similarity.top_k(scores[positions], candidates.ids[positions], k)]
    if not np.isfinite(distances[order]).all():  # coarse-to-fine left too few candidates: shapes deleted meanwhile
        raise ServiceUnavailable("the library changed while the query was scored; search again")
    excluded = exclude_id is not None and candidates.position(exclude_id) is not None
    names = _names(services, candidates.ids[order].tolist())
    order = [i for i in order if int(candidates.ids[i]) in names]  # a shape deleted since the index was read
    matches = [
        RankedShape(
            rank=rank,
            shape_id=int(candidates.ids[i]),
            name=names[int(candidates.ids[i])],
            label=candidates.labels[i],
            distance=float(distances[i]),
            has_thumbnail=bool(candidates.thumbnails[i]),
        )
        for rank, i in enumerate(order, start=1)
    ]
    return SearchResult(
        matches=matches,
        query=query,
        database_size=candidates.size - int(excluded),
        params_version=services.params.version,
        timing_ms={
            "describe": round(describe_s * 1000, 2),
            "score": round(score_s * 1000, 2),
            "total": round((time.perf_counter() - started) * 1000, 2),
        },
        ranking=ranking,
        ranking_reason=reason,
    )


def _names(services: Services, ids: list[int]) -> dict[int, str]:
    """The names of the shapes ``ids`` (the matches of one search; the index holds none), one indexed read."""
    if not ids:
        return {}
    with services.reader() as session:
        rows = session.execute(select(Shape.id, Shape.name).where(Shape.id.in_(ids))).all()
    return {int(r.id): str(r.name) for r in rows}


def _ranking_scores(
    services: Services,
    candidates: IndexSnapshot,
    distances: np.ndarray,
    positions: np.ndarray,
    query: QueryInfo,
    own: QueryGlobals,
    diffuse: bool = True,
) -> tuple[np.ndarray, str, str | None]:
    """What ``positions`` are ranked by: eq. 9 (``"raw"``), or for a complete query under a preset that fuses,
    ``fuse(eq. 9, L1 bag-of-features distance, fusion, also=[(Shape-DNA distance, dna_fusion), (covariance
    distance, covariance_fusion), (shape-distribution distance, distribution_fusion)])`` over the candidates with a
    finite distance, each row standardised over them (``"fused"``; +inf elsewhere, as the scorer's non-candidates).
    Without a Shape-DNA, a covariance or a shape distribution for the query or some candidate (stored before it
    existed), the others keep their proportions (`without`). The
    reason, when the preset fuses but this query is ranked raw or without one of them. Under a preset that
    diffuses (``Ranking.diffusion``) and with ``diffuse``, the fused scores re-ranked by a walk over the
    candidates' neighbour links (`_diffused_scores`, ``"diffused"``). A query with a boundary: `_partial_scores`."""
    ranking = PRESET_RANKINGS[services.params.preset]
    query_bof, query_dna, query_covariance = own.bof, own.shape_dna, own.covariance
    query_distribution = own.distribution
    if query.boundary_vertices_excluded != 0:
        return _partial_scores(ranking, candidates, distances, positions, query_covariance, query_distribution,
                               query_bof)
    if ranking.fusion == 0:
        return distances, "raw", None
    if query_bof is None or not np.isfinite(query_bof).all():
        floor = MIN_SHAPE_DNA_VERTICES
        if query.shape_id is not None:  # /similar: the stored shape's own, absent since before they existed
            why = "the shape was stored without them: `sparseshape reindex` adds them"
        elif query.vertices is not None and query.vertices < floor:
            why = f"it has {query.vertices} vertices, fewer than the {floor} a Shape-DNA needs"
        else:
            why = "its spectrum could not be solved"
        return distances, "raw", f"no global descriptors for the query ({why}): ranked by eq. 9 alone"
    scored = positions[np.isfinite(distances[positions])]
    if scored.size == 0:
        return distances, "raw", None
    histograms = level_histograms(candidates.bof[scored])
    if not np.isfinite(histograms).all():
        return distances, "raw", "some candidates were stored without a bag-of-features: run `sparseshape reindex`"
    dnas = candidates.shape_dna[scored]
    covariances = candidates.covariance[scored]
    no_dna = ranking.dna_fusion > 0 and not _all_finite(query_dna, dnas)
    no_covariance = ranking.covariance_fusion > 0 and not _all_finite(query_covariance, covariances)
    distributions = candidates.distribution[scored]
    no_distribution = ranking.distribution_fusion > 0 and (
        query_distribution is None or not query_distribution.any() or not distributions.any(axis=1).all()
    )
    ranking = without(ranking, shape_dna=no_dna, covariance=no_covariance, distribution=no_distribution)
    missing = [name for name, gone in (("Shape-DNA", no_dna), ("a descriptor covariance", no_covariance),
                                       ("a shape distribution", no_distribution)) if gone]
    reason = None
    if missing:
        reason = (f"some shapes were stored without {' or '.join(missing)}: fused without it; run "
                  "`sparseshape reindex`")
    also: list[tuple[np.ndarray, float]] = []
    if ranking.dna_fusion > 0:
        assert query_dna is not None
        also.append((shape_dna_distances(query_dna, dnas)[0], ranking.dna_fusion))
    if ranking.covariance_fusion > 0:
        assert query_covariance is not None
        also.append((covariance_distances(query_covariance, covariances), ranking.covariance_fusion))
    if ranking.distribution_fusion > 0:
        assert query_distribution is not None
        also.append((distribution_distances(query_distribution, distributions), ranking.distribution_fusion))
    scores = np.full(distances.shape, np.inf)
    scores[scored] = fuse(
        distances[scored], l1_distances(query_bof, histograms), ranking.fusion, also=also, scale=ranking.fusion_scale
    )
    if ranking.diffusion == 0 or not diffuse:
        return scores, "fused", reason
    scores, walked, note = _diffused_scores(ranking, candidates, scores, scored)
    reason = "; ".join(r for r in (reason, note) if r) or None
    return scores, "diffused" if walked else "fused", reason


def _diffused_scores(
    ranking: Ranking, candidates: IndexSnapshot, scores: np.ndarray, scored: np.ndarray
) -> tuple[np.ndarray, bool, str | None]:
    """The fused ``scores`` of ``scored`` re-ranked by `sparseshape.ranking.diffused` over the graph of their
    stored links among themselves (a link to a shape that is not a candidate of this query is dropped: the
    evaluation's walk leaves the query's source and unscored shapes out the same way). The cascade scores a
    shortlist above ``exhaustive_up_to`` shapes, so the walk never covers more than the candidates it kept.
    A candidate not linked yet is ranked by its fused rank alone; with none linked, nothing is walked. Returns
    the scores, whether they were walked, and what the reason should say."""
    unlinked = ~candidates.linked[scored]
    if unlinked.all():
        return scores, False, ("no shape of the library is linked yet: ranked without the walk over the "
                               f"neighbour links; {LINKED_SOON}")
    ids = candidates.ids[scored]  # ascending, as the positions are
    neighbours = candidates.link_ids[scored].astype(np.int64)
    at = np.minimum(np.searchsorted(ids, neighbours), ids.size - 1)
    found = (neighbours >= 0) & (ids[at] == neighbours)
    affinities = np.where(found, candidates.link_affinities[scored] / 255, 0.0)  # `affinity_levels`
    graph = links_graph(np.where(found, at, -1), affinities)
    walked = np.full(scores.shape, np.inf)
    walked[scored] = diffused(scores[scored], graph, ranking.diffusion, ranking.diffusion_alpha,
                              ranking.diffusion_blend, unlinked=unlinked if unlinked.any() else None)
    note = None
    if unlinked.any():
        note = (f"{int(unlinked.sum())} of the {scored.size} candidates are not linked yet (stored since the last "
                f"relink): each ranked by its fused rank alone; {LINKED_SOON}")
    return walked, True, note


def _partial_scores(
    ranking: Ranking,
    candidates: IndexSnapshot,
    distances: np.ndarray,
    positions: np.ndarray,
    query_covariance: np.ndarray | None,
    query_distribution: np.ndarray | None = None,
    query_bof: np.ndarray | None = None,
) -> tuple[np.ndarray, str, str | None]:
    """A query with a boundary: eq. 9 (``"raw"``), or under a ranking with ``partial_covariance_fusion``,
    ``partial_distribution_fusion`` and ``partial_bof_fusion`` ``fuse(eq. 9, covariance distance,
    partial_covariance_fusion, also=[(shape-distribution distance, partial_distribution_fusion), (bag-of-features
    distance, partial_bof_fusion)])``, each distance to the nearer of the candidate's own descriptor and its partial
    version's (`sparseshape.covariance.partial_distances`, `sparseshape.distribution.partial_distribution_distances`,
    `sparseshape.bof.partial_l1_distances` with the histogram of the query's capped surface; its own alone for a
    candidate stored before the version's existed, which the reason then says). Where the query or some candidate has no
    such descriptor, that row is left out (the others keep their weights, eq. 9 the rest) and the reason says so;
    without any, eq. 9 alone."""
    if not ranking.fuses(has_boundary=True):
        return distances, "raw", "the query has a boundary (a partial query): eq. 9 alone"
    scored = positions[np.isfinite(distances[positions])]
    if scored.size == 0:
        return distances, "raw", None
    rows: list[tuple[np.ndarray, float]] = []
    notes: list[str] = []
    if ranking.partial_covariance_fusion > 0:
        row, note = _partial_covariance_row(candidates, scored, query_covariance)
        if row is not None:
            rows.append((row, ranking.partial_covariance_fusion))
        notes += [note] if note else []
    if ranking.partial_distribution_fusion > 0:
        row, note = _partial_distribution_row(candidates, scored, query_distribution)
        if row is not None:
            rows.append((row, ranking.partial_distribution_fusion))
        notes += [note] if note else []
    if ranking.partial_bof_fusion > 0:
        row, note = _partial_bof_row(candidates, scored, query_bof)
        if row is not None:
            rows.append((row, ranking.partial_bof_fusion))
        notes += [note] if note else []
    reason = "; ".join(notes) or None
    if not rows:
        return distances, "raw", f"{reason}: eq. 9 alone"
    (first, weight), rest = rows[0], rows[1:]
    scores = np.full(distances.shape, np.inf)
    scores[scored] = fuse(distances[scored], first, weight, also=rest, scale=ranking.fusion_scale)
    return scores, "fused", reason


def _partial_covariance_row(
    candidates: IndexSnapshot, scored: np.ndarray, query: np.ndarray | None
) -> tuple[np.ndarray | None, str | None]:
    """The partial query's covariance distances to ``scored`` (or None) and what the reason should say."""
    if query is None or not np.isfinite(query).all():
        return None, "no descriptor covariance for the query (too few descriptors)"
    own = candidates.covariance[scored]
    if not np.isfinite(own).all():
        return None, "some candidates were stored without a descriptor covariance: run `sparseshape reindex`"
    versions = candidates.version_covariance[scored]
    note = None
    if not np.isfinite(versions).all():
        note = ("some candidates have no partial version's covariance (stored before it existed, or too small to "
                "cut): compared by their own; `sparseshape reindex` adds it to the former")
    return partial_distances(query, own, versions), note


def _partial_distribution_row(
    candidates: IndexSnapshot, scored: np.ndarray, query: np.ndarray | None
) -> tuple[np.ndarray | None, str | None]:
    """The partial query's shape-distribution distances to ``scored`` (or None) and what the reason should say."""
    if query is None or not query.any():
        return None, "no shape distribution for the query"
    own = candidates.distribution[scored]
    if not own.any(axis=1).all():
        return None, "some candidates were stored without a shape distribution: run `sparseshape reindex`"
    versions = candidates.version_distribution[scored]
    note = None
    if not versions.any(axis=1).all():
        note = ("some candidates have no partial version's shape distribution (stored before it existed, or too small "
                "to cut): compared by their own; `sparseshape reindex` adds it to the former")
    return partial_distribution_distances(query, own, versions), note


def _partial_bof_row(
    candidates: IndexSnapshot, scored: np.ndarray, query: np.ndarray | None
) -> tuple[np.ndarray | None, str | None]:
    """The partial query's bag-of-features distances to ``scored`` (or None) and what the reason should say."""
    if query is None or not np.isfinite(query).all():
        return None, ("no bag-of-features of the query's capped surface (a stored shape keeps only that of its "
                      "surface as it is)")
    own = candidates.bof[scored]
    if not own.any(axis=1).all():
        return None, "some candidates were stored without a bag-of-features: run `sparseshape reindex`"
    versions = candidates.version_bof[scored]
    note = None
    if not versions.any(axis=1).all():
        note = ("some candidates have no partial version's bag-of-features (stored before it existed, or too small "
                "to cut): compared by their own; `sparseshape reindex` adds it to the former")
    return partial_l1_distances(query, level_histograms(own), level_histograms(versions)), note


def _all_finite(query: np.ndarray | None, candidates: np.ndarray) -> bool:
    """Whether a global descriptor exists for the query and every candidate (NaN rows: stored before it did)."""
    return query is not None and bool(np.isfinite(query).all()) and bool(np.isfinite(candidates).all())
