"""``monopair adapt-depth``: the depth scale of real photographs, measured without labels from
the camera's height.

The network's depth is that of the object's 3D centre, which moves along its viewing ray
(eq. 2): at s x the depth (y_c, z) becomes (s y_c, s z), and its bottom's y s y_c + h / 2. The
road under a car-mounted camera lies at a known height: KITTI's car bottoms follow
y = H + k z, H = 1.639 m, k = 0.0029 (``KITTI_GROUND``, a line fitted to the Car labels at
4-40 m of the train split). So s = (H - h / 2) / (y_c - k z) puts a car on the road, and its
median over a model's confident cars on unlabelled frames is the factor its depths need on
frames like those: about 1 on renderings, where the model was trained, and less on KITTI's
real photographs, which it reads too far (model card). ``DecodeConfig.depth_scale`` applies
it; the command writes it into the model's metadata (``monopair.depth_adaptation``).

    monopair adapt-depth models/weights/monopair_lite_int8.onnx \
        --frames ../shared/kitti_raw/2011_09_26_drive_0052 \
        --calib ../shared/kitti_raw/2011_09_26_drive_0052/calib.txt \
        --rendered data/kitti_synth_v2 --rendered-split configs/splits/val_calib.txt
"""

from __future__ import annotations

import argparse
import importlib.util
import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from kitti.dataset import KittiDataset
from kitti.io import read_calib
from models.dataset import image_files
from models.runtime import DEPTH_SCALE_RANGE, METADATA_PREFIX
from models.types import Calibration, Detections

from .calibrate import write_metadata
from .images import decode_image
from .pipeline import Detector, PipelineOptions

MIN_CARS = 10  # fewer confident cars than this say too little to set a scale
DEPTH_RANGE = (4.0, 40.0)  # m: near cars are truncated, far ones' bottoms are a pixel or two
MIN_CENTRE_Y = 0.4  # m below the camera: a car's centre higher than this is not on the road


@dataclass(frozen=True)
class GroundPrior:
    """The y (m, down) of car bottoms at depth z ahead of the camera: height + slope z."""

    height: float
    slope: float = 0.0

    def __post_init__(self) -> None:
        # y_c - k z > MIN_CENTRE_Y - |k| z_max > 0 for every car read: a positive factor
        max_slope = MIN_CENTRE_Y / DEPTH_RANGE[1]
        if not (np.isfinite(self.height) and self.height > MIN_CENTRE_Y):
            raise ValueError(f"camera height must be above {MIN_CENTRE_Y} m, got {self.height}")
        if not (np.isfinite(self.slope) and abs(self.slope) < max_slope):
            raise ValueError(
                f"ground slope must be within +-{max_slope:g} (dy/dz), got {self.slope}"
            )


KITTI_GROUND = GroundPrior(height=1.639, slope=0.0029)


@dataclass(frozen=True)
class DepthScaleEstimate:
    """The median depth factor of ``cars`` cars on ``frames`` frames and its bootstrap 90%
    interval."""

    scale: float
    interval_90: tuple[float, float]
    cars: int
    frames: int


def ground_ratios(
    detections: Detections,
    prior: GroundPrior,
    min_score: float,
    car_class: int = 0,
    depth_range: tuple[float, float] = DEPTH_RANGE,
) -> NDArray[np.float64]:
    """(H - h / 2) / (y_c - k z) of each car scoring >= ``min_score`` whose centre is more
    than MIN_CENTRE_Y below the camera, at a depth within ``depth_range``: the depth factor
    that puts it on the road y = H + k z (y_c, z: its centre, h: its height)."""
    half = 0.5 * detections.dims[:, 0]
    y_centre, z = detections.location[:, 1] - half, detections.location[:, 2]
    cars = (detections.cls == car_class) & (detections.score >= min_score)
    cars &= (y_centre > MIN_CENTRE_Y) & (z > depth_range[0]) & (z < depth_range[1])
    return (prior.height - half[cars]) / (y_centre[cars] - prior.slope * z[cars])


def estimate(
    ratios: NDArray[np.float64], frames: int, resamples: int = 2000, seed: int = 0
) -> DepthScaleEstimate:
    """The median of ``ratios`` with a bootstrap 90% interval; ValueError under MIN_CARS."""
    ratios = np.asarray(ratios, dtype=np.float64)
    if ratios.size < MIN_CARS:
        raise ValueError(
            f"only {ratios.size} confident cars on {frames} frames; a depth scale needs at "
            f"least {MIN_CARS} (more frames, or a lower --min-score)"
        )
    rng = np.random.default_rng(seed)
    medians = np.median(rng.choice(ratios, size=(resamples, ratios.size)), axis=1)
    low, high = np.percentile(medians, [5, 95])
    return DepthScaleEstimate(
        float(np.median(ratios)), (float(low), float(high)), ratios.size, frames
    )


def frame_ratios(
    detector: Detector,
    frames: Iterable[tuple[Path, Calibration]],
    prior: GroundPrior,
    min_score: float,
) -> tuple[NDArray[np.float64], int]:
    """``ground_ratios`` of the model's cars over ``frames`` (image, camera), depths as the
    network reads them (depth scale 1); also the number of frames."""
    options = PipelineOptions(score_threshold=min_score, refine=False, depth_scale=1.0)
    car = detector.classes.index("Car")
    ratios, count = [], 0
    for path, camera in frames:
        result = detector.detect(decode_image(path.read_bytes()), camera, options)
        ratios.append(ground_ratios(result.detections, prior, min_score, car))
        count += 1
    return np.concatenate(ratios) if ratios else np.zeros(0), count


def _record(found: DepthScaleEstimate) -> dict:
    return {
        "scale": round(found.scale, 4),
        "interval_90": [round(v, 4) for v in found.interval_90],
        "cars": found.cars,
        "frames": found.frames,
    }


def _summary(name: str, found: DepthScaleEstimate) -> str:
    low, high = found.interval_90
    return (
        f"{name}: depth scale {found.scale:.3f} (90% {low:.3f}-{high:.3f}) from {found.cars} cars "
        f"on {found.frames} frames"
    )


def main(args: argparse.Namespace) -> int:
    if importlib.util.find_spec("onnx") is None:  # needed at the end, to write the metadata
        raise ValueError("adapt-depth writes the model's metadata with onnx: pip install onnx")
    model = Path(args.model)
    detector = Detector(model)
    prior = GroundPrior(
        KITTI_GROUND.height if args.camera_height is None else args.camera_height,
        KITTI_GROUND.slope if args.ground_slope is None else args.ground_slope,
    )
    images = image_files(Path(args.frames))  # none: FileNotFoundError, said by the CLI
    if "Car" not in detector.classes:
        raise ValueError(f"{model} has no Car class to read the road from ({detector.classes})")
    camera = read_calib(Path(args.calib)).camera
    jobs = tqdm([(path, camera) for path in images], desc="real frames", unit="frame")
    real = estimate(*frame_ratios(detector, jobs, prior, args.min_score))
    low, high = DEPTH_SCALE_RANGE
    if not low <= real.scale <= high:
        raise ValueError(f"measured depth scale {real.scale:.3f} is outside [{low}, {high}]")
    print(_summary(f"{Path(args.frames).name} (unlabelled)", real))
    record = _record(real) | {
        "frames_from": Path(args.frames).name,
        "min_score": args.min_score,
        "ground": asdict(prior),
    }
    if args.rendered:
        ds = KittiDataset(Path(args.rendered))
        names = ds.frames(args.rendered_split)[: args.rendered_limit]
        rendered = tqdm(
            [(ds.image_path(f), ds.calib(f).camera) for f in names], desc="rendered", unit="frame"
        )
        check = estimate(*frame_ratios(detector, rendered, prior, args.min_score))
        print(_summary(f"{Path(args.rendered).name} (rendered, not applied)", check))
        record["rendered_check"] = _record(check)
    out = Path(args.out) if args.out else model
    write_metadata(model, out, {f"{METADATA_PREFIX}depth_adaptation": json.dumps(record)})
    print(f"wrote depth_adaptation (scale {record['scale']}) into {out}")
    if args.json:
        Path(args.json).write_text(json.dumps(record, indent=1) + "\n")
    return 0
