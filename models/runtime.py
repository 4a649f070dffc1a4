"""ONNX Runtime on CPU (torch-free): load a MonoPair model, check its metadata against the
code's layout (refusing a mismatch, naming it), and run one image."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from .cpu import int8_products_saturate
from .decode import DEFAULT_SCORE_THRESHOLD, SigmaScale
from .layout import Layout, LayoutMismatch, check_compatible
from .tone import ToneMatch

METADATA_PREFIX = "monopair."
FP32_MODEL = Path(__file__).parent / "weights" / "monopair_lite.onnx"
INT8_MODEL = FP32_MODEL.with_name("monopair_lite_int8.onnx")
# Served by default: the int8 model (bench.quantize of FP32_MODEL, same metadata) meets the
# 60 ms HTTP median on 2 cores with the flip test in the graph; the fp32 one does not, and
# int8 loses no AP against it (models/weights/MODEL_CARD.md, docs/performance.md).
DEFAULT_MODEL = INT8_MODEL


class ModelError(RuntimeError):
    """The model file is missing, unreadable or not a MonoPair model of this code's layout."""


@dataclass(frozen=True)
class RuntimeOptions:
    intra_op_threads: int = 0  # 0: ONNX Runtime's default (all cores)
    inter_op_threads: int = 1
    allow_spinning: bool = True
    optimized_model_path: str | None = None  # save the optimised graph here (faster reloads)
    # Flush denormals to zero (sets FTZ/DAZ on the thread creating the first session, too).
    # No measurable effect on this model's ORT kernels (docs/performance.md), so off.
    denormal_as_zero: bool = False
    # Stop the intra-op threads' busy-wait when a run ends (spinning still bridges the gaps
    # between the ops of one run): the latency of spinning without its ~30 ms of CPU burnt
    # after every run (docs/performance.md).
    stop_spinning_after_run: bool = True
    dynamic_block_base: int = 0  # > 0: ORT splits parallel loops into shrinking blocks
    # Exact int8 products (``session.x64quantprecision``: u8 x u8 kernels). On x86 CPUs
    # without VNNI ONNX Runtime's u8 x s8 kernels sum pairs of products in a saturating int16,
    # and the served file's Car M+H BEV/3D sum was 3.6 lower on rendered val (2.4 refined);
    # exact, it scores as with VNNI to the last digit, for ~1.1x the inference time
    # (session 40, ``bench.ab F F --exact-int8-a off --exact-int8-b on``). With VNNI the outputs are
    # bit-identical and it took 1.71x as long (session 39). None: exact where the products
    # would saturate (``models.cpu.int8_products_saturate``), so the model card's numbers are
    # what every CPU gives; True / False force it.
    exact_int8: bool | None = None

    def exact_int8_active(self) -> bool:
        """Whether sessions made with these options multiply int8 exactly by request."""
        return int8_products_saturate() if self.exact_int8 is None else self.exact_int8


@dataclass
class ModelInfo:
    path: str
    layout: Layout
    metadata: dict[str, str]
    sha256: str = ""
    outputs: list[str] = field(default_factory=list)
    # parsed once from the metadata at load (``calibration_from_metadata``)
    sigma_scale: SigmaScale = SigmaScale()  # 1 where the model was never calibrated
    refinement: dict = field(default_factory=dict)  # what ``monopair calibrate`` measured
    scoring: dict = field(default_factory=dict)  # the measured depth confidence of the score
    depth_adaptation: dict = field(default_factory=dict)  # what ``monopair adapt-depth`` measured
    tone_match: ToneMatch | None = None  # what ``monopair adapt-tone`` measured (None: off)

    @property
    def variant(self) -> str:
        return self.metadata.get("variant", "monopair")

    @property
    def flip_test(self) -> bool:
        """Whether the graph averages the image's and its mirror's maps (``DeployModel``)."""
        return self.metadata.get("flip_test", "false") == "true"

    @property
    def training_focal(self) -> float:
        return float(self.metadata.get("training_focal", "0") or 0)

    @property
    def refine_default(self) -> bool:
        """Refine unless asked otherwise? The measured verdict; the paper's yes if unmeasured."""
        return bool(self.refinement.get("default", True))

    @property
    def refine_weighting(self) -> str:
        """The solve's weighting ``monopair calibrate`` measured better (``solver.Weighting``
        value); the paper's when unmeasured."""
        return str(self.refinement.get("weighting", "paper"))

    @property
    def refine_pair_sigma_factor(self) -> float | Sequence[float]:
        """The factors on sigma^k in the solve (one, or one per axis of k^v) that ``monopair
        calibrate`` measured best (``RefineOptions.pair_sigma_factor`` validates them); 1 (the
        paper's) when unmeasured."""
        return self.refinement.get("pair_sigma_factor", 1.0)

    @property
    def refine_pair_score_threshold(self) -> float:
        """``DecodeConfig.pair_score_threshold`` the refinement default was measured with:
        only detections this confident join pairs (``monopair calibrate`` uses the
        recommended score threshold); 0 (every detection, as older files were measured)
        when unrecorded."""
        return float(self.refinement.get("pair_score_threshold", 0.0))

    @property
    def depth_confidence(self) -> float:
        """``DecodeConfig.depth_confidence`` as ``monopair calibrate`` measured it (0: the
        heatmap score alone, when unmeasured)."""
        return float(self.scoring.get("depth_confidence", 0.0))

    @property
    def depth_reference(self) -> float | None:
        """``DecodeConfig.depth_reference`` as ``monopair calibrate`` measured it (None: the
        object's own depth, when unmeasured)."""
        value = self.scoring.get("depth_reference")
        return None if value is None else float(value)

    @property
    def nms_iou(self) -> float | None:
        """``DecodeConfig.nms_iou`` as ``monopair calibrate`` measured it (None: no NMS beyond
        the 3x3 peak rule, when unmeasured)."""
        value = self.scoring.get("nms_iou")
        return None if value is None else float(value)

    @property
    def depth_scale(self) -> float:
        """``DecodeConfig.depth_scale`` for real photographs as ``monopair adapt-depth``
        measured it from the camera height on unlabelled frames (1 when unmeasured)."""
        return float(self.depth_adaptation.get("scale", 1.0))

    @property
    def score_threshold(self) -> float:
        """The score threshold ``monopair calibrate`` recommends for this model's scores
        (``DEFAULT_SCORE_THRESHOLD`` when unmeasured)."""
        return float(self.scoring.get("score_threshold", DEFAULT_SCORE_THRESHOLD))


# the depth scales a model may carry (``ModelInfo.depth_scale``); the request option's bounds
DEPTH_SCALE_RANGE = (0.5, 2.0)


def _finite_in(value: object, low: float, high: float) -> bool:
    """Whether ``value`` is a number (not a bool), finite, within [low, high]."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    return math.isfinite(value) and low <= value <= high


def calibration_from_metadata(meta: dict[str, str]) -> tuple[SigmaScale, dict, dict, dict]:
    """The sigma scales, the refinement verdict and the scoring ``monopair calibrate`` stored,
    and the depth adaptation of ``monopair adapt-depth`` (defaults when absent); raises
    ValueError / KeyError / TypeError on malformed entries."""
    text = meta.get("sigma_scale")
    scale = SigmaScale.from_json(text) if text else SigmaScale()
    keys = ("refinement", "scoring", "depth_adaptation")
    refinement, scoring, adaptation = (json.loads(meta.get(k, "{}") or "{}") for k in keys)
    for key, value in zip(keys, (refinement, scoring, adaptation), strict=True):
        if not isinstance(value, dict):
            raise TypeError(f"{key} must be a JSON object, got {type(value).__name__}")
    bounded = (
        ("scoring", scoring, "depth_confidence", 0.0, float("inf"), 0.0),
        ("scoring", scoring, "score_threshold", 0.0, 1.0, 0.0),
        ("refinement", refinement, "pair_score_threshold", 0.0, 1.0, 0.0),
        # a recorded adaptation must say its scale
        ("depth_adaptation", adaptation, "scale", *DEPTH_SCALE_RANGE, None if adaptation else 1.0),
    )
    for group, entries, key, low, high, default in bounded:
        value = entries.get(key, default)
        if not _finite_in(value, low, high):
            raise ValueError(
                f"{group}.{key} must be a finite number in [{low:g}, {high:g}], got {value!r}"
            )
    reference = scoring.get("depth_reference")
    if reference is not None and not (
        isinstance(reference, int | float) and not isinstance(reference, bool)
        and math.isfinite(reference) and reference > 0
    ):  # fmt: skip
        raise ValueError(
            f"scoring.depth_reference must be null or a positive number, got {reference!r}"
        )
    nms = scoring.get("nms_iou")
    if nms is not None and not (
        isinstance(nms, int | float) and not isinstance(nms, bool) and 0 < nms <= 1
    ):
        raise ValueError(f"scoring.nms_iou must be null or a number in (0, 1], got {nms!r}")
    return scale, refinement, scoring, adaptation


def _session_options(options: RuntimeOptions) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = options.intra_op_threads
    so.inter_op_num_threads = options.inter_op_threads
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.add_session_config_entry(
        "session.intra_op.allow_spinning", "1" if options.allow_spinning else "0"
    )
    so.add_session_config_entry(
        "session.set_denormal_as_zero", "1" if options.denormal_as_zero else "0"
    )
    if options.stop_spinning_after_run:
        so.add_session_config_entry("session.force_spinning_stop", "1")
    if options.dynamic_block_base > 0:
        so.add_session_config_entry("session.dynamic_block_base", str(options.dynamic_block_base))
    if options.exact_int8_active():
        so.add_session_config_entry("session.x64quantprecision", "1")
    if options.optimized_model_path:
        so.optimized_model_filepath = options.optimized_model_path
    return so


class OnnxModel:
    """A loaded, validated MonoPair ONNX model."""

    def __init__(
        self, path: str | os.PathLike = DEFAULT_MODEL, options: RuntimeOptions = RuntimeOptions()
    ) -> None:
        path = Path(path)
        if not path.is_file():
            raise ModelError(f"model file not found: {path}")
        self.exact_int8 = options.exact_int8_active()
        try:
            self.session = ort.InferenceSession(
                str(path), _session_options(options), providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # ORT raises its own exception types for corrupt files
            raise ModelError(f"cannot load model {path}: {exc}") from exc
        raw = self.session.get_modelmeta().custom_metadata_map
        meta = {
            k[len(METADATA_PREFIX) :]: v for k, v in raw.items() if k.startswith(METADATA_PREFIX)
        }
        if "layout" not in meta:
            raise ModelError(f"{path} has no monopair layout metadata: not a MonoPair export")
        layout = Layout.from_json(meta["layout"])
        expected = Layout(input_height=layout.input_height, input_width=layout.input_width)
        try:
            check_compatible(expected, layout)
        except LayoutMismatch as exc:
            raise ModelError(f"{path}: {exc}") from exc
        try:
            sigma_scale, refinement, scoring, adaptation = calibration_from_metadata(meta)
        except (ValueError, KeyError, TypeError) as exc:
            raise ModelError(f"{path}: bad calibration metadata: {exc}") from exc
        try:
            tone = ToneMatch.from_json(meta["tone_match"]) if meta.get("tone_match") else None
        except (ValueError, KeyError, TypeError) as exc:
            raise ModelError(f"{path}: bad tone_match metadata: {exc}") from exc
        if meta.get("layout_hash") != layout.hash:
            raise ModelError(
                f"{path}: layout hash {meta.get('layout_hash')} does not match its layout ({layout.hash})"
            )
        self.outputs = [o.name for o in self.session.get_outputs()]
        missing = [b.name for b in layout.branches if b.name not in self.outputs]
        if missing:
            raise ModelError(f"{path}: outputs missing for branches {missing}")
        shape = self.session.get_inputs()[0].shape
        if list(shape[2:]) != [layout.input_height, layout.input_width]:
            raise ModelError(f"{path}: input shape {shape} does not match the layout's input size")
        self.input_name = self.session.get_inputs()[0].name
        self.layout = layout
        self.info = ModelInfo(
            str(path), layout, meta, _sha256(path), self.outputs, sigma_scale, refinement,
            scoring, adaptation, tone,
        )  # fmt: skip

    def run(self, batch: NDArray[np.uint8]) -> dict[str, NDArray]:
        """Run a (1, 3, H, W) uint8 RGB batch; outputs by name."""
        values = self.session.run(self.outputs, {self.input_name: batch})
        return dict(zip(self.outputs, values, strict=True))


def _sha256(path: Path) -> str:
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def describe(info: ModelInfo) -> dict:
    """JSON-ready model metadata (for /v1/model)."""
    return {
        "path": Path(info.path).name,
        "sha256": info.sha256,
        "layout_hash": info.layout.hash,
        "classes": list(info.layout.classes),
        "input_size": {"height": info.layout.input_height, "width": info.layout.input_width},
        "down_ratio": info.layout.down_ratio,
        "branches": [
            {"name": b.name, "channels": b.channels, "activation": b.activation}
            for b in info.layout.branches
        ],
        "variant": info.variant,
        "flip_test": info.flip_test,
        "refine_default": info.refine_default,
        "refinement": info.refinement,
        "pair_score_threshold": info.refine_pair_score_threshold,
        "sigma_scale": json.loads(info.sigma_scale.to_json()),
        "scoring": info.scoring,
        "depth_confidence": info.depth_confidence,
        "depth_reference": info.depth_reference,
        "nms_iou": info.nms_iou,
        "score_threshold": info.score_threshold,
        "depth_scale": info.depth_scale,
        "depth_adaptation": info.depth_adaptation,
        "tone_match_strength": None if info.tone_match is None else info.tone_match.strength,
        "version": info.metadata.get("version", ""),
        "network": json.loads(info.metadata.get("network", "{}") or "{}"),
        "training_data": json.loads(info.metadata.get("training_data", "{}") or "{}"),
    }
