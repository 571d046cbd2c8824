"""/metrics in Prometheus text format: request latency, rejections by reason, queue depth and shapes by status,
job durations, index size. The store figures are read from the database on each scrape, so they cover every worker."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily
from prometheus_client.registry import Collector
from prometheus_client.utils import floatToGoString
from sqlalchemy import case, func, select
from starlette.types import ASGIApp, Receive, Scope, Send

from app.api.asgi import StatusRecorder
from app.services.fairness import REJECTION_REASONS
from app.store.models import Job, JobStatus, Shape, utcnow

router = APIRouter(tags=["health"])
log = logging.getLogger("sparseshape.api")
JOB_BUCKETS = (0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 600)


class _StoreCollector(Collector):
    """Read on every scrape, so the figures are those of the database, whoever wrote them."""

    def __init__(self, services: Callable[[], object | None]) -> None:
        self._services = services

    def collect(self) -> Iterator[GaugeMetricFamily | HistogramMetricFamily]:
        services = self._services()
        if services is None:
            return
        up = GaugeMetricFamily("sparseshape_database_up", "Whether the last scrape could read the database")
        try:
            families = self._store_families(services)
        except Exception:  # a scrape during a database outage still answers, with database_up 0
            log.warning("metrics: the database could not be read", exc_info=True)
            families = []
        up.add_metric([], 1.0 if families else 0.0)
        index = GaugeMetricFamily("sparseshape_index_size", "Dictionaries in the search index")
        snapshot = services.index.snapshot()  # type: ignore[attr-defined]
        index.add_metric([], snapshot.size)
        unlinked = GaugeMetricFamily("sparseshape_index_unlinked",
                                     "Shapes in the search index without neighbour links yet (app.services.links)")
        unlinked.add_metric([], int((~snapshot.linked).sum()))
        yield from (*families, up, index, unlinked)

    def _store_families(self, services: object) -> list[GaugeMetricFamily | HistogramMetricFamily]:
        jobs = GaugeMetricFamily("sparseshape_jobs", "Jobs (queue depth) by status", labels=["status"])
        shapes = GaugeMetricFamily("sparseshape_shapes", "Shapes by status", labels=["status"])
        oldest = GaugeMetricFamily(
            "sparseshape_oldest_queued_job_age_seconds", "Age of the oldest queued job"
        )
        with services.engine.connect() as connection:  # type: ignore[attr-defined]
            job_counts = dict(connection.execute(select(Job.status, func.count()).group_by(Job.status)).all())
            for status in JobStatus:
                jobs.add_metric([status.value], job_counts.get(status.value, 0))
            shape_counts = dict(
                connection.execute(select(Shape.status, func.count()).group_by(Shape.status)).all()
            )
            for shape_status in ("queued", "processing", "ready", "failed"):
                shapes.add_metric([shape_status], shape_counts.get(shape_status, 0))
            first = connection.execute(
                select(func.min(Job.created_at)).where(Job.status == JobStatus.QUEUED)
            ).scalar()
            oldest.add_metric([], (utcnow() - first).total_seconds() if first is not None else 0.0)
            durations = _job_durations(connection)
        return [jobs, shapes, oldest, durations]


def _job_durations(connection) -> HistogramMetricFamily:  # type: ignore[no-untyped-def]
    """Run time of finished jobs (the attempt that finished them), as a histogram built in one query."""
    finished = Job.duration_s.is_not(None)
    columns = [func.sum(case((Job.duration_s <= bound, 1), else_=0)) for bound in JOB_BUCKETS]
    row = connection.execute(
        select(func.count(), func.coalesce(func.sum(Job.duration_s), 0.0), *columns).where(finished)
    ).one()
    total, seconds = int(row[0]), float(row[1])
    buckets = [(floatToGoString(bound), int(value or 0)) for bound, value in zip(JOB_BUCKETS, row[2:], strict=True)]
    family = HistogramMetricFamily("sparseshape_job_duration_seconds", "Run time of finished jobs")
    family.add_metric([], buckets + [("+Inf", total)], seconds)
    return family


class Metrics:
    """A registry per app (several apps may live in one test process)."""

    def __init__(self, services: Callable[[], object | None]) -> None:
        self.registry = CollectorRegistry()
        self.latency = Histogram(
            "sparseshape_http_request_duration_seconds",
            "HTTP request latency by route template",
            ["method", "route", "status"],
            registry=self.registry,
            buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30),
        )
        self.rejections = Counter(
            "sparseshape_rejections",
            "Searches and uploads refused by the fairness rules (429) or the query processes' limits (413)",
            ["reason"],
            registry=self.registry,
        )
        for reason in REJECTION_REASONS:
            self.rejections.labels(reason)
        self.registry.register(_StoreCollector(services))


class LatencyMiddleware:
    """Times every HTTP request into ``Metrics.latency``, labelled by the matched route's template."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        recorder = StatusRecorder(send)
        try:
            await self.app(scope, receive, recorder)
        finally:
            route = getattr(scope.get("route"), "path", None) or "unmatched"
            self.metrics.latency.labels(scope["method"], route, str(recorder.status)).observe(
                time.perf_counter() - started
            )


@router.get("/metrics", include_in_schema=False)
def metrics(request: Request) -> Response:
    return Response(generate_latest(request.app.state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
