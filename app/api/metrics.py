"""/metrics in Prometheus text format: request latency, queue depth and shapes by status, index size."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector
from sqlalchemy import func, select
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.store.models import Job, Shape

router = APIRouter(tags=["health"])


class _StoreCollector(Collector):
    """Read on every scrape, so the figures are those of the database, whoever wrote them."""

    def __init__(self, services: Callable[[], object | None]) -> None:
        self._services = services

    def collect(self) -> Iterator[GaugeMetricFamily]:
        services = self._services()
        if services is None:
            return
        jobs = GaugeMetricFamily("sparseshape_jobs", "Jobs by status", labels=["status"])
        shapes = GaugeMetricFamily("sparseshape_shapes", "Shapes by status", labels=["status"])
        with services.engine.connect() as connection:  # type: ignore[attr-defined]
            for status, count in connection.execute(select(Job.status, func.count()).group_by(Job.status)):
                jobs.add_metric([status], count)
            for status, count in connection.execute(
                select(Shape.status, func.count()).group_by(Shape.status)
            ):
                shapes.add_metric([status], count)
        index = GaugeMetricFamily("sparseshape_index_size", "Dictionaries in the search index")
        index.add_metric([], services.index.snapshot().size)  # type: ignore[attr-defined]
        yield from (jobs, shapes, index)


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
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = getattr(scope.get("route"), "path", None) or "unmatched"
            self.metrics.latency.labels(scope["method"], route, str(status)).observe(
                time.perf_counter() - started
            )


@router.get("/metrics", include_in_schema=False)
def metrics(request: Request) -> Response:
    return Response(generate_latest(request.app.state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
