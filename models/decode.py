"""Network outputs -> detections and pair constraints (paper sections 3.2-3.4, 3.6).

Outputs are looked up by branch NAME, never by position. The exported graph already applies
each branch's activation and may also provide the heatmap peaks (``peak_scores`` and
``peak_indices``, from an in-graph 3x3 max-pool + top-K); without them peaks are found here.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from kitti.iou import box2d_overlap_matrix

from . import geometry
from .layout import Layout
from .pairs import match_pairs
from .targets import decode_orientation
from .types import Calibration, Detections, PairConstraints, sigma_per_axis

PEAK_SCORES = "peak_scores"
PEAK_INDICES = "peak_indices"
# the score threshold of models that record none (``ModelInfo.score_threshold``)
DEFAULT_SCORE_THRESHOLD = 0.3


@dataclass(frozen=True)
class SigmaScale:
    """Calibration factors of the network's sigmas (fitted on train frames by
    ``monopair calibrate`` so that 1 sigma covers ~68% of errors; stored in the ONNX metadata):
    sigma_z, sigma_uv, sigma^k per axis, and the refined objects' posterior location sigma
    per axis (x, y, z)."""

    depth: float = 1.0
    offset_3d: float = 1.0
    pair: tuple[float, float, float] = (1.0, 1.0, 1.0)
    location: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> SigmaScale:
        raw = json.loads(text)
        location = raw["location"]  # one number for all axes in models calibrated before
        scale = cls(
            depth=float(raw["depth"]),
            offset_3d=float(raw["offset_3d"]),
            pair=tuple(float(v) for v in raw["pair"]),  # type: ignore[arg-type]
            location=tuple(  # type: ignore[arg-type]
                float(v) for v in (location if isinstance(location, list) else [location] * 3)
            ),
        )
        values = [scale.depth, scale.offset_3d, *scale.pair, *scale.location]
        if (len(scale.pair), len(scale.location)) != (3, 3) or not all(
            np.isfinite(v) and v > 0 for v in values
        ):
            raise ValueError(f"sigma scales must be positive and finite, got {raw}")
        return scale


@dataclass(frozen=True)
class DecodeConfig:
    score_threshold: float = DEFAULT_SCORE_THRESHOLD
    max_detections: int = 50
    # Scale predicted depth by fx_caller / fx_train when the caller's camera has another focal
    # length than the training camera (objects of the same size look fx-proportionally big).
    focal_correction: bool = False
    training_focal: float = 0.0  # fx of the training camera in *input* pixels; from metadata
    # Only detections at least this confident take part in pairs (and so in the refinement);
    # low-score detections (kept for recall) would otherwise pull real objects around.
    pair_score_threshold: float = 0.0
    sigma_scale: SigmaScale = SigmaScale()
    # score = heatmap peak x exp(-depth_confidence * sigma_z / z_ref): detections ranked by how
    # sure their depth is, too (0: the heatmap alone, the paper's). z_ref is the object's own
    # depth (None: the relative depth error) or ``depth_reference`` metres (the absolute error:
    # far, unsure objects rank lower still). ``monopair calibrate`` measures both and stores
    # them in the model (``monopair.scoring``).
    depth_confidence: float = 0.0
    depth_reference: float | None = None
    # Depth and sigma_z x this once the score has read them (the score's depth confidence and
    # threshold were measured on renderings, at 1): the network's depth bias on the images'
    # domain, measured without labels from the camera height (``monopair adapt-depth``: below
    # 1 on real photographs, 1 on renderings). Objects move along their rays; the pair
    # distances are kept as read. The 2D boxes' width and height / this, about their centres,
    # after the NMS: a domain whose objects the network reads too far is one it sees too
    # small, by the same factor (``docs/pipeline.md``, "Real photographs").
    depth_scale: float = 1.0
    # Class-wise 2D NMS: of two boxes of one class overlapping by more than this IoU only the
    # higher-scored is kept (None: the 3x3 peak rule alone, the paper's). Measured per model
    # by ``monopair calibrate`` (``monopair.scoring``).
    nms_iou: float | None = None


def suppress_duplicates(
    bbox: NDArray[np.float64], cls: NDArray[np.int64], score: NDArray[np.float64], iou: float
) -> NDArray[np.int64]:
    """Greedy class-wise 2D NMS, highest score first: the kept indices, by descending score."""
    order = np.argsort(-np.asarray(score), kind="stable")
    overlap = box2d_overlap_matrix(bbox, bbox) > iou
    overlap &= np.asarray(cls)[:, None] == np.asarray(cls)[None, :]
    kept: list[int] = []
    for d in order:
        if not overlap[d, kept].any():
            kept.append(int(d))
    return np.asarray(kept, dtype=np.int64)


def find_peaks(heatmap: NDArray[np.float32], k: int) -> tuple[NDArray, NDArray]:
    """Top-k local maxima (3x3) of a (C, H, W) heatmap: scores and flat indices over C*H*W."""
    C, H, W = heatmap.shape
    padded = np.pad(heatmap, ((0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    windows = np.lib.stride_tricks.sliding_window_view(padded, (3, 3), axis=(1, 2))
    is_peak = heatmap >= windows.max(axis=(-1, -2))
    scores = np.where(is_peak, heatmap, 0.0).reshape(-1)
    k = min(k, scores.size)
    top = np.argpartition(-scores, k - 1)[:k]
    top = top[np.argsort(-scores[top], kind="stable")]
    return scores[top], top


def _gather(outputs: dict[str, NDArray], name: str, positions: NDArray) -> NDArray[np.float64]:
    dense = np.asarray(outputs[name])[0]  # (C, H, W)
    return dense.reshape(dense.shape[0], -1)[:, positions].T.astype(np.float64)


def decode(
    outputs: dict[str, NDArray],
    layout: Layout,
    calib: Calibration,
    input_affine: NDArray[np.float64],
    image_size: tuple[int, int],
    config: DecodeConfig = DecodeConfig(),
) -> tuple[Detections, PairConstraints]:
    """Decode one image's outputs (batch of 1) into detections in original-image pixels.

    ``calib`` is the caller's camera for the original image, ``input_affine`` maps original
    pixels to network-input pixels (the letterbox), ``image_size`` is the original (w, h).
    """
    H, W, d = layout.output_height, layout.output_width, float(layout.down_ratio)
    if PEAK_SCORES in outputs and PEAK_INDICES in outputs:
        scores = np.asarray(outputs[PEAK_SCORES], dtype=np.float64).reshape(-1)
        flat = np.asarray(outputs[PEAK_INDICES], dtype=np.int64).reshape(-1)
    else:
        scores, flat = find_peaks(np.asarray(outputs["heatmap"])[0], layout.max_objects)
    # the depth confidence only lowers scores: peaks under the threshold cannot pass it
    keep = np.isfinite(scores) & (scores >= config.score_threshold)
    scores, flat = scores[keep], flat[keep]
    cls, pos = flat // (H * W), flat % (H * W)
    ys, xs = (pos // W).astype(np.float64), (pos % W).astype(np.float64)
    keypoint = np.stack([xs, ys], axis=1)

    size = _gather(outputs, "box_size", pos)
    off2d = _gather(outputs, "offset_2d", pos)
    depth = _gather(outputs, "depth", pos)[:, 0]
    off3d = _gather(outputs, "offset_3d", pos)
    dims = _gather(outputs, "dimensions", pos)
    rot = _gather(outputs, "orientation", pos)
    sigma_z = _gather(outputs, "sigma_depth", pos)[:, 0] * config.sigma_scale.depth
    sigma_uv = _gather(outputs, "sigma_offset_3d", pos)[:, 0] * config.sigma_scale.offset_3d
    reference = depth if config.depth_reference is None else config.depth_reference
    with np.errstate(divide="ignore", invalid="ignore"):
        scores = scores * np.exp(-config.depth_confidence * sigma_z / reference)
    # after the score, whose depth confidence and threshold renderings measured
    depth, sigma_z = depth * config.depth_scale, sigma_z * config.depth_scale

    inverse = np.linalg.inv(input_affine)
    scale = float(input_affine[0, 0])
    center_2d_feat = keypoint + off2d
    c2d = center_2d_feat * d
    corners = np.concatenate([c2d - 0.5 * size * d, c2d + 0.5 * size * d], axis=1)
    bbox = geometry.clip_boxes(geometry.apply_affine_boxes(inverse, corners), image_size)
    center_uv = geometry.apply_affine(inverse, (keypoint + off3d) * d)
    if config.focal_correction and config.training_focal > 0:
        depth = depth * (calib.fx * scale) / config.training_focal
    sigma_uv_px = sigma_uv * d / scale

    values = np.column_stack([bbox, center_uv, depth, dims, rot, sigma_z, sigma_uv_px, scores])
    finite = np.all(np.isfinite(values), axis=1) & (depth > geometry.NEAR_PLANE)
    finite &= np.all(dims > 0, axis=1) & (sigma_z > 0) & (sigma_uv_px > 0)
    sel = np.flatnonzero(finite & (scores >= config.score_threshold))
    sel = sel[np.argsort(-scores[sel], kind="stable")]
    if config.nms_iou is not None:
        sel = sel[suppress_duplicates(bbox[sel], cls[sel], scores[sel], config.nms_iou)]
    sel = sel[: config.max_detections]
    if config.depth_scale != 1.0:  # after the NMS, which renderings measured on boxes as read
        half = 0.5 * size[sel] * d / config.depth_scale
        wide = np.concatenate([c2d[sel] - half, c2d[sel] + half], axis=1)
        bbox[sel] = geometry.clip_boxes(geometry.apply_affine_boxes(inverse, wide), image_size)

    center = geometry.backproject(calib.P, center_uv[sel, 0], center_uv[sel, 1], depth[sel])
    alpha = decode_orientation(rot[sel])
    detections = Detections(
        cls=cls[sel].astype(np.int64),
        score=scores[sel],
        bbox=bbox[sel],
        dims=dims[sel],
        location=geometry.center_to_bottom(center, dims[sel, 0]),
        rotation_y=geometry.alpha_to_rotation_y(alpha, center[:, 0], center[:, 2]),
        alpha=alpha,
        center_uv=center_uv[sel],
        depth=depth[sel],
        sigma_depth=sigma_z[sel],
        sigma_uv=sigma_uv_px[sel],
        sigma_location=np.full((len(sel), 3), np.nan),
        refined=np.zeros(len(sel), dtype=bool),
    )
    members = np.flatnonzero(detections.score >= config.pair_score_threshold)
    pairs = decode_pairs(outputs, layout, center_2d_feat[sel][members], detections.cls[members])
    return detections, PairConstraints(
        members[pairs.i],
        members[pairs.j],
        pairs.distance,
        sigma_per_axis(pairs.sigma, len(pairs)) * np.asarray(config.sigma_scale.pair),
    )


def decode_pairs(
    outputs: dict[str, NDArray], layout: Layout, centers_feat: NDArray, classes: NDArray
) -> PairConstraints:
    """Inference pairs: the matching rule on predicted 2D centres (feature cells); k~^v and
    sigma^k read at the rounded midpoint (paper section 3.4: no offset for pair keypoints)."""
    H, W = layout.output_height, layout.output_width
    pairs = match_pairs(centers_feat, classes)
    if len(pairs) == 0:
        return PairConstraints.empty()
    mid = np.rint(0.5 * (centers_feat[pairs[:, 0]] + centers_feat[pairs[:, 1]])).astype(np.int64)
    inside = (mid[:, 0] >= 0) & (mid[:, 0] < W) & (mid[:, 1] >= 0) & (mid[:, 1] < H)
    pairs, mid = pairs[inside], mid[inside]
    pos = mid[:, 1] * W + mid[:, 0]
    distance = _gather(outputs, "pair_distance", pos)
    sigma = sigma_per_axis(_gather(outputs, "sigma_pair", pos), len(pos))  # (M, 3)
    ok = np.all(np.isfinite(distance), axis=1) & np.all(np.isfinite(sigma) & (sigma > 0), axis=1)
    return PairConstraints(pairs[ok, 0], pairs[ok, 1], distance[ok], sigma[ok])
