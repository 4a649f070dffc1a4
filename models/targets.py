"""Training targets (numpy, shared with inference): CenterNet heatmaps plus MonoPair's 3D and
pair targets (paper sections 3.2-3.4), and the horizontal flip that keeps them consistent.

All inputs are in the *network input image* (after the letterbox / augmentation affine) with
that image's projection matrix; outputs are in feature-map cells (input / down ratio).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from . import geometry
from .layout import Layout
from .pairs import match_pairs
from .types import Objects3D

MAX_PAIRS = 128

# MultiBin (Mousavian et al., as in CenterNet): two overlapping bins centred at -pi/2 and
# +pi/2; each channel quadruple is (logit off, logit on, sin(residual), cos(residual)).
BIN_CENTERS = (-0.5 * np.pi, 0.5 * np.pi)


def gaussian_radius(height: NDArray, width: NDArray, min_overlap: float = 0.7) -> NDArray:
    """CenterNet's radius so that a box shifted by it still has IoU >= min_overlap."""
    h, w = np.asarray(height, np.float64), np.asarray(width, np.float64)
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + np.sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + np.sqrt(b2**2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (h + w)
    c3 = (min_overlap - 1) * w * h
    r3 = (b3 + np.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return np.minimum(np.minimum(r1, r2), r3)


def draw_gaussian(heatmap: NDArray[np.float32], center: tuple[int, int], radius: int) -> None:
    """Max-splat a Gaussian (sigma = diameter / 6) centred on integer ``center`` (x, y)."""
    diameter = 2 * radius + 1
    ys, xs = np.ogrid[-radius : radius + 1, -radius : radius + 1]
    sigma = diameter / 6.0
    g = np.exp(-(xs * xs + ys * ys) / (2 * sigma * sigma)).astype(np.float32)
    x, y = center
    H, W = heatmap.shape
    left, right = min(x, radius), min(W - x, radius + 1)
    top, bottom = min(y, radius), min(H - y, radius + 1)
    region = heatmap[y - top : y + bottom, x - left : x + right]
    patch = g[radius - top : radius + bottom, radius - left : radius + right]
    np.maximum(region, patch, out=region)


def encode_orientation(alpha: NDArray) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """MultiBin targets: bin membership (K, 2) and residual angle (K, 2) to each bin centre."""
    a = geometry.wrap_angle(alpha)
    in_bin0 = (a < np.pi / 6) | (a > 5 * np.pi / 6)
    in_bin1 = (a > -np.pi / 6) | (a < -5 * np.pi / 6)
    bins = np.stack([in_bin0, in_bin1], axis=1).astype(np.int64)
    res = np.stack([a - BIN_CENTERS[0], a - BIN_CENTERS[1]], axis=1).astype(np.float32)
    return bins, res


def decode_orientation(rot: NDArray) -> NDArray[np.float64]:
    """alpha from the 8 MultiBin scalars (..., 8): the more confident bin's residual."""
    r = np.asarray(rot, dtype=np.float64)
    use0 = r[..., 1] > r[..., 5]
    a0 = np.arctan2(r[..., 2], r[..., 3]) + BIN_CENTERS[0]
    a1 = np.arctan2(r[..., 6], r[..., 7]) + BIN_CENTERS[1]
    return geometry.wrap_angle(np.where(use0, a0, a1))


def flip_horizontal(objects: Objects3D, P: NDArray, width: int) -> tuple[Objects3D, NDArray]:
    """Mirror a frame's labels and camera for an image flipped left-right (u' = W - 1 - u).

    The mirrored world has x' = -x, so rotation_y' = pi - rotation_y and alpha' = pi - alpha;
    the camera becomes F P M with F the image flip and M = diag(-1, 1, 1, 1). Pair targets
    |R(gamma)(c_i - c_j)| are invariant under this mirror, as the tests check.
    """
    F = geometry.affine_matrix(-1.0, 1.0, width - 1.0, 0.0)
    P_flipped = F @ np.asarray(P, dtype=np.float64) @ np.diag([-1.0, 1.0, 1.0, 1.0])
    bbox = objects.bbox.copy()
    bbox[:, 0], bbox[:, 2] = width - 1.0 - objects.bbox[:, 2], width - 1.0 - objects.bbox[:, 0]
    location = objects.location.copy()
    location[:, 0] *= -1
    flipped = replace(
        objects,
        bbox=bbox,
        location=location,
        rotation_y=geometry.wrap_angle(np.pi - objects.rotation_y),
        alpha=geometry.wrap_angle(np.pi - objects.alpha),
    )
    return flipped, P_flipped


@dataclass(frozen=True)
class ObjectCells:
    """Objects on the output map, in cells: boxes clipped to the map (N, 4), their centres
    (N, 2) and keypoint cells (N, 2 ints), and ``keep``, the indices of the objects that get
    targets (a box inside the map, a layout class; at most ``layout.max_objects``)."""

    box: NDArray[np.float64]
    center: NDArray[np.float64]
    keypoint: NDArray[np.int64]
    keep: NDArray[np.int64]


def object_cells(objects: Objects3D, layout: Layout) -> ObjectCells:
    """Where each object's targets go on the output map."""
    H, W, d = layout.output_height, layout.output_width, float(layout.down_ratio)
    box = geometry.clip_boxes(objects.bbox.astype(np.float64) / d, (W, H))
    bw, bh = box[:, 2] - box[:, 0], box[:, 3] - box[:, 1]
    center = np.stack([box[:, 0] + box[:, 2], box[:, 1] + box[:, 3]], axis=1) / 2
    valid = (bw > 0) & (bh > 0) & (objects.cls >= 0) & (objects.cls < len(layout.classes))
    return ObjectCells(
        box=box,
        center=center,
        keypoint=np.floor(center).astype(np.int64),
        keep=np.flatnonzero(valid)[: layout.max_objects],
    )


def in_front(uv: NDArray, depth: NDArray) -> NDArray[np.bool_]:
    """Projected 3D centres (``geometry.project``) in front of the camera: the objects that
    get 3D targets."""
    return (depth > geometry.NEAR_PLANE) & np.all(np.isfinite(uv), axis=1)


@dataclass(frozen=True)
class PairTargets:
    """The labelled pairs of one frame (paper section 3.4): ``members`` (M, 2) object indices,
    ``keypoint`` (M, 2) the (x, y) cell of the pair's midpoint, ``distance`` (M, 3) k^v."""

    members: NDArray[np.int64]
    keypoint: NDArray[np.int64]
    distance: NDArray[np.float64]


def pair_targets(
    objects: Objects3D, cells: ObjectCells, with_3d: NDArray[np.bool_], layout: Layout
) -> PairTargets:
    """Pairs by the circle rule among the kept objects with 3D targets (``with_3d``, per
    object), at most MAX_PAIRS."""
    candidates = cells.keep[with_3d[cells.keep]]
    members = candidates[match_pairs(cells.center[candidates], objects.cls[candidates])]
    members = members[:MAX_PAIRS].reshape(-1, 2)
    a, b = members[:, 0], members[:, 1]
    mid = np.rint(0.5 * (cells.center[a] + cells.center[b])).astype(np.int64)
    mid[:, 0] = np.clip(mid[:, 0], 0, layout.output_width - 1)
    mid[:, 1] = np.clip(mid[:, 1], 0, layout.output_height - 1)
    distance = geometry.pair_distance(objects.center[a], objects.center[b]).reshape(-1, 3)
    return PairTargets(members=members, keypoint=mid, distance=distance)


def encode(
    objects: Objects3D,
    P: NDArray,
    layout: Layout,
    with_3d: bool = True,
    ignore_boxes: NDArray | None = None,
) -> dict[str, NDArray]:
    """Dense and sparse targets for one frame.

    ``objects`` are in input-image pixels (class ids index ``layout.classes``), ``P`` is the
    input image's projection matrix. With ``with_3d=False`` (2D-only augmentation such as
    random scale/crop, paper section 4.1) the 3D and pair masks are zero. ``ignore_boxes``
    (K, 4 input pixels: DontCare regions) become ``heatmap_ignore`` cells where the heatmap
    loss does not count negatives.
    """
    H, W, d = layout.output_height, layout.output_width, float(layout.down_ratio)
    K = layout.max_objects
    C = len(layout.classes)
    heatmap = np.zeros((C, H, W), np.float32)
    t: dict[str, NDArray] = {
        "index": np.zeros(K, np.int64),
        "mask": np.zeros(K, np.float32),
        "mask_3d": np.zeros(K, np.float32),
        "box_size": np.zeros((K, 2), np.float32),
        "offset_2d": np.zeros((K, 2), np.float32),
        "depth": np.zeros((K, 1), np.float32),
        "offset_3d": np.zeros((K, 2), np.float32),
        "dimensions": np.zeros((K, 3), np.float32),
        "rot_bin": np.zeros((K, 2), np.int64),
        "rot_res": np.zeros((K, 2), np.float32),
        "pair_index": np.zeros(MAX_PAIRS, np.int64),
        "pair_mask": np.zeros(MAX_PAIRS, np.float32),
        "pair_distance": np.zeros((MAX_PAIRS, 3), np.float32),
    }
    cells = object_cells(objects, layout)
    center_2d, keypoint, keep = cells.center, cells.keypoint, cells.keep
    bw, bh = cells.box[:, 2] - cells.box[:, 0], cells.box[:, 3] - cells.box[:, 1]

    centers_3d = objects.center
    uv3d, cam_depth = geometry.project(P, centers_3d)
    ok_3d = in_front(uv3d, cam_depth)
    bins, res = encode_orientation(objects.alpha)
    radius = np.maximum(0, gaussian_radius(np.ceil(bh), np.ceil(bw))).astype(np.int64)

    for k, n in enumerate(keep):
        kx, ky = keypoint[n]
        draw_gaussian(heatmap[objects.cls[n]], (int(kx), int(ky)), int(radius[n]))
        t["index"][k] = ky * W + kx
        t["mask"][k] = 1.0
        t["box_size"][k] = (bw[n], bh[n])
        t["offset_2d"][k] = center_2d[n] - keypoint[n]
        if with_3d and ok_3d[n]:
            t["mask_3d"][k] = 1.0
            t["depth"][k, 0] = centers_3d[n, 2]
            t["offset_3d"][k] = uv3d[n] / d - keypoint[n]
            t["dimensions"][k] = objects.dims[n]
            t["rot_bin"][k] = bins[n]
            t["rot_res"][k] = res[n]
    t["heatmap"] = heatmap
    ignore = np.zeros((H, W), np.float32)
    for x1, y1, x2, y2 in [] if ignore_boxes is None else np.asarray(ignore_boxes) / d:
        ignore[max(0, int(y1)) : int(np.ceil(y2)) + 1, max(0, int(x1)) : int(np.ceil(x2)) + 1] = 1.0
    t["heatmap_ignore"] = ignore

    if with_3d:
        pairs = pair_targets(objects, cells, ok_3d, layout)
        m = len(pairs.members)
        t["pair_index"][:m] = pairs.keypoint[:, 1] * W + pairs.keypoint[:, 0]
        t["pair_mask"][:m] = 1.0
        t["pair_distance"][:m] = pairs.distance
    return t
