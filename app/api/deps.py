"""Request dependencies: the services container (``app.services.container``), the one session dependency,
path parameters, write and search access, fairness between clients."""

from __future__ import annotations

import hashlib
import hmac
import threading
from collections.abc import AsyncIterator, Iterator
from typing import Annotated

from fastapi import Depends, FastAPI, Path, Request
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.api.schemas import ErrorBody
from app.errors import Forbidden, OverBudget, TooManyRequests, Unauthorized
from app.services.container import Services
from app.services.fairness import TokenBuckets, client_of, current_client
from app.settings import Settings
from app.store.keys import ApiKeyRepository, KeyCheck

WRITE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


def get_services(request: Request) -> Services:
    return request.app.state.services  # type: ignore[no-any-return]


ServicesDep = Annotated[Services, Depends(get_services)]


def get_session(request: Request, services: ServicesDep) -> Iterator[Session]:
    """A session for the request. Writes (POST/PUT/PATCH/DELETE) take SQLite's write lock at BEGIN.

    The route (through the service it calls) is the boundary: it commits before returning, so a ``202`` is
    only sent for committed rows; anything uncommitted is rolled back here.
    """
    factory = services.writer if request.method in WRITE_METHODS else services.reader
    session = factory()
    try:
        yield session
    finally:
        session.rollback()
        session.close()


SessionDep = Annotated[Session, Depends(get_session)]


# Row ids are 32-bit integers in both databases: a larger id is a client error, never a database overflow.
MAX_ID = 2**31 - 1
ShapeId = Annotated[int, Path(ge=1, le=MAX_ID, description="shape id")]
JobId = Annotated[int, Path(ge=1, le=MAX_ID, description="job id")]

AUTH_ERRORS: dict[int | str, dict[str, object]] = {
    401: {"model": ErrorBody, "description": "keys are configured and none (or an unknown one) was sent"},
    403: {"model": ErrorBody, "description": "the key was revoked"},
}


def check_api_key(request: Request, services: Services) -> None:
    """With keys configured (``SPARSESHAPE_API_KEYS`` or the ``api_keys`` table), demand a valid one.

    401 without a key or with an unknown one, 403 with a revoked one. Comparisons are constant time; the key
    is never logged (nor is the Authorization header).
    """
    env_keys = services.settings.api_keys
    token = _bearer(request)
    if token and any(hmac.compare_digest(token.encode(), key.encode()) for key in env_keys):
        request.state.key_id = _env_key_id(token)
        return
    with services.reader() as session:
        repo = ApiKeyRepository(session)
        if not env_keys and not repo.any():
            return  # keys are off: the embedded local default
        outcome = repo.check(token) if token else KeyCheck.UNKNOWN
    if outcome is KeyCheck.VALID:
        request.state.key_id = token.split("_", 2)[1]
        return
    if outcome is KeyCheck.REVOKED:
        raise Forbidden("this API key has been revoked")
    raise Unauthorized("this endpoint needs 'Authorization: Bearer <api key>'")


def require_write_access(request: Request, services: ServicesDep) -> None:
    check_api_key(request, services)


def require_search_access(request: Request, services: ServicesDep) -> None:
    """Searches are open unless ``SPARSESHAPE_AUTH_SEARCH`` is set (then as for writes)."""
    if services.settings.auth_search:
        check_api_key(request, services)


WriteAccess = Depends(require_write_access)
SearchAccess = Depends(require_search_access)


def _bearer(request: Request) -> str:
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    return token.strip() if scheme.lower() == "bearer" else ""


def _env_key_id(token: str) -> str:
    return "env-" + hashlib.sha256(token.encode()).hexdigest()[:12]  # never the key itself


def _valid_key_id(request: Request, services: Services) -> str | None:
    """The id of the request's API key if it is valid, else None (for a search that did not check it)."""
    token = _bearer(request)
    if any(hmac.compare_digest(token.encode(), key.encode()) for key in services.settings.api_keys):
        return _env_key_id(token)
    with services.reader() as session:
        if ApiKeyRepository(session).check(token) is KeyCheck.VALID:
            return token.split("_", 2)[1]
    return None


_BUCKETS_LOCK = threading.Lock()


def _buckets(app: FastAPI, settings: Settings) -> TokenBuckets:
    with _BUCKETS_LOCK:  # one set of buckets per app (several apps may live in one test process)
        buckets: TokenBuckets | None = getattr(app.state, "client_buckets", None)
        if buckets is None:
            buckets = app.state.client_buckets = TokenBuckets(settings.client_rate_per_s, settings.client_burst)
        return buckets


async def client_fairness(request: Request, services: ServicesDep) -> AsyncIterator[None]:
    """Searches and uploads: take a token from the client's bucket (429 when empty) and tag the request's
    query-pool calls with the client (`app.services.fairness`); rejections are counted in ``/metrics``.

    Async, so that ``current_client`` is set in the request's own context, which the route's thread copies.
    The key id comes from the access check when it ran (``request.state.key_id``), else from checking the key.
    """
    key_id = getattr(request.state, "key_id", None)
    if key_id is None and _bearer(request):
        key_id = await run_in_threadpool(_valid_key_id, request, services)
    client = client_of(key_id, request.client.host if request.client else None)
    rejections = request.app.state.metrics.rejections
    try:
        _buckets(request.app, services.settings).take(client)
    except TooManyRequests as exc:
        rejections.labels(exc.reason).inc()
        raise
    current_client.set(client)  # the request's task context only: no reset needed
    try:
        yield
    except (TooManyRequests, OverBudget) as exc:
        rejections.labels(exc.reason).inc()
        raise


FAIRNESS_ERRORS: dict[int | str, dict[str, object]] = {
    413: {"model": ErrorBody, "description": "over a limit (file, counts, or the memory or time to describe it)"},
    429: {"model": ErrorBody, "description": "over the client's rate or share of the query pool (Retry-After)"},
}
Fairness = Depends(client_fairness)
