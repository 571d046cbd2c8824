"""The one error hierarchy of the service; ``app.main`` turns every one into ``{"error", "detail"}``."""

from __future__ import annotations


class AppError(Exception):
    """Base class. ``message`` is for a person; ``status_code`` is the HTTP status it maps to."""

    status_code = 500

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class NotFound(AppError):
    status_code = 404


class PayloadTooLarge(AppError):
    status_code = 413


class UnsupportedFormat(AppError):
    status_code = 415


class InvalidInput(AppError):
    status_code = 422


class Conflict(AppError):
    status_code = 409


class Unauthorized(AppError):
    status_code = 401


class Forbidden(AppError):
    status_code = 403


class ServiceUnavailable(AppError):
    status_code = 503


def error_body(error: str, detail: str) -> dict[str, str]:
    """The single error body shape of the API."""
    return {"error": error, "detail": detail}
