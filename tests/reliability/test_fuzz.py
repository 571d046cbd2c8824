"""Property-based fuzzing of the HTTP API from its own OpenAPI schema (schemathesis, bounded).

Every operation gets ``MAX_EXAMPLES`` generated requests, schema-valid and schema-violating; each response
must not be a 5xx and must match what the schema declares (status code, content type, body, headers).
"""

from __future__ import annotations

import atexit
import tempfile
import uuid
from collections.abc import Callable
from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from app.main import create_app
from app.settings import Settings
from app.store.migrate import upgrade
from tests.conftest import TEST_DEFAULTS, _pg_admin_url

MAX_EXAMPLES = 25
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
    response_headers_conformance,
]


def _database_url() -> tuple[str, Callable[[], None]]:
    """PostgreSQL when there is one (the stricter database: NUL in text, 32-bit ids), else an SQLite file.

    Made at import: schemathesis reads the schema when the module is collected.
    """
    import sqlalchemy as sa

    admin = _pg_admin_url()
    if admin is None:
        path = Path(tempfile.mkdtemp(prefix="fuzz-")) / "fuzz.db"
        return f"sqlite:///{path}", lambda: None
    name = f"sparseshape_fuzz_{uuid.uuid4().hex[:12]}"
    engine = sa.create_engine(admin, isolation_level="AUTOCOMMIT")
    with engine.connect() as connection:
        connection.execute(sa.text(f'CREATE DATABASE "{name}"'))

    def drop() -> None:
        with engine.connect() as connection:
            connection.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        engine.dispose()

    return admin.rsplit("/", 1)[0] + f"/{name}", drop


_URL, _DROP = _database_url()
atexit.register(_DROP)
SETTINGS = Settings(
    database_url=_URL,
    data_dir=Path(tempfile.mkdtemp(prefix="fuzz-data-")),
    max_upload_bytes=2_000_000,
    **TEST_DEFAULTS,
)
upgrade(SETTINGS)
schema = schemathesis.openapi.from_asgi("/openapi.json", create_app(SETTINGS))
schema.config.generation.update(modes=["positive", "negative"], max_examples=MAX_EXAMPLES)


@schema.parametrize()
@settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,
    database=None,
)
def test_api_conforms_to_its_schema(case):
    case.call_and_validate(checks=CHECKS)
