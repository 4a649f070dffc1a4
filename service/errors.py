"""The service's one error type and its JSON shape: ``{"error": {status, code, message, field}}``."""

from __future__ import annotations

import json
from typing import Any


class ServiceError(Exception):
    """A request the service refuses, with the HTTP status and what is wrong."""

    def __init__(
        self,
        status: int,
        code: str,
        message: str,
        field: str | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(message)
        self.status, self.code, self.message, self.field = status, code, message, field
        self.headers = headers or {}

    def to_dict(self) -> dict[str, Any]:
        error: dict[str, Any] = {"status": self.status, "code": self.code, "message": self.message}
        if self.field is not None:
            error["field"] = self.field
        return {"error": error}

    def to_json(self) -> bytes:
        return json.dumps(self.to_dict()).encode()


def bad_request(message: str, field: str | None = None) -> ServiceError:
    return ServiceError(400, "bad_request", message, field)


def invalid(code: str, message: str, field: str | None = None) -> ServiceError:
    """422: well-formed HTTP, unusable content (intrinsics, options, image content)."""
    return ServiceError(422, code, message, field)


def too_large(message: str, field: str | None = None) -> ServiceError:
    return ServiceError(413, "too_large", message, field)


def unsupported(message: str, field: str | None = None) -> ServiceError:
    return ServiceError(415, "unsupported_media_type", message, field)


def overloaded(retry_after_s: int) -> ServiceError:
    return ServiceError(
        503,
        "overloaded",
        "the service is at capacity (all workers busy, queue full); retry shortly",
        headers={"Retry-After": str(retry_after_s)},
    )


def unavailable(reason: str, retry_after_s: int | None) -> ServiceError:
    headers = {"Retry-After": str(retry_after_s)} if retry_after_s else {}
    return ServiceError(503, "model_unavailable", reason, headers=headers)


def deadline_exceeded(timeout_s: float) -> ServiceError:
    return ServiceError(504, "deadline_exceeded", f"the request took longer than {timeout_s:g} s")
