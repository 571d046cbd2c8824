"""Assertions shared by the reliability tests: the store is consistent, the processes are alive."""

from __future__ import annotations

import time

import httpx
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.settings import Settings
from app.store.blobs import BlobStore
from app.store.db import make_engine
from app.store.doctor import examine
from app.store.models import Dictionary, Job, Shape

TERMINAL = ("ready", "failed")


def assert_consistent(settings: Settings, processes_were_killed: bool = False) -> dict[str, int]:
    """No partial rows: every shape has its file and a job; every ready one its results; every failed one a
    reason; no orphan blob or temp file (``sparseshape doctor`` with no grace period finds nothing).

    A process SIGKILLed while writing a blob necessarily leaves its temp file behind (never a row pointing at
    it): with ``processes_were_killed`` those are allowed, and ``doctor --repair`` must remove them."""
    engine = make_engine(settings)
    try:
        with Session(engine) as session:
            blobs = BlobStore(settings.data_dir)
            report = examine(session, blobs, repair=False, grace_s=0.0)
            if processes_were_killed and report.problems == report.as_dict()["stale_temp"] > 0:
                examine(session, blobs, repair=True, grace_s=0.0)
                session.commit()
                report = examine(session, blobs, repair=False, grace_s=0.0)
            assert report.problems == 0, report.as_dict()
            no_job = session.scalars(
                select(Shape.id).where(~select(Job.id).where(Job.shape_id == Shape.id).exists())
            ).all()
            assert not no_job, f"shapes without any job row: {no_job}"
            failed_silently = session.scalars(
                select(Shape.id).where(Shape.status == "failed", (Shape.error.is_(None)) | (Shape.error == ""))
            ).all()
            assert not failed_silently, f"failed shapes without a reason: {failed_silently}"
            ready_without_dictionary = session.scalars(
                select(Shape.id).where(
                    Shape.status == "ready",
                    ~select(Dictionary.id)
                    .where(Dictionary.shape_id == Shape.id, Dictionary.params_version == Shape.params_version)
                    .exists(),
                )
            ).all()
            assert not ready_without_dictionary, ready_without_dictionary
            counts = dict(session.execute(select(Shape.status, func.count()).group_by(Shape.status)).all())
    finally:
        engine.dispose()
    return {k: int(v) for k, v in counts.items()}


def wait_terminal(client: httpx.Client, ids: list[int], timeout: float = 120.0) -> dict[int, dict]:
    """Poll until every shape is ready or failed; returns the records."""
    deadline = time.monotonic() + timeout
    pending = set(ids)
    records: dict[int, dict] = {}
    while pending:
        for shape_id in sorted(pending):
            record = client.get(f"/v1/shapes/{shape_id}").json()
            if record["status"] in TERMINAL:
                records[shape_id] = record
                pending.discard(shape_id)
        if pending and time.monotonic() > deadline:
            raise AssertionError(f"not terminal after {timeout} s: {sorted(pending)}")
        if pending:
            time.sleep(0.2)
    return records


def assert_up(client: httpx.Client) -> None:
    assert client.get("/healthz", timeout=5).status_code == 200
    assert client.get("/readyz", timeout=5).status_code == 200
