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
