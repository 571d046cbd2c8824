"""Request dependencies: the services container, the one session dependency, write access."""

from __future__ import annotations

import hmac
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated

from fastapi import Depends, Request
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from app.api.compute import QueryPool
from app.errors import Unauthorized
from app.settings import Settings
from app.store.blobs import BlobStore
from app.store.index import ShapeIndex

if TYPE_CHECKING:
    from sparseshape import Params

WRITE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


@dataclass
class Services:
    """Everything a request may use; built once by ``create_app``'s lifespan."""

    settings: Settings
    params: Params
    engine: Engine
    reader: sessionmaker[Session]
    writer: sessionmaker[Session]
    blobs: BlobStore
    index: ShapeIndex
    pool: QueryPool


def get_services(request: Request) -> Services:
    return request.app.state.services  # type: ignore[no-any-return]


ServicesDep = Annotated[Services, Depends(get_services)]


def get_session(request: Request, services: ServicesDep) -> Iterator[Session]:
    """A session for the request. Writes (POST/PUT/PATCH/DELETE) take SQLite's write lock at BEGIN.

    The route is the boundary: it commits before returning, so a ``202`` is only sent for committed rows;
    anything uncommitted is rolled back here.
    """
    factory = services.writer if request.method in WRITE_METHODS else services.reader
    session = factory()
    try:
        yield session
    finally:
        session.rollback()
        session.close()


SessionDep = Annotated[Session, Depends(get_session)]


def require_write_access(request: Request, services: ServicesDep) -> None:
    """With ``SPARSESHAPE_API_KEYS`` set, writes need ``Authorization: Bearer <key>`` (issue 7 extends)."""
    keys = services.settings.api_keys
    if not keys:
        return
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not any(hmac.compare_digest(token.strip(), key) for key in keys):
        raise Unauthorized("this endpoint needs 'Authorization: Bearer <api key>'")


WriteAccess = Depends(require_write_access)
