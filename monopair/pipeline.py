"""The library API: image + camera -> 3D detections, one call, stage by stage.

    detector = Detector()                       # the embedded default model
    result = detector.detect(image_rgb, calib)  # PipelineOptions(refine=False) to skip Ceres

Stages (timed in ``DetectionResult.timings_ms``): preprocess (letterbox), inference (ONNX
Runtime), head_decode (peaks, branches, eq. 2, metric uncertainties), pair_solve (Ceres).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from kitti.io import KittiObject
from models.decode import DecodeConfig, decode
from models.preprocess import letterbox_affine, to_network_input
from models.runtime import (
    DEFAULT_MODEL,
    DEPTH_SCALE_RANGE,
    ModelError,
    OnnxModel,
    RuntimeOptions,
)
from models.types import Calibration, Detections, PairConstraints
from solver.problem import Weighting
from solver.refine import RefineOptions, RefineSummary, refine
from solver.uncertainty import location_sigma


@dataclass(frozen=True)
class PipelineOptions:
    # None: the model's recommendation (ModelInfo.score_threshold, measured by calibrate)
    score_threshold: float | None = None
    # None: the model's measured recommendation (ModelInfo.refine_default); True/False forces
    refine: bool | None = None
    max_detections: int = 50
    # Scale depth by fx_caller / fx_train when the camera's focal length (after the letterbox)
    # differs from the training camera's: monocular depth is learned as apparent size.
    focal_correction: bool = False
    # see DecodeConfig.pair_score_threshold; None: the one the model's refinement default was
    # measured with (ModelInfo.refine_pair_score_threshold)
    pair_score_threshold: float | None = None
    # depth (and sigma_z) x this (DecodeConfig.depth_scale); None: the model's, measured for
    # real photographs (ModelInfo.depth_scale). Rendered frames are measured at 1, their own.
    depth_scale: float | None = None

    def __post_init__(self) -> None:
        low, high = DEPTH_SCALE_RANGE
        if self.depth_scale is not None and not low <= self.depth_scale <= high:
            raise ValueError(f"depth_scale must be in [{low}, {high}], got {self.depth_scale}")


# The depth scale renderings are measured at: the network reads the kind of frames it was
# trained on without bias (``monopair adapt-depth --rendered``: 1.000); a model's own
# ``depth_scale`` is for real photographs.
RENDERED_DEPTH_SCALE = 1.0


@dataclass
class DetectionResult:
    detections: Detections
    pairs: PairConstraints
    refine_summary: RefineSummary | None
    image_size: tuple[int, int]  # (width, height)
    timings_ms: dict[str, float] = field(default_factory=dict)


class Detector:
    """A validated ONNX model plus the decode and refinement steps."""

    def __init__(
        self,
        model_path: str | Path = DEFAULT_MODEL,
        runtime: RuntimeOptions = RuntimeOptions(),
        refine_options: RefineOptions | None = None,
    ) -> None:
        """``refine_options=None``: the solver's defaults with the model's measured weighting
        and pair sigma factor."""
        self.model = OnnxModel(model_path, runtime)
        self.layout = self.model.layout
        if refine_options is None:
            info = self.model.info
            try:
                refine_options = RefineOptions(
                    weighting=Weighting(info.refine_weighting),
                    pair_sigma_factor=info.refine_pair_sigma_factor,
                )
            except (ValueError, TypeError) as exc:
                raise ModelError(f"{model_path}: bad refinement metadata: {exc}") from exc
        self.refine_options = refine_options

    @property
    def classes(self) -> tuple[str, ...]:
        return self.layout.classes

    def detect(
        self,
        image_rgb: NDArray[np.uint8],
        calib: Calibration,
        options: PipelineOptions = PipelineOptions(),
    ) -> DetectionResult:
        """Detect 3D objects in an (H, W, 3) uint8 RGB image seen by ``calib``."""
        timings: dict[str, float] = {}
        outputs, affine = self.infer(image_rgb, timings)
        image_size = (image_rgb.shape[1], image_rgb.shape[0])
        result = self.postprocess(outputs, affine, image_size, calib, options)
        result.timings_ms = timings | result.timings_ms
        return result

    def infer(
        self, image_rgb: NDArray[np.uint8], timings: dict[str, float] | None = None
    ) -> tuple[dict[str, NDArray], NDArray[np.float64]]:
        """Letterbox and run the network: its outputs and the original -> input affine."""
        timings = {} if timings is None else timings
        tic = time.perf_counter()
        height, width = image_rgb.shape[:2]
        size = (self.layout.input_width, self.layout.input_height)
        affine = letterbox_affine((width, height), size)
        batch = to_network_input(image_rgb, affine, size, self.model.info.tone_match)
        tic = _lap(timings, "preprocess", tic)
        outputs = self.model.run(batch)
        _lap(timings, "inference", tic)
        return outputs, affine

    def score_threshold(self, options: PipelineOptions) -> float:
        """The score threshold ``options`` get (None: the model's recommendation)."""
        if options.score_threshold is None:
            return self.model.info.score_threshold
        return options.score_threshold

    def pair_score_threshold(self, options: PipelineOptions) -> float:
        """The score a detection needs to join pairs under ``options`` (None: the one the
        model's refinement default was measured with)."""
        if options.pair_score_threshold is None:
            return self.model.info.refine_pair_score_threshold
        return options.pair_score_threshold

    def depth_scale(self, options: PipelineOptions) -> float:
        """The depth scale ``options`` get (None: the model's, for real photographs)."""
        if options.depth_scale is None:
            return self.model.info.depth_scale
        return options.depth_scale

    def decode_config(self, options: PipelineOptions) -> DecodeConfig:
        """How ``postprocess`` decodes under ``options``: theirs plus the model's measured
        facts (training focal, sigma scales, depth confidence and reference, NMS, recommended
        threshold, the pairs' score threshold, the depth scale)."""
        info = self.model.info
        return DecodeConfig(
            score_threshold=self.score_threshold(options),
            max_detections=options.max_detections,
            focal_correction=options.focal_correction,
            training_focal=info.training_focal,
            pair_score_threshold=self.pair_score_threshold(options),
            sigma_scale=info.sigma_scale,
            depth_confidence=info.depth_confidence,
            depth_reference=info.depth_reference,
            nms_iou=info.nms_iou,
            depth_scale=self.depth_scale(options),
        )

    def refines(self, options: PipelineOptions) -> bool:
        """Whether ``options`` get the pair refinement (None: the model's recommendation)."""
        if self.model.info.variant != "monopair":
            return False
        return self.model.info.refine_default if options.refine is None else options.refine

    def refine(
        self, detections: Detections, pairs: PairConstraints, calib: Calibration
    ) -> tuple[Detections, RefineSummary]:
        """The pair refinement with the model's solve, the refined objects' posterior location
        sigma times the model's measured scale."""
        detections, summary = refine(detections, pairs, calib, self.refine_options)
        scale = self.model.info.sigma_scale.location
        if scale != (1.0, 1.0, 1.0):
            sigma = np.where(
                detections.refined[:, None],
                detections.sigma_location * np.asarray(scale),
                detections.sigma_location,
            )
            detections = replace(detections, sigma_location=sigma)
        return detections, summary

    def postprocess(
        self,
        outputs: dict[str, NDArray],
        affine: NDArray[np.float64],
        image_size: tuple[int, int],
        calib: Calibration,
        options: PipelineOptions = PipelineOptions(),
    ) -> DetectionResult:
        """Network outputs -> decoded (and, as ``refines`` says, refined) detections."""
        timings: dict[str, float] = {}
        tic = time.perf_counter()
        config = self.decode_config(options)
        detections, pairs = decode(outputs, self.layout, calib, affine, image_size, config)
        detections = with_location_sigma(detections, calib)
        tic = _lap(timings, "head_decode", tic)
        summary = None
        if self.refines(options):
            detections, summary = self.refine(detections, pairs, calib)
        _lap(timings, "pair_solve", tic)
        return DetectionResult(detections, pairs, summary, image_size, timings)


def with_location_sigma(detections: Detections, calib: Calibration) -> Detections:
    """Metric (x, y, z) sigma from sigma_uv and sigma_z through eq. 2 (unrefined objects)."""
    if len(detections) == 0:
        return replace(detections, sigma_location=np.zeros((0, 3)))
    sigma = location_sigma(
        calib.P,
        detections.center_uv[:, 0],
        detections.center_uv[:, 1],
        detections.depth,
        detections.sigma_uv,
        detections.sigma_depth,
    )
    return replace(detections, sigma_location=sigma)


def _lap(timings: dict[str, float], stage: str, tic: float) -> float:
    now = time.perf_counter()
    timings[stage] = (now - tic) * 1000.0
    return now


def to_kitti_objects(detections: Detections, classes: tuple[str, ...]) -> list[KittiObject]:
    """Detections as KITTI label rows with scores (truncated/occluded unknown: 0 / 0)."""
    return [
        KittiObject(
            type=classes[int(detections.cls[n])],
            truncated=0.0,
            occluded=0,
            alpha=float(detections.alpha[n]),
            bbox=tuple(float(v) for v in detections.bbox[n]),  # type: ignore[arg-type]
            dims=tuple(float(v) for v in detections.dims[n]),  # type: ignore[arg-type]
            location=tuple(float(v) for v in detections.location[n]),  # type: ignore[arg-type]
            rotation_y=float(detections.rotation_y[n]),
            score=float(detections.score[n]),
        )
        for n in range(len(detections))
    ]
