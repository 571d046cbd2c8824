"""describe(): descriptors + dictionary end to end; parameters, bad input, and real pose pairs."""

import csv
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from sparseshape import PRESETS, InvalidMeshError, Params, describe, describe_query, distance, load_mesh
from sparseshape.bof import global_descriptors
from sparseshape.mesh import clean_mesh
from sparseshape.pipeline import learn_dictionary
from sparseshape.sparse import KSVD_CODINGS, KSVD_REPLACEMENTS, ksvd

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
FAST = Params(max_iter=60)


def cut_sphere(subdivisions=3):
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    keep = s.triangles_center[:, 2] < 0.6
    return clean_mesh(s.vertices, s.faces[keep])


def test_describe_excludes_the_boundary_band_and_learns_a_dictionary():
    mesh = cut_sphere()
    result = describe(mesh, FAST)
    excluded = mesh.excluded_vertices
    assert result.descriptors.shape == (int((~excluded).sum()), 10)
    assert result.descriptors.dtype == np.float32
    np.testing.assert_array_equal(result.kept_vertices, np.flatnonzero(~excluded))
    assert result.boundary_vertices_excluded == int(excluded.sum()) > 0
    np.testing.assert_allclose(np.linalg.norm(result.descriptors, axis=1), 1.0, rtol=1e-5)
    assert result.dictionary.shape == (10, 12) and result.dictionary.dtype == np.float32
    assert 0 <= result.training_error < 1e-2
    assert result.params_version == FAST.version
    assert {"laplacian", "eigenpairs", "descriptors", "ksvd"} <= set(result.timings)


@pytest.mark.parametrize("signature, size", [("ihks", 10), ("sihks", 10), ("sihks+ihks", 20), ("sihks+ihks/10", 10)])
def test_descriptor_size_is_the_width_describe_gives(signature, size):
    params = replace(FAST, signature=signature)
    result = describe(cut_sphere(), params)
    assert params.descriptor_size == size == result.descriptors.shape[1] == result.dictionary.shape[0]


def test_describe_query_has_no_dictionary():
    result = describe_query(cut_sphere())
    assert result.dictionary is None and result.training_error is None
    assert result.n_descriptors > 12


def test_boundary_rings_widen_the_exclusion():
    mesh = cut_sphere()
    narrow = describe_query(mesh, Params(boundary_rings=1))
    wide = describe_query(mesh, Params(boundary_rings=3))
    assert wide.n_descriptors < narrow.n_descriptors


def test_same_seed_same_bytes_other_seed_other_dictionary():
    mesh = cut_sphere()
    first, again = describe(mesh, FAST), describe(mesh, FAST)
    assert first.dictionary.tobytes() == again.dictionary.tobytes()
    other = describe(mesh, replace(FAST, seed=1))
    assert other.dictionary.tobytes() != first.dictionary.tobytes()


def test_params_version_is_stable_and_tracks_every_parameter():
    assert Params().version == Params().version == PRESETS["paper"].version
    assert replace(Params(), preset="renamed").version == Params().version
    for change in [dict(sparsity=3), dict(n_atoms=24), dict(max_iter=10), dict(laplacian="cotangent"),
                   dict(boundary_rings=2), dict(seed=4), dict(time_window=0.2), dict(ksvd_coding="keep-better"),
                   dict(signature="sihks"), dict(cap_fairing="biharmonic"), dict(cap_rings="adaptive"),
                   dict(ksvd_replacement="unused+duplicates")]:
        assert replace(Params(), **change).version != Params().version, change
    with pytest.raises(ValueError, match="sparsity"):
        Params(sparsity=0)
    with pytest.raises(ValueError, match="laplacian"):
        Params(laplacian="magic")
    with pytest.raises(ValueError, match="ksvd_coding"):
        Params(ksvd_coding="optimal")
    with pytest.raises(ValueError, match="ksvd_replacement"):
        Params(ksvd_replacement="duplicates")
    with pytest.raises(ValueError, match="cap_fairing"):
        Params(cap_fairing="plaster")
    with pytest.raises(ValueError, match="cap_rings"):
        Params(cap_rings="spiral")


def test_the_old_ksvd_variant_keeps_the_version_it_had_before_the_fields_existed():
    """Stored dictionaries are keyed by version: robust's parameters with the keep-better coding and
    near-duplicate replacement of issue 8 still hash to the version robust had before issue 13, and the preset's
    change of coding gave it a new one (its stored shapes are re-described by `sparseshape reindex`)."""
    unbridged = replace(PRESETS["robust"], bridge_share=None)
    assert unbridged.version == "r1-302955292124"  # before a query's pieces were joined
    assert replace(unbridged, augment_share=None).version == "r1-916967a66df5"  # before the fixed share
    assert replace(unbridged, augment=None, augment_share=None).version == "r1-2164ed4eb90f"  # no versions
    uniform_robust = replace(unbridged, augment=None, augment_share=None, cap_rings="uniform")
    assert uniform_robust.version == "r1-b44b2be7284f"  # robust before the adaptive cap rings
    membrane_robust = replace(uniform_robust, cap_fairing="membrane")
    assert membrane_robust.version == "r1-38f6b707f7b1"  # robust before the biharmonic caps
    old_robust = replace(
        membrane_robust, ksvd_coding="keep-better", ksvd_replacement="unused+duplicates", signature="ihks",
        time_window=0.1,
    )
    assert old_robust.version == "r1-5e5677548244"
    ihks_robust = replace(membrane_robust, signature="ihks", time_window=0.1)
    assert ihks_robust.version == "r1-a43341858290"  # robust before its window
    assert replace(ihks_robust, time_window=0.4).version == "r1-5955440e9ca7"  # robust before the scale-invariant HKS
    sihks_robust = replace(membrane_robust, signature="sihks", time_window=0.1)
    assert sihks_robust.version == "r1-d5501a18385b"  # robust before the projected pair
    assert PRESETS["robust"].version != old_robust.version
    variants = {replace(Params(), ksvd_coding=c, ksvd_replacement=r).version
                for c in KSVD_CODINGS for r in KSVD_REPLACEMENTS}
    assert len(variants) == 4  # leaving a field out of the hash at one value still tells all four apart


def test_describe_passes_every_ksvd_field_to_ksvd():
    mesh = cut_sphere()
    X = describe_query(mesh, FAST).descriptors.astype(np.float64)
    dictionaries = set()
    for coding in KSVD_CODINGS:
        for replacement in KSVD_REPLACEMENTS:
            params = replace(FAST, ksvd_coding=coding, ksvd_replacement=replacement)
            direct = ksvd(X, n_atoms=12, sparsity=2, max_iter=60, tol=0.0, seed=0, coding=coding,
                          replacement=replacement)
            described = describe(mesh, params).dictionary
            assert described.tobytes() == direct.dictionary.astype(np.float32).tobytes(), params
            assert learn_dictionary(X, params).dictionary.tobytes() == direct.dictionary.tobytes()
            dictionaries.add(described.tobytes())
    assert len(dictionaries) >= 2  # the variants do differ here


def test_paper_preset_holds_the_papers_parameters():
    paper = PRESETS["paper"]
    assert (paper.n_eigenpairs, paper.n_times, paper.time_window, paper.n_atoms, paper.sparsity,
            paper.max_iter, paper.boundary_rings) == (100, 10, 0.1, 12, 2, 1000, 1)
    assert (paper.ksvd_coding, paper.ksvd_replacement) == ("greedy", "unused")


def strip(n=12):
    """A flat strip two triangles wide: every vertex is on the boundary."""
    xs = np.arange(n, dtype=float)
    vertices = np.concatenate([np.c_[xs, np.zeros(n), np.zeros(n)], np.c_[xs, np.ones(n), np.zeros(n)]])
    faces = [[i, i + 1, n + i] for i in range(n - 1)] + [[i + 1, n + i + 1, n + i] for i in range(n - 1)]
    return vertices, np.array(faces)


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: clean_mesh(*strip()), "boundary"),
        (lambda: clean_mesh(np.eye(3), np.array([[0, 1, 2]])), "vertices"),
        (lambda: clean_mesh(trimesh.creation.box().vertices[:5], np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4]])),
         "vertices"),
    ],
)
def test_meshes_too_small_or_all_boundary_are_rejected(build, message):
    with pytest.raises(InvalidMeshError, match=message):
        describe(build(), FAST)


def test_two_disjoint_spheres_describe_the_larger():
    big = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    small = trimesh.creation.icosphere(subdivisions=2, radius=0.3).apply_translation([5, 0, 0])
    both = trimesh.util.concatenate([big, small])
    result = describe(load_mesh(both.export(file_type="ply"), "ply"), FAST)
    assert result.n_vertices == len(big.vertices)
    assert result.components_removed == 1


def sumner_pairs():
    labels = DATA / "sumner_poses" / "labels.csv"
    if not labels.exists():
        pytest.skip(f"real meshes not present at {labels.parent} (licensed data, not shipped)")
    rows = list(csv.DictReader(labels.open()))
    chosen = {}
    for row in rows:
        chosen.setdefault(row["class"], [])
        if len(chosen[row["class"]]) < 2:
            chosen[row["class"]].append(DATA / "sumner_poses" / "meshes" / row["file"])
    return {label: chosen[label] for label in ("cat", "horse", "elephant")}


@pytest.mark.slow
def test_real_pose_pairs_of_one_class_score_closer_than_other_classes():
    pairs = sumner_pairs()
    params = Params(max_iter=200)
    described = {label: [describe(load_mesh(path), params) for path in paths] for label, paths in pairs.items()}
    for label, (database, query) in described.items():
        same = distance(database.dictionary, query.descriptors)
        for other, (other_database, _) in described.items():
            if other != label:
                cross = distance(other_database.dictionary, query.descriptors)
                assert same < cross, f"{label} query: own class {same:.3g} vs {other} {cross:.3g}"


def test_capping_keeps_descriptors_on_original_vertices_only():
    mesh = cut_sphere()
    plain = describe_query(mesh, Params())
    capped = describe_query(mesh, Params(cap_holes=True))
    np.testing.assert_array_equal(capped.kept_vertices, plain.kept_vertices)
    assert capped.n_vertices == mesh.n_vertices
    assert "capping" in capped.timings
    assert not np.allclose(capped.descriptors, plain.descriptors)  # the spectrum changed
    faired = describe_query(mesh, Params(cap_holes=True, cap_fairing="biharmonic"))
    np.testing.assert_array_equal(faired.kept_vertices, plain.kept_vertices)
    assert not np.allclose(faired.descriptors, capped.descriptors)  # the fairing reaches the descriptors


def test_robust_preset_differs_from_paper_only_where_documented():
    robust, paper = PRESETS["robust"], PRESETS["paper"]
    assert robust.version != paper.version
    assert (robust.ksvd_coding, robust.ksvd_replacement) == ("greedy", "unused")
    assert robust.signature == "sihks+ihks/10" and paper.signature == "ihks"
    assert (robust.time_window, paper.time_window) == (0.4, 0.1)
    assert robust.cap_fairing == "biharmonic" and paper.cap_fairing == "membrane"
    assert robust.cap_rings == "adaptive" and paper.cap_rings == "uniform"
    assert robust.augment == "cuts:2" and paper.augment is None
    assert robust.augment_share == 0.5 and paper.augment_share is None
    assert robust.bridge_share == 0.1 and paper.bridge_share is None
    assert replace(robust, preset="paper", augment=None, augment_share=None, bridge_share=None, cap_holes=False,
                   cap_fairing=paper.cap_fairing, cap_rings=paper.cap_rings, max_iter=paper.max_iter,
                   signature=paper.signature, time_window=paper.time_window, ksvd_coding=paper.ksvd_coding,
                   ksvd_replacement=paper.ksvd_replacement) == paper


def test_preset_versions_are_pinned():
    # A stored dictionary is valid only under its version: a new Params field that moves these (say, one missing
    # from UNVERSIONED_AT) makes every deployment reindex. Change the pins only together with a deliberate change.
    from sparseshape import PRESETS

    assert PRESETS["paper"].version == "r1-a37016c47096"
    assert PRESETS["robust"].version == "r1-14e60978bcb1"


def test_a_shape_described_as_it_is_gives_the_global_descriptors_of_a_second_solve():
    """One eigen solve serves the I-HKS and the global descriptors a complete query is fused with: they are those
    of `global_descriptors`' own solve, bit for bit, where describe solved the same problem (nothing capped)."""
    sphere = trimesh.creation.icosphere(subdivisions=3)
    closed = clean_mesh(sphere.vertices * [1.0, 1.3, 0.8], sphere.faces)
    robust = PRESETS["robust"]
    for mesh, params in ((closed, robust), (cut_sphere(), replace(robust, cap_holes=False))):
        described = describe_query(mesh, params)
        solved = global_descriptors(mesh, params.laplacian)
        assert described.global_features is not None
        np.testing.assert_array_equal(described.global_features.histogram, solved.histogram)
        np.testing.assert_array_equal(described.global_features.shape_dna, solved.shape_dna)
        assert described.eigenvalues.shape == (params.n_eigenpairs,)  # the I-HKS's own count
    # capped holes, or pieces joined by bridges, are another problem than the mesh as it is: none given
    assert describe_query(cut_sphere(), robust).global_features is None
    two = trimesh.util.concatenate([sphere, trimesh.creation.icosphere(2).apply_translation([3.0, 0, 0])])
    pieces = clean_mesh(two.vertices, two.faces, keep="pieces")
    assert describe_query(pieces, robust).global_features is None  # bridged
    apart = describe_query(pieces, replace(robust, bridge_share=None))
    np.testing.assert_array_equal(apart.global_features.histogram, global_descriptors(pieces).histogram)
    assert describe(closed, FAST).global_features is not None


def test_a_capped_query_gets_the_global_descriptors_of_its_capped_surface():
    """A partial query's histogram and Shape-DNA come from the solve of its capped surface (one eigenpair more),
    read at its own vertices: nearer the whole shape's than those of the open cut as it is, and nothing for a
    mesh that needed no cap. A stored shape keeps its first partial version's the same way."""
    sphere = trimesh.creation.icosphere(subdivisions=4)
    whole = clean_mesh(sphere.vertices * [1.0, 1.3, 0.8], sphere.faces)
    keep = sphere.triangles_center[:, 2] < 0.5
    cut = clean_mesh(sphere.vertices * [1.0, 1.3, 0.8], sphere.faces[keep])
    robust = PRESETS["robust"]
    capped = describe_query(cut, robust).capped_features
    assert capped is not None and capped.histogram.shape == (64,) and capped.shape_dna.shape == (30,)
    assert describe_query(whole, robust).capped_features is None
    whole_features, open_features = global_descriptors(whole), global_descriptors(cut)
    assert np.abs(capped.histogram - whole_features.histogram).sum() < np.abs(
        open_features.histogram - whole_features.histogram).sum()
    assert np.linalg.norm(capped.shape_dna - whole_features.shape_dna) < np.linalg.norm(
        open_features.shape_dna - whole_features.shape_dna)
    assert describe_query(cut, replace(robust, cap_holes=False)).capped_features is None
    stored = describe(whole, replace(robust, max_iter=5))
    assert stored.version_features is not None
    first = describe_query(stored.version_meshes[0], robust).capped_features
    np.testing.assert_array_equal(stored.version_features.histogram, first.histogram)
