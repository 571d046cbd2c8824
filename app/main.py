"""``create_app(settings)``: the FastAPI app, its lifespan (engine, index, query pool, scorer), error handlers,
the middlewares and the web page."""

from __future__ import annotations

import logging
import re
import threading
import time
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import DBAPIError
from starlette.datastructures import MutableHeaders
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api import docs, health, jobs, labels, metrics, search, shapes
from app.api.asgi import StatusRecorder
from app.errors import AppError, error_body
from app.logs import configure_logging, request_id
from app.services.container import Services, build_services
from app.services.links import Linker
from app.settings import Settings
from app.store.repositories import ShapeRepository
from sparseshape.ranking import PRESET_RANKINGS

log = logging.getLogger("sparseshape.api")
STATIC_DIR = Path(__file__).resolve().parent / "web" / "static"
_MULTIPART_SLACK = 64 * 1024  # form fields and boundaries around the file


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the service. ``settings`` defaults to the environment (``SPARSESHAPE_*``)."""
    settings = settings or Settings()
    configure_logging(settings.log_level, settings.log_format)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        services = build_services(settings)
        app.state.services = services
        services.scorer.warm_up_in_background()
        _warn_of_other_versions(services)
        stop = threading.Event()
        refresher = threading.Thread(
            target=_refresh_loop, args=(services, stop), name="index-refresh", daemon=True
        )
        refresher.start()
        linker = None
        if settings.relink_interval_s > 0 and PRESET_RANKINGS[settings.preset].diffusion > 0:
            linker = threading.Thread(target=_link_loop, args=(services, stop), name="linker", daemon=True)
            linker.start()
        try:
            yield
        finally:
            stop.set()
            refresher.join(timeout=5)
            if linker is not None:
                linker.join(timeout=30)  # it stops between two shapes
            services.pool.shutdown()
            if services.shards is not None:
                services.shards.close()
            services.engine.dispose()

    app = _Service(
        title="sparseshape",
        version="0.1.0",
        description="Full and partial 3D shape retrieval by sparse reconstruction of heat kernel signatures.",
        lifespan=lifespan,
        docs_url=None,  # app.api.docs serves /docs from the package's assets
        redoc_url=None,
        # enforced while the body streams in (chunked uploads included), before multipart parsing spools it
        max_body_size=settings.max_upload_bytes + _MULTIPART_SLACK,
    )
    app.state.settings = settings
    app.state.metrics = metrics.Metrics(lambda: getattr(app.state, "services", None))
    _install_error_handlers(app)
    app.add_middleware(metrics.LatencyMiddleware, metrics=app.state.metrics)
    for module in (shapes, search, jobs, labels, health, metrics, docs):
        app.include_router(module.router)
    _mount_web(app)
    _document_errors(app)
    return app


def _document_errors(app: FastAPI) -> None:
    """Make the OpenAPI schema say what the handlers send: every 422 is an ``ErrorBody``, not FastAPI's
    ``HTTPValidationError`` (our validation handler rewrites those), and the body-size 413 applies to every
    operation that takes a body."""
    from fastapi.openapi.utils import get_openapi

    def openapi() -> dict:  # type: ignore[type-arg]
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(
            title=app.title, version=app.version, description=app.description, routes=app.routes
        )
        error_ref = {"$ref": "#/components/schemas/ErrorBody"}
        error = {"description": "error", "content": {"application/json": {"schema": error_ref}}}
        for path in schema.get("paths", {}).values():
            for operation in path.values():
                responses = operation.setdefault("responses", {})
                if "422" in responses:
                    responses["422"] = {**error, "description": responses["422"].get("description", "error")}
                if "requestBody" in operation:
                    responses.setdefault(
                        "413", {**error, "description": "the request body is over the limit"}
                    )
                    responses.setdefault("400", {**error, "description": "malformed multipart body"})
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        for name in ("HTTPValidationError", "ValidationError"):
            components.pop(name, None)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def _warn_of_other_versions(services: Services) -> None:
    try:
        with services.reader() as session:
            stale = ShapeRepository(session).ready_under_other_versions(services.params.version)
    except DBAPIError:  # /readyz reports an unreachable database; startup goes on
        return
    if stale:
        log.warning(
            "%d ready shape(s) were described under another params version than %s and are not searched; "
            "run `sparseshape reindex`",
            stale,
            services.params.version,
        )


def _refresh_loop(services: Services, stop: threading.Event) -> None:
    # a shape that became ready is searchable within about one refresh interval, searched or not
    while not stop.wait(services.settings.index_refresh_s):
        try:
            services.index.refresh(force=True)
        except Exception:  # the database may be briefly unavailable; the next poll retries
            log.warning("search index refresh failed", exc_info=True)


def _link_loop(services: Services, stop: threading.Event) -> None:
    # new shapes are linked within about one interval of becoming searchable (`app.services.links.Linker`)
    linker = Linker(services)
    while not stop.wait(services.settings.relink_interval_s):
        try:
            report = linker.step(stop)
            if report.linked:
                log.info("linked %d shape(s)", report.linked)
        except Exception:  # the database may be briefly unavailable; the next round retries
            log.warning("relinking failed", exc_info=True)


def _install_error_handlers(app: FastAPI) -> None:
    from sparseshape.errors import ShapeError

    @app.exception_handler(AppError)
    async def _app_error(_request: Request, exc: AppError) -> JSONResponse:
        return JSONResponse(
            error_body(type(exc).__name__, exc.message), status_code=exc.status_code, headers=exc.headers
        )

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

    @app.exception_handler(DBAPIError)
    async def _database_error(_request: Request, exc: DBAPIError) -> JSONResponse:
        # a restarted or unreachable database is a temporary condition, not a bug: 503, the client retries
        if exc.connection_invalidated or _is_operational(exc):
            log.warning("database unavailable", exc_info=exc)
            return JSONResponse(
                error_body("DatabaseUnavailable", "the database is unavailable; try again shortly"),
                status_code=503,
            )
        log.error("database error", exc_info=exc)
        return JSONResponse(error_body("InternalError", "an unexpected error occurred"), status_code=500)

    @app.exception_handler(Exception)
    async def _unexpected(_request: Request, exc: Exception) -> JSONResponse:
        log.error("unhandled error", exc_info=exc)
        return JSONResponse(error_body("InternalError", "an unexpected error occurred"), status_code=500)


def _is_operational(exc: DBAPIError) -> bool:
    from sqlalchemy.exc import InterfaceError, OperationalError

    return isinstance(exc, (OperationalError, InterfaceError))


def _mount_web(app: FastAPI) -> None:
    # the web engineer owns the directory; we only make sure it exists so the mount works on a fresh tree
    STATIC_DIR.mkdir(parents=True, exist_ok=True)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False, response_model=None)
    def index_page(request: Request) -> HTMLResponse | JSONResponse:
        page = STATIC_DIR / "index.html"
        if not page.is_file():
            return JSONResponse(error_body("NotFound", "the web page is not built; the API is at /docs"), 404)
        settings: Settings = request.app.state.settings
        return HTMLResponse(render_index(page.read_text(encoding="utf-8"), top_k_max=settings.top_k_max))


# The top-k input of the page (index.html) with its `max` attribute; the page reads the limit from it.
_TOP_K_INPUT = re.compile(r'(<input\b[^>]*\bid="search-topk"[^>]*\bmax=")\d+(")')


def render_index(html: str, *, top_k_max: int) -> str:
    """The page with the configured ``SPARSESHAPE_TOP_K_MAX`` as its top-k input's ``max`` (no API route needed)."""
    return _TOP_K_INPUT.sub(lambda match: f"{match.group(1)}{int(top_k_max)}{match.group(2)}", html, count=1)


class _Service(FastAPI):
    """FastAPI with a declared-length check outside its whole middleware stack.

    FastAPI's ``max_body_size`` enforces the limit while the body streams in, but answers a too-large declared
    Content-Length in plain text; this answers that case first, with the JSON error body and before reading.
    """

    def build_middleware_stack(self) -> ASGIApp:
        assert self.max_body_size is not None
        return _RequestId(_BodySizeLimit(super().build_middleware_stack(), self.max_body_size))


_REQUEST_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
access_log = logging.getLogger("sparseshape.access")


class _RequestId:
    """Outermost: take the client's ``X-Request-ID`` (if sane) or make one, put it in every log line of the
    request (a context variable) and echo it on the response; one access-log line per request."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = next((v for k, v in scope.get("headers", ()) if k == b"x-request-id"), b"").decode("latin-1")
        rid = given if _REQUEST_ID.match(given) else uuid.uuid4().hex
        token = request_id.set(rid)
        started = time.perf_counter()

        def add_id(message: Message) -> None:
            MutableHeaders(scope=message)["X-Request-ID"] = rid

        recorder = StatusRecorder(send, on_start=add_id)
        try:
            await self.app(scope, receive, recorder)
        finally:
            if scope.get("path") not in ("/healthz", "/metrics"):
                status = recorder.status
                access_log.info(
                    "%s %s %s",
                    scope["method"],
                    scope.get("path"),
                    status,
                    extra={"status": status, "duration_ms": round((time.perf_counter() - started) * 1000, 2)},
                )
            request_id.reset(token)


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
