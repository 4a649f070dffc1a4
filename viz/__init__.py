"""Drawings of detection results: projected 3D boxes beside a bird's-eye view (OpenCV only)."""

from .draw import (
    BevTransform,
    RenderLayout,
    RenderOptions,
    class_color,
    projected_box_edges,
    render_layout,
    render_result,
    save_rendering,
    write_image,
)

__all__ = [
    "BevTransform",
    "RenderLayout",
    "RenderOptions",
    "class_color",
    "projected_box_edges",
    "render_layout",
    "render_result",
    "save_rendering",
    "write_image",
]
