"""The overlap measures of the KITTI object devkit, vectorised over box pairs.

Everything works on *aligned* pairs: row k of ``a`` is compared with row k of ``b``.
Conventions are the devkit's (``cpp/evaluate_object.cpp``):

- 2D: boxes (x1, y1, x2, y2) in pixels, areas without the +1 of some other toolkits;
  ``criterion="union"`` is IoU, ``criterion="a"`` is intersection over the area of ``a``
  (used for detections inside DontCare regions).
- BEV: the rectangle of a 3D box on the ground plane (x, z), l along the heading,
  rotated by rotation_y exactly as the devkit's ``toPolygon``.
- 3D: BEV intersection times the overlap of the vertical extents, with ``location`` the
  KITTI *bottom* centre and y pointing down, so a box spans [y - h, y].
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

_EPS = 1e-9  # metres (or unit parameter) of slack for points on edges


def box2d_overlap(
    a: ArrayLike, b: ArrayLike, criterion: Literal["union", "a"] = "union"
) -> FloatArray:
    """Overlap of aligned 2D boxes (N, 4): IoU, or intersection / area(a) with ``"a"``."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    w = np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0])
    h = np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1])
    hit = (w > 0) & (h > 0)  # the devkit returns 0 when w <= 0 or h <= 0
    inter = np.where(hit, w * h, 0.0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    if criterion == "a":
        denom = area_a
    else:
        denom = area_a + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) - inter
    out = np.zeros(len(a))
    np.divide(inter, denom, out=out, where=hit)
    return out


def box2d_overlap_matrix(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """IoU of every box of ``a`` (N, 4) with every box of ``b`` (M, 4): (N, M)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    pairs = box2d_overlap(np.repeat(a, len(b), axis=0), np.tile(b, (len(a), 1)))
    return pairs.reshape(len(a), len(b))


def bev_corners(location: ArrayLike, dims_hwl: ArrayLike, rotation_y: ArrayLike) -> FloatArray:
    """Ground-plane rectangles (N, 4, 2) as (x, z) corners, the devkit's ``toPolygon``."""
    loc = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    dims = np.asarray(dims_hwl, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(rotation_y, dtype=np.float64).reshape(-1)
    half_l, half_w = 0.5 * dims[:, 2:3], 0.5 * dims[:, 1:2]
    lx = np.array([1.0, 1.0, -1.0, -1.0]) * half_l  # (N, 4) along the heading
    wz = np.array([1.0, -1.0, -1.0, 1.0]) * half_w
    c, s = np.cos(ry)[:, None], np.sin(ry)[:, None]
    x = c * lx + s * wz + loc[:, 0:1]
    z = -s * lx + c * wz + loc[:, 2:3]
    return np.stack([x, z], axis=-1)


def _cross(u: FloatArray, v: FloatArray) -> FloatArray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def polygon_area(poly: ArrayLike) -> FloatArray:
    """Unsigned shoelace area of polygons (N, K, 2)."""
    p = np.asarray(poly, dtype=np.float64)
    return 0.5 * np.abs(_cross(p, np.roll(p, -1, axis=1)).sum(axis=1))


def _inside(points: FloatArray, poly: FloatArray) -> NDArray[np.bool_]:
    """Whether points (N, P, 2) lie in convex polygons (N, K, 2) of either orientation."""
    edge = np.roll(poly, -1, axis=1) - poly  # (N, K, 2)
    orient = np.sign(_cross(poly, np.roll(poly, -1, axis=1)).sum(axis=1))  # (N,)
    rel = points[:, :, None, :] - poly[:, None, :, :]  # (N, P, K, 2)
    side = _cross(edge[:, None], rel) * orient[:, None, None]  # |edge| * signed distance
    slack = _EPS * np.linalg.norm(edge, axis=-1)[:, None, :]
    return np.all(side >= -slack, axis=2)


def convex_intersection_area(pa: ArrayLike, pb: ArrayLike) -> FloatArray:
    """Intersection areas of aligned convex polygons (N, K, 2) and (N, M, 2).

    The intersection is the convex hull of the corners of each polygon inside the other
    and of the edge-edge crossings; those points are ordered by angle about their mean
    and summed with the shoelace formula, all pairs at once.
    """
    a = np.asarray(pa, dtype=np.float64)
    b = np.asarray(pb, dtype=np.float64)
    n = a.shape[0]
    if n == 0:
        return np.zeros(0)
    da = np.roll(a, -1, axis=1) - a  # (N, K, 2) edge vectors
    db = np.roll(b, -1, axis=1) - b
    # Segment a_i + t da_i meets b_j + u db_j: solve with 2D cross products.
    denom = _cross(da[:, :, None, :], db[:, None, :, :])  # (N, K, M)
    qp = b[:, None, :, :] - a[:, :, None, :]
    parallel = np.abs(denom) < 1e-12
    safe = np.where(parallel, 1.0, denom)
    t = _cross(qp, db[:, None, :, :]) / safe
    u = _cross(qp, da[:, :, None, :]) / safe
    crossing = ~parallel & (t >= -_EPS) & (t <= 1 + _EPS) & (u >= -_EPS) & (u <= 1 + _EPS)
    hits = a[:, :, None, :] + t[..., None] * da[:, :, None, :]
    points = np.concatenate([a, b, hits.reshape(n, -1, 2)], axis=1)
    valid = np.concatenate([_inside(a, b), _inside(b, a), crossing.reshape(n, -1)], axis=1)
    count = valid.sum(axis=1)
    centre = (points * valid[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    rel = points - centre[:, None, :]
    angle = np.where(valid, np.arctan2(rel[..., 1], rel[..., 0]), np.inf)
    order = np.argsort(angle, axis=1)
    ring = np.take_along_axis(points, order[..., None], axis=1)
    ring_valid = np.take_along_axis(valid, order, axis=1)
    # Invalid slots (sorted last) repeat the first point: zero-length edges add no area.
    ring = np.where(ring_valid[..., None], ring, ring[:, :1, :])
    area = polygon_area(ring)
    return np.where(count >= 3, area, 0.0)


def bev_iou(
    loc_a: ArrayLike,
    dims_a: ArrayLike,
    ry_a: ArrayLike,
    loc_b: ArrayLike,
    dims_b: ArrayLike,
    ry_b: ArrayLike,
) -> FloatArray:
    """Bird's-eye-view IoU of aligned 3D box pairs (rotated rectangles on the x-z plane)."""
    return bev_and_3d_iou(loc_a, dims_a, ry_a, loc_b, dims_b, ry_b)[0]


def iou_3d(
    loc_a: ArrayLike,
    dims_a: ArrayLike,
    ry_a: ArrayLike,
    loc_b: ArrayLike,
    dims_b: ArrayLike,
    ry_b: ArrayLike,
) -> FloatArray:
    """3D IoU of aligned box pairs: BEV intersection x vertical overlap (bottom centres)."""
    return bev_and_3d_iou(loc_a, dims_a, ry_a, loc_b, dims_b, ry_b)[1]


def bev_and_3d_iou(
    loc_a: ArrayLike,
    dims_a: ArrayLike,
    ry_a: ArrayLike,
    loc_b: ArrayLike,
    dims_b: ArrayLike,
    ry_b: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """BEV and 3D IoU of aligned pairs, sharing one rotated-rectangle intersection."""
    la = np.asarray(loc_a, dtype=np.float64).reshape(-1, 3)
    lb = np.asarray(loc_b, dtype=np.float64).reshape(-1, 3)
    da = np.asarray(dims_a, dtype=np.float64).reshape(-1, 3)
    db = np.asarray(dims_b, dtype=np.float64).reshape(-1, 3)
    ca, cb = bev_corners(la, da, ry_a), bev_corners(lb, db, ry_b)
    inter = convex_intersection_area(ca, cb)
    bev = _ratio(inter, polygon_area(ca) + polygon_area(cb) - inter)
    # y points down: a box spans [y - h, y] (the devkit's box3DOverlap).
    top = np.maximum(la[:, 1] - da[:, 0], lb[:, 1] - db[:, 0])
    bottom = np.minimum(la[:, 1], lb[:, 1])
    inter_vol = inter * np.maximum(0.0, bottom - top)
    union_vol = da.prod(axis=1) + db.prod(axis=1) - inter_vol
    return bev, _ratio(inter_vol, union_vol)


def bev_extent_overlap(
    loc_a: ArrayLike,
    dims_a: ArrayLike,
    ry_a: ArrayLike,
    loc_b: ArrayLike,
    dims_b: ArrayLike,
    ry_b: ArrayLike,
) -> NDArray[np.bool_]:
    """Whether the axis-aligned x-z extents of aligned pairs overlap (a cheap pre-filter)."""
    ea, eb = _half_extent(dims_a, ry_a), _half_extent(dims_b, ry_b)
    la, lb = (
        np.asarray(loc_a, np.float64).reshape(-1, 3),
        np.asarray(loc_b, np.float64).reshape(-1, 3),
    )
    gap = np.abs(la[:, [0, 2]] - lb[:, [0, 2]])
    return np.all(gap < ea + eb, axis=1)


def _half_extent(dims_hwl: ArrayLike, rotation_y: ArrayLike) -> FloatArray:
    dims = np.asarray(dims_hwl, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(rotation_y, dtype=np.float64).reshape(-1)
    c, s = np.abs(np.cos(ry)), np.abs(np.sin(ry))
    half_l, half_w = 0.5 * np.abs(dims[:, 2]), 0.5 * np.abs(dims[:, 1])
    return np.stack([c * half_l + s * half_w, s * half_l + c * half_w], axis=1)


def _ratio(num: FloatArray, den: FloatArray) -> FloatArray:
    out = np.zeros(num.shape)
    np.divide(num, den, out=out, where=den > 0)
    return out
