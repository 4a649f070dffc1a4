"""Camera and box geometry, pure vectorised numpy (KITTI rectified camera frame:
x right, y down, z forward; rotation_y about +y).

Equation numbers refer to the MonoPair paper (CVPR 2020).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

NEAR_PLANE = 0.1  # metres; box edges are clipped here before projection


def wrap_angle(angle: ArrayLike) -> FloatArray:
    """Wrap angles to [-pi, pi)."""
    a = np.asarray(angle, dtype=np.float64)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def project(P: ArrayLike, points: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Project camera points (..., 3) through a 3x4 P; returns pixels (..., 2) and depth (...)."""
    P = np.asarray(P, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    hom = pts @ P[:, :3].T + P[:, 3]
    depth = hom[..., 2]
    return hom[..., :2] / depth[..., None], depth


def backproject(P: ArrayLike, u: ArrayLike, v: ArrayLike, z: ArrayLike) -> FloatArray:
    """Eq. 2 with the full 3x4 P: the camera point (x, y, z) whose projection is (u, v).

    z is the camera-frame depth (KITTI's location z). P's 4th column (baseline to camera 0)
    is kept: dropping it shifts u by about fx * tx / z pixels.
    """
    P = np.asarray(P, dtype=np.float64)
    u, v, z = (np.asarray(a, dtype=np.float64) for a in (u, v, z))
    if not u.shape == v.shape == z.shape:
        u, v, z = np.broadcast_arrays(u, v, z)
    w = z * P[2, 2] + P[2, 3]  # homogeneous scale = depth seen by this camera
    # Solve [fx 0 cx; 0 fy cy] x = ... for the general upper-triangular P (skew P[0,1] kept).
    out = np.empty(u.shape + (3,))
    out[..., 1] = (v * w - P[1, 2] * z - P[1, 3]) / P[1, 1]
    out[..., 0] = (u * w - P[0, 1] * out[..., 1] - P[0, 2] * z - P[0, 3]) / P[0, 0]
    out[..., 2] = z
    return out


def backprojection_matrix(P: ArrayLike) -> FloatArray:
    """Eq. 2 as a linear map: the (4, 3) A with c = (u w, v w, z, 1) A, w = P22 z + P23, for
    the full 3x4 P (``backproject`` in one matrix product; for the solver's inner loop)."""
    P = np.asarray(P, dtype=np.float64)
    A = np.zeros((4, 3))
    A[1:, 1] = 1.0 / P[1, 1], -P[1, 2] / P[1, 1], -P[1, 3] / P[1, 1]  # y
    A[0, 0] = 1.0 / P[0, 0]  # x = (u w - P01 y - P02 z - P03) / P00
    A[1:, 0] = -P[0, 1] * A[1:, 1] / P[0, 0]
    A[2:, 0] -= P[0, 2:] / P[0, 0]
    A[2, 2] = 1.0  # z
    return A


def ray_angle(x: ArrayLike, z: ArrayLike) -> FloatArray:
    """Viewing angle gamma = arctan(x / z) of a point (paper section 3.2)."""
    return np.arctan2(np.asarray(x, dtype=np.float64), np.asarray(z, dtype=np.float64))


def rotation_y_to_alpha(rotation_y: ArrayLike, x: ArrayLike, z: ArrayLike) -> FloatArray:
    """Local (observation) angle alpha = rotation_y - gamma, wrapped to [-pi, pi)."""
    return wrap_angle(np.asarray(rotation_y, dtype=np.float64) - ray_angle(x, z))


def alpha_to_rotation_y(alpha: ArrayLike, x: ArrayLike, z: ArrayLike) -> FloatArray:
    """Global yaw rotation_y = alpha + gamma, wrapped to [-pi, pi)."""
    return wrap_angle(np.asarray(alpha, dtype=np.float64) + ray_angle(x, z))


def box_corners(dims_hwl: ArrayLike, location: ArrayLike, rotation_y: ArrayLike) -> FloatArray:
    """The 8 corners (N, 8, 3) of boxes with KITTI's convention.

    ``location`` is the bottom centre; corners 0-3 are the bottom face, 4-7 the top face,
    corners 0, 1, 4, 5 the front (+x in the object frame, the direction it faces).
    """
    dims = np.atleast_2d(np.asarray(dims_hwl, dtype=np.float64))
    loc = np.atleast_2d(np.asarray(location, dtype=np.float64))
    ry = np.atleast_1d(np.asarray(rotation_y, dtype=np.float64))
    h, w, l = dims[:, 0:1], dims[:, 1:2], dims[:, 2:3]
    xs = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64) * 0.5 * l
    ys = np.array([0, 0, 0, 0, -1, -1, -1, -1], dtype=np.float64) * h
    zs = np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=np.float64) * 0.5 * w
    c, s = np.cos(ry)[:, None], np.sin(ry)[:, None]
    x = c * xs + s * zs
    z = -s * xs + c * zs
    return np.stack([x, np.broadcast_to(ys, x.shape), z], axis=-1) + loc[:, None, :]


# The 12 edges of a box as corner index pairs.
BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)


def projected_box_2d(
    P: ArrayLike, corners: ArrayLike, image_size: tuple[int, int] | None = None
) -> tuple[FloatArray, FloatArray]:
    """2D boxes (N, 4: x1 y1 x2 y2) of projected 3D boxes (N, 8, 3).

    Edges crossing the near plane are clipped there first, so boxes partly behind the camera
    project correctly. With ``image_size`` (width, height) the box is clipped to the image
    (KITTI's pixel extent is [0, width - 1] x [0, height - 1]). Also returns the unclipped box.
    Boxes entirely behind the near plane get NaN.
    """
    pts = np.asarray(corners, dtype=np.float64)
    a, b = pts[:, BOX_EDGES[:, 0]], pts[:, BOX_EDGES[:, 1]]  # (N, 12, 3)
    za, zb = a[..., 2], b[..., 2]
    crosses = (za - NEAR_PLANE) * (zb - NEAR_PLANE) < 0
    t = np.where(crosses, (NEAR_PLANE - za) / np.where(crosses, zb - za, 1.0), 0.0)
    cut = a + t[..., None] * (b - a)
    cand = np.concatenate([pts, cut], axis=1)  # (N, 20, 3)
    valid = np.concatenate([pts[..., 2] >= NEAR_PLANE, crosses], axis=1)
    cand_z = np.where(valid, cand[..., 2], 1.0)
    uv, _ = project(P, np.concatenate([cand[..., :2], cand_z[..., None]], axis=-1))
    big = np.inf
    x1 = np.where(valid, uv[..., 0], big).min(axis=1)
    y1 = np.where(valid, uv[..., 1], big).min(axis=1)
    x2 = np.where(valid, uv[..., 0], -big).max(axis=1)
    y2 = np.where(valid, uv[..., 1], -big).max(axis=1)
    raw = np.stack([x1, y1, x2, y2], axis=1)
    raw[~valid.any(axis=1)] = np.nan
    if image_size is None:
        return raw, raw.copy()
    return clip_boxes(raw, image_size), raw


def clip_boxes(boxes: ArrayLike, image_size: tuple[float, float]) -> FloatArray:
    """(N, 4: x1 y1 x2 y2) boxes clipped to KITTI's pixel extent [0, w - 1] x [0, h - 1] of an
    image ``image_size`` = (w, h) (a copy)."""
    width, height = image_size
    out = np.array(boxes, dtype=np.float64)
    out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0.0, width - 1.0)
    out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0.0, height - 1.0)
    return out


def rotation_gamma(gamma: ArrayLike) -> FloatArray:
    """R(gamma) of paper eq. 4: rotation about Y into the local frame of a viewing ray."""
    g = np.asarray(gamma, dtype=np.float64)
    c, s = np.cos(g), np.sin(g)
    zero, one = np.zeros_like(g), np.ones_like(g)
    rows = [[c, zero, -s], [zero, one, zero], [s, zero, c]]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def pair_distance(center_i: ArrayLike, center_j: ArrayLike) -> FloatArray:
    """Eq. 3: k^v = |R(gamma_ij)(c_i - c_j)| with gamma_ij = arctan(p_x / p_z) of the midpoint.

    Centres are 3D box centres (..., 3) in the camera frame.
    """
    ci = np.asarray(center_i, dtype=np.float64)
    cj = np.asarray(center_j, dtype=np.float64)
    mid = 0.5 * (ci + cj)
    gamma = np.arctan(mid[..., 0] / mid[..., 2])
    return np.abs(np.einsum("...ab,...b->...a", rotation_gamma(gamma), ci - cj))


def bottom_to_center(location: ArrayLike, height: ArrayLike) -> FloatArray:
    """KITTI bottom-centre location -> 3D box centre (y - h/2, y points down)."""
    loc = np.array(location, dtype=np.float64)
    loc[..., 1] -= 0.5 * np.asarray(height, dtype=np.float64)
    return loc


def center_to_bottom(center: ArrayLike, height: ArrayLike) -> FloatArray:
    """3D box centre -> KITTI bottom-centre location (y + h/2)."""
    loc = np.array(center, dtype=np.float64)
    loc[..., 1] += 0.5 * np.asarray(height, dtype=np.float64)
    return loc


# --- How intrinsics change when the image is resized, cropped or padded -------------------
#
# An image operation that maps pixel (u, v) to (a_u u + b_u, a_v v + b_v) is the affine
# A = [[a_u, 0, b_u], [0, a_v, b_v], [0, 0, 1]]; the new projection matrix is A @ P.


def affine_matrix(scale_u: float, scale_v: float, shift_u: float, shift_v: float) -> FloatArray:
    return np.array([[scale_u, 0.0, shift_u], [0.0, scale_v, shift_v], [0.0, 0.0, 1.0]])


def resize_affine(src_size: tuple[int, int], dst_size: tuple[int, int]) -> FloatArray:
    """Affine of cv2.resize from (w, h) to (w', h') under the pixel-centre convention."""
    sw, sh = dst_size[0] / src_size[0], dst_size[1] / src_size[1]
    return affine_matrix(sw, sh, 0.5 * sw - 0.5, 0.5 * sh - 0.5)


def crop_affine(left: float, top: float) -> FloatArray:
    """Affine of cropping an image at (left, top): pixels shift by -(left, top)."""
    return affine_matrix(1.0, 1.0, -left, -top)


def pad_affine(left: float, top: float) -> FloatArray:
    """Affine of padding an image by (left, top) pixels on the left and top."""
    return affine_matrix(1.0, 1.0, left, top)


def transform_projection(affine: ArrayLike, P: ArrayLike) -> FloatArray:
    """The projection matrix of the transformed image: A @ P (K and P's 4th column both change)."""
    return np.asarray(affine, dtype=np.float64) @ np.asarray(P, dtype=np.float64)


def apply_affine(affine: ArrayLike, uv: ArrayLike) -> FloatArray:
    """Map pixel coordinates (..., 2) through an affine."""
    A = np.asarray(affine, dtype=np.float64)
    pts = np.asarray(uv, dtype=np.float64)
    return pts @ A[:2, :2].T + A[:2, 2]


def apply_affine_boxes(affine: ArrayLike, boxes: ArrayLike) -> FloatArray:
    """Map axis-aligned boxes (K, 4: x1 y1 x2 y2) through a scale+shift affine."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return np.concatenate([apply_affine(affine, b[:, :2]), apply_affine(affine, b[:, 2:])], axis=1)
