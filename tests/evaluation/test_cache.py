"""Cache keys depend on what each stage reads: descriptors on descriptor fields, dictionaries on every field."""

from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from sparseshape import PRESETS, Params, describe, load_mesh
from sparseshape.evaluation import cache, tasks
from tests.core.shapes import make_creature


def test_every_params_field_is_classified():
    # A new Params field must be added to DESCRIPTOR_FIELDS (describe_query reads it), DICTIONARY_FIELDS (only
    # K-SVD or scoring read it) or LABEL_FIELDS; until then it is keyed as a descriptor field (never stale, just
    # recomputed), and this test says which one is missing.
    assert cache.unclassified_fields() == []
    groups = [cache.DESCRIPTOR_FIELDS, cache.DICTIONARY_FIELDS, cache.LABEL_FIELDS]
    assert sum(len(g) for g in groups) == len({name for g in groups for name in g})  # no field in two groups
    assert {f.name for f in fields(Params)} == {name for g in groups for name in g}


def test_an_unclassified_field_is_keyed_like_a_descriptor_field(monkeypatch):
    monkeypatch.setattr(cache, "DICTIONARY_FIELDS", tuple(f for f in cache.DICTIONARY_FIELDS if f != "max_iter"))
    assert "max_iter" in cache.descriptor_fields()
    assert cache.descriptor_key(Params()) != cache.descriptor_key(Params(max_iter=50))


@pytest.mark.parametrize(
    "change",
    [
        {"max_iter": 50},
        {"coding": "exact"},
        {"sparsity": 3},
        {"tolerance": 1e-6},
        {"ksvd_coding": "keep-better"},
        {"ksvd_replacement": "unused+duplicates"},
        {"preset": "x"},
    ],
)
def test_descriptor_key_ignores_dictionary_only_fields(change):
    base = Params()
    varied = replace(base, **change)
    assert cache.descriptor_key(varied) == cache.descriptor_key(base)
    assert cache.baseline_key(varied) == cache.baseline_key(base)
    if "preset" not in change:
        assert cache.dictionary_key(varied) != cache.dictionary_key(base)


@pytest.mark.parametrize("change", [{"n_times": 8}, {"cap_holes": True}, {"n_eigenpairs": 50}, {"time_window": 0.2}])
def test_descriptor_key_changes_with_descriptor_fields(change):
    base = Params()
    varied = replace(base, **change)
    assert cache.descriptor_key(varied) != cache.descriptor_key(base)
    assert cache.dictionary_key(varied) != cache.dictionary_key(base)


def test_baseline_key_reads_the_laplacian_only():
    assert cache.baseline_key(Params(laplacian="cotangent")) != cache.baseline_key(Params())
    assert cache.baseline_key(Params(n_times=8, cap_holes=True)) == cache.baseline_key(Params())


def test_cut_key_changes_with_every_part_of_a_query():
    keys = cache.StageKeys.of(Params())
    base = ("sha", "holes", 2, (0.1, 0.2, 0.3), 4, 7)
    key = cache.cut_key(keys, *base)
    for position, other in enumerate(("sha2", "cuts", 3, (0.1, 0.25, 0.3), 5, 8)):
        changed = list(base)
        changed[position] = other
        assert cache.cut_key(keys, *changed) != key
    assert cache.cut_key(cache.StageKeys.of(Params(max_iter=5)), *base) == key  # cuts never read Params


def test_every_module_hashed_into_a_key_exists():
    # code_digest skips a missing file, so a renamed module would silently stop invalidating the cache
    package = Path(cache.__file__).resolve().parents[1]
    assert [name for name in cache.CODE_MODULES if not (package / name).is_file()] == []


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_the_evaluations_dictionary_is_describes_dictionary(preset, tmp_path):
    # the evaluation's database stage learns dictionaries from cached descriptors (its own and, with `augment`,
    # its partial versions'): for every preset they must be the dictionaries `describe` learns from the mesh
    params = replace(PRESETS[preset], max_iter=min(PRESETS[preset].max_iter, 40))
    mesh = make_creature("tripod", pose_seed=2, subdivisions=3)
    path = tmp_path / "tripod.ply"
    path.write_bytes(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(file_type="ply"))
    loaded = load_mesh(path)
    described = describe(loaded, params)
    keys = cache.StageKeys.of(params)
    for cache_dir in (None, str(tmp_path / "cache"), str(tmp_path / "cache")):  # computed, stored, read back
        entry = tasks.database_task(str(path), "sha", params, keys, cache_dir)
        np.testing.assert_array_equal(entry["dictionary"], described.dictionary)
        assert entry["ksvd_iterations"] == described.ksvd_iterations
    assert ("versions" in described.timings) == (params.augment is not None)


def test_a_draw_of_versions_keys_the_versions_and_dictionaries_only():
    params = PRESETS["robust"]
    first, other = cache.StageKeys.of(params), cache.StageKeys.of(params, version_draw=1)
    assert cache.StageKeys.of(params, version_draw=0) == first  # draw 0: the keys from before draws existed
    assert (other.descriptors, other.baselines, other.cuts) == (first.descriptors, first.baselines, first.cuts)
    assert other.versions != first.versions and other.dictionaries != first.dictionaries
    assert cache.StageKeys.of(params, version_draw=2).dictionaries not in (first.dictionaries, other.dictionaries)


def test_a_database_shape_learns_from_its_draw_of_versions(tmp_path):
    params = replace(PRESETS["robust"], max_iter=10)
    mesh = make_creature("tripod", pose_seed=2, subdivisions=3)
    path = tmp_path / "tripod.ply"
    path.write_bytes(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(file_type="ply"))
    store = str(tmp_path / "cache")
    first = tasks.database_task(str(path), "sha", params, cache.StageKeys.of(params), store)
    other = tasks.database_task(str(path), "sha", params, cache.StageKeys.of(params, version_draw=1), store)
    np.testing.assert_array_equal(first["descriptors"], other["descriptors"])  # the shape's own: shared
    assert not np.array_equal(first["dictionary"], other["dictionary"])  # learned from another cut of it
    again = tasks.database_task(str(path), "sha", params, cache.StageKeys.of(params), store)
    np.testing.assert_array_equal(again["dictionary"], first["dictionary"])  # each draw read back as its own


def test_entries_round_trip_and_a_torn_file_reads_as_missing(tmp_path):
    file = cache.cache_file(str(tmp_path), "descriptors", "k")
    cache.save(file, {"descriptors": np.ones((3, 2), dtype=np.float32), "n_vertices": 5})
    loaded = cache.load(file)
    assert loaded["n_vertices"] == 5 and loaded["descriptors"].dtype == np.float32
    file.write_bytes(b"not a zip")
    assert cache.load(file) is None
    assert cache.cache_file(None, "descriptors", "k") is None and cache.load(None) is None
