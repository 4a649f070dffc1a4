"""Request fields (validated, unknown names rejected) and the documented response shapes.

The response models document ``monopair.serialize.result_to_dict`` plus the service's
``model`` and ``timings_ms``; a test validates real answers against them (extra=forbid),
so the OpenAPI document cannot drift from what the service sends.
"""

from __future__ import annotations

import json
from typing import Any, Literal, get_type_hints

from pydantic import BaseModel, ConfigDict, Field, create_model, field_validator

from models.runtime import DEPTH_SCALE_RANGE
from monopair.pipeline import PipelineOptions
from solver.refine import RefineSummary

KITTI_P2 = (
    "P2: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 "
    "1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03"
)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class IntrinsicsFields(_Strict):
    """The camera, given one way: ``calib``, ``K``, or all of ``fx, fy, cx, cy`` (pixels)."""

    calib: str | None = Field(
        default=None,
        description="KITTI calib file text, a 'P2: ...' line, 12 numbers (P2) or 9 (K)",
        examples=[KITTI_P2],
    )
    K: list[list[float]] | list[float] | None = Field(
        default=None,
        description="3x3 camera matrix as JSON (nested rows or 9 numbers)",
        examples=[[[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]]],
    )
    fx: float | None = Field(default=None, description="focal length x (px)", examples=[721.5377])
    fy: float | None = Field(default=None, description="focal length y (px)", examples=[721.5377])
    cx: float | None = Field(
        default=None, description="principal point x (px)", examples=[609.5593]
    )
    cy: float | None = Field(default=None, description="principal point y (px)", examples=[172.854])

    @field_validator("K", mode="before")
    @classmethod
    def _k_from_text(cls, value: Any) -> Any:
        """Multipart sends K as a JSON string."""
        if isinstance(value, str):
            if value.count("[") > 16:  # 3x3 needs 4; deeper nesting is not a matrix
                raise ValueError("nested too deeply (send [[fx,0,cx],[0,fy,cy],[0,0,1]])")
            try:
                return json.loads(value)
            except (ValueError, RecursionError):
                raise ValueError("not valid JSON (send [[fx,0,cx],[0,fy,cy],[0,0,1]])") from None
        return value


class OptionFields(_Strict):
    score_threshold: float | None = Field(
        default=None,
        ge=0.0,
        le=1.0,
        description="minimum detection score; unset: the model's recommended threshold "
        "(GET /v1/model: score_threshold)",
    )
    refine: bool | None = Field(
        default=None,
        description="refine with the pair graph (Ceres), paper 3.6; unset: the model's "
        "measured recommendation (GET /v1/model: refine_default)",
    )
    focal_correction: bool = Field(
        default=False, description="scale depth by fx / the training camera's fx"
    )
    depth_scale: float | None = Field(
        default=None,
        ge=DEPTH_SCALE_RANGE[0],
        le=DEPTH_SCALE_RANGE[1],
        description="multiply depth and sigma_z by this, and divide the 2D boxes' size by it "
        "about their centres; unset: the model's, measured for real photographs from the camera "
        "height (GET /v1/model: depth_scale); 1 for renderings",
    )

    def to_options(self) -> PipelineOptions:
        """The pipeline options these fields ask for (unset ones: the model's defaults)."""
        return PipelineOptions(
            score_threshold=self.score_threshold,
            refine=self.refine,
            focal_correction=self.focal_correction,
            depth_scale=self.depth_scale,
        )


class StreamConfig(IntrinsicsFields, OptionFields):
    """The first (text) WebSocket message: intrinsics plus options for the frames after it."""


class BatchFields(IntrinsicsFields, OptionFields):
    format: Literal["json", "kitti"] = Field(
        default="json", description="json detections or KITTI lines"
    )


class DetectFields(BatchFields):
    render: bool = Field(default=False, description="answer image/png: 3D boxes + bird's-eye view")


QUERY_OPTIONS = ("format", "refine", "render", "score_threshold")
# The options a detect request may give as query parameters: DetectFields' own definitions.
QueryOptions = create_model(
    "QueryOptions",
    __base__=_Strict,
    **{  # type: ignore[call-overload]
        name: (DetectFields.model_fields[name].annotation, DetectFields.model_fields[name])
        for name in QUERY_OPTIONS
    },
)


class DetectJsonRequest(DetectFields):
    """``POST /v1/detect`` with ``Content-Type: application/json``."""

    image: str = Field(
        min_length=1, description="JPEG or PNG bytes, base64 (a data: URL prefix is accepted)"
    )


# ----------------------------------------------------------------------------- responses


class Dimensions(_Strict):
    h: float
    w: float
    l: float  # noqa: E741


class Uncertainty(_Strict):
    sigma_z: float = Field(description="depth sigma (m)")
    sigma_uv: float = Field(description="projected 3D centre sigma (image px)")
    location_sigma: list[float] = Field(description="metric (x, y, z) sigma of the location (m)")


class DetectionOut(_Strict):
    type: str = Field(examples=["Car"])
    truncated: float
    occluded: int
    alpha: float
    bbox: list[float] = Field(description="x1, y1, x2, y2 (image px)")
    dimensions: Dimensions
    location: list[float] = Field(description="KITTI bottom centre x, y, z (m, camera frame)")
    rotation_y: float
    score: float = Field(
        description="heatmap peak x exp(-c sigma_z / z), c: GET /v1/model depth_confidence"
    )
    uncertainty: Uncertainty
    refined: bool = Field(description="moved by the pair-graph solve")


class PairOut(_Strict):
    i: int
    j: int
    k: list[float] = Field(description="predicted pair distance k~^v (m), paper eq. 3")
    sigma_k: list[float] = Field(
        description="sigma^k (m) per axis of k~^v (x, y, z of the pair's local frame); a "
        "model with the paper's scalar sigma^k repeats it"
    )


class ImageSize(_Strict):
    width: int
    height: int


def _refinement_model() -> type[BaseModel]:
    """``RefineSummary``'s fields, so the documented shape follows the solver's dataclass;
    floats may be null (the costs are NaN, sent as null, when nothing was solved)."""
    fields: dict[str, Any] = {}
    for name, kind in get_type_hints(RefineSummary).items():
        fields[name] = (kind | None, ...) if kind is float else (kind, ...)
    return create_model(
        "RefinementOut",
        __config__=ConfigDict(extra="forbid"),
        __doc__="The pair-graph solve (paper 3.6), as ``solver.refine.RefineSummary``.",
        **fields,
    )


RefinementOut = _refinement_model()


class ModelSummary(_Strict):
    name: str
    version: str
    sha256: str
    layout_hash: str


class Timings(_Strict):
    """Milliseconds per stage; ``queue_wait`` is the time admitted but waiting for a worker."""

    upload_read: float | None = Field(
        default=None, description="absent on batch lines (the summary line has it)"
    )
    queue_wait: float
    image_decode: float
    preprocess: float
    inference: float
    head_decode: float
    pair_solve: float
    serialize: float
    total: float
    render: float | None = None


class DetectResponse(_Strict):
    image_size: ImageSize
    detections: list[DetectionOut]
    pairs: list[PairOut]
    refinement: RefinementOut | None  # type: ignore[valid-type]
    model: ModelSummary
    timings_ms: Timings


class StreamAnswer(DetectResponse):
    frame: int
    dropped: list[int]


class ErrorBody(_Strict):
    status: int
    code: str = Field(examples=["invalid_intrinsics"])
    message: str = Field(examples=["fx must be a positive focal length in pixels, got -1"])
    field: str | None = None


class ErrorResponse(_Strict):
    error: ErrorBody
