"""API keys: every write endpoint is 401 without a key, 403 with a revoked one, and succeeds with a valid one;
keys are managed by `sparseshape keys`, stored hashed, and never logged."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.api.deps import WRITE_METHODS
from app.logs import JsonFormatter
from app.main import create_app
from app.store.db import make_engine
from app.store.models import ApiKey
from tests.conftest import ROOT, mesh_bytes, settings_env

# The write endpoints, by (method, route). A new one must be added here, and so gets tested.
WRITES = {("POST", "/v1/shapes"), ("PATCH", "/v1/shapes/{shape_id}"), ("DELETE", "/v1/shapes/{shape_id}")}


def _cli(settings, *args: str) -> str:
    done = subprocess.run(
        [str(Path(sys.executable).parent / "sparseshape"), *args],
        env=settings_env(settings),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


def _write_routes(app) -> set[tuple[str, str]]:
    """Every write operation the API declares (from its OpenAPI schema), searches aside."""
    found = set()
    for path, operations in app.openapi()["paths"].items():
        for method in operations:
            if method.upper() in WRITE_METHODS and path != "/v1/search":
                found.add((method.upper(), path))
    return found


def _call(client, method, path, shape_id, headers, variant):
    if method == "POST":
        return client.post(
            path, files={"file": (f"k{variant}.off", mesh_bytes("torus", 30 + variant))}, headers=headers
        )
    body = {"json": {"label": f"k{variant}"}} if method == "PATCH" else {}
    return client.request(method, path.format(shape_id=shape_id), headers=headers, **body)


@pytest.mark.parametrize("backend", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def test_keys_table_401_403_and_success_on_every_write(make_settings, backend, caplog):
    settings = make_settings(backend)
    app = create_app(settings)
    assert _write_routes(app) == WRITES
    with TestClient(app) as client:
        # no key anywhere: the embedded default is open
        open_upload = client.post("/v1/shapes", files={"file": ("o.off", mesh_bytes("torus", 29))})
        assert open_upload.status_code == 202, open_upload.text

        valid = _cli(settings, "keys", "create", "alice").strip().splitlines()[-1]
        revoked = _cli(settings, "keys", "create", "mallory").strip().splitlines()[-1]
        assert valid.startswith("ssk_") and revoked.startswith("ssk_")
        assert "revoked" in _cli(settings, "keys", "revoke", revoked.split("_")[1])
        listing = _cli(settings, "keys", "list")
        assert "alice" in listing and "mallory" in listing
        assert valid.split("_", 2)[2] not in listing and revoked.split("_", 2)[2] not in listing

        caplog.set_level(logging.DEBUG)
        shape_id = open_upload.json()["id"]
        for variant, (method, path) in enumerate(sorted(WRITES, key=lambda w: (w[0] == "DELETE", w))):  # DELETE last
            none = _call(client, method, path, shape_id, {}, variant)
            assert none.status_code == 401 and none.json()["error"] == "Unauthorized", (method, path, none.text)
            wrong = _call(client, method, path, shape_id, {"Authorization": "Bearer ssk_00000000_nope"}, variant)
            assert wrong.status_code == 401, (method, path, wrong.text)
            forged = _call(client, method, path, shape_id, {"Authorization": f"Bearer {valid[:-2]}xx"}, variant)
            assert forged.status_code == 401, (method, path, forged.text)
            gone = _call(client, method, path, shape_id, {"Authorization": f"Bearer {revoked}"}, variant)
            assert gone.status_code == 403 and gone.json()["error"] == "Forbidden", (method, path, gone.text)
            ok = _call(client, method, path, shape_id, {"Authorization": f"Bearer {valid}"}, variant)
            assert 200 <= ok.status_code < 300, (method, path, ok.text)
        # reads stay open
        assert client.get("/v1/shapes").status_code == 200
        assert client.post("/v1/search", files={"file": ("q.off", mesh_bytes("torus", 2))}).status_code == 200

    formatter = JsonFormatter()
    logged = "\n".join(formatter.format(record) for record in caplog.records)
    for key in (valid, revoked):
        assert key not in logged and key.split("_", 2)[2] not in logged
    engine = make_engine(settings)
    with Session(engine) as session:
        rows = session.scalars(select(ApiKey)).all()
        stored = " ".join(f"{r.key_id} {r.salt} {r.secret_hash} {r.name}" for r in rows)
    engine.dispose()
    assert len(rows) == 2 and valid.split("_", 2)[2] not in stored  # hashed at rest
    assert len({r.salt for r in rows}) == 2  # a salt per key


@pytest.mark.parametrize("backend", ["sqlite"])
def test_env_keys_and_search_auth(make_settings, backend):
    settings = make_settings(backend, api_keys=["env-secret"], auth_search=True)
    with TestClient(create_app(settings)) as client:
        files = {"file": ("q.off", mesh_bytes("torus", 2))}
        assert client.post("/v1/search", files=files).status_code == 401
        assert client.get("/v1/shapes/1/similar").status_code == 401
        good = {"Authorization": "Bearer env-secret"}
        assert client.post("/v1/search", files=files, headers=good).status_code == 200
        created = client.post("/v1/shapes", files={"file": ("e.off", mesh_bytes("torus", 40))}, headers=good)
        assert created.status_code == 202, created.text
        assert client.delete(f"/v1/shapes/{created.json()['id']}").status_code == 401
        assert client.delete(f"/v1/shapes/{created.json()['id']}", headers=good).status_code == 204
