"""The one error hierarchy of the service; ``app.main`` turns every one into ``{"error", "detail"}``."""

from __future__ import annotations

import math


class AppError(Exception):
    """Base class. ``message`` is for a person; ``status_code`` is the HTTP status it maps to."""

    status_code = 500
    headers: dict[str, str] | None = None  # extra response headers (Retry-After)

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class NotFound(AppError):
    status_code = 404


class PayloadTooLarge(AppError):
    status_code = 413


class UnsupportedFormat(AppError):
    status_code = 415


class OverBudget(PayloadTooLarge):
    """A query that needed more memory or time to describe than its process is allowed (its process was
    replaced). ``reason`` labels the rejection in ``/metrics``."""

    def __init__(self, message: str, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


class InvalidInput(AppError):
    status_code = 422


class Conflict(AppError):
    status_code = 409


class Unauthorized(AppError):
    status_code = 401


class Forbidden(AppError):
    status_code = 403


class TooManyRequests(AppError):
    """A client over its rate or its share of the query pool; ``Retry-After`` says when to come back."""

    status_code = 429

    def __init__(self, message: str, reason: str, retry_after_s: float) -> None:
        super().__init__(message)
        self.reason = reason
        self.retry_after_s = max(1, math.ceil(retry_after_s))
        self.headers = {"Retry-After": str(self.retry_after_s)}


class ServiceUnavailable(AppError):
    status_code = 503


def error_body(error: str, detail: str) -> dict[str, str]:
    """The single error body shape of the API."""
    return {"error": error, "detail": detail}
