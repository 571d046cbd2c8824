"""Migrations: upgrade from an empty database to head, downgrade to base cleanly, upgrade again."""

import sqlalchemy as sa

from app.settings import Settings
from app.store.migrate import current_revision, downgrade, head_revision, upgrade

TABLES = {"shapes", "dictionaries", "jobs", "api_keys"}


def _tables(url: str) -> set[str]:
    engine = sa.create_engine(url)
    try:
        return set(sa.inspect(engine).get_table_names()) - {"alembic_version"}
    finally:
        engine.dispose()


def test_upgrade_from_empty_and_downgrade_cleanly(backend, make_database, tmp_path):
    url = make_database(backend)
    settings = Settings(database_url=url, data_dir=tmp_path)
    assert _tables(url) == set()

    upgrade(settings)
    assert _tables(url) == TABLES
    engine = sa.create_engine(url)
    assert current_revision(engine) == head_revision()
    indexes = {ix["name"] for ix in sa.inspect(engine).get_indexes("shapes")}
    assert {"ix_shapes_status", "ix_shapes_label", "ix_shapes_params_version"} <= indexes
    uniques = {u["name"] for u in sa.inspect(engine).get_unique_constraints("shapes")}
    assert "uq_shapes_sha256" in uniques  # named by the naming convention
    engine.dispose()

    downgrade(settings, "base")
    assert _tables(url) == set()
    upgrade(settings)
    assert _tables(url) == TABLES


def test_migration_files_are_dated():
    from pathlib import Path

    versions = Path(__file__).resolve().parents[2] / "migrations" / "versions"
    names = [p.name for p in versions.glob("*.py")]
    assert names and all(name[:8].isdigit() and name[8] == "_" for name in names), names


def test_the_bag_of_features_column_is_added_nullable_to_existing_dictionaries(backend, make_database, tmp_path):
    url = make_database(backend)
    settings = Settings(database_url=url, data_dir=tmp_path)
    upgrade(settings, "c4d2e3f6a7b8")  # before the column
    engine = sa.create_engine(url)
    with engine.begin() as connection:
        connection.execute(sa.text(
            "INSERT INTO shapes (name, metadata, sha256, filename, format, size_bytes, file_key, status, created_at,"
            " updated_at) VALUES ('s', '{}', :sha, 's.off', 'off', 1, 'k', 'ready', :now, :now)"
        ), {"sha": "0" * 64, "now": "2026-12-15 00:00:00"})
        connection.execute(sa.text(
            "INSERT INTO dictionaries (shape_id, params_version, data, n_times, n_atoms, created_at)"
            " SELECT id, 'v1', :data, 1, 1, :now FROM shapes"
        ), {"data": b"\0\0\0\0", "now": "2026-12-15 00:00:00"})
    upgrade(settings)
    columns = {c["name"]: c for c in sa.inspect(engine).get_columns("dictionaries")}
    assert columns["bof"]["nullable"]
    with engine.connect() as connection:
        assert connection.execute(sa.text("SELECT bof FROM dictionaries")).scalar_one() is None
    downgrade(settings, "c4d2e3f6a7b8")
    assert "bof" not in {c["name"] for c in sa.inspect(engine).get_columns("dictionaries")}
    engine.dispose()
