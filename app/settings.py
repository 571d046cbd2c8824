"""The one settings class of the service (env prefix ``SPARSESHAPE_``); the only place settings are read."""

from __future__ import annotations

import dataclasses
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

if TYPE_CHECKING:  # the numeric core is imported lazily so `app.settings` stays cheap to import
    from sparseshape import Params

# The choices, checked when the settings are read (a typo fails at start-up, not at the first job or query).
# ``Preset`` must name exactly ``sparseshape.PRESETS`` (a test checks; the core is not imported here).
Preset = Literal["paper", "robust"]
LogFormat = Literal["json", "text"]  # json: one object per line, request_id/job_id
LogLevel = Literal["CRITICAL", "ERROR", "WARNING", "INFO", "DEBUG"]  # any case in the environment
MIN_VERTEX_BUDGET = 200  # ``sparseshape.budget.MIN_VERTEX_BUDGET`` (a test checks; the core is not imported here)
Scoring = Literal["local", "ray"]


class SettingsError(ValueError):
    """Settings that fail validation, as one line naming each bad variable, its value and what is allowed."""


class Settings(BaseSettings):
    """Configuration of the API, workers and CLI. Every field is ``SPARSESHAPE_<NAME>`` in the environment."""

    model_config = SettingsConfigDict(env_prefix="SPARSESHAPE_", extra="ignore", frozen=True)

    # storage
    data_dir: Path = Path("./data")
    database_url: str = ""  # empty: SQLite file ``<data_dir>/sparseshape.db``
    sqlite_busy_timeout_ms: int = 15_000

    # numeric core
    # "robust" beat "paper" at every missing rate and on complete shapes on both shared sets (docs/evaluation.md);
    # "paper" is the faithful method.
    preset: Preset = "robust"
    ksvd_max_iter: int | None = None  # overrides the preset's K-SVD iteration cap (tests use ~50)

    # uploads and queries
    max_upload_bytes: int = 100 * 1024 * 1024
    max_metadata_bytes: int = 16 * 1024
    max_metadata_depth: int = 8  # nesting levels of the metadata JSON object
    max_vertices: int = 500_000  # checked against the file's header before parsing, and again after
    max_faces: int = 1_000_000
    top_k_max: int = 100
    mesh_view_max_faces: int = 300_000  # GET /v1/shapes/{id}/mesh refuses larger meshes
    # processes computing query descriptors for the API (bounded). 2, with one describe in flight per client
    # (client_max_inflight): a client posting the largest queries holds one process, never both (issue 16 part 4;
    # measured in docs/reliability.md: small client p99 0.39 s beside it, 15.1 s with one process)
    query_pool_size: int = 2
    query_timeout_s: float = 300.0

    # search index
    index_refresh_s: float = 0.5
    # Libraries of at most this many searchable shapes (after a label filter) are scored exhaustively; above,
    # coarse-to-fine (`sparseshape.cascade`, docs/method.md §5): the same top results, in a fraction of the time.
    exhaustive_up_to: int = 5_000
    # neighbour links (`app.services.links`): every this many seconds the API links the ready shapes that have
    # none, and links every shape again once the library has doubled since it last did, while it holds at most
    # relink_all_up_to shapes (a full pass is one /similar search a shape; above, `sparseshape relink --all` is
    # a batch job to schedule). 0: off (several API processes would each do it: run `sparseshape relink` from
    # one place instead).
    relink_interval_s: float = 5.0
    relink_all_up_to: int = 2_000

    # sharded scoring (issue 14 part 2; docs/architecture.md "Sharded scoring on Ray"). "local": the API process
    # scores every query itself. "ray": SPARSESHAPE_RAY_SHARDS actors on the Ray cluster at SPARSESHAPE_RAY_ADDRESS
    # each hold the shapes with id % shards == their number and score their slice; the API merges them (the same
    # ids and distances as "local"). An empty address starts a Ray of this machine's own (development, tests);
    # "auto" joins the cluster this host is a node of. Ray is imported only with "ray" (`pip install '.[ray]'`).
    scoring: Scoring = "local"
    ray_address: str = ""
    ray_shards: int = 2
    ray_shard_cpus: float = 1.0  # Ray CPUs each shard reserves, and its kernel's threads (at least one)

    # workers
    worker_concurrency: int = 1
    job_lease_s: float = 60.0
    job_poll_s: float = 0.5
    job_max_attempts: int = 3
    job_backoff_s: float = 2.0  # retry n waits backoff * 2**(n-1)

    # access (issue 7): when non-empty, write endpoints require `Authorization: Bearer <key>`
    # Keys created with `sparseshape keys create` (hashed in the api_keys table) turn the check on as well.
    api_keys: Annotated[list[str], NoDecode] = Field(default_factory=list)
    auth_search: bool = False  # also require a key for POST /v1/search and /similar when keys are on

    # hard limits in the processes that describe (issue 16; docs/reliability.md has the measurements). A query
    # child or a worker over its address-space ceiling (RLIMIT_AS) fails that query (413) or job (failed) only;
    # 0 turns a ceiling off. numba/LLVM and BLAS reserve address space: the ceiling is virtual, not resident.
    query_memory_mb: int = 8_192  # measured peak at 500k vertices: 5247 MB
    job_memory_mb: int = 8_192  # measured peak of describe() at 500k vertices: 5095 MB
    job_timeout_s: float = 1_800.0  # a job still describing after this fails with the reason (0: no budget)

    # fairness between clients (issue 16), per API process: a client is its API key, else its address
    client_max_inflight: int = 1  # query describes of one client running at once in the query pool
    client_max_queued: int = 8  # of one client waiting for the pool, in arrival order; beyond: 429
    client_rate_per_s: float = 50.0  # token bucket for searches and uploads (0: no rate limit)
    client_burst: int = 100

    # compute budget (issue 16 part 1; docs/reliability.md has the measurements): a cleaned mesh with more vertices
    # than this is simplified (`sparseshape.budget`: quadric decimation that keeps the boundary and the band along
    # it) before it is described, for queries and stored shapes alike, after the SPARSESHAPE_MAX_VERTICES check;
    # the uploaded file is still what is stored and served. 0: off; else at least MIN_VERTEX_BUDGET.
    vertex_budget: int = 20_000

    log_level: LogLevel = "INFO"
    log_format: LogFormat = "json"

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, value: object) -> object:
        if isinstance(value, str):
            return [k.strip() for k in value.split(",") if k.strip()]
        return value

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper_level(cls, value: object) -> object:
        return value.upper() if isinstance(value, str) else value

    @field_validator("database_url")
    @classmethod
    def _normalise_url(cls, value: str) -> str:
        # Heroku/compose style URLs name no driver; we ship psycopg 3.
        for prefix in ("postgres://", "postgresql://"):
            if value.startswith(prefix):
                return "postgresql+psycopg://" + value[len(prefix) :]
        return value

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if self.query_pool_size < 1 or self.worker_concurrency < 1:
            raise ValueError("query_pool_size and worker_concurrency must be >= 1")
        if self.client_max_inflight < 1 or self.client_max_queued < 0 or self.client_burst < 1:
            raise ValueError(
                "SPARSESHAPE_CLIENT_MAX_INFLIGHT and SPARSESHAPE_CLIENT_BURST must be >= 1, "
                "SPARSESHAPE_CLIENT_MAX_QUEUED >= 0"
            )
        if min(self.query_memory_mb, self.job_memory_mb, self.job_timeout_s, self.client_rate_per_s) < 0:
            raise ValueError("memory ceilings, SPARSESHAPE_JOB_TIMEOUT_S and _CLIENT_RATE_PER_S must be >= 0")
        if self.exhaustive_up_to < 0:
            raise ValueError(f"SPARSESHAPE_EXHAUSTIVE_UP_TO must be >= 0, got {self.exhaustive_up_to}")
        if self.vertex_budget != 0 and self.vertex_budget < MIN_VERTEX_BUDGET:
            raise ValueError(
                f"SPARSESHAPE_VERTEX_BUDGET must be 0 (off) or at least {MIN_VERTEX_BUDGET}, got {self.vertex_budget}"
            )
        if self.ray_shards < 1 or not self.ray_shard_cpus > 0:
            raise ValueError(
                f"SPARSESHAPE_RAY_SHARDS must be >= 1 and SPARSESHAPE_RAY_SHARD_CPUS > 0, got {self.ray_shards} "
                f"and {self.ray_shard_cpus}"
            )
        return self

    @property
    def resolved_database_url(self) -> str:
        """The URL actually used: the configured one, or the SQLite file in ``data_dir``."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'sparseshape.db').resolve()}"

    @property
    def is_sqlite(self) -> bool:
        return self.resolved_database_url.startswith("sqlite")

    def environment(self) -> dict[str, str]:
        """The ``SPARSESHAPE_*`` variables that make another process read exactly these settings."""
        env = {}
        for name, value in self.model_dump().items():
            if value is None:
                continue
            env[f"SPARSESHAPE_{name.upper()}"] = ",".join(value) if isinstance(value, list) else str(value)
        return env

    def params(self) -> Params:
        """The numeric-core parameters: the preset, with the configured overrides."""
        return _params(self.preset, self.ksvd_max_iter)


@lru_cache(maxsize=8)
def _params(preset: str, ksvd_max_iter: int | None) -> Params:
    from sparseshape import PRESETS

    try:
        params = PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}") from None
    if ksvd_max_iter is not None:
        params = dataclasses.replace(params, max_iter=ksvd_max_iter)
    return params


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings read from the environment (tests build ``Settings(...)`` directly).

    Raises ``SettingsError`` (one line, for an entry point to print and exit) when a variable is invalid.
    """
    try:
        return Settings()
    except ValidationError as exc:
        raise SettingsError(_one_line(exc)) from None


def _one_line(error: ValidationError) -> str:
    problems = []
    for item in error.errors(include_url=False):
        name = f"SPARSESHAPE_{item['loc'][0]}".upper() if item["loc"] else "settings"
        if item["type"] == "literal_error":
            problems.append(f"{name}={item['input']!r} is not allowed (expected {item['ctx']['expected']})")
        elif item["loc"]:
            problems.append(f"{name}={item['input']!r}: {item['msg']}")
        else:  # a check across fields: the message names them
            problems.append(item["msg"])
    return "invalid settings: " + "; ".join(problems)
