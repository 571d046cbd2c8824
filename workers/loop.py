"""The job loop: claim -> run (lease renewed by a heartbeat thread) -> finish | fail | retry; a supervisor."""

from __future__ import annotations

import faulthandler
import gc
import logging
import multiprocessing
import os
import signal
import socket
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from typing import Any

from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from app.logs import configure_logging
from app.logs import job_id as current_job_id
from app.settings import Settings, get_settings
from app.store.blobs import BlobStore
from app.store.db import make_engine, session_factory, transaction
from app.store.jobs import ClaimedJob, claim_job, fail_exhausted, fail_job, renew_lease, retry_job
from sparseshape.errors import ShapeError
from workers.context import JobContext, JobRunner, LeaseLost
from workers.describe import warm_up
from workers.runners import RUNNERS

log = logging.getLogger("sparseshape.worker")


class WorkerShutdown(BaseException):
    """Raised inside a running job by SIGTERM/SIGINT: the job is released back to the queue."""


class JobOverTime(BaseException):
    """Raised inside a running job by SIGALRM after ``SPARSESHAPE_JOB_TIMEOUT_S``: the job fails with the reason.

    A BaseException, like ``WorkerShutdown``, so that no ``except Exception`` in a runner swallows it. Python runs
    the handler between bytecodes: a long native call (a sparse factorization) finishes first.
    """


class Worker:
    """One single-threaded worker; ``run_forever`` until SIGTERM/SIGINT (or ``max_jobs`` for tests).

    ``runners`` maps a job kind to the function that runs it (default ``workers.runners.RUNNERS``; tests pass
    stubs). A job of a kind not in it fails with the reason.
    """

    def __init__(self, settings: Settings, runners: Mapping[str, JobRunner] | None = None) -> None:
        self.settings = settings
        self.engine = make_engine(settings, pool_size=2)
        self.writer = session_factory(self.engine, write=True)
        self.context = JobContext(settings, self.engine, BlobStore(settings.data_dir), self.writer, self)
        self.runners = RUNNERS if runners is None else runners
        self.owner = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self.stopping = False
        self.interruptible = False
        self.job_started = time.perf_counter()
        self._database_failures = 0
        self._time_budget = False  # SIGALRM handled (main thread only): jobs get SPARSESHAPE_JOB_TIMEOUT_S

    # signals ----------------------------------------------------------------------------------------------
    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)
        signal.signal(signal.SIGALRM, self._on_alarm)
        self._time_budget = self.settings.job_timeout_s > 0

    def _on_signal(self, signum: int, _frame: Any) -> None:
        log.info("worker %s: signal %s, stopping", self.owner, signum)
        self.stopping = True
        if self.interruptible:
            self.interruptible = False
            raise WorkerShutdown

    def _on_alarm(self, _signum: int, _frame: Any) -> None:
        if self.interruptible:  # not while the results are being committed
            self.interruptible = False
            raise JobOverTime

    # loop -------------------------------------------------------------------------------------------------
    def run_forever(self, max_jobs: int | None = None) -> None:
        done = 0
        log.info("worker %s started", self.owner)
        while not self.stopping and (max_jobs is None or done < max_jobs):
            job = self._next_job()
            if job is not None:
                self.run_job(job)
                done += 1
        log.info("worker %s stopped", self.owner)

    def _next_job(self) -> ClaimedJob | None:
        """A claimed job, or None after a wait (the poll interval; a growing backoff while the database is down)."""
        try:
            job = self._claim()
            if job is None:
                self._sweep()
        except DBAPIError:  # database restarting or unreachable: back off and reconnect, never exit
            self._database_failures += 1
            delay = min(30.0, self.settings.job_poll_s * 2**self._database_failures)
            log.warning(
                "database unavailable (try %d); retry in %.1f s", self._database_failures, delay, exc_info=True
            )
            time.sleep(delay)
            return None
        self._database_failures = 0
        if job is None:
            time.sleep(self.settings.job_poll_s)
        return job

    def _claim(self) -> ClaimedJob | None:
        with transaction(self.writer) as session:
            return claim_job(session, self.owner, self.settings.job_lease_s, self.settings.job_max_attempts)

    def _sweep(self) -> None:
        with transaction(self.writer) as session:
            failed = fail_exhausted(session, self.settings.job_max_attempts)
        if failed:
            log.warning("marked %d job(s) failed after their last lease expired", failed)

    # one job ----------------------------------------------------------------------------------------------
    def run_job(self, job: ClaimedJob) -> None:
        token = current_job_id.set(job.id)
        try:
            self._run_job(job)
        finally:
            current_job_id.reset(token)

    def _run_job(self, job: ClaimedJob) -> None:
        log.info("job claimed", extra={"shape_id": job.shape_id, "attempt": job.attempts, "worker": self.owner})
        self.job_started = time.perf_counter()
        runner = self.runners.get(job.kind)
        if runner is None:
            self._fail_unknown_kind(job)
            return
        heartbeat = _Heartbeat(self.writer, job, self.settings.job_lease_s)
        heartbeat.start()
        try:
            self._run_interruptibly(runner, job)
        except WorkerShutdown:
            self._release(job)
        except JobOverTime:
            budget = self.settings.job_timeout_s
            self._reject(job, f"describing took longer than {budget:g} s (SPARSESHAPE_JOB_TIMEOUT_S); stopped")
        except MemoryError:  # over the worker's ceiling: a retry would hit it again
            gc.collect()
            ceiling = self.settings.job_memory_mb
            self._reject(job, f"describing needs more than {ceiling} MB (SPARSESHAPE_JOB_MEMORY_MB)")
        except LeaseLost as exc:
            log.warning("job %s: %s; results discarded", job.id, exc)
        except ShapeError as exc:
            self._reject(job, exc.message)
        except Exception as exc:
            self._retry_or_give_up(job, exc)
        else:
            log.info("job done", extra={"shape_id": job.shape_id, "duration_s": round(self._elapsed(), 3)})
        finally:
            heartbeat.stop()

    def _run_interruptibly(self, runner: JobRunner, job: ClaimedJob) -> None:
        """Run ``runner``; a SIGTERM meanwhile raises ``WorkerShutdown`` in it, until ``complete`` commits."""
        self.interruptible = True
        try:
            if self.stopping:  # the signal came between the claim and here
                raise WorkerShutdown
            if self._time_budget:
                signal.setitimer(signal.ITIMER_REAL, self.settings.job_timeout_s)
            runner(self.context, job)
        finally:
            self.interruptible = False
            if self._time_budget:
                signal.setitimer(signal.ITIMER_REAL, 0)

    def _elapsed(self) -> float:
        return time.perf_counter() - self.job_started

    # outcomes other than done -----------------------------------------------------------------------------
    def _release(self, job: ClaimedJob) -> None:
        self._settle(lambda s: retry_job(s, job, "released: worker shut down", 0.0, count_attempt=False))
        log.info("job %s released on shutdown", job.id)

    def _reject(self, job: ClaimedJob, reason: str) -> None:
        self._settle(lambda s: fail_job(s, job, reason, self._elapsed()))
        log.info("job failed: the mesh was rejected", extra={"shape_id": job.shape_id, "reason": reason})

    def _fail_unknown_kind(self, job: ClaimedJob) -> None:
        reason = f"unknown job kind {job.kind!r}; this worker runs: {', '.join(sorted(self.runners))}"
        self._settle(lambda s: fail_job(s, job, reason, self._elapsed()))
        log.error("job %s failed: %s", job.id, reason)

    def _retry_or_give_up(self, job: ClaimedJob, exc: Exception) -> None:
        """An unexpected error is retried with exponential backoff, until the attempts are used up."""
        reason = f"{type(exc).__name__}: {exc}"
        log.error("job %s attempt %s raised", job.id, job.attempts, exc_info=exc)
        if job.attempts >= self.settings.job_max_attempts:
            final = f"gave up after {job.attempts} attempts: {reason}"
            self._settle(lambda s: fail_job(s, job, final, self._elapsed()))
        else:
            delay = self.settings.job_backoff_s * 2 ** (job.attempts - 1)
            self._settle(lambda s: retry_job(s, job, reason, delay))

    def _settle(self, action: Callable[[Session], bool]) -> None:
        try:
            with transaction(self.writer) as session:
                action(session)
        except DBAPIError:  # the lease then runs out and the job is claimed again: nothing is lost
            log.warning("could not record the job's outcome; retried after its lease", exc_info=True)

    def close(self) -> None:
        self.engine.dispose()


class _Heartbeat(threading.Thread):
    """Renews the lease every lease/3 seconds while the job runs."""

    def __init__(self, writer: sessionmaker[Session], job: ClaimedJob, lease_s: float) -> None:
        super().__init__(name=f"lease-{job.id}", daemon=True)
        self.writer, self.job, self.lease_s = writer, job, lease_s
        self._stop_event = threading.Event()

    def run(self) -> None:
        while not self._stop_event.wait(self.lease_s / 3):
            try:
                with transaction(self.writer) as session:
                    if not renew_lease(session, self.job, self.lease_s):
                        return
            except Exception:  # a missed beat is not fatal; the next one may succeed
                log.warning("lease renewal for job %s failed", self.job.id, exc_info=True)

    def stop(self) -> None:
        self._stop_event.set()
        self.join(timeout=5)


# processes --------------------------------------------------------------------------------------------------
def _configure_logging(settings: Settings) -> None:
    configure_logging(settings.log_level, settings.log_format)


def worker_process(runners: Mapping[str, JobRunner] | None = None) -> None:
    """Entry point of one worker process (settings from the environment; ``runners`` as for ``Worker``).

    With the default runners it describes a small mesh first (`workers.describe.warm_up`), before claiming a job,
    so that no job's stored timings include the kernels' compilation. Then the process's address space is capped
    at ``SPARSESHAPE_JOB_MEMORY_MB``: a job over it fails with the reason and the worker goes on (jobs run in
    this process; a ``MemoryError`` unwinds only the job's frames).
    """
    from app.runtime import limit_address_space, prepare_compute_process

    prepare_compute_process(preload=("trimesh",))  # trimesh loaded once at start, not inside the first job
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 <pid>`: dump every thread's stack
    settings = get_settings()
    _configure_logging(settings)
    if runners is None:  # the real describe job (tests' stub runners compute nothing)
        seconds = warm_up(settings.params())
        if seconds is not None:
            log.info("kernels ready", extra={"warm_up_s": round(seconds, 3)})
    # After the warm-up's imports and compilation: the ceiling bounds what a job adds (docs/reliability.md)
    limit_address_space(settings.job_memory_mb)
    worker = Worker(settings, runners)
    worker.install_signal_handlers()
    try:
        worker.run_forever()
    finally:
        worker.close()


def run(concurrency: int | None = None, runners: Mapping[str, JobRunner] | None = None) -> int:
    """Run ``concurrency`` workers: in-process when 1, else supervised children (restarted on crash)."""
    settings = get_settings()
    count = concurrency or settings.worker_concurrency
    if count <= 1:
        worker_process(runners)
        return 0
    _configure_logging(settings)
    return _supervise(count, runners)


def _supervise(count: int, runners: Mapping[str, JobRunner] | None) -> int:
    """Keep ``count`` spawned worker processes alive until SIGTERM/SIGINT, then stop them (SIGTERM, then kill)."""
    context = multiprocessing.get_context("spawn")
    stopping = False

    def on_signal(_signum: int, _frame: Any) -> None:
        nonlocal stopping
        stopping = True

    def start_child(i: int) -> multiprocessing.process.BaseProcess:
        child = context.Process(target=worker_process, args=(runners,), name=f"worker-{i}")
        child.start()
        return child

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    children = [start_child(i) for i in range(count)]
    while not stopping:
        time.sleep(0.5)
        for i, child in enumerate(children):
            if not child.is_alive() and not stopping:
                log.warning("worker process %s exited with %s; restarting", child.pid, child.exitcode)
                children[i] = start_child(i)
    for child in children:
        if child.is_alive() and child.pid is not None:
            os.kill(child.pid, signal.SIGTERM)
    for child in children:
        child.join(timeout=30)
        if child.is_alive():
            child.kill()
    return 0
