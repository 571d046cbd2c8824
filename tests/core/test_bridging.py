"""Queries whose holes cut them apart, joined back by tubes (`Params.bridge_share`): one mesh, oriented, whose
area and spectrum are the complete shape's again, and a description that uses every piece."""

from collections import Counter
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from sparseshape import PRESETS, Params, describe_query
from sparseshape.bridging import bridge_pieces
from sparseshape.capping import cap_holes
from sparseshape.mesh import boundary_vertex_mask, clean_mesh, triangle_areas, vertex_components
from sparseshape.pieces import split_pieces
from sparseshape.spectrum import eigenpairs, laplacian

BRIDGED = replace(PRESETS["robust"], bridge_share=0.01)


def capsule():
    """A capsule along z (radius 0.5, 2 long between its caps) meshed finely enough to cut a band from."""
    coarse = trimesh.creation.capsule(height=2.0, radius=0.5, count=[24, 24])
    vertices, faces = trimesh.remesh.subdivide_to_size(coarse.vertices, coarse.faces, max_edge=0.08)
    return clean_mesh(vertices, faces)


def banded(mesh, half_width=0.15):
    """The capsule with the band ``|z| < half_width`` removed: two pieces, each with one boundary loop."""
    centroids = mesh.vertices[mesh.faces].mean(axis=1)
    kept = mesh.faces[np.abs(centroids[:, 2]) >= half_width]
    return clean_mesh(mesh.vertices, kept, keep="pieces")


def first_eigenvalue(vertices, faces):
    L, M = laplacian(vertices, faces, "robust")
    eigenvalues, _ = eigenpairs(L, M, k=3)
    return float(eigenvalues[1])


def test_a_band_cut_from_a_capsule_is_bridged_into_one_closed_oriented_mesh():
    pieces = split_pieces(banded(capsule()))
    assert len(pieces) == 2
    bridged = bridge_pieces([(piece.mesh.vertices, piece.mesh.faces) for piece in pieces])
    assert bridged.joined == (True, True)
    n_original = sum(piece.mesh.n_vertices for piece in pieces)
    assert bridged.n_original_vertices == n_original
    assert len(bridged.vertices) > n_original  # the tube has rings of its own
    np.testing.assert_array_equal(bridged.vertices[: pieces[0].mesh.n_vertices], pieces[0].mesh.vertices)
    assert vertex_components(bridged.faces, len(bridged.vertices))[0] == 1
    assert not boundary_vertex_mask(bridged.faces, len(bridged.vertices)).any()  # both loops stitched
    half_edges = np.concatenate([bridged.faces[:, [0, 1]], bridged.faces[:, [1, 2]], bridged.faces[:, [2, 0]]])
    assert max(Counter(map(tuple, half_edges.tolist())).values()) == 1  # oriented as the pieces are


def test_the_tube_restores_the_missing_area_and_the_spectrum():
    complete = capsule()
    pieces = split_pieces(banded(complete))
    bridged = bridge_pieces([(piece.mesh.vertices, piece.mesh.faces) for piece in pieces])
    full_area = complete.area
    assert triangle_areas(bridged.vertices, bridged.faces).sum() == pytest.approx(full_area, rel=0.02)
    # the lowest mode runs along the capsule: the largest piece alone (capped) is half as long, so about four
    # times as stiff; joined back, the shape is the capsule's again
    full = first_eigenvalue(complete.vertices, complete.faces)
    capped = cap_holes(pieces[0].mesh.vertices, pieces[0].mesh.faces, fairing="biharmonic")
    alone = first_eigenvalue(capped.vertices, capped.faces)
    joined = first_eigenvalue(bridged.vertices, bridged.faces)
    assert joined == pytest.approx(full, rel=0.05)
    assert alone > 2 * full


def test_a_closed_piece_is_left_out_of_the_bridged_mesh():
    pieces = split_pieces(banded(capsule()))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.3).apply_translation([3.0, 0, 0])
    parts = [(piece.mesh.vertices, piece.mesh.faces) for piece in pieces] + [(ball.vertices, ball.faces)]
    bridged = bridge_pieces(parts)
    assert bridged.joined == (True, True, False)
    assert bridged.n_original_vertices == sum(piece.mesh.n_vertices for piece in pieces)
    assert bridged.faces.max() < len(bridged.vertices)
    assert vertex_components(bridged.faces, len(bridged.vertices))[0] == 1


def test_describe_query_bridges_every_piece_and_excludes_each_ones_boundary():
    mesh = banded(capsule())
    largest_only = describe_query(mesh, replace(PRESETS["robust"], bridge_share=None))
    bridged = describe_query(mesh, BRIDGED)
    assert [piece.used for piece in largest_only.pieces] == [True, False]
    assert [piece.used for piece in bridged.pieces] == [True, True]
    assert all(piece.reason is None and piece.descriptors > 0 for piece in bridged.pieces)
    assert bridged.n_descriptors == sum(piece.descriptors for piece in bridged.pieces)
    assert bridged.n_descriptors > largest_only.n_descriptors
    # rows index the whole query mesh, none on or next to the boundary the holes left
    near_boundary = np.zeros(mesh.n_vertices, dtype=bool)
    near_boundary[mesh.faces[mesh.boundary_vertices[mesh.faces].any(axis=1)].ravel()] = True
    assert not near_boundary[bridged.kept_vertices].any()
    assert len(np.unique(bridged.kept_vertices)) == bridged.n_descriptors
    assert bridged.timings["bridging"] >= 0
    np.testing.assert_allclose(np.linalg.norm(bridged.descriptors, axis=1), 1.0, rtol=1e-5)


def test_a_connected_query_is_described_as_without_bridges():
    mesh = capsule()
    a, b = describe_query(mesh, replace(PRESETS["robust"], bridge_share=None)), describe_query(mesh, BRIDGED)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    np.testing.assert_array_equal(a.kept_vertices, b.kept_vertices)


def test_bridge_share_excludes_min_piece_share_and_is_versioned_only_when_set():
    with pytest.raises(ValueError, match="bridge_share"):
        Params(bridge_share=0.1, min_piece_share=0.02)
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="bridge_share"):
            Params(bridge_share=bad)
    assert PRESETS["paper"].bridge_share is None and PRESETS["robust"].bridge_share == 0.1
    for preset in PRESETS.values():
        unbridged = replace(preset, bridge_share=None)
        assert replace(preset, bridge_share=0.1).version != unbridged.version
        assert replace(preset, bridge_share=0.1).version != replace(preset, bridge_share=0.2).version
    # off is left out of the hash: the paper's version is the one it had before the field existed
    assert PRESETS["paper"].version == replace(PRESETS["paper"], bridge_share=None).version == "r1-a37016c47096"
