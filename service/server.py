"""Run the service under uvicorn: ``monopair serve`` / ``python -m service``."""

from __future__ import annotations

import argparse
import faulthandler
from typing import Any

from .settings import ServiceSettings

# CLI flag (argparse dest) -> settings field; a flag left unset keeps the environment's value
FLAG_TO_SETTING = {
    "host": "host",
    "port": "port",
    "model": "model_path",
    "workers": "workers",
    "intra_op_threads": "intra_op_threads",
    "queue_limit": "queue_limit",
    "request_timeout": "request_timeout_s",
    "max_upload_bytes": "max_upload_bytes",
    "max_pixels": "max_pixels",
    "stream_queue_frames": "stream_queue_frames",
    "log_level": "log_level",
}


def settings_from_args(args: argparse.Namespace) -> ServiceSettings:
    """Settings from the environment (``MONOPAIR_*``), overridden by the flags given."""
    overrides: dict[str, Any] = {
        field: getattr(args, flag)
        for flag, field in FLAG_TO_SETTING.items()
        if getattr(args, flag, None) is not None
    }
    return ServiceSettings(**overrides)


def protocol_with_header_timeout(timeout_s: float) -> type:
    """uvicorn's h11 protocol, closing a connection whose first request line and headers
    have not all arrived within ``timeout_s`` (uvicorn has no such timer: a client sending
    its headers byte by byte would hold the connection for ever)."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class LimitedH11Protocol(H11Protocol):
        def connection_made(self, transport):
            super().connection_made(transport)
            self.header_timer = self.loop.call_later(timeout_s, self._headers_too_slow)

        def _headers_too_slow(self) -> None:
            if self.cycle is None and not self.transport.is_closing():
                self.transport.close()

        def handle_events(self) -> None:
            super().handle_events()
            if self.cycle is not None:
                self.header_timer.cancel()

        def connection_lost(self, exc):
            self.header_timer.cancel()
            super().connection_lost(exc)

    return LimitedH11Protocol


def uvicorn_config(app: Any, settings: ServiceSettings, **overrides: Any) -> Any:
    """The uvicorn configuration of the service: h11 with bounded header bytes and a header
    timeout, WebSocket messages bounded by the upload limit, graceful drain on SIGTERM."""
    import uvicorn

    options: dict[str, Any] = {
        "host": settings.host,
        "port": settings.port,
        "log_level": settings.log_level,
        "access_log": False,  # the service logs one JSON line per request itself
        "http": protocol_with_header_timeout(settings.header_timeout_s),
        # h11 refuses headers still incomplete past this many bytes after a read (400); the
        # HeaderLimitMiddleware answers 431 to larger ones that arrived in a single read
        "h11_max_incomplete_event_size": settings.max_header_bytes,
        "ws_max_size": settings.max_upload_bytes,
        "timeout_graceful_shutdown": int(settings.shutdown_timeout_s),
    }
    return uvicorn.Config(app, **(options | overrides))


def arm_crash_traces() -> None:
    """A native crash (SIGSEGV, SIGABRT, ... in ONNX Runtime, OpenCV or Ceres) prints every
    thread's Python stack, then hands the signal on to the handler installed before (glog's,
    which pyceres' import installs over Python's own and which prints the native trace)."""
    if faulthandler.is_enabled():  # enable() alone would keep whatever replaced it since
        faulthandler.disable()
    faulthandler.enable(all_threads=True)


def serve(args: argparse.Namespace) -> int:
    """Start uvicorn on the app; SIGTERM / Ctrl-C drain in-flight requests, then exit."""
    import uvicorn

    from .access import configure_logging
    from .app import create_app

    settings = settings_from_args(args)
    configure_logging(settings.log_level)
    app = create_app(settings)
    arm_crash_traces()  # after create_app, whose imports (pyceres) install their own handler
    uvicorn.Server(uvicorn_config(app, settings)).run()
    return 0
