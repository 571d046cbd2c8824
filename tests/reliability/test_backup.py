"""``sparseshape backup`` / ``restore`` (issue 16): a backup taken while the service runs restores into an empty
data directory and database, and the restored service gives the same search results."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import ROOT, SHAPE_CLASSES, mesh_bytes, settings_env

SPARSESHAPE = [sys.executable, "-c", "from app.cli import main; main()"]


def cli(settings, *args):  # type: ignore[no-untyped-def]
    return subprocess.run(
        [*SPARSESHAPE, *args], env=settings_env(settings), cwd=ROOT, capture_output=True, text=True, timeout=300
    )


def rankings(service) -> list[list[tuple[int, float]]]:  # type: ignore[no-untyped-def]
    results = []
    for kind in SHAPE_CLASSES:
        response = service.search(mesh_bytes(kind, 2), top_k=6)
        assert response.status_code == 200, response.text
        results.append([(m["shape_id"], round(m["distance"], 6)) for m in response.json()["matches"]])
    return results


def test_a_backup_restores_into_an_empty_data_dir_with_the_same_results(
    backend, make_settings, live_service, tmp_path
):  # type: ignore[no-untyped-def]
    source = make_settings(backend)
    service = live_service(source, workers=1)
    ids = []
    for kind in SHAPE_CLASSES:
        for variant in (0, 1):
            response = service.upload(mesh_bytes(kind, variant), f"{kind}{variant}.off", label=kind)
            assert response.status_code == 202, response.text
            ids.append(response.json()["id"])
    service.wait_status(ids, timeout=180)
    before = rankings(service)
    assert all(len(r) == len(ids) for r in before)

    done = cli(source, "backup", str(tmp_path / "backup"))  # online: the service keeps running
    assert done.returncode == 0, done.stdout + done.stderr
    assert "6 shapes" in done.stdout
    again = cli(source, "backup", str(tmp_path / "backup"))
    assert again.returncode == 1 and "not an empty directory" in again.stderr

    refused = cli(source, "restore", str(tmp_path / "backup"))  # the source is in use: not without --force
    assert refused.returncode == 1 and "not empty" in refused.stderr and "--force" in refused.stderr

    target = make_settings(backend, migrate=False)  # a fresh database and an empty data directory
    done = cli(target, "restore", str(tmp_path / "backup"))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "restored 6 shapes" in done.stdout
    restored = live_service(target, workers=0)
    assert rankings(restored) == before
    listed = restored.client.get("/v1/shapes", params={"limit": 50}).json()
    original = restored.client.get(f"/v1/shapes/{ids[0]}/file")
    assert original.status_code == 200 and original.content == mesh_bytes(SHAPE_CLASSES[0], 0)
    assert {s["id"] for s in listed["items"]} == set(ids)
