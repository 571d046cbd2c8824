"""``create_app(settings)``: the FastAPI app, its lifespan (engine, index, query pool), error handlers."""

from __future__ import annotations

import logging
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Receive, Scope, Send

from app.api import health, jobs, labels, metrics, search, shapes
from app.api.compute import QueryPool
from app.api.deps import Services
from app.errors import AppError, error_body
from app.settings import Settings
from app.store.blobs import BlobStore
from app.store.db import make_engine, session_factory
from app.store.index import ShapeIndex

log = logging.getLogger("sparseshape.api")
STATIC_DIR = Path(__file__).resolve().parent / "web" / "static"
_MULTIPART_SLACK = 64 * 1024  # form fields and boundaries around the file


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the service. ``settings`` defaults to the environment (``SPARSESHAPE_*``)."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        services = _build_services(settings)
        app.state.services = services
        stop = threading.Event()
        refresher = threading.Thread(
            target=_refresh_loop, args=(services, stop), name="index-refresh", daemon=True
        )
        refresher.start()
        try:
            yield
        finally:
            stop.set()
            refresher.join(timeout=5)
            services.pool.shutdown()
            services.engine.dispose()

    app = _Service(
        title="sparseshape",
        version="0.1.0",
        description="Full and partial 3D shape retrieval by sparse reconstruction of I-HKS descriptors.",
        lifespan=lifespan,
        # enforced while the body streams in (chunked uploads included), before multipart parsing spools it
        max_body_size=settings.max_upload_bytes + _MULTIPART_SLACK,
    )
    app.state.settings = settings
    app.state.metrics = metrics.Metrics(lambda: getattr(app.state, "services", None))
    _install_error_handlers(app)
    app.add_middleware(metrics.LatencyMiddleware, metrics=app.state.metrics)
    for module in (shapes, search, jobs, labels, health, metrics):
        app.include_router(module.router)
    _mount_web(app)
    return app


def _build_services(settings: Settings) -> Services:
    params = settings.params()
    engine = make_engine(settings)
    return Services(
        settings=settings,
        params=params,
        engine=engine,
        reader=session_factory(engine),
        writer=session_factory(engine, write=True),
        blobs=BlobStore(settings.data_dir),
        index=ShapeIndex(engine, params.version, min_interval_s=settings.index_refresh_s),
        pool=QueryPool(settings.query_pool_size, settings.query_timeout_s),
    )


def _refresh_loop(services: Services, stop: threading.Event) -> None:
    # a shape that became ready is searchable within about one refresh interval, searched or not
    while not stop.wait(services.settings.index_refresh_s):
        try:
            services.index.refresh(force=True)
        except Exception:  # the database may be briefly unavailable; the next poll retries
            log.warning("search index refresh failed", exc_info=True)


def _install_error_handlers(app: FastAPI) -> None:
    from sparseshape.errors import ShapeError

    @app.exception_handler(AppError)
    async def _app_error(_request: Request, exc: AppError) -> JSONResponse:
        return JSONResponse(error_body(type(exc).__name__, exc.message), status_code=exc.status_code)

    @app.exception_handler(ShapeError)
    async def _shape_error(_request: Request, exc: ShapeError) -> JSONResponse:
        # the core knows nothing of HTTP: an unusable mesh is the client's input error
        return JSONResponse(error_body(type(exc).__name__, exc.message), status_code=422)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for error in exc.errors():
            where = ".".join(str(p) for p in error.get("loc", ()) if p != "body")
            parts.append(f"{where}: {error.get('msg')}" if where else str(error.get("msg")))
        return JSONResponse(error_body("ValidationError", "; ".join(parts)), status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        names = {404: "NotFound", 405: "MethodNotAllowed", 413: "PayloadTooLarge"}
        detail = str(exc.detail)
        if exc.status_code == 413:  # FastAPI's streaming body limit
            detail = f"the request body is over the limit of {request.app.max_body_size} bytes"
        return JSONResponse(
            error_body(names.get(exc.status_code, "HTTPError"), detail),
            status_code=exc.status_code,
            headers=getattr(exc, "headers", None),
        )

    @app.exception_handler(Exception)
    async def _unexpected(_request: Request, exc: Exception) -> JSONResponse:
        log.error("unhandled error", exc_info=exc)
        return JSONResponse(error_body("InternalError", "an unexpected error occurred"), status_code=500)


def _mount_web(app: FastAPI) -> None:
    # the web engineer owns the directory; we only make sure it exists so the mount works on a fresh tree
    STATIC_DIR.mkdir(parents=True, exist_ok=True)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False, response_model=None)
    def index_page() -> FileResponse | JSONResponse:
        page = STATIC_DIR / "index.html"
        if not page.is_file():
            return JSONResponse(error_body("NotFound", "the web page is not built; the API is at /docs"), 404)
        return FileResponse(page, media_type="text/html")


class _Service(FastAPI):
    """FastAPI with a declared-length check outside its whole middleware stack.

    FastAPI's ``max_body_size`` enforces the limit while the body streams in, but answers a too-large declared
    Content-Length in plain text; this answers that case first, with the JSON error body and before reading.
    """

    def build_middleware_stack(self) -> ASGIApp:
        assert self.max_body_size is not None
        return _BodySizeLimit(super().build_middleware_stack(), self.max_body_size)


class _BodySizeLimit:
    """Refuse a request whose declared Content-Length is over the upload limit before reading any of it."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            for name, value in scope.get("headers", ()):
                if name == b"content-length" and value.isdigit() and int(value) > self.max_bytes:
                    detail = f"the request body is over the limit of {self.max_bytes} bytes"
                    await JSONResponse(error_body("PayloadTooLarge", detail), status_code=413)(
                        scope, receive, send
                    )
                    return
        await self.app(scope, receive, send)
