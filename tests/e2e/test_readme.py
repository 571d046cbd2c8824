"""The README's curl session, CLI and Python client examples, run exactly as printed against a live service (uvicorn
and a worker, a fresh SQLite database for each block), so the README cannot drift from what the service does.

Blocks are marked ``<!-- readme-test: NAME ... -->`` on the line before their fence. The only substitution is the
base URL (``http://127.0.0.1:8000`` -> the test service's; the CLI gets it from ``SPARSESHAPE_API_URL``, as the
README says); the meshes the examples name (``cat-0.obj``, ``partial-cat.ply``, ``./meshes``...) are small
generated ones written under those names into the folder the block runs in.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ROOT, LiveService, procedural_mesh

pytestmark = pytest.mark.slow

README = ROOT / "README.md"
README_URL = "http://127.0.0.1:8000"
_MARKED = re.compile(r"^<!-- readme-test: (\w+)[^\n]*-->\n```(\w+)\n(.*?)^```$", re.MULTILINE | re.DOTALL)
_FENCE = re.compile(r"^```(\w*)\n(.*?)^```$", re.MULTILINE | re.DOTALL)
_MARK = "@@readme-test@@"


def readme_blocks() -> dict[str, tuple[str, str]]:
    """``name -> (language, code)`` of every marked fenced block of the README."""
    return {name: (lang, code) for name, lang, code in _MARKED.findall(README.read_text(encoding="utf-8"))}


def write_meshes(folder: Path) -> None:
    """The files the examples name: two library shapes (a capsule "cat", a torus "dog") and a partial query (the
    noisy capsule with one end cut off, so it has a boundary), plus ``meshes/`` and ``labels.csv`` for ingest."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cat-0.obj").write_text(procedural_mesh("capsule", 0).export(file_type="obj"))
    (folder / "dog-0.obj").write_text(procedural_mesh("torus", 0).export(file_type="obj"))
    query = procedural_mesh("capsule", 2)
    keep = query.triangles_center[:, 2] < 1.1  # the cap above z = 1.1 cut off
    query.update_faces(keep)
    query.remove_unreferenced_vertices()
    for name in ("partial-cat.ply", "query.ply"):
        (folder / name).write_bytes(query.export(file_type="ply"))
    meshes = folder / "meshes"
    meshes.mkdir(exist_ok=True)
    shutil.copy(folder / "cat-0.obj", meshes / "cat-0.obj")
    shutil.copy(folder / "dog-0.obj", meshes / "dog-0.obj")
    (folder / "labels.csv").write_text("file,label\ncat-0.obj,cat\ndog-0.obj,dog\n")


def run_shell_block(code: str, base_url: str, cwd: Path, timeout: float = 240.0) -> list[tuple[str, int, str]]:
    """Run a shell block as one bash script, command by command; ``(command, exit code, output)`` of each.

    A marker line with the exit code is printed after each command line (comment lines are left alone), so each
    command's output can be checked on its own while the variables set by one (``B``, ``HANDLE``) reach the next.
    """
    commands = [line for line in code.replace(README_URL, base_url).splitlines() if line.split("#", 1)[0].strip()]
    script = "".join(f'{line}\nprintf "\\n{_MARK} %d\\n" "$?"\n' for line in commands)
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPARSESHAPE_")}
    env |= {"SPARSESHAPE_API_URL": base_url, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{env['PATH']}"}
    env |= {"COLUMNS": "200", "NO_COLOR": "1"}  # rich: tables not wrapped, no escape codes
    done = subprocess.run(
        ["bash", "-c", script], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )
    parts = re.split(rf"\n?{_MARK} (\d+)\n", done.stdout)
    outputs, codes = parts[0:-1:2], [int(c) for c in parts[1::2]]
    assert len(codes) == len(commands), (done.stdout, done.stderr)
    return [(command, code_, out.strip()) for command, code_, out in zip(commands, codes, outputs, strict=True)]


def _only(results: list[tuple[str, int, str]], fragment: str) -> str:
    """The output of the one command containing ``fragment``."""
    found = [out for command, _, out in results if fragment in command]
    assert len(found) == 1, (fragment, [c for c, _, _ in results])
    return found[0]


@pytest.fixture
def service(live_service: Callable[..., LiveService], make_settings) -> LiveService:
    """A fresh service per block: the README's ids (shape 1, 2) are those of a fresh database."""
    return live_service(make_settings("sqlite"), workers=1)


def test_every_curl_cli_and_client_example_of_the_readme_is_marked_to_run():
    blocks = readme_blocks()
    assert set(blocks) >= {"curl", "cli", "client"}, sorted(blocks)
    marked = {code for _, code in blocks.values()}
    for _, code in _FENCE.findall(README.read_text(encoding="utf-8")):
        if "curl -s" in code or "from sparseshape_client" in code:
            assert code in marked, f"a README example that no test runs:\n{code}"


def test_the_curl_session_runs_as_printed(service, tmp_path):
    if shutil.which("jq") is None:
        pytest.skip("the README's curl session uses jq, which is not installed")
    write_meshes(tmp_path)
    results = run_shell_block(readme_blocks()["curl"][1], service.base_url, tmp_path)
    assert [(c, code) for c, code, _ in results if code != 0] == []
    for command, _, out in results:  # every answer with a body is JSON, and none is an error
        if out and "DELETE" not in command:
            assert set(json.loads(out)) != {"error", "detail"}, (command, out)

    first = json.loads(_only(results, "label=cat $B/v1/shapes"))
    assert (first["id"], first["status"], first["label"]) == (1, "queued", "cat")
    assert json.loads(_only(results, "label=dog"))["id"] == 2
    duplicate = json.loads(_only(results, "label=lion $B/v1/shapes"))
    assert duplicate["duplicate"] is True and duplicate["id"] == 1 and duplicate["label"] == "cat"
    assert "'cat'" in duplicate["note"] and "'lion'" in duplicate["note"]

    ranked = json.loads(_only(results, "top_k=5 $B/v1/search"))
    assert [m["rank"] for m in ranked["matches"]] == [1, 2] and ranked["database_size"] == 2
    assert ranked["matches"][0]["shape_id"] == 1  # the partial cat is closest to the cat
    in_query = json.loads(_only(results, "?top_k=1&label=cat"))
    assert [(m["shape_id"], m["label"]) for m in in_query["matches"]] == [(1, "cat")]
    top = json.loads(_only(results, "explain=top"))
    assert top["explain"]["shape_id"] == top["matches"][0]["shape_id"] == 1
    assert json.loads(_only(results, "explain_shape_id=2"))["explain"]["shape_id"] == 2
    by_handle = json.loads(_only(results, "explain/2"))
    assert by_handle["shape_id"] == 2 and len(by_handle["vertex_error"]) == len(by_handle["vertices"])
    similar = json.loads(_only(results, "/similar?top_k=5"))
    assert [m["shape_id"] for m in similar["matches"]] == [2]
    patched = json.loads(_only(results, "-X PATCH"))
    assert (patched["id"], patched["label"]) == (1, "lion")
    assert _only(results, "-X DELETE") == ""
    assert service.client.get("/v1/shapes/1").status_code == 404


def test_the_cli_examples_run_as_printed(service, tmp_path):
    write_meshes(tmp_path)
    results = run_shell_block(readme_blocks()["cli"][1], service.base_url, tmp_path)
    assert [(c, code, out) for c, code, out in results if code != 0] == []
    assert re.search(r"uploaded\s+2", _only(results, "sparseshape ingest")), results
    table = _only(results, "sparseshape search")
    assert re.search(r"^\s*1[\s│]+cat-0[\s│]+cat[\s│]", table, re.MULTILINE), table  # rank 1: the cat
    assert "label 'lion'" in _only(results, "sparseshape update")
    assert "ready" in _only(results, "sparseshape status")
    labels = {s["label"] for s in service.client.get("/v1/shapes").json()["items"]}
    assert labels == {"lion", "dog"} or labels == {"cat", "lion"}  # shape 1 is whichever ingest stored first


def test_the_client_example_runs_as_printed(service, tmp_path):
    write_meshes(tmp_path)
    code = readme_blocks()["client"][1].replace(README_URL, service.base_url)
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPARSESHAPE_")}
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    rank, name, label, distance = lines[0].split()
    assert (rank, name, label) == ("1", "cat-0", "cat") and np.isfinite(float(distance))
    shape_id, n_errors = lines[1].split()
    assert shape_id == "1" and int(n_errors) > 0
    assert lines[2] == "lion"
