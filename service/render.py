"""The drawing hook (``render=true``): ``viz.draw.render_result``, imported only when asked."""

from __future__ import annotations

import importlib

from .errors import ServiceError
from .predictor import Renderer


def load_renderer() -> Renderer:
    """``viz.draw.render_result``, or a 501 saying why drawing is not available."""
    try:
        module = importlib.import_module("viz.draw")
    except ImportError as exc:
        raise ServiceError(
            501,
            "render_unavailable",
            f"rendering is not available in this build (cannot import viz.draw: {exc})",
            "render",
        ) from None
    renderer = getattr(module, "render_result", None)
    if not callable(renderer):
        raise ServiceError(
            501, "render_unavailable", "viz.draw has no render_result function", "render"
        )
    return renderer
