"""`sparseshape ingest` against a live service: Ctrl-C, the labels CSV, and ``--wait`` after an earlier run.

The service has no workers unless a test starts one, so uploads stay queued and a run is only the uploads.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from app.cli import app
from sparseshape_client import Client
from tests.conftest import LiveService, procedural_mesh
from tests.e2e.conftest import write_mesh

pytestmark = pytest.mark.slow
SPARSESHAPE = Path(sys.executable).parent / "sparseshape"
runner = CliRunner()


def invoke(*args: str):
    return runner.invoke(app, list(args), catch_exceptions=False)


@pytest.fixture
def service(live_service: Callable[..., LiveService], make_settings) -> LiveService:
    """A live API on a fresh SQLite database, no workers."""
    return live_service(make_settings("sqlite"), workers=0)


def stored(service: LiveService) -> list:
    with Client(service.base_url) as client:
        return list(client.list(page_size=500))


def distinct_meshes(folder: Path, count: int) -> list[Path]:
    """``count`` OFF files of one small sphere, each with one vertex moved a little: distinct content."""
    folder.mkdir(parents=True)
    base = procedural_mesh("sphere", 0)
    paths = []
    for i in range(count):
        vertices = np.array(base.vertices)
        vertices[0, 0] += 1e-4 * (i + 1)
        path = folder / f"sphere-{i:03d}.off"
        path.write_text(trimesh.exchange.off.export_off(trimesh.Trimesh(vertices, base.faces, process=False)))
        paths.append(path)
    return paths


def summary_count(output: str, row: str) -> int:
    found = re.search(rf"{re.escape(row)}\s+(\d+)", output)
    assert found, f"no {row!r} row in:\n{output}"
    return int(found.group(1))


def _default_sigint() -> None:
    # A shell starts background jobs with SIGINT ignored, and Python then never raises KeyboardInterrupt: give
    # the child the default disposition, as a terminal's foreground process has.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_stops_at_once_prints_the_summary_exits_130_and_a_rerun_resumes(service, tmp_path: Path):
    total = 200
    folder = tmp_path / "library"
    distinct_meshes(folder, total)
    command = [str(SPARSESHAPE), "ingest", str(folder), "--api", service.base_url, "-j", "1"]
    ingest = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint
    )
    try:
        deadline = time.monotonic() + 60
        while len(stored(service)) < 3:  # interrupt once it is well under way
            assert ingest.poll() is None, ingest.communicate()
            assert time.monotonic() < deadline, "ingest stored nothing in 60 s"
            time.sleep(0.05)
        ingest.send_signal(signal.SIGINT)
        interrupted = time.monotonic()
        out, err = ingest.communicate(timeout=30)
        took = time.monotonic() - interrupted
    finally:
        if ingest.poll() is None:
            ingest.kill()
            ingest.communicate()
    assert ingest.returncode == 130, out + err
    print(f"ingest stopped {took:.2f} s after Ctrl-C")
    assert took < 3.0, f"ingest took {took:.1f} s to stop after Ctrl-C"
    assert "Traceback" not in err, err
    uploaded = summary_count(out, "uploaded")
    not_done = summary_count(out, "not done (interrupted)")
    assert uploaded >= 3 and uploaded + not_done == total, out
    assert "run the same command again to resume" in out
    time.sleep(0.5)  # an upload abandoned in flight may still land: at most one with -j 1
    count = len(stored(service))
    assert uploaded <= count <= uploaded + 1 and count < total, (count, out)

    rerun = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert summary_count(rerun.stdout, "uploaded") == total - count, rerun.stdout
    assert summary_count(rerun.stdout, "skipped (already stored)") == count, rerun.stdout
    assert len(stored(service)) == total


def three_meshes(folder: Path) -> None:
    write_mesh(folder, "sphere", "sphere", 0)
    write_mesh(folder / "rings", "torus", "torus", 0, fmt="ply")
    write_mesh(folder, "capsule", "capsule", 0, fmt="obj")


def test_labels_come_from_named_columns_in_any_order_and_are_counted_first(service, tmp_path: Path):
    folder = tmp_path / "library"
    three_meshes(folder)
    labels = tmp_path / "labels.csv"
    labels.write_text("class,file\nround,sphere.off\nring,rings/torus\n")  # capsule: no row
    result = invoke("ingest", str(folder), "--labels", str(labels), "--api", service.base_url)
    assert result.exit_code == 0, result.output
    assert f"3 mesh files under {folder}: 2 labelled, 1 unlabelled" in result.stderr, result.stderr
    # the count comes before the uploads start
    assert result.stderr.index("2 labelled") < result.stderr.index("uploading"), result.stderr
    assert {s.name: s.label for s in stored(service)} == {"sphere": "round", "torus": "ring", "capsule": None}


@pytest.mark.parametrize("header", ["file,label", "path,class", "name,label", "label,filename"])
def test_each_named_header_is_read_by_name(header: str, tmp_path: Path):
    from app.cli.client_cmds import read_labels

    file_first = header.split(",")[0] in ("file", "path", "name", "filename")
    row = "a.off,cat" if file_first else "cat,a.off"
    path = tmp_path / "labels.csv"
    path.write_text(f"{header}\n{row}\n")
    assert read_labels(path) == {"a.off": "cat"}


def test_labels_that_name_no_file_refuse_with_one_line_unless_allowed(service, tmp_path: Path):
    folder = tmp_path / "library"
    three_meshes(folder)
    labels = tmp_path / "labels.csv"
    labels.write_text("file,label\nlibrary/sphere.off,round\nlibrary/rings/torus.ply,ring\n")  # one level off
    refused = invoke("ingest", str(folder), "--labels", str(labels), "--api", service.base_url)
    assert refused.exit_code == 2, refused.output
    lines = refused.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in refused.output, refused.stderr
    assert str(labels) in lines[0] and "none of the 3 mesh files" in lines[0] and "--allow-unlabelled" in lines[0]
    assert stored(service) == []  # refused before uploading anything

    allowed = invoke(
        "ingest", str(folder), "--labels", str(labels), "--allow-unlabelled", "--api", service.base_url
    )
    assert allowed.exit_code == 0, allowed.output
    assert "0 labelled, 3 unlabelled" in allowed.stderr and "2 row(s) of labels.csv name no file" in allowed.stderr
    assert {s.label for s in stored(service)} == {None}


@pytest.mark.parametrize(
    "content, message",
    [
        (None, "cannot read the labels file"),
        ("id,label,extra\n1,cat,x\n", "needs a file column"),
        ("file,label\nsphere.off\n", "expected a file and a label"),
    ],
    ids=["missing", "no file column", "short row"],
)
def test_a_bad_labels_file_is_one_line_and_exit_2(content: str | None, message: str, tmp_path: Path):
    folder = tmp_path / "library"
    three_meshes(folder)
    labels = tmp_path / "labels.csv"
    if content is not None:
        labels.write_text(content)
    result = invoke("ingest", str(folder), "--labels", str(labels), "--api", "http://127.0.0.1:9")
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and str(labels) in lines[0], result.stderr
    assert "Traceback" not in result.output


def test_wait_also_waits_for_files_stored_by_an_earlier_run(service, tmp_path: Path):
    folder = tmp_path / "library"
    three_meshes(folder)
    first = invoke("ingest", str(folder), "--api", service.base_url)  # no worker: all three stay queued
    assert first.exit_code == 0, first.output
    assert {s.status for s in stored(service)} == {"queued"}

    # The worker comes up while the rerun waits; a rerun that returned at once would find them still queued.
    record = tmp_path / "jobs.txt"
    starter = threading.Timer(
        1.0,
        service.start_worker,
        kwargs={"runner": "tests.workers.stub_runner:record_job", "env": {"SPARSESHAPE_TEST_RECORD": str(record)}},
    )
    starter.start()
    try:
        rerun = invoke("ingest", str(folder), "--wait", "--wait-timeout", "120", "--api", service.base_url)
    finally:
        starter.join()
    assert rerun.exit_code == 0, rerun.output
    assert summary_count(rerun.stdout, "skipped (already stored)") == 3, rerun.stdout
    assert {s.status for s in stored(service)} == {"ready"}
