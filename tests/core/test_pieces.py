"""Queries in several pieces: each piece described on its own and pooled, small pieces left out with a reason,
and connected meshes described exactly as before pieces existed."""

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from sparseshape import PRESETS, InvalidMeshError, Params, describe_query
from sparseshape.mesh import clean_mesh
from sparseshape.pieces import split_pieces

PIECES = Params(min_piece_share=0.02)


def spheres(*specs):
    """Separate icospheres, one per ``(subdivisions, radius)``, placed along x in the given order."""
    parts, x = [], 0.0
    for subdivisions, radius in specs:
        x += radius
        parts.append(trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius).apply_translation([x, 0, 0]))
        x += radius + 1.0
    return parts


def cleaned(*parts, keep="pieces"):
    both = trimesh.util.concatenate(parts)
    return clean_mesh(both.vertices, both.faces, keep=keep)


def alone(part, params):
    return describe_query(clean_mesh(part.vertices, part.faces), params)


def blocks(description):
    """The descriptors' rows split by piece, in piece order."""
    counts = [piece.descriptors for piece in description.pieces]
    return np.split(description.descriptors, np.cumsum(counts)[:-1])


ROBUST_PIECES = replace(PRESETS["robust"], min_piece_share=0.02, bridge_share=None)


@pytest.mark.parametrize("params", [PIECES, ROBUST_PIECES], ids=["plain", "robust"])
def test_two_spheres_give_both_blocks_each_as_described_alone(params):
    small, big = spheres((3, 0.8), (3, 1.0))  # the larger second: piece order is by area, not by position
    mesh = cleaned(small, big)
    query = describe_query(mesh, params)

    assert [(p.vertices, p.used, p.reason) for p in query.pieces] == [(642, True, None), (642, True, None)]
    assert [p.area_share for p in query.pieces] == pytest.approx([1 / 1.64, 0.64 / 1.64], rel=1e-3)
    for block, part, piece in zip(blocks(query), (big, small), query.pieces, strict=True):
        single = alone(part, params)
        # its own spectrum, so its own times: equal to the solver's precision, not bit for bit, since a piece alone
        # solves one eigenpair more for the global descriptors and a later piece of a query does not
        np.testing.assert_allclose(piece.eigenvalues, single.eigenvalues, rtol=1e-9, atol=0)
        np.testing.assert_allclose(block, single.descriptors, rtol=1e-5, atol=1e-7)
    assert query.eigenvalues.tobytes() == query.pieces[0].eigenvalues.tobytes()
    assert query.n_vertices == mesh.n_vertices == 2 * 642 and query.components_removed == 0
    # kept_vertices index the whole cleaned mesh: the big sphere's descriptors sit on its vertices
    first = query.pieces[0].descriptors
    assert mesh.vertices[query.kept_vertices[:first], 0].min() > 2.6 - 1e-9
    assert mesh.vertices[query.kept_vertices[first:], 0].max() < 1.6 + 1e-9
    assert set(query.timings) >= {"laplacian", "eigenpairs", "descriptors", "pieces"}


def test_a_piece_below_the_share_or_the_eigenpair_minimum_is_reported_unused():
    big, other, crumb, speck = spheres((3, 1.0), (3, 0.8), (3, 0.1), (1, 0.3))  # 642, 642, 642, 42 vertices
    query = describe_query(cleaned(big, other, crumb, speck), PIECES)

    used = [p.used for p in query.pieces]
    assert used == [True, True, False, False]
    by_size = {p.vertices: p for p in query.pieces[2:]}
    assert "below min_piece_share 0.02" in by_size[642].reason  # 0.1^2 / 1.74: under 1 % of the area
    assert "42 vertices: 100 eigenpairs need at least 101" in by_size[42].reason  # 5 % of the area, too few vertices
    assert by_size[42].area_share > PIECES.min_piece_share
    assert all(p.descriptors == 0 and p.eigenvalues is None for p in query.pieces[2:])
    assert query.n_descriptors == 2 * 642
    two = describe_query(cleaned(big, other), PIECES)
    assert query.descriptors.tobytes() == two.descriptors.tobytes()  # the unused pieces change nothing


def test_fewer_eigenpairs_admit_the_small_piece_with_its_own_times():
    big, speck = spheres((3, 1.0), (1, 0.5))
    params = replace(PIECES, n_eigenpairs=30)
    query = describe_query(cleaned(big, speck), params)
    assert [p.used for p in query.pieces] == [True, True]
    assert blocks(query)[1].tobytes() == alone(speck, params).descriptors.tobytes()


def test_a_piece_that_is_all_boundary_has_no_descriptor_and_says_so():
    (big,) = spheres((3, 1.0))
    n = 60
    xs = np.arange(n, dtype=float) * 0.05
    strip_vertices = np.concatenate([np.c_[xs, np.zeros(n), np.zeros(n)], np.c_[xs, np.full(n, 0.05), np.zeros(n)]])
    strip_faces = [[i, i + 1, n + i] for i in range(n - 1)] + [[i + 1, n + i + 1, n + i] for i in range(n - 1)]
    strip = trimesh.Trimesh(strip_vertices + [0, 3, 0], np.array(strip_faces), process=False)
    query = describe_query(cleaned(big, strip), replace(PIECES, min_piece_share=0.001))
    assert [p.used for p in query.pieces] == [True, False]
    assert query.pieces[1].vertices == 2 * n and "boundary" in query.pieces[1].reason


def test_largest_only_is_the_default_and_describes_the_largest_as_alone():
    big, small = spheres((3, 1.0), (3, 0.8))
    mesh = cleaned(big, small)
    query = describe_query(mesh, Params())
    assert Params().min_piece_share is None
    assert query.descriptors.tobytes() == alone(big, Params()).descriptors.tobytes()
    assert [p.used for p in query.pieces] == [True, False]
    assert query.pieces[1].reason == "largest piece only (min_piece_share is None)"


@pytest.mark.parametrize("cap_holes", [False, True])
@pytest.mark.parametrize("max_descriptors", [None, 200])
def test_a_connected_mesh_is_described_byte_for_byte_as_without_pieces(cap_holes, max_descriptors):
    s = trimesh.creation.icosphere(subdivisions=3)
    mesh = clean_mesh(s.vertices, s.faces[s.triangles_center[:, 2] < 0.6], keep="pieces")
    default = describe_query(mesh, Params(cap_holes=cap_holes), max_descriptors=max_descriptors)
    pieces = describe_query(mesh, replace(PIECES, cap_holes=cap_holes), max_descriptors=max_descriptors)
    for name in ("descriptors", "kept_vertices", "eigenvalues"):
        assert getattr(pieces, name).tobytes() == getattr(default, name).tobytes(), name
    assert list(pieces.timings) == list(default.timings)
    assert "pieces" not in default.timings
    for name in ("n_vertices", "n_faces", "area", "boundary_vertices_excluded", "components_removed"):
        assert getattr(pieces, name) == getattr(default, name), name
    (piece,) = default.pieces
    assert (piece.vertices, piece.area_share, piece.used) == (mesh.n_vertices, 1.0, True)
    assert piece.descriptors == default.n_descriptors


def test_max_descriptors_applies_to_the_pooled_rows_and_keeps_piece_order():
    big, small = spheres((3, 1.0), (3, 0.8))
    mesh = cleaned(big, small)
    full = describe_query(mesh, PIECES)
    sampled = describe_query(mesh, PIECES, max_descriptors=300)
    assert sampled.n_descriptors == 300 == sum(p.descriptors for p in sampled.pieces)
    assert all(p.descriptors > 0 for p in sampled.pieces)
    assert "sampling" in sampled.timings
    rows = {int(v): row for v, row in zip(full.kept_vertices, full.descriptors, strict=True)}
    np.testing.assert_array_equal(sampled.descriptors, [rows[int(v)] for v in sampled.kept_vertices])
    first = sampled.pieces[0].descriptors
    assert mesh.vertices[sampled.kept_vertices[:first], 0].max() < mesh.vertices[sampled.kept_vertices[first:], 0].min()


def test_the_largest_piece_is_held_to_the_one_piece_minimum():
    tiny, crumb = spheres((0, 1.0), (0, 0.9))  # 12 vertices each
    with pytest.raises(InvalidMeshError, match="at least 20 are needed"):
        describe_query(cleaned(tiny, crumb), PIECES)


def test_split_pieces_orders_by_area_and_maps_vertices():
    small, big = spheres((3, 0.8), (2, 1.0))
    mesh = cleaned(small, big)
    pieces = split_pieces(mesh)
    assert [p.mesh.n_vertices for p in pieces] == [162, 642]
    assert sum(p.area_share for p in pieces) == pytest.approx(1.0)
    for piece in pieces:
        np.testing.assert_array_equal(piece.mesh.vertices, mesh.vertices[piece.vertex_index])
        own_faces = mesh.faces[np.isin(mesh.faces[:, 0], piece.vertex_index)]
        np.testing.assert_array_equal(piece.vertex_index[piece.mesh.faces], own_faces)
    connected = clean_mesh(big.vertices, big.faces)
    (only,) = split_pieces(connected)
    assert only.mesh is connected and only.area_share == 1.0


def test_min_piece_share_is_checked_and_versioned_only_when_set():
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="min_piece_share"):
            Params(min_piece_share=bad)
    for preset in PRESETS.values():
        assert preset.min_piece_share is None
        alone = replace(preset, bridge_share=None)  # the two ways to use pieces exclude each other
        assert replace(alone, min_piece_share=0.02).version != alone.version
        assert replace(alone, min_piece_share=0.05).version != replace(alone, min_piece_share=0.02).version
    # robust's version from before the field existed (robust's own parameters are asserted in test_pipeline)
    old_robust = replace(
        PRESETS["robust"], ksvd_coding="keep-better", ksvd_replacement="unused+duplicates", signature="ihks",
        time_window=0.1, cap_fairing="membrane", cap_rings="uniform", augment=None, augment_share=None,
        bridge_share=None,
    )
    assert old_robust.version == "r1-5e5677548244"
