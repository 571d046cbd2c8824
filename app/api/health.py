"""/healthz (the process answers) and /readyz (database reachable, migrations at head, and with
``SPARSESHAPE_SCORING=ray`` every shard loaded)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from sqlalchemy import text

from app.api.deps import ServicesDep
from app.api.schemas import ErrorBody, Health, Readiness
from app.errors import error_body
from app.store.migrate import current_revision, head_revision

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
async def healthz() -> Health:
    # async and touching nothing: answers while every thread and query process is busy
    return Health(status="ok")


@router.get("/readyz", response_model=Readiness, responses={503: {"model": ErrorBody}})
def readyz(services: ServicesDep) -> Readiness | JSONResponse:
    try:
        with services.engine.connect() as connection:
            connection.execute(text("SELECT 1"))
        revision = current_revision(services.engine)
    except Exception as exc:
        return JSONResponse(
            error_body("DatabaseUnavailable", f"{type(exc).__name__}: {exc}"), status_code=503
        )
    head = head_revision()
    if revision != head:
        detail = f"database at migration {revision}, code expects {head}; run `sparseshape migrate`"
        return JSONResponse(error_body("MigrationsPending", detail), status_code=503)
    if services.shards is not None:
        _, problems = services.shards.status()
        if problems:
            detail = f"{len(problems)} of {services.shards.n} shards cannot score: " + "; ".join(map(str, problems))
            return JSONResponse(error_body("ShardsNotLoaded", detail), status_code=503)
    return Readiness(status="ready", database="ok", revision=revision, head=head)
