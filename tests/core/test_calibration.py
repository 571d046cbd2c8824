"""`sparseshape.ranking`: calibrated distances demote hubs, trimmed means keep a query's best-explained part."""

import numpy as np
import pytest

from sparseshape.ranking import (
    Ranking,
    affinity_levels,
    calibrate,
    calibration_stats,
    diffused,
    expanded,
    fuse,
    library_graph,
    links_graph,
    mutual_proximity,
    neighbour_affinities,
    neighbour_links,
    smoothed,
    standardised,
    symmetrised,
    trimmed_mean,
)


def test_trimmed_mean_keeps_the_smallest_share():
    errors = np.array([4.0, 1.0, 3.0, 2.0])
    assert trimmed_mean(errors, 1.0) == pytest.approx(2.5)
    assert trimmed_mean(errors, 0.5) == pytest.approx(1.5)
    assert trimmed_mean(errors, 0.6) == pytest.approx(2.0)  # ceil(2.4) = 3 kept
    assert trimmed_mean(errors, 0.01) == pytest.approx(1.0)  # never fewer than one


def test_znorm_and_csls_statistics_skip_nan_pairs():
    C = np.array([[np.nan, 2.0], [1.0, np.nan], [3.0, 4.0], [5.0, 6.0]])
    shift, scale = calibration_stats(C, "znorm")
    np.testing.assert_allclose(shift, [3.0, 4.0])
    np.testing.assert_allclose(scale, [np.std([1, 3, 5]), np.std([2, 4, 6])])
    shift, scale = calibration_stats(C, "csls", csls_k=2)
    np.testing.assert_allclose(shift, [2.0, 3.0])
    np.testing.assert_allclose(scale, [1.0, 1.0])
    shift, scale = calibration_stats(C, "csls", csls_k=10)  # k capped at the finite count
    np.testing.assert_allclose(shift, [3.0, 4.0])


def test_a_constant_column_is_left_uncalibrated_in_scale():
    shift, scale = calibration_stats(np.array([[1.0, 2.0], [1.0, 3.0]]), "znorm")
    assert scale[0] == 1.0 and np.isfinite(calibrate(np.array([1.0, 2.0]), shift, scale)).all()


def test_calibration_refuses_too_small_samples():
    with pytest.raises(ValueError, match="two finite"):
        calibration_stats(np.array([[1.0, np.nan], [2.0, np.nan]]), "znorm")


@pytest.mark.parametrize("method", ["znorm", "csls"])
def test_calibration_demotes_a_hub(method):
    # Dictionary 0 reconstructs everything fairly well (a hub); dictionary 1 only its own kind of shape.
    rng = np.random.default_rng(0)
    sample = np.column_stack([rng.normal(0.30, 0.01, 50), rng.normal(0.60, 0.05, 50)])
    query = np.array([0.29, 0.40])  # raw: the hub wins; relative to each one's usual distances, dictionary 1 does
    assert np.argmin(query) == 0
    shift, scale = calibration_stats(sample, method, csls_k=5)
    assert np.argmin(calibrate(query, shift, scale)) == 1


def test_ranking_scope_and_validation():
    assert not Ranking().calibrates(has_boundary=False) and not Ranking().trims(has_boundary=True)
    complete_only = Ranking(calibration="znorm")
    assert complete_only.calibrates(has_boundary=False) and not complete_only.calibrates(has_boundary=True)
    assert Ranking(calibration="csls", scope="all").calibrates(has_boundary=True)
    assert Ranking(trim=0.8).trims(has_boundary=True) and not Ranking(trim=0.8).trims(has_boundary=False)
    for bad in ({"calibration": "z"}, {"scope": "partial"}, {"trim": 0.0}, {"trim": 1.5}, {"csls_k": 0}):
        with pytest.raises(ValueError):
            Ranking(**bad)


def test_fusion_standardises_each_distance_before_weighting():
    ours = np.array([0.010, 0.020, 0.030, 5.0])  # position 3: the query itself, left out
    other = np.array([30.0, 10.0, 20.0, 0.0])
    fused = fuse(ours, other, 0.5, exclude=3)
    z_ours = (ours[:3] - ours[:3].mean()) / ours[:3].std()
    z_other = (other[:3] - other[:3].mean()) / other[:3].std()
    np.testing.assert_allclose(fused[:3], 0.5 * z_ours + 0.5 * z_other)
    np.testing.assert_allclose(fuse(ours, other, 0.0, exclude=3)[:3], z_ours)
    assert np.argmin(fuse(ours, other, 1.0, exclude=3)[:3]) == 1
    assert Ranking(fusion=0.5).fuses(has_boundary=False) and not Ranking(fusion=0.5).fuses(has_boundary=True)
    with pytest.raises(ValueError):
        Ranking(fusion=1.5)


def test_a_third_distance_joins_the_fusion_with_its_weight_taken_from_ours():
    ours = np.array([0.010, 0.020, 0.030, 5.0])
    other = np.array([30.0, 10.0, 20.0, 0.0])
    dna = np.array([0.5, 0.9, 0.1, 0.0])
    z = [(x[:3] - x[:3].mean()) / x[:3].std() for x in (ours, other, dna)]
    fused = fuse(ours, other, 0.25, exclude=3, also=[(dna, 0.25)])
    np.testing.assert_allclose(fused[:3], 0.5 * z[0] + 0.25 * z[1] + 0.25 * z[2])
    assert np.argmin(fuse(ours, other, 0.0, exclude=3, also=[(dna, 1.0)])[:3]) == 2
    assert Ranking(dna_fusion=0.3).fuses(has_boundary=False) and not Ranking(dna_fusion=0.3).fuses(True)
    with pytest.raises(ValueError):
        Ranking(fusion=0.6, dna_fusion=0.5)


def test_the_fusion_scales_robust_and_rank():
    row = np.array([1.0, 2.0, 3.0, 100.0, 0.0])  # position 4 left out; 100 is a far candidate
    robust = standardised(row, exclude=4, scale="robust")
    centre, spread = 2.5, 1.4826 * np.median(np.abs(row[:4] - 2.5))
    np.testing.assert_allclose(robust, (row - centre) / spread)
    # the far candidate inflates the standard deviation, so "std" squeezes the near ones together
    assert np.ptp(standardised(row, exclude=4)[:3]) < np.ptp(robust[:3])
    np.testing.assert_allclose(standardised(row, exclude=4, scale="rank"), [0, 1 / 3, 2 / 3, 1, 0])
    ours, other = np.array([0.1, 0.2, 0.3, 9.0]), np.array([3.0, 1.0, 2.0, 0.0])
    # ranks 0, 1/2, 1 and 1, 0, 1/2, a half each: candidate 1 is first
    fused = fuse(ours, other, 0.5, exclude=3, scale="rank")
    np.testing.assert_allclose(fused[:3], [0.5, 0.25, 0.75])
    assert Ranking().fusion_scale == "std"
    with pytest.raises(ValueError, match="fusion_scale"):
        Ranking(fusion_scale="minmax")


def test_symmetrised_averages_both_directions_and_demotes_a_hub():
    # shape 2 is a hub: its dictionary explains every shape's descriptors well (column 2 small), but no other
    # dictionary explains its own varied descriptors (row 2 large)
    D = np.array([[0.1, 0.5, 0.2], [0.5, 0.1, 0.2], [0.9, 0.9, 0.1]])
    S = symmetrised(D)
    np.testing.assert_allclose(S, S.T)
    assert S[0, 1] == pytest.approx(0.5) and S[0, 2] == pytest.approx(0.55)
    assert np.argsort(D[0, [1, 2]])[0] == 1  # one direction: shape 0's nearest other shape is the hub
    assert np.argsort(S[0, [1, 2]])[0] == 0  # both: shape 1
    with pytest.raises(ValueError, match="square"):
        symmetrised(np.zeros((2, 3)))
    assert Ranking().symmetric is False


def test_expansion_lets_the_neighbours_of_the_best_candidates_outvote_a_look_alike():
    # candidates 0-2 are one class (near each other), 3 a look-alike of another class (far from all of them)
    library = np.array([
        [0.0, 1.0, 1.0, 9.0],
        [1.0, 0.0, 1.0, 9.0],
        [1.0, 1.0, 0.0, 9.0],
        [9.0, 9.0, 9.0, 0.0],
    ])
    query = np.array([2.0, 2.5, 4.0, 1.9])  # the look-alike is nearest alone; two of the class are next
    assert np.argmin(query) == 3
    blended = expanded(query, library, k=3, weight=0.5)
    assert np.argsort(blended)[:3].tolist() == [0, 1, 3]
    np.testing.assert_allclose(expanded(query, library, k=0, weight=0.5), expanded(query, library, k=3, weight=0.0))


def test_expansion_never_uses_the_excluded_source():
    rng = np.random.default_rng(0)
    library = rng.random((6, 6))
    query = rng.random(6)
    query[2] = -5.0  # the source: nearest by far, so it would be the first neighbour if it were not excluded
    moved = library.copy()
    moved[2] = rng.random(6)  # the source's own row changes nothing
    moved[:, 2] = rng.random(6)  # nor does any shape's distance to it
    a = expanded(query, library, k=2, weight=0.5, exclude=2)
    b = expanded(query, moved, k=2, weight=0.5, exclude=2)
    keep = np.arange(6) != 2
    np.testing.assert_allclose(a[keep], b[keep])
    assert a[2] == query[2]


def test_expansion_is_validated():
    with pytest.raises(ValueError, match="expansion"):
        Ranking(expansion=-1)
    with pytest.raises(ValueError, match="expansion_weight"):
        Ranking(expansion=3, expansion_weight=1.0)


def _two_classes() -> np.ndarray:
    """A library of two classes of four, 0-3 and 4-7: near each other within a class, far across."""
    library = np.full((8, 8), 9.0)
    for members in (range(4), range(4, 8)):
        for a in members:
            for b in members:
                library[a, b] = 1.0 + 0.1 * abs(a - b)
    np.fill_diagonal(library, 0.0)
    return library


def test_neighbour_affinities_are_the_k_nearest_and_blind_to_the_rows_scale():
    row = np.array([3.0, 1.0, np.inf, 2.0, 5.0, 0.5])
    a = neighbour_affinities(row, k=3)
    assert np.flatnonzero(a).tolist() == [1, 3, 5]  # 1.0, 2.0, 0.5; the infinite one never
    a = neighbour_affinities(row, k=3, exclude=np.array([False, False, False, False, False, True]))
    assert np.flatnonzero(a).tolist() == [0, 1, 3]
    assert a[1] == 1.0 and a[0] == pytest.approx(np.exp(-1.0))
    np.testing.assert_allclose(neighbour_affinities(7 * row - 4, k=3), neighbour_affinities(row, k=3))


def test_neighbour_links_are_what_the_library_graph_is_built_from():
    library = _two_classes()
    library[7, :] = np.inf  # a shape that scored nothing links to nothing
    neighbours, affinities = neighbour_links(library, k=2)
    assert neighbours.shape == affinities.shape == (8, 2)
    assert neighbours[0].tolist() == [1, 2] and affinities[0, 0] == 1.0  # nearest first, itself never
    assert neighbours[7].tolist() == [-1, -1] and not affinities[7].any()
    graph = library_graph(library, k=2)  # its affinities in 255ths, as the service's index holds them
    np.testing.assert_allclose(graph.toarray(), links_graph(neighbours, affinities).toarray(), atol=1 / 255)
    rounded = links_graph(neighbours, affinity_levels(affinities) / 255)
    np.testing.assert_array_equal(graph.toarray(), rounded.toarray())
    np.testing.assert_allclose(graph.toarray(), graph.toarray().T)
    assert (graph.diagonal() == 1.0).all()
    assert not graph.toarray()[:4, 4:].any()  # no edge across the classes
    assert graph[0, 1] == pytest.approx((1.0 + 1.0) / 2) and graph[0, 2] == pytest.approx(np.exp(-1.0) / 2, abs=1 / 255)


def test_diffusion_lifts_the_class_of_the_querys_neighbours_above_a_look_alike():
    library = _two_classes()
    query = np.array([1.0, 1.1, 3.0, 3.1, 2.0, 8.0, 8.0, 8.0])  # two of class A, then B's look-alike 4
    assert np.argsort(query)[:3].tolist() == [0, 1, 4]
    ranked = diffused(query, library_graph(library, k=3), k=2, alpha=0.5, blend=0.0)
    assert np.argsort(ranked)[:4].tolist() == [0, 1, 2, 3]  # A's other two walked to through 0 and 1
    np.testing.assert_array_equal(diffused(query, library_graph(library, k=3).toarray(), k=2, blend=0.0), ranked)
    # blend 1: the query's own ranking, as ranks
    np.testing.assert_array_equal(np.argsort(diffused(query, library_graph(library, 3), 2, blend=1.0)),
                                  np.argsort(query))


def test_diffusion_keeps_the_source_and_unscored_candidates_out():
    library = _two_classes()
    query = np.array([0.1, 1.0, 1.1, 3.0, np.inf, 2.0, 8.0, 8.0])
    graph = library_graph(library, 3)
    ranked = diffused(query, graph, k=2, exclude=0)
    assert ranked[0] == query[0] and np.isinf(ranked[4])
    rewired = graph.toarray()
    rewired[0, :] = rewired[:, 0] = 1.0  # the source's edges are not walked, whatever they are
    np.testing.assert_array_equal(diffused(query, rewired, k=2, exclude=0), ranked)
    rest = np.delete(ranked, [0, 4])
    assert ((rest >= 0) & (rest <= 5)).all()  # blended ranks among the six scored candidates


def test_an_unlinked_candidate_is_ranked_by_its_distance_alone():
    library = _two_classes()
    query = np.array([1.0, 1.1, 3.0, 3.1, 2.0, 8.0, 8.0, 8.0])
    graph = library_graph(library, 3)
    unlinked = np.zeros(8, dtype=bool)
    unlinked[[2, 4]] = True
    walked = diffused(query, graph, k=2, unlinked=unlinked)
    by_distance = np.argsort(np.argsort(query, kind="stable"), kind="stable")
    np.testing.assert_array_equal(walked[unlinked], by_distance[unlinked])  # 2 and 4: their rank by distance
    np.testing.assert_array_equal(walked[~unlinked], diffused(query, graph, k=2)[~unlinked])  # the others as before


def test_smoothing_moves_up_the_candidate_whose_classmates_are_near_too():
    library = _two_classes()
    graph = library_graph(library, 3)
    scores = np.array([0.5, 1.0, 1.1, 1.2, 0.4, 3.0, 3.1, 3.2])  # 4, of the far class, is the nearest alone
    assert int(np.argmin(scores)) == 4
    out = smoothed(scores, graph, 0.5)
    assert int(np.argmin(out)) == 0  # its neighbours 1-3 are near too; 4's are far
    np.testing.assert_array_equal(smoothed(scores, graph, 0.0), scores)
    alone = np.eye(8)  # no neighbours: every score as it was
    np.testing.assert_allclose(smoothed(scores, alone, 0.5), scores)
    left_out = smoothed(scores, graph, 0.5, exclude=0)
    assert left_out[0] == scores[0]
    rewired = graph.toarray()
    rewired[0, 1:] = rewired[1:, 0] = 5.0  # the source's links do not vote
    np.testing.assert_allclose(smoothed(scores, rewired, 0.5, exclude=0), left_out)
    with pytest.raises(ValueError, match="partial_smoothing"):
        Ranking(partial_smoothing=1.0)


def test_the_symmetric_normalisation_walks_the_same_clusters():
    library = _two_classes()
    query = np.array([1.0, 1.1, 3.0, 3.1, 2.0, 8.0, 8.0, 8.0])
    graph = library_graph(library, k=3)
    walked = diffused(query, graph, k=2, blend=0.0, normalisation="symmetric")
    assert np.argsort(walked)[:4].tolist() == [0, 1, 2, 3]
    rng = np.random.default_rng(0)  # a graph with uneven degrees: the two normalisations move mass differently
    library, query = rng.random((30, 30)), rng.random(30)
    graph = library_graph(library, 5)
    assert (diffused(query, graph, k=5, blend=0.0, normalisation="symmetric")
            != diffused(query, graph, k=5, blend=0.0)).any()
    with pytest.raises(ValueError, match="diffusion_normalisation"):
        Ranking(diffusion_normalisation="other")


def test_diffusion_is_validated():
    with pytest.raises(ValueError, match="diffusion must"):
        Ranking(diffusion=-1)
    with pytest.raises(ValueError, match="diffusion_alpha"):
        Ranking(diffusion=5, diffusion_alpha=1.0)
    with pytest.raises(ValueError, match="diffusion_blend"):
        Ranking(diffusion=5, diffusion_blend=1.5)


def test_mutual_proximity_takes_a_hubs_advantage_away():
    # shape 3 is a hub: near every shape (its column is small); shape 1 is near the query alone
    library = np.array([
        [0.0, 5.0, 5.0, 1.0],
        [5.0, 0.0, 5.0, 1.0],
        [5.0, 5.0, 0.0, 1.0],
        [5.0, 5.0, 5.0, 0.0],
    ])
    query = np.array([np.inf, 1.2, 4.0, 1.0])  # the hub is nearest by a little
    assert np.nanargmin(query) == 3
    mp = mutual_proximity(query, library)
    assert np.argmin(mp) == 1  # by the hub's column, 1.0 is not near at all
    assert np.isinf(mp[0])  # an unscored candidate keeps its distance


def test_mutual_proximity_leaves_the_source_out_of_every_column():
    rng = np.random.default_rng(1)
    library = rng.random((6, 6))
    query = rng.random(6)
    moved = library.copy()
    moved[2] = rng.random(6)  # the source's own row is in no column's share
    a = mutual_proximity(query, library, exclude=2)
    np.testing.assert_array_equal(a, mutual_proximity(query, moved, exclude=2))
    assert a[2] == query[2]
    assert ((np.delete(a, 2) >= 0) & (np.delete(a, 2) <= 1)).all()
