"""Request ids, one JSON log line per request, request counts by status, and the last-resort
500 (a JSON body, never a bare traceback). Pure ASGI so streamed bodies are counted too."""

from __future__ import annotations

import json
import logging
import re
import sys
import time
import uuid
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .errors import ServiceError
from .metrics import Metrics

access_log = logging.getLogger("monopair.access")
REQUEST_ID_HEADER = "x-request-id"
_VALID_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, then the record's ``fields``."""

    def format(self, record: logging.LogRecord) -> str:
        line: dict[str, Any] = {
            "ts": round(record.created, 3),
            "level": record.levelname.lower(),
            "logger": record.name,
        }
        fields = getattr(record, "fields", None)
        if isinstance(fields, dict):
            line.update(fields)
        else:
            line["message"] = record.getMessage()
        if record.exc_info:
            line["exception"] = self.formatException(record.exc_info)
        return json.dumps(line, default=str)


def configure_logging(level: str = "info") -> None:
    """JSON lines on stderr for the ``monopair`` loggers."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    root = logging.getLogger("monopair")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False


def request_id_of(scope: Scope) -> str:
    for name, value in scope.get("headers", []):
        if name == b"x-request-id":
            text = value.decode("latin-1")
            if _VALID_ID.match(text):
                return text
    return uuid.uuid4().hex


class AccessMiddleware:
    """Wraps the app: request id in ``scope['state']`` and the response, log, count."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        request_id = request_id_of(scope)
        state = scope.setdefault("state", {})
        state["request_id"] = request_id
        start = time.perf_counter()
        sizes = {"request": 0, "response": 0}
        status: list[int] = []

        async def receive_counting() -> Message:
            message = await receive()
            if message["type"] == "http.request":
                sizes["request"] += len(message.get("body", b""))
            elif message["type"] == "websocket.receive":
                sizes["request"] += len(message.get("bytes") or b"") + len(
                    (message.get("text") or "").encode()
                )
            return message

        async def send_tagged(message: Message) -> None:
            kind = message["type"]
            if kind == "http.response.start":
                status.append(message["status"])
                headers = list(message.get("headers", []))
                headers.append((REQUEST_ID_HEADER.encode(), request_id.encode()))
                message = {**message, "headers": headers}
            elif kind == "http.response.body":
                sizes["response"] += len(message.get("body", b""))
            elif kind == "websocket.accept":
                status.append(101)
                headers = list(message.get("headers", []))
                headers.append((REQUEST_ID_HEADER.encode(), request_id.encode()))
                message = {**message, "headers": headers}
            elif kind == "websocket.send":
                sizes["response"] += len(message.get("bytes") or b"") + len(
                    (message.get("text") or "").encode()
                )
            elif kind == "websocket.close" and not status:
                status.append(403)
            await send(message)

        failure: BaseException | None = None
        try:
            await self.app(scope, receive_counting, send_tagged)
        except Exception as exc:  # the last resort: a JSON 500, logged with its traceback
            failure = exc
            if scope["type"] == "http" and not status:
                error = ServiceError(500, "internal_error", f"internal error ({request_id})")
                await send_tagged(
                    {
                        "type": "http.response.start",
                        "status": 500,
                        "headers": [(b"content-type", b"application/json")],
                    }
                )
                await send_tagged({"type": "http.response.body", "body": error.to_json()})
        finally:
            self._log(scope, state, request_id, status, sizes, start, failure)

    def _log(
        self,
        scope: Scope,
        state: dict[str, Any],
        request_id: str,
        status: list[int],
        sizes: dict[str, int],
        start: float,
        failure: BaseException | None,
    ) -> None:
        code = status[0] if status else 0
        route = scope.get("route")
        template = getattr(route, "path", None) or "unmatched"
        if scope["type"] == "http":
            self.metrics.requests.labels(route=template, status=str(code)).inc()
        fields: dict[str, Any] = {
            "event": "request",
            "request_id": request_id,
            "method": scope.get("method", "WEBSOCKET"),
            "path": scope.get("path", ""),
            "route": template,
            "status": code,
            "request_bytes": sizes["request"],
            "response_bytes": sizes["response"],
            "duration_ms": round((time.perf_counter() - start) * 1000.0, 3),
        }
        for key in ("timings_ms", "error", "detections", "frames", "dropped"):
            if key in state:
                fields[key] = state[key]
        if failure is not None:
            level = logging.ERROR
        elif code >= 500:
            level = logging.WARNING
        else:
            level = logging.INFO
        access_log.log(level, "request", extra={"fields": fields}, exc_info=failure)
