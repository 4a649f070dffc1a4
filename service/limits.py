"""Request limits enforced before the app reads a byte: header size and bytes in flight.

``HeaderLimitMiddleware``: request line + headers over ``max_header_bytes`` get a 431.

``BodyBudgetMiddleware``: request bodies are admitted against one budget.

Admission control (``Predictor.ensure_capacity``) counts detections; the bodies waiting to
become detections are memory too, and they are read before a slot is taken. This ASGI
middleware reserves each POST's declared ``Content-Length`` (or, without one, the upload
limit) and answers 503 with ``Retry-After`` when the reservations would pass
``max_inflight_bytes``; a reservation lasts until the response is sent.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Receive, Scope, Send

from .errors import ServiceError


async def send_error(send: Send, error: ServiceError, extra: list[tuple[bytes, bytes]]) -> None:
    """A JSON error response, connection closed after it."""
    headers = [(b"content-type", b"application/json"), (b"connection", b"close"), *extra]
    await send({"type": "http.response.start", "status": error.status, "headers": headers})
    await send({"type": "http.response.body", "body": error.to_json()})


class HeaderLimitMiddleware:
    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            size = len(scope.get("raw_path") or b"") + len(scope.get("query_string") or b"")
            size += sum(len(k) + len(v) + 4 for k, v in scope.get("headers", ()))
            if size > self.max_bytes:
                error = ServiceError(
                    431,
                    "headers_too_large",
                    f"request line and headers of {size} bytes exceed {self.max_bytes} bytes",
                )
                await send_error(send, error, [])
                return
        await self.app(scope, receive, send)


class BodyBudgetMiddleware:
    def __init__(self, app: ASGIApp, budget: int, unknown_length: int, retry_after_s: int) -> None:
        self.app, self.budget = app, budget
        self.unknown_length, self.retry_after_s = unknown_length, retry_after_s
        self.in_flight = 0  # event loop only

    def _reservation(self, scope: Scope) -> int:
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    return max(0, int(value))
                except ValueError:
                    return self.unknown_length  # the route answers the malformed header
        return self.unknown_length

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in ("POST", "PUT", "PATCH"):
            await self.app(scope, receive, send)
            return
        # a body larger than the whole budget is the route's 413, reserved as the budget
        need = min(self._reservation(scope), self.budget)
        if self.in_flight + need > self.budget:
            error = ServiceError(
                503,
                "overloaded",
                f"{self.in_flight} request bytes are being received; the service takes "
                f"{self.budget} at once, retry shortly",
            )
            await send_error(send, error, [(b"retry-after", str(self.retry_after_s).encode())])
            return
        self.in_flight += need
        try:
            await self.app(scope, receive, send)
        finally:
            self.in_flight -= need
