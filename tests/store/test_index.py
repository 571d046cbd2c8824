"""Search index: incremental refresh from the database, removal at once, label mask (ranking: tests/core)."""

from datetime import timedelta

import numpy as np
import pytest
from sqlalchemy import delete, update

from app.store.db import make_engine, session_factory, transaction
from app.store.index import ShapeIndex
from app.store.models import Dictionary, Shape, utcnow
from app.store.repositories import ShapeRepository


@pytest.fixture
def store(settings):
    """(a write-session factory, a ShapeIndex of params version "v1" polling without rate limit)."""
    engine = make_engine(settings)
    yield session_factory(engine, write=True), ShapeIndex(engine, "v1", min_interval_s=0.0)
    engine.dispose()


def _ready_shape(session, i, label, version="v1"):
    shape, _ = ShapeRepository(session).create_with_job(
        name=f"s{i}",
        label=label,
        sha256=f"{i:064x}",
        filename="x.off",
        format="off",
        size_bytes=1,
        file_key="0" * 64,
        metadata_={},
    )
    session.execute(
        update(Shape)
        .where(Shape.id == shape.id)
        .values(status="ready", params_version=version, updated_at=utcnow())
    )
    ShapeRepository(session).put_dictionary(shape.id, version, np.full((10, 12), i, dtype=np.float32), 0.0)
    return shape.id


def test_refresh_is_incremental_and_removal_immediate(store):
    writer, index = store
    assert index.refresh().size == 0
    with transaction(writer) as session:
        a = _ready_shape(session, 1, "cat")
        b = _ready_shape(session, 2, "dog")
        _ready_shape(session, 3, "cat", version="other")  # other params: not indexed
    snap = index.refresh()
    assert snap.ids.tolist() == [a, b]
    assert snap.dictionaries.shape == (2, 10, 12) and snap.dictionaries.dtype == np.float32
    assert snap.dictionaries.flags.c_contiguous
    assert snap.select(label="cat").ids.tolist() == [a]
    assert snap.select(label="dog").ids.tolist() == [b]
    assert snap.select() is snap  # no filter, no copy

    with transaction(writer) as session:
        c = _ready_shape(session, 4, "cat")
    assert index.refresh().ids.tolist() == [a, b, c]

    index.remove(b)  # the API's DELETE: gone before any poll
    assert index.snapshot().ids.tolist() == [a, c]
    with transaction(writer) as session:
        ShapeRepository(session).delete(session.get(Shape, b))
        ShapeRepository(session).delete(session.get(Shape, a))  # deleted by someone else: found by the poll
    assert index.refresh().ids.tolist() == [c]
    np.testing.assert_array_equal(index.snapshot().dictionaries[0], np.full((10, 12), 4, dtype=np.float32))


def test_refresh_replaces_redescribed_shapes_and_keeps_ids_sorted(store):
    writer, index = store
    with transaction(writer) as session:
        a = _ready_shape(session, 1, "cat")
        b = _ready_shape(session, 2, "dog")
        late = ShapeRepository(session).create_with_job(
            name="late", label="cat", sha256=f"{99:064x}", filename="x.off", format="off", size_bytes=1,
            file_key="0" * 64, metadata_={},
        )[0].id
    assert index.refresh().ids.tolist() == [a, b]

    with transaction(writer) as session:  # a newer id becomes ready, then an older one
        c = _ready_shape(session, 3, "cat")
    assert index.refresh().ids.tolist() == [a, b, c]  # appended
    with transaction(writer) as session:
        # later than the others by more than the poll's 1 s overlap, so that only this row is re-read
        session.execute(update(Shape).where(Shape.id == late).values(status="ready", params_version="v1",
                                                                      updated_at=utcnow() + timedelta(seconds=10)))
        ShapeRepository(session).put_dictionary(late, "v1", np.full((10, 12), 7, dtype=np.float32), 0.0)
    snap = index.refresh()
    assert snap.ids.tolist() == sorted([a, b, c, late])  # an id below the newest: merged in order

    with transaction(writer) as session:  # re-described: a new dictionary, a new updated_at
        ShapeRepository(session).put_dictionary(b, "v1", np.full((10, 12), 5, dtype=np.float32), 0.0)
        session.execute(update(Shape).where(Shape.id == b).values(updated_at=utcnow() + timedelta(seconds=20)))
    snap = index.refresh()
    assert snap.ids.tolist() == sorted([a, b, c, late])  # replaced, not added twice
    np.testing.assert_array_equal(snap.dictionaries[snap.position(b)], np.full((10, 12), 5, dtype=np.float32))
    np.testing.assert_array_equal(snap.dictionaries[snap.position(late)], np.full((10, 12), 7, dtype=np.float32))

    with transaction(writer) as session:  # no longer ready, not deleted: found by the count
        session.execute(update(Shape).where(Shape.id == a).values(status="failed",
                                                                   updated_at=utcnow() + timedelta(seconds=30)))
    snap = index.refresh()
    assert snap.ids.tolist() == sorted([b, c, late])
    assert snap.dictionaries.flags.c_contiguous and snap.labels.tolist() == [
        {b: "dog", c: "cat", late: "cat"}[i] for i in snap.ids.tolist()
    ]


def test_a_shape_ready_with_an_old_timestamp_is_found(store):
    """A writer whose clock is behind: its row's updated_at is older than the index's watermark."""
    writer, index = store
    with transaction(writer) as session:
        a = _ready_shape(session, 1, "cat")
    assert index.refresh().ids.tolist() == [a]
    with transaction(writer) as session:
        b = _ready_shape(session, 2, "dog")
        session.execute(update(Shape).where(Shape.id == b).values(updated_at=utcnow() - timedelta(minutes=5)))
    assert index.refresh().ids.tolist() == [a, b]
    assert index.refresh().ids.tolist() == [a, b]  # and the next poll is a quiet one again


def test_a_ready_shape_without_its_dictionary_neither_shows_nor_reloads(store, monkeypatch):
    writer, index = store
    with transaction(writer) as session:
        a = _ready_shape(session, 1, "cat")
        broken = _ready_shape(session, 2, "cat")
        session.execute(delete(Dictionary).where(Dictionary.shape_id == broken))
    reloads = []
    refresh_locked = index._refresh_locked
    monkeypatch.setattr(index, "_refresh_locked", lambda s, reload=False: (reloads.append(reload),
                                                                         refresh_locked(s, reload))[1])
    assert index.refresh().ids.tolist() == [a]
    assert index.refresh().ids.tolist() == [a]
    assert reloads == [False, False]  # no full reload for the row a load cannot read


def test_bag_of_features_rows_follow_their_shapes_and_are_zero_where_none(store):
    writer, index = store
    with transaction(writer) as session:
        a = _ready_shape(session, 1, "cat")
        b = _ready_shape(session, 2, "dog")
        histogram = np.linspace(0, 1, 64, dtype=np.float32)
        version = histogram[::-1].copy()
        dna = np.linspace(12.5, 400.0, 30, dtype=np.float32)  # unit-area eigenvalues: about 4 pi i
        distribution = np.arange(32, dtype=np.uint8) * 8
        ShapeRepository(session).put_dictionary(b, "v1", np.full((10, 12), 2, dtype=np.float32), 0.0, bof=histogram,
                                                shape_dna=dna, distribution=distribution, version_bof=version)
    snap = index.refresh()
    levels = np.round(histogram * 255).astype(np.uint8)  # held as levels, 255 at the largest bin
    assert snap.bof.shape == (2, 64) and snap.bof.dtype == np.uint8  # (docs/performance.md)
    assert not snap.bof[0].any() and np.array_equal(snap.bof[1], levels)  # 0: none
    assert snap.version_bof.dtype == np.uint8 and not snap.version_bof[0].any()
    np.testing.assert_array_equal(snap.version_bof[1], levels[::-1])
    assert snap.shape_dna.dtype == np.float16 and np.isnan(snap.shape_dna[0]).all()  # Shape-DNA as float16
    np.testing.assert_array_equal(snap.shape_dna[1], dna.astype(np.float16))
    assert snap.distribution.dtype == np.uint8 and not snap.distribution[0].any()  # 0: none
    assert snap.distribution[1].tolist() == distribution.tolist()
    dogs = snap.select(label="dog")
    assert dogs.ids.tolist() == [b] and np.array_equal(dogs.bof[0], levels)
    index.remove(a)
    assert np.array_equal(index.snapshot().bof, levels[None, :])
    assert np.array_equal(index.snapshot().version_bof, levels[::-1][None, :])


def test_shard_indexes_partition_the_library_by_id_and_follow_it_incrementally(store, settings):
    """A shard of sharded scoring (`ShapeIndex(shard=(r, n))`): the shapes with id % n == r, by the same poll."""
    writer, index = store
    engine = make_engine(settings)
    shards = [ShapeIndex(engine, "v1", min_interval_s=0.0, shard=(r, 3)) for r in range(3)]
    with transaction(writer) as session:
        for i in range(8):
            _ready_shape(session, i, "cat" if i % 2 else "dog")
    for round_ in range(2):  # the first load, then an incremental poll after a change
        whole = index.refresh()
        parts = [shard.refresh() for shard in shards]
        assert [p.ids.tolist() for p in parts] == [[i for i in whole.ids.tolist() if i % 3 == r] for r in range(3)]
        for part in parts:
            at = np.searchsorted(whole.ids, part.ids)
            assert part.dictionaries.tobytes() == whole.dictionaries[at].tobytes()
            assert part.labels.tolist() == whole.labels[at].tolist()
        with transaction(writer) as session:
            session.execute(update(Shape).where(Shape.id == int(whole.ids[4])).values(status="failed"))
            _ready_shape(session, 20 + round_, "cat")
    engine.dispose()
    with pytest.raises(ValueError, match="`shard` should be"):
        ShapeIndex(engine, "v1", shard=(3, 3))


def test_links_are_read_cut_to_the_index_width_and_follow_a_relink(store):
    from app.services.links import links_blob
    from app.store.index import N_LINKS

    writer, index = store
    with transaction(writer) as session:
        a, b, c = (_ready_shape(session, i, "cat") for i in (1, 2, 3))
        session.execute(update(Dictionary).where(Dictionary.shape_id == a).values(
            links=links_blob(np.array([b, c]), np.array([1.0, 0.25]))))
        session.execute(update(Dictionary).where(Dictionary.shape_id == b).values(
            links=links_blob(np.arange(100, 100 + N_LINKS + 2), np.linspace(1, 0.1, N_LINKS + 2))))
        session.execute(update(Dictionary).where(Dictionary.shape_id == c).values(links=b""))  # none to link to
    snap = index.refresh()
    assert snap.link_ids.dtype == np.int32 and snap.link_affinities.dtype == np.uint8  # 255ths
    assert snap.link_ids[0].tolist() == [b, c] + [-1] * (N_LINKS - 2)
    assert snap.link_affinities[0].tolist()[:3] == [255, 64, 0]
    assert snap.link_ids[1].tolist() == list(range(100, 100 + N_LINKS))  # the strongest N_LINKS of a longer list
    assert snap.linked.tolist() == [True, True, True] and (snap.link_ids[2] == -1).all()
    with transaction(writer) as session:  # re-described: its links are gone until the next relink
        ShapeRepository(session).put_dictionary(a, "v1", np.full((10, 12), 7, dtype=np.float32), 0.0)
        session.execute(update(Shape).where(Shape.id == a).values(updated_at=utcnow()))
    snap = index.refresh()
    assert snap.linked.tolist() == [False, True, True] and (snap.link_ids[0] == -1).all()
    assert snap.select(label="cat").linked.tolist() == [False, True, True]
    index.remove(b)
    assert index.snapshot().link_ids.shape == (2, N_LINKS) and index.snapshot().linked.tolist() == [False, True]
