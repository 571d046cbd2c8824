"""Structured logs: one JSON object per line with the request id (API) or job id (workers) of the work."""

from __future__ import annotations

import contextvars
import json
import logging
import sys
import traceback
from datetime import UTC, datetime
from typing import Any

request_id: contextvars.ContextVar[str | None] = contextvars.ContextVar("request_id", default=None)
job_id: contextvars.ContextVar[int | None] = contextvars.ContextVar("job_id", default=None)

# LogRecord attributes that are not "extra" fields
_STANDARD = frozenset(
    vars(logging.LogRecord("", 0, "", 0, "", (), None)).keys() | {"message", "asctime", "taskName"}
)
# never written, whatever a caller passes in ``extra``
_SECRET_FIELDS = frozenset({"authorization", "api_key", "key", "token", "password", "secret"})


class JsonFormatter(logging.Formatter):
    """``{"ts", "level", "logger", "message", "request_id"?, "job_id"?, <extra fields>..., "exc"?}``."""

    def format(self, record: logging.LogRecord) -> str:
        entry: dict[str, Any] = {
            "ts": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        rid = getattr(record, "ctx_request_id", None) or request_id.get()
        jid = getattr(record, "ctx_job_id", None) or job_id.get()
        if rid is not None:
            entry["request_id"] = rid
        if jid is not None:
            entry["job_id"] = jid
        for name, value in vars(record).items():
            if name in _STANDARD or name.startswith("ctx_") or name.lower() in _SECRET_FIELDS:
                continue
            if name not in entry or value is not None:  # an explicit ``extra`` beats the context
                entry[name] = value
        if record.exc_info:
            entry["exc"] = "".join(traceback.format_exception(*record.exc_info)).rstrip()
        return json.dumps(entry, default=str)


class _TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        ids = " ".join(
            f"{k}={v}"
            for k, v in (("request_id", request_id.get()), ("job_id", job_id.get()))
            if v is not None
        )
        base = super().format(record)
        return f"{base} [{ids}]" if ids else base


_MARK = "_sparseshape_handler"
_base_factory = logging.getLogRecordFactory()


def _record_with_context(*args: Any, **kwargs: Any) -> logging.LogRecord:
    # stamped when the record is made, in the request's/job's context (a handler may format it later)
    record = _base_factory(*args, **kwargs)
    record.ctx_request_id = request_id.get()
    record.ctx_job_id = job_id.get()
    return record


class _DropAll(logging.Filter):
    """On ``uvicorn.access``: the service writes its own access line (``sparseshape.access``: request id, status,
    duration) for every request, and uvicorn's would say the same again."""

    def filter(self, record: logging.LogRecord) -> bool:
        return False


def configure_logging(level: str = "INFO", fmt: str = "json") -> None:
    """Install one stderr handler on the root logger (idempotent; replaces only a handler of ours).

    uvicorn's own loggers propagate to it, so their lines are JSON too; its access log is silenced (a filter,
    which uvicorn's own logging setup, before or after this, leaves in place), so each request is logged once.
    """
    logging.setLogRecordFactory(_record_with_context)
    root = logging.getLogger()
    for handler in list(root.handlers):
        if getattr(handler, _MARK, False):
            root.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr)
    setattr(handler, _MARK, True)
    if fmt == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(_TextFormatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
    root.addHandler(handler)
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        logger = logging.getLogger(name)
        logger.handlers = []
        logger.propagate = True
    access = logging.getLogger("uvicorn.access")
    if not any(isinstance(f, _DropAll) for f in access.filters):
        access.addFilter(_DropAll())
