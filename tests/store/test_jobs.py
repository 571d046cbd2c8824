"""Job queue semantics on both databases: compare-and-set claim, lease expiry, retry, exhaustion."""

import time
from datetime import timedelta

from sqlalchemy import update

from app.store.db import make_engine, session_factory, transaction
from app.store.jobs import claim_job, fail_exhausted, finish_job, renew_lease, retry_job
from app.store.models import Job, Shape, utcnow
from app.store.repositories import ShapeRepository


def _queue(writer, n):
    ids = []
    with transaction(writer) as session:
        repo = ShapeRepository(session)
        for i in range(n):
            shape, job = repo.create_with_job(
                name=f"s{i}",
                sha256=f"{i:064x}",
                filename="x.off",
                format="off",
                size_bytes=1,
                file_key="0" * 64,
                metadata_={},
            )
            ids.append(job.id)
    return ids


def test_claim_is_exclusive_and_leases_expire(settings):
    engine = make_engine(settings)
    writer = session_factory(engine, write=True)
    (job_id,) = _queue(writer, 1)
    with transaction(writer) as session:
        first = claim_job(session, "a", lease_s=0.5, max_attempts=3)
    with transaction(writer) as session:
        assert claim_job(session, "b", lease_s=0.5, max_attempts=3) is None  # held by a
    assert first is not None and first.id == job_id and first.attempts == 1
    with transaction(writer) as session:
        assert session.get(Shape, first.shape_id).status == "processing"
        assert renew_lease(session, first, 0.5)
    time.sleep(0.7)
    with transaction(writer) as session:
        second = claim_job(session, "b", lease_s=5, max_attempts=3)  # a's lease expired
    assert second is not None and second.id == job_id and second.attempts == 2
    with transaction(writer) as session:
        assert not finish_job(session, first)  # a lost its lease: its results are refused
        assert not renew_lease(session, first, 5)
        assert finish_job(session, second)
    with transaction(writer) as session:
        assert session.get(Job, job_id).status == "done"
    engine.dispose()


def test_retry_waits_for_backoff_and_exhausted_leases_fail(settings):
    engine = make_engine(settings)
    writer = session_factory(engine, write=True)
    (job_id,) = _queue(writer, 1)
    with transaction(writer) as session:
        job = claim_job(session, "a", 30, 2)
        assert retry_job(session, job, "boom", delay_s=30)
    with transaction(writer) as session:
        assert claim_job(session, "a", 30, 2) is None  # not due yet
        session.execute(update(Job).values(run_after=utcnow() - timedelta(seconds=1)))
    with transaction(writer) as session:
        job = claim_job(session, "a", 30, 2)
        assert job.attempts == 2
        # the worker dies on its last attempt: the lease expires, nobody may claim it, the sweep fails it
        session.execute(update(Job).values(lease_expires_at=utcnow() - timedelta(seconds=1)))
    with transaction(writer) as session:
        assert claim_job(session, "b", 30, 2) is None
        assert fail_exhausted(session, 2) == 1
    with transaction(writer) as session:
        row = session.get(Job, job_id)
        assert row.status == "failed" and "lease expired" in row.last_error
        assert session.get(Shape, row.shape_id).status == "failed"
    engine.dispose()
