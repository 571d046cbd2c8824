"""``Services``: everything a request may use, built once per API process by ``build_services``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from app.mesh_files import MeshLimits
from app.services.compute import QueryPool, Scorer
from app.services.queries import QueryCache
from app.settings import Settings
from app.store.blobs import BlobStore
from app.store.db import make_engine, session_factory
from app.store.index import ShapeIndex

if TYPE_CHECKING:
    from app.services.shards import ShardSet
    from sparseshape import Params


@dataclass
class Services:
    """The API process's shared state; ``create_app``'s lifespan builds it and shuts it down."""

    settings: Settings
    params: Params
    engine: Engine
    reader: sessionmaker[Session]
    writer: sessionmaker[Session]
    blobs: BlobStore
    index: ShapeIndex
    pool: QueryPool
    scorer: Scorer
    queries: QueryCache = field(default_factory=QueryCache)
    shards: ShardSet | None = None  # SPARSESHAPE_SCORING=ray: the shard actors that score (app.services.shards)

    @property
    def limits(self) -> MeshLimits:
        """What an uploaded mesh may declare and have (``SPARSESHAPE_MAX_VERTICES`` / ``_MAX_FACES``), and the
        vertex budget a query is described under (``SPARSESHAPE_VERTEX_BUDGET``)."""
        return MeshLimits(self.settings.max_vertices, self.settings.max_faces, self.settings.vertex_budget)


def build_services(settings: Settings) -> Services:
    params = settings.params()
    engine = make_engine(settings)
    shards = None
    if settings.scoring == "ray":  # Ray is imported only here
        from app.services.shards import ShardSet

        shards = ShardSet.start(settings)
    return Services(
        settings=settings,
        params=params,
        engine=engine,
        reader=session_factory(engine),
        writer=session_factory(engine, write=True),
        blobs=BlobStore(settings.data_dir),
        index=ShapeIndex(engine, params.version, min_interval_s=settings.index_refresh_s),
        pool=QueryPool.from_settings(settings),
        scorer=Scorer(settings.query_timeout_s, exhaustive_up_to=settings.exhaustive_up_to),
        shards=shards,
    )
