"""Run the service under uvicorn: ``monopair serve`` / ``python -m service``."""

from __future__ import annotations

import argparse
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


def serve(args: argparse.Namespace) -> int:
    """Start uvicorn on the app; SIGTERM / Ctrl-C drain in-flight requests, then exit."""
    import uvicorn

    from .access import configure_logging
    from .app import create_app

    settings = settings_from_args(args)
    configure_logging(settings.log_level)
    app = create_app(settings)
    uvicorn.run(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        access_log=False,  # the service logs one JSON line per request itself
        ws_max_size=settings.max_upload_bytes,
        timeout_graceful_shutdown=int(settings.shutdown_timeout_s),
    )
    return 0
