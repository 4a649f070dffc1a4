"""Drawings of a detection result: the image with each detection's projected 3D box, beside a
bird's-eye view (BEV) in metres with location uncertainty ellipses and refined pairs.

OpenCV only (no matplotlib). Images are (H, W, 3) uint8 RGB and every colour here is RGB.
Geometry follows KITTI's rectified camera frame (x right, y down, z forward).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from kitti.io import KittiObject
from models.geometry import BOX_EDGES, NEAR_PLANE, backproject, box_corners, project
from models.types import Calibration, Detections, PairConstraints

FloatArray = NDArray[np.float64]
Color = tuple[int, int, int]

CLASS_COLORS: dict[str, Color] = {
    "Car": (0, 190, 255),
    "Pedestrian": (255, 64, 64),
    "Cyclist": (64, 224, 64),
}
_FALLBACK_COLORS: tuple[Color, ...] = ((255, 160, 0), (200, 90, 255), (255, 230, 60))
GT_COLOR: Color = (255, 255, 255)
PAIR_COLOR: Color = (255, 220, 0)  # a pair whose two objects were refined
PAIR_UNUSED_COLOR: Color = (140, 140, 140)  # a predicted pair the solver did not apply
BEV_BACKGROUND: Color = (24, 24, 28)
BEV_RING_COLOR: Color = (78, 78, 86)
BEV_TEXT_COLOR: Color = (190, 190, 190)
CANVAS_BACKGROUND: Color = (0, 0, 0)

# A box is drawn as its 12 edges plus the two diagonals of the front face (corners 0, 1, 4, 5),
# a cross that marks the side the object faces.
FRONT_DIAGONALS = np.array([[0, 5], [1, 4]])
DRAWN_EDGES = np.concatenate([BOX_EDGES, FRONT_DIAGONALS])
N_BOX_EDGES = len(BOX_EDGES)

_SHIFT = 4  # fixed-point bits for sub-pixel OpenCV drawing
_ONE = 1 << _SHIFT
_COORD_LIMIT = 1.0e5  # pixels; anything drawn is clipped to the panel first, this is a guard
_BEV_MARGIN_BOTTOM = 14  # px below the camera in the BEV panel
_BEV_MARGIN_TOP = 4
_MIN_BEV_HEIGHT = 240
_DASH = (7.0, 5.0)  # dash and gap lengths in px


class ResultLike(Protocol):
    """What ``render_result`` reads of ``monopair.pipeline.DetectionResult``."""

    @property
    def detections(self) -> Detections: ...

    @property
    def pairs(self) -> PairConstraints: ...


@dataclass(frozen=True)
class RenderOptions:
    """Panel extents and drawing settings. The BEV covers z in [0, bev_forward_m] and
    x in [-bev_lateral_m, bev_lateral_m]; its height is the image height unless given."""

    bev_forward_m: float = 60.0
    bev_lateral_m: float = 30.0
    bev_height: int | None = None
    ring_step_m: float = 10.0
    thickness: int = 2
    show_unused_pairs: bool = True
    labels: bool = True  # class, score and depth tags on the image

    def __post_init__(self) -> None:
        if not (self.bev_forward_m > 0 and self.bev_lateral_m > 0 and self.ring_step_m > 0):
            raise ValueError("BEV extents and ring step must be positive")
        if self.bev_height is not None and self.bev_height < 32:
            raise ValueError(f"bev_height must be >= 32 px, got {self.bev_height}")
        if self.thickness < 1:
            raise ValueError(f"thickness must be >= 1, got {self.thickness}")


@dataclass(frozen=True)
class BevTransform:
    """Metres (x, z) in the camera frame -> pixels of the BEV panel (z forward is up)."""

    scale: float  # pixels per metre
    origin: tuple[float, float]  # the camera's pixel in the panel
    size: tuple[int, int]  # panel (width, height)

    def to_pixels(self, x: ArrayLike, z: ArrayLike) -> FloatArray:
        """Panel pixels (..., 2) of ground points (x, z)."""
        x, z = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(z, np.float64))
        return np.stack([self.origin[0] + x * self.scale, self.origin[1] - z * self.scale], -1)


@dataclass(frozen=True)
class RenderLayout:
    """Where the panels sit in the rendering: the image at (0, 0), the BEV at ``bev_offset``."""

    size: tuple[int, int]  # (width, height) of the whole rendering
    image_size: tuple[int, int]
    bev_offset: tuple[int, int]
    bev: BevTransform

    def bev_to_canvas(self, x: ArrayLike, z: ArrayLike) -> FloatArray:
        """Rendering pixels (..., 2) of ground points (x, z) in the BEV panel."""
        return self.bev.to_pixels(x, z) + np.asarray(self.bev_offset, dtype=np.float64)


def render_layout(
    image_size: tuple[int, int], options: RenderOptions = RenderOptions()
) -> RenderLayout:
    """The panel geometry of a rendering of an image of ``image_size`` (width, height)."""
    width, height = image_size
    bev_h = options.bev_height if options.bev_height is not None else max(height, _MIN_BEV_HEIGHT)
    scale = (bev_h - _BEV_MARGIN_BOTTOM - _BEV_MARGIN_TOP) / options.bev_forward_m
    bev_w = max(32, round(2.0 * options.bev_lateral_m * scale))
    bev = BevTransform(scale, (bev_w / 2.0, float(bev_h - _BEV_MARGIN_BOTTOM)), (bev_w, bev_h))
    return RenderLayout((width + bev_w, max(height, bev_h)), (width, height), (width, 0), bev)


def class_color(name: str, index: int = 0) -> Color:
    """The drawing colour of a class (RGB); unknown classes get a palette colour by index."""
    return CLASS_COLORS.get(name, _FALLBACK_COLORS[index % len(_FALLBACK_COLORS)])


def projected_box_edges(
    P: ArrayLike, dims_hwl: ArrayLike, location: ArrayLike, rotation_y: ArrayLike
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Image segments of 3D boxes: (N, 14, 2, 2) pixel endpoints and an (N, 14) visible mask.

    Rows follow ``DRAWN_EDGES`` (the 12 box edges, then the front face's two diagonals).
    Edges crossing the near plane are cut there before projection, so boxes partly behind
    the camera are drawn correctly; edges wholly behind it are not visible (NaN endpoints).
    """
    corners = box_corners(dims_hwl, location, rotation_y)
    a = corners[:, DRAWN_EDGES[:, 0]]
    b = corners[:, DRAWN_EDGES[:, 1]]
    za, zb = a[..., 2:3], b[..., 2:3]
    visible = (za[..., 0] >= NEAR_PLANE) | (zb[..., 0] >= NEAR_PLANE)
    dz = np.where(zb == za, 1.0, zb - za)
    cut = a + ((NEAR_PLANE - za) / dz) * (b - a)  # the point on the edge at z = NEAR_PLANE
    a = np.where(za < NEAR_PLANE, cut, a)
    b = np.where(zb < NEAR_PLANE, cut, b)
    ends = np.stack([a, b], axis=-2)  # (N, 14, 2, 3)
    ends[..., 2] = np.maximum(ends[..., 2], NEAR_PLANE)  # only matters where not visible
    uv, _ = project(P, ends)
    uv[~visible] = np.nan
    return uv, visible


def _clip_segments(
    p0: FloatArray, p1: FloatArray, rect: tuple[float, float, float, float]
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Liang-Barsky clipping of segments (M, 2) to rect (xmin, ymin, xmax, ymax)."""
    xmin, ymin, xmax, ymax = rect
    d = p1 - p0
    t0 = np.zeros(len(p0))
    t1 = np.ones(len(p0))
    keep = np.all(np.isfinite(p0), axis=1) & np.all(np.isfinite(p1), axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        for p, q in (
            (-d[:, 0], p0[:, 0] - xmin),
            (d[:, 0], xmax - p0[:, 0]),
            (-d[:, 1], p0[:, 1] - ymin),
            (d[:, 1], ymax - p0[:, 1]),
        ):
            keep &= ~((p == 0) & (q < 0))
            r = q / p
            t0 = np.where(p < 0, np.maximum(t0, r), t0)
            t1 = np.where(p > 0, np.minimum(t1, r), t1)
    keep &= t0 <= t1
    t0, t1 = np.where(keep, t0, 0.0), np.where(keep, t1, 0.0)
    return p0 + t0[:, None] * d, p0 + t1[:, None] * d, keep


def _dashes(p0: FloatArray, p1: FloatArray) -> tuple[FloatArray, FloatArray, NDArray[np.int64]]:
    """Split segments into dashes of _DASH (dash, gap) pixels; also each dash's segment."""
    dash, gap = _DASH
    length = np.linalg.norm(p1 - p0, axis=1)
    count = np.ceil(length / (dash + gap)).astype(np.int64)
    seg = np.repeat(np.arange(len(p0)), count)
    if seg.size == 0:
        return np.zeros((0, 2)), np.zeros((0, 2)), seg
    k = np.arange(seg.size) - np.repeat(np.cumsum(count) - count, count)
    start = k * (dash + gap)
    stop = np.minimum(start + dash, length[seg])
    unit = (p1 - p0)[seg] / np.maximum(length[seg], 1e-9)[:, None]
    return p0[seg] + unit * start[:, None], p0[seg] + unit * stop[:, None], seg


def _fixed(p: FloatArray) -> NDArray[np.int64]:
    return np.round(np.clip(p, -_COORD_LIMIT, _COORD_LIMIT) * _ONE).astype(np.int64)


def _draw_segments(
    img: NDArray[np.uint8],
    p0: FloatArray,
    p1: FloatArray,
    color: Color | Sequence[Color],
    thickness: int,
    dashed: bool = False,
) -> None:
    """Draw segments (M, 2) -> (M, 2) in pixel coordinates, clipped to the image, in order.

    ``color`` is one colour or one per segment.
    """
    height, width = img.shape[:2]
    colors = np.broadcast_to(np.asarray(color, dtype=np.int64).reshape(-1, 3), (len(p0), 3))
    pad = thickness + 1.0
    p0, p1, keep = _clip_segments(p0, p1, (-pad, -pad, width - 1 + pad, height - 1 + pad))
    p0, p1, colors = p0[keep], p1[keep], colors[keep]
    if dashed:
        p0, p1, piece_of = _dashes(p0, p1)
        colors = colors[piece_of]
    for a, b, c in zip(_fixed(p0).tolist(), _fixed(p1).tolist(), colors.tolist(), strict=True):
        cv2.line(img, (a[0], a[1]), (b[0], b[1]), c, thickness, cv2.LINE_AA, _SHIFT)


def _font_scale(height: int) -> float:
    return float(np.clip(height / 900.0, 0.38, 1.1))


def _put_label(img: NDArray[np.uint8], text: str, x: float, y: float, color: Color) -> None:
    """A text tag with a filled background, above (x, y) if it fits, else below it."""
    height, width = img.shape[:2]
    scale = _font_scale(height)
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    left = int(np.clip(x, 0, max(0, width - tw - 4)))
    top = int(y) - th - base - 4
    if top < 0:
        top = int(np.clip(y, 0, max(0, height - th - base - 4)))
    cv2.rectangle(img, (left, top), (left + tw + 4, top + th + base + 4), color, cv2.FILLED)
    cv2.putText(
        img, text, (left + 2, top + th + 2), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1,
        cv2.LINE_AA,
    )  # fmt: skip


def _field(values: NDArray, n: int, fill: float | bool, width: int | None = None) -> NDArray:
    """A per-detection array, or ``fill`` where the field was left empty."""
    shape = (n,) if width is None else (n, width)
    values = np.asarray(values)
    return values if values.shape == shape else np.full(shape, fill)


@dataclass(frozen=True)
class _Boxes:
    """The boxes to draw, as arrays (detections or ground truth)."""

    dims: FloatArray
    location: FloatArray
    rotation_y: FloatArray

    @classmethod
    def from_labels(cls, objects: Sequence[KittiObject]) -> _Boxes:
        rows = [o for o in objects if not o.is_dontcare]
        return cls(
            np.array([o.dims for o in rows], dtype=np.float64).reshape(-1, 3),
            np.array([o.location for o in rows], dtype=np.float64).reshape(-1, 3),
            np.array([o.rotation_y for o in rows], dtype=np.float64),
        )


def _draw_image_boxes(
    img: NDArray[np.uint8],
    P: FloatArray,
    boxes: _Boxes,
    colors: Sequence[Color],
    thickness: int,
    dashed: bool,
) -> FloatArray:
    """Projected 3D boxes on the image; returns each box's top-left pixel (N, 2) (NaN if unseen)."""
    if len(boxes.rotation_y) == 0:
        return np.zeros((0, 2))
    uv, _ = projected_box_edges(P, boxes.dims, boxes.location, boxes.rotation_y)
    per_edge = np.repeat(np.asarray(colors, dtype=np.int64), N_BOX_EDGES, axis=0)
    edges = uv[:, :N_BOX_EDGES].reshape(-1, 2, 2)
    _draw_segments(img, edges[:, 0], edges[:, 1], per_edge.tolist(), thickness, dashed)
    if not dashed:  # ground truth gets no front cross
        cross = uv[:, N_BOX_EDGES:].reshape(-1, 2, 2)
        per_cross = np.repeat(np.asarray(colors, dtype=np.int64), 2, axis=0)
        _draw_segments(img, cross[:, 0], cross[:, 1], per_cross.tolist(), max(1, thickness - 1))
    height, width = img.shape[:2]
    pts = uv[:, :N_BOX_EDGES].reshape(len(uv), -1, 2)
    seen = np.all(np.isfinite(pts), axis=-1)
    u = np.where(seen, pts[..., 0], np.nan)
    v = np.where(seen, pts[..., 1], np.nan)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: boxes not in view
        x1, x2 = np.nanmin(u, axis=1), np.nanmax(u, axis=1)
        y1, y2 = np.nanmin(v, axis=1), np.nanmax(v, axis=1)
        in_view = (x2 >= 0) & (x1 <= width - 1) & (y2 >= 0) & (y1 <= height - 1)
    top_left = np.stack([np.clip(x1, 0, width - 1), np.clip(y1, 0, height - 1)], axis=1)
    top_left[~in_view] = np.nan
    return top_left


def _bev_box_polygons(boxes: _Boxes) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Ground footprints (N, 4, 2: x, z), centres (N, 2) and front-edge midpoints (N, 2)."""
    corners = box_corners(boxes.dims, boxes.location, boxes.rotation_y)[:, :4][..., [0, 2]]
    return corners, corners.mean(axis=1), 0.5 * (corners[:, 0] + corners[:, 1])


def _draw_bev_boxes(
    bev: NDArray[np.uint8],
    tf: BevTransform,
    boxes: _Boxes,
    colors: Sequence[Color],
    thickness: int,
    dashed: bool,
) -> None:
    """Footprints as rotated rectangles, each with a heading tick from its centre to its front."""
    if len(boxes.rotation_y) == 0:
        return
    footprint, centre, front = _bev_box_polygons(boxes)
    px = tf.to_pixels(footprint[..., 0], footprint[..., 1])  # (N, 4, 2)
    tick = tf.to_pixels(
        np.stack([centre[:, 0], front[:, 0]], 1), np.stack([centre[:, 1], front[:, 1]], 1)
    )
    # Per box: its 4 footprint edges, then its heading tick (N, 5, 2, 2).
    segments = np.concatenate([np.stack([px, np.roll(px, -1, axis=1)], axis=2), tick[:, None]], 1)
    per_segment = np.repeat(np.asarray(colors, dtype=np.int64), 5, axis=0).tolist()
    flat = segments.reshape(-1, 2, 2)
    _draw_segments(bev, flat[:, 0], flat[:, 1], per_segment, thickness, dashed)


def _draw_bev_grid(
    bev: NDArray[np.uint8],
    tf: BevTransform,
    calib: Calibration,
    image_width: int,
    options: RenderOptions,
) -> None:
    """Range rings every ``ring_step_m`` metres, the optical axis and the camera's field of view."""
    ox, oy = tf.origin
    centre = (round(ox * _ONE), round(oy * _ONE))
    scale = _font_scale(tf.size[1])
    reach = float(np.hypot(options.bev_forward_m, options.bev_lateral_m))
    for r in np.arange(options.ring_step_m, reach + options.ring_step_m, options.ring_step_m):
        radius = round(r * tf.scale * _ONE)
        cv2.circle(bev, centre, radius, BEV_RING_COLOR, 1, cv2.LINE_AA, _SHIFT)
        y = int(oy - r * tf.scale) - 3
        if r <= options.bev_forward_m and y > 12:
            cv2.putText(
                bev, f"{r:g} m", (int(ox) + 4, y), cv2.FONT_HERSHEY_SIMPLEX, scale * 0.85,
                BEV_TEXT_COLOR, 1, cv2.LINE_AA,
            )  # fmt: skip
    axis = tf.to_pixels([0.0, 0.0], [0.0, options.bev_forward_m])
    _draw_segments(bev, axis[:1], axis[1:], BEV_RING_COLOR, 1)
    far = 2.0 * reach
    edge = backproject(calib.P, [0.0, image_width - 1.0], [calib.cy, calib.cy], [far, far])
    rays = tf.to_pixels(edge[:, 0], edge[:, 2])
    origin = np.array([[ox, oy], [ox, oy]])
    _draw_segments(bev, origin, rays, BEV_RING_COLOR, 1, dashed=True)
    tri = np.array([[ox, oy - 7], [ox - 5, oy + 4], [ox + 5, oy + 4]])
    cv2.fillPoly(bev, [np.round(tri * _ONE).astype(np.int32)], BEV_TEXT_COLOR, cv2.LINE_AA, _SHIFT)


def _draw_legend(bev: NDArray[np.uint8], options: RenderOptions, with_gt: bool) -> None:
    scale = _font_scale(bev.shape[0]) * 0.85
    (_, th), _ = cv2.getTextSize("Ag", cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    rows: list[tuple[str, Color, bool]] = [
        (f"bird's-eye view, rings {options.ring_step_m:g} m", BEV_TEXT_COLOR, False),
        ("ellipse: 1-sigma location", BEV_TEXT_COLOR, False),
        ("refined pair", PAIR_COLOR, True),
    ]
    if with_gt:
        rows.append(("ground truth", GT_COLOR, True))
    y = 6 + th
    for text, color, swatch in rows:
        x = 6
        if swatch:
            cv2.line(bev, (x, y - th // 2), (x + 14, y - th // 2), color, 2, cv2.LINE_AA)
            x += 18
        cv2.putText(bev, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)
        y += th + 6


def _draw_ellipses(
    bev: NDArray[np.uint8],
    tf: BevTransform,
    centre_xz: FloatArray,
    sigma_xz: FloatArray,
    colors: Sequence[Color],
) -> None:
    """Axis-aligned 1-sigma ellipses of the location's x and z standard deviations."""
    limit = 4.0 * max(tf.size)
    centres = tf.to_pixels(centre_xz[:, 0], centre_xz[:, 1])
    for n in range(len(centres)):
        sx, sz = sigma_xz[n]
        if not (np.isfinite(sx) and np.isfinite(sz) and sx > 0 and sz > 0):
            continue
        if not np.all(np.abs(centres[n]) < limit):
            continue
        axes = (round(min(sx * tf.scale, limit) * _ONE), round(min(sz * tf.scale, limit) * _ONE))
        c = (round(centres[n, 0] * _ONE), round(centres[n, 1] * _ONE))
        cv2.ellipse(bev, c, axes, 0.0, 0.0, 360.0, colors[n], 1, cv2.LINE_AA, _SHIFT)


def _draw_pairs(
    bev: NDArray[np.uint8],
    tf: BevTransform,
    centre_xz: FloatArray,
    pairs: PairConstraints,
    refined: NDArray[np.bool_],
    options: RenderOptions,
) -> None:
    """Lines between paired objects' centres: solid yellow where both ends were refined."""
    n = len(centre_xz)
    if len(pairs) == 0 or n == 0:
        return
    i, j = np.asarray(pairs.i, np.int64), np.asarray(pairs.j, np.int64)
    ok = (i >= 0) & (i < n) & (j >= 0) & (j < n) & (i != j)
    i, j = i[ok], j[ok]
    used = refined[i] & refined[j]
    px = tf.to_pixels(centre_xz[:, 0], centre_xz[:, 1])
    if options.show_unused_pairs:
        _draw_segments(bev, px[i[~used]], px[j[~used]], PAIR_UNUSED_COLOR, 1, dashed=True)
    _draw_segments(bev, px[i[used]], px[j[used]], PAIR_COLOR, options.thickness)


def render_result(
    image_rgb: NDArray[np.uint8],
    result: ResultLike,
    calib: Calibration,
    classes: Sequence[str],
    ground_truth: Sequence[KittiObject] | None = None,
    options: RenderOptions = RenderOptions(),
) -> NDArray[np.uint8]:
    """The image with the detections' projected 3D boxes, beside a bird's-eye view.

    Image: each box in its class colour with the front face crossed, labelled with class,
    score and depth (``*`` marks refined objects). BEV (metres, camera at the origin, z up):
    range rings, footprints with heading ticks, 1-sigma location ellipses from
    ``sigma_location`` x/z, and pair lines (solid yellow: both objects refined; dashed grey:
    predicted pairs not applied). ``ground_truth`` label rows are drawn dashed in white.
    ``render_layout`` gives the panel geometry. Returns a new RGB uint8 array.
    """
    image = np.asarray(image_rgb)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {image.dtype} {image.shape}")
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    if image.shape[2] != 3:
        raise ValueError(f"image must have 3 channels, got shape {image.shape}")
    height, width = image.shape[:2]
    layout = render_layout((width, height), options)
    tf = layout.bev
    det = result.detections
    n = len(det)
    names = [classes[c] if 0 <= c < len(classes) else f"class{c}" for c in det.cls.tolist()]
    colors = [class_color(name, int(c)) for name, c in zip(names, det.cls.tolist(), strict=True)]
    refined = _field(det.refined, n, False).astype(bool)
    sigma = _field(det.sigma_location, n, np.nan, 3)
    far_first = np.argsort(-det.location[:, 2], kind="stable") if n else np.zeros(0, np.int64)
    boxes = _Boxes(det.dims[far_first], det.location[far_first], det.rotation_y[far_first])
    ordered_colors = [colors[k] for k in far_first.tolist()]
    gt = _Boxes.from_labels(ground_truth) if ground_truth is not None else None
    gt_colors = [GT_COLOR] * (len(gt.rotation_y) if gt is not None else 0)

    panel = np.ascontiguousarray(image).copy()
    if gt is not None:
        _draw_image_boxes(panel, calib.P, gt, gt_colors, options.thickness, dashed=True)
    top_left = _draw_image_boxes(panel, calib.P, boxes, ordered_colors, options.thickness, False)
    for row, k in enumerate(far_first.tolist()):
        if options.labels and np.all(np.isfinite(top_left[row])):
            text = f"{names[k]} {det.score[k]:.2f} {det.location[k, 2]:.1f}m" + (
                "*" if refined[k] else ""
            )
            _put_label(panel, text, top_left[row, 0], top_left[row, 1], colors[k])

    bev = np.empty((tf.size[1], tf.size[0], 3), dtype=np.uint8)
    bev[:] = BEV_BACKGROUND
    _draw_bev_grid(bev, tf, calib, width, options)
    if gt is not None:
        _draw_bev_boxes(bev, tf, gt, gt_colors, options.thickness, dashed=True)
    centre_xz = det.location[:, [0, 2]]
    _draw_pairs(bev, tf, centre_xz, result.pairs, refined, options)
    _draw_bev_boxes(bev, tf, boxes, ordered_colors, options.thickness, dashed=False)
    _draw_ellipses(bev, tf, centre_xz, sigma[:, [0, 2]], colors)
    _draw_legend(bev, options, gt is not None)

    canvas = np.empty((layout.size[1], layout.size[0], 3), dtype=np.uint8)
    canvas[:] = CANVAS_BACKGROUND
    canvas[:height, :width] = panel
    ox, oy = layout.bev_offset
    canvas[oy : oy + tf.size[1], ox : ox + tf.size[0]] = bev
    return canvas


def save_rendering(
    path: str | Path,
    image_rgb: NDArray[np.uint8],
    result: ResultLike,
    calib: Calibration,
    classes: Sequence[str],
    ground_truth: Sequence[KittiObject] | None = None,
    options: RenderOptions = RenderOptions(),
) -> Path:
    """Render (see ``render_result``) and write a PNG; creates the parent directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    drawing = render_result(image_rgb, result, calib, classes, ground_truth, options)
    write_image(path, drawing)
    return path


def write_image(path: str | Path, image_rgb: NDArray[np.uint8], jpeg_quality: int = 90) -> None:
    """Write an RGB image as PNG or JPEG (by the suffix); raises OSError if it fails."""
    path = Path(path)
    params = (
        [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
    )
    if not cv2.imwrite(str(path), cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), params):
        raise OSError(f"could not write image {path}")


def encode_png(image_rgb: NDArray[np.uint8]) -> bytes:
    """PNG bytes of an RGB image (for an HTTP response)."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()
