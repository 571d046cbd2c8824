"""Operator tools and observability: `sparseshape requeue | doctor | reindex`, JSON logs with request and
job ids, X-Request-ID, and /metrics (latency histogram, queue depth, job durations, index size)."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.logs import JsonFormatter, _record_with_context, job_id
from app.main import create_app
from app.store.blobs import BlobStore
from app.store.db import make_engine, session_factory, transaction
from app.store.doctor import examine
from app.store.jobs import claim_job, fail_job, finish_job, requeue_failed
from app.store.models import Job, Shape
from app.store.repositories import ShapeRepository
from tests.conftest import ROOT, mesh_bytes, settings_env

SPARSESHAPE = str(Path(sys.executable).parent / "sparseshape")


def _shape(session, blobs, data: bytes, **fields):
    key = blobs.put(data)
    shape, job = ShapeRepository(session).create_with_job(
        name="s", sha256=key, filename="s.off", format="off", size_bytes=len(data), file_key=key, metadata_={}
    )
    for name, value in fields.items():
        setattr(shape, name, value)
    session.flush()
    return shape, job


def _cli(settings, *args, check=True):
    done = subprocess.run(
        [SPARSESHAPE, *args], env=settings_env(settings), cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    if check:
        assert done.returncode == 0, done.stdout + done.stderr
    return done


@pytest.mark.parametrize("backend", ["sqlite"])
def test_requeue_resets_failed_jobs(make_settings, backend):
    settings = make_settings(backend)
    engine = make_engine(settings)
    writer = session_factory(engine, write=True)
    blobs = BlobStore(settings.data_dir)
    with transaction(writer) as session:
        shape, _ = _shape(session, blobs, mesh_bytes("torus", 50))
    with transaction(writer) as session:
        claimed = claim_job(session, "test", 10, 3)
        fail_job(session, claimed, "boom")
    with transaction(writer) as session:
        assert requeue_failed(session) == [claimed.id]
    with Session(engine) as session:
        job, stored = session.get(Job, claimed.id), session.get(Shape, shape.id)
        assert (job.status, job.attempts, stored.status, stored.error) == ("queued", 0, "queued", None)
    # and through the CLI
    with transaction(writer) as session:
        fail_job(session, claim_job(session, "test", 10, 3), "boom again")
    assert "requeued 1 failed job" in _cli(settings, "requeue").stdout
    engine.dispose()


@pytest.mark.parametrize("backend", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def test_doctor_reports_and_repairs_orphans(make_settings, backend):
    settings = make_settings(backend)
    engine = make_engine(settings)
    writer = session_factory(engine, write=True)
    blobs = BlobStore(settings.data_dir)
    with transaction(writer) as session:
        lost, _ = _shape(session, blobs, mesh_bytes("torus", 51))
        jobless, jobless_job = _shape(session, blobs, mesh_bytes("torus", 52))
        hollow, hollow_job = _shape(
            session, blobs, mesh_bytes("torus", 53), status="ready", params_version="v", descriptors_key="a" * 64
        )
        session.delete(jobless_job)
        session.execute(update(Job).where(Job.id == hollow_job.id).values(status="done"))
        lost_key, lost_id, jobless_id, hollow_id = lost.file_key, lost.id, jobless.id, hollow.id
    blobs.delete(lost_key)
    orphan = blobs.put(b"nobody names me")
    old = time.time() - 7200
    os.utime(blobs.path(orphan), (old, old))
    temp = blobs.path(orphan).parent / ".tmp-crashed"
    temp.write_bytes(b"half")
    os.utime(temp, (old, old))

    report = _cli(settings, "doctor", "--json", check=False)
    assert report.returncode == 1
    found = json.loads(report.stdout)
    assert found["missing_file"] == [lost_id] and found["no_job"] == [jobless_id]
    assert found["missing_results"] == [hollow_id] and found["orphan_blobs"] == 1 and found["stale_temp"] == 1

    repaired = json.loads(_cli(settings, "doctor", "--repair", "--json").stdout)
    assert repaired["orphan_blobs_deleted"] == 1 and not blobs.exists(orphan) and not temp.exists()
    with Session(engine) as session:
        assert session.get(Shape, lost_id).status == "failed"
        queued = set(session.scalars(select(Job.shape_id).where(Job.status == "queued")))
        assert {jobless_id, hollow_id} <= queued
        after = examine(session, blobs, grace_s=0)
    assert after.missing_file == [lost_id]  # reported, not repairable: the upload is gone
    assert not (after.no_job or after.orphan_blobs or after.stale_temp)
    engine.dispose()


@pytest.mark.parametrize("backend", ["sqlite"])
def test_reindex_redescribes_other_params_versions_and_resumes(make_settings, backend, live_service):
    settings = make_settings(backend)
    engine = make_engine(settings)
    writer = session_factory(engine, write=True)
    blobs = BlobStore(settings.data_dir)
    with transaction(writer) as session:
        ids = []
        for variant in (54, 55):
            shape, job = _shape(session, blobs, mesh_bytes("torus", variant), status="ready", params_version="old")
            session.execute(update(Job).where(Job.id == job.id).values(status="done"))
            ids.append(shape.id)
    first = _cli(settings, "reindex", "--no-wait").stdout
    assert "2 shape(s) to re-describe, 2 job(s) queued now" in first
    again = _cli(settings, "reindex", "--no-wait").stdout  # resumable: nothing queued twice
    assert "0 job(s) queued now, 2 already pending" in again
    live_service(settings, workers=1)
    done = _cli(settings, "reindex", "--timeout-s", "180")  # exit 0: all at the target (the worker may be quick)
    assert "ready at" in done.stdout and "still pending" not in done.stdout, done.stdout
    target = settings.params().version
    with Session(engine) as session:
        assert {session.get(Shape, i).params_version for i in ids} == {target}
    assert "0 shape(s) to re-describe" in _cli(settings, "reindex").stdout
    engine.dispose()


@pytest.mark.parametrize("backend", ["sqlite"])
def test_reindex_also_redescribes_shapes_stored_without_a_global_descriptor(make_settings, backend):
    import numpy as np

    settings = make_settings(backend)  # robust: complete queries fused with the histogram, Shape-DNA, covariance
    target = settings.params().version
    engine = make_engine(settings)
    writer = session_factory(engine, write=True)
    blobs = BlobStore(settings.data_dir)
    histogram, dna, cov = np.full(64, 1 / 64), np.arange(1, 31, dtype=np.float32), np.zeros(55, np.float32)
    vbof = np.full(64, 1 / 64)
    stored = ((57, 0, None, None, None, None, vbof), (58, 0, histogram, dna, cov, cov, vbof),
              (59, 12, None, None, None, None, vbof), (60, 0, histogram, None, cov, cov, vbof),
              (61, 0, histogram, dna, None, cov, vbof), (64, 0, histogram, dna, cov, None, vbof),
              (65, 0, histogram, dna, cov, np.zeros(0), np.zeros(0)), (68, 0, histogram, dna, cov, cov, None))
    with transaction(writer) as session:
        for variant, boundary, bof, shape_dna, covariance, version, version_bof in stored:
            shape, job = _shape(
                session, blobs, mesh_bytes("torus", variant), status="ready", params_version=target,
                boundary_vertices_excluded=boundary,
            )
            session.execute(update(Job).where(Job.id == job.id).values(status="done"))
            ShapeRepository(session).put_dictionary(
                shape.id, target, np.zeros((10, 12)), 0.0, bof=bof, shape_dna=shape_dna, covariance=covariance,
                version_covariance=version, distribution=np.full(32, 9, np.uint8),
                version_distribution=np.full(32, 9, np.uint8),
                version_bof=version_bof,
            )
    # every shape without a histogram, a Shape-DNA, a descriptor covariance or its version's, or its version's
    # histogram (68), the open one (boundary 12) too: it is a candidate like any other; those with all of them are
    # current, and so is the one whose version's are empty (it has no partial version: describing it again would
    # not give it one)
    assert "6 shape(s) to re-describe, 6 job(s) queued now" in _cli(settings, "reindex", "--no-wait").stdout
    engine.dispose()


@pytest.mark.parametrize("backend", ["sqlite"])
def test_reindex_fills_a_missing_covariance_from_the_stored_descriptors_without_a_job(make_settings, backend):
    import numpy as np

    from app.store.models import Dictionary
    from sparseshape.covariance import log_covariance

    settings = make_settings(backend)
    target = settings.params().version
    engine = make_engine(settings)
    writer = session_factory(engine, write=True)
    blobs = BlobStore(settings.data_dir)
    descriptors = np.random.default_rng(0).normal(size=(200, 10)).astype(np.float32)
    histogram, dna = np.full(64, 1 / 64), np.arange(1, 31, dtype=np.float32)
    with transaction(writer) as session:
        ids = []
        for variant, key in ((62, blobs.put_arrays(descriptors=descriptors)), (63, "0" * 64)):  # 63: blob gone
            shape, job = _shape(session, blobs, mesh_bytes("torus", variant), status="ready", params_version=target,
                                descriptors_key=key)
            session.execute(update(Job).where(Job.id == job.id).values(status="done"))
            ShapeRepository(session).put_dictionary(shape.id, target, np.zeros((10, 12)), 0.0, bof=histogram,
                                                    shape_dna=dna, version_covariance=np.zeros(55),
                                                    distribution=np.full(32, 9, np.uint8),
                                                    version_distribution=np.zeros(0, np.uint8),
                                                    version_bof=np.zeros(0, np.float32))
            ids.append(shape.id)
        before = session.get(Shape, ids[0]).updated_at
    out = _cli(settings, "reindex", "--no-wait").stdout
    # the one with its descriptors is filled (no job); the one whose blob is gone is re-described
    assert "filled the descriptor covariance of 1 shape(s)" in out and "1 shape(s) to re-describe" in out, out
    with Session(engine) as session:
        stored = session.scalar(select(Dictionary.covariance).where(Dictionary.shape_id == ids[0]))
        assert np.frombuffer(stored, dtype=np.float32).tolist() == log_covariance(descriptors).tolist()
        assert session.get(Shape, ids[0]).updated_at > before  # so that the indexes re-read it
        assert session.scalar(select(Dictionary.covariance).where(Dictionary.shape_id == ids[1])) is None
    engine.dispose()


@pytest.mark.parametrize("backend", ["sqlite"])
def test_reindex_fills_missing_shape_distributions_from_the_stored_mesh_without_a_job(make_settings, backend):
    """Its own and its partial version's (cut again from the stored mesh): what an upgrade from D2 leaves NULL."""
    import numpy as np

    from app.store.models import Dictionary
    from sparseshape import load_mesh
    from sparseshape.distribution import angle_distance_histogram
    from sparseshape.mesh import clean_mesh
    from workers.describe import version_distribution

    settings = make_settings(backend)
    target = settings.params().version
    engine = make_engine(settings)
    writer = session_factory(engine, write=True)
    blobs = BlobStore(settings.data_dir)
    mesh = load_mesh(mesh_bytes("torus", 66), "off")
    mesh_key = blobs.put_arrays(vertices=mesh.vertices.astype(np.float32), faces=mesh.faces.astype(np.int32))
    histogram, dna, cov = np.full(64, 1 / 64), np.arange(1, 31, dtype=np.float32), np.zeros(55, np.float32)
    with transaction(writer) as session:
        ids = []
        for variant, key in ((66, mesh_key), (67, "0" * 64)):  # 67: its mesh blob is gone
            shape, job = _shape(session, blobs, mesh_bytes("torus", variant), status="ready", params_version=target,
                                mesh_key=key)
            session.execute(update(Job).where(Job.id == job.id).values(status="done"))
            ShapeRepository(session).put_dictionary(shape.id, target, np.zeros((10, 12)), 0.0, bof=histogram,
                                                    shape_dna=dna, covariance=cov, version_covariance=cov,
                                                    version_bof=np.zeros(0, np.float32))
            ids.append(shape.id)
        before = session.get(Shape, ids[0]).updated_at
    out = _cli(settings, "reindex", "--no-wait").stdout
    assert "filled the shape distribution of 1 shape(s)" in out and "1 shape(s) to re-describe" in out, out
    assert "filled the partial version's shape distribution of 1 shape(s)" in out, out
    with Session(engine) as session:
        stored = session.scalar(select(Dictionary.distribution).where(Dictionary.shape_id == ids[0]))
        expected = angle_distance_histogram(mesh.vertices.astype(np.float32), mesh.faces)
        assert np.frombuffer(stored, dtype=np.uint8).tolist() == expected.tolist()
        assert session.get(Shape, ids[0]).updated_at > before  # so that the indexes re-read it
        version = session.scalar(select(Dictionary.version_distribution).where(Dictionary.shape_id == ids[0]))
        stored_mesh = clean_mesh(mesh.vertices.astype(np.float32), mesh.faces)
        assert version == version_distribution(stored_mesh, settings.params()).tobytes()
        assert session.scalar(select(Dictionary.version_distribution).where(Dictionary.shape_id == ids[1])) is None
        assert session.scalar(select(Dictionary.distribution).where(Dictionary.shape_id == ids[1])) is None
    engine.dispose()


@pytest.mark.parametrize("backend", ["sqlite"])
def test_request_ids_json_logs_and_metrics(make_settings, backend, caplog):
    settings = make_settings(backend)
    app = create_app(settings)  # configures logging (WARNING in tests): capture INFO after it
    caplog.set_level(logging.INFO)
    with TestClient(app) as client:
        given = client.get("/v1/shapes", headers={"X-Request-ID": "trace-42"})
        assert given.headers["x-request-id"] == "trace-42"
        made = client.get("/v1/shapes", headers={"X-Request-ID": "bad id with spaces" * 10})
        assert len(made.headers["x-request-id"]) == 32 and " " not in made.headers["x-request-id"]
        upload = client.post(
            "/v1/shapes", files={"file": ("m.off", mesh_bytes("torus", 56))}, headers={"X-Request-ID": "up-1"}
        )
        assert upload.status_code == 202
        engine = make_engine(settings)
        writer = session_factory(engine, write=True)
        with transaction(writer) as session:
            finish_job(session, claim_job(session, "test", 10, 3), duration_s=0.7)
        engine.dispose()
        text = client.get("/metrics").text
    lines = [json.loads(JsonFormatter().format(r)) for r in caplog.records]
    queued = [line for line in lines if line["message"] == "shape queued"]
    assert queued and queued[0]["request_id"] == "up-1" and queued[0]["job_id"] == upload.json()["job_id"]
    access = [line for line in lines if line["logger"] == "sparseshape.access" and line.get("request_id") == "trace-42"]
    assert access and access[0]["status"] == 200
    assert 'sparseshape_http_request_duration_seconds_bucket{le="0.1",method="GET",route="/v1/shapes"' in text
    assert 'sparseshape_jobs{status="done"} 1.0' in text and 'sparseshape_jobs{status="queued"} 0.0' in text
    assert 'sparseshape_job_duration_seconds_bucket{le="1.0"} 1.0' in text
    assert "sparseshape_job_duration_seconds_sum 0.7" in text
    assert "sparseshape_index_size 0.0" in text and "sparseshape_database_up 1.0" in text


def test_job_id_reaches_worker_log_lines():
    record = logging.LogRecord("sparseshape.worker", logging.INFO, __file__, 1, "x", (), None)
    token = job_id.set(7)
    try:
        made = _record_with_context("sparseshape.worker", logging.INFO, __file__, 1, "job done", (), None)
    finally:
        job_id.reset(token)
    assert json.loads(JsonFormatter().format(made))["job_id"] == 7
    assert "job_id" not in json.loads(JsonFormatter().format(record))
