"""``monopair adapt-tone``: match every input's colour histogram to the training renders'.

Measures the target (the per-channel grey-level CDF of the letterboxed training renders),
then chooses the blend strength on labelled renders the way ``monopair calibrate`` chooses a
score setting: the largest Car moderate+hard sum of BEV/3D @0.5/0.7 and 2D@0.7 (refinement
off), ties to the weaker blend. Unlabelled real frames, when given, are only reported (their
confident cars at each strength, and how many of those a drive's next or previous frame sees
too); they choose nothing. The result is written into the model's
metadata (``monopair.tone_match``), which ``Detector.infer`` applies (``models.tone``).

    monopair adapt-tone models/weights/monopair_lite_int8.onnx --data data/kitti_synth_v2 \
        --choose-split configs/splits/val_calib.txt --real-frames ../shared/kitti_raw/...
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from kitti.dataset import KittiDataset
from kitti.io import read_calib
from kitti.iou import box2d_overlap_matrix
from models.dataset import image_files
from models.preprocess import image_region, letterbox_affine, warp_image
from models.runtime import METADATA_PREFIX
from models.tone import ToneMatch, channel_cdfs
from models.types import Calibration

from .calibrate import SCORE_CELLS, Frames, evaluate_val, write_metadata
from .images import decode_image
from .pipeline import RENDERED_DEPTH_SCALE, Detector, PipelineOptions


def target_cdf(paths: list[Path], input_size: tuple[int, int]) -> NDArray[np.float64]:
    """The mean per-channel CDF of ``paths`` letterboxed to ``input_size`` (w, h), padding
    left out: the pooled histogram, each frame weighted by its pixels."""
    total = np.zeros((3, 256))
    for path in tqdm(paths, desc="target", unit="frame"):
        image = decode_image(path.read_bytes())
        src = (image.shape[1], image.shape[0])
        affine = letterbox_affine(src, input_size)
        x0, y0, x1, y1 = image_region(affine, src, input_size)
        region = warp_image(image, affine, input_size)[y0:y1, x0:x1]
        total += channel_cdfs(np.ascontiguousarray(region)) * region.shape[0] * region.shape[1]
    return total / total[:, -1:]


def rendered_sum(detector: Detector, ds: KittiDataset, frames: list[str], desc: str) -> float:
    """Car moderate+hard sum of ``SCORE_CELLS`` over ``frames``, refinement off."""
    options = PipelineOptions(score_threshold=0.1, depth_scale=RENDERED_DEPTH_SCALE)
    report = evaluate_val(Frames(detector, ds, frames, desc), options, refine=False)
    return float(sum(sum(report["Car"][st][m]["AP40"][1:]) for st, m in SCORE_CELLS))


PERSIST_IOU = 0.5  # a car box seen again in the next or previous frame (0.1 s at 10 Hz)


@dataclass(frozen=True)
class Drive:
    """Unlabelled real frames, decoded once: their images, the numbers their names give (a
    drive's frame order; unnumbered names are never adjacent) and their camera."""

    images: list[NDArray[np.uint8]]
    numbers: list[int]
    camera: Calibration


def read_drive(folder: Path, calib: Path) -> Drive:
    """The frames of ``folder`` and the camera of its KITTI ``calib`` file."""
    paths = image_files(folder)
    numbers = [int(p.stem) if p.stem.isdigit() else -10 * (k + 1) for k, p in enumerate(paths)]
    images = [decode_image(p.read_bytes()) for p in paths]
    return Drive(images, numbers, read_calib(calib).camera)


def real_cars(detector: Detector, drive: Drive) -> tuple[float, float | None]:
    """Car detections per frame at the model's recommended threshold on unlabelled frames,
    and how many of them per frame overlap a Car box of an adjacent frame at 2D IoU >=
    PERSIST_IOU: cars that persist through a drive (None when no two frames' numbered names
    are consecutive)."""
    car = detector.classes.index("Car")
    boxes = []
    for image in drive.images:
        result = detector.detect(image, drive.camera)
        boxes.append(result.detections.bbox[result.detections.cls == car])
    numbers = drive.numbers
    persistent, sequenced = 0, False
    for k, own in enumerate(boxes):
        seen = np.zeros(len(own), bool)
        for j in (k - 1, k + 1):
            if not (0 <= j < len(boxes) and abs(numbers[j] - numbers[k]) == 1):
                continue  # not the drive's next or previous frame
            sequenced = True
            if len(own) and len(boxes[j]):
                seen |= box2d_overlap_matrix(own, boxes[j]).max(axis=1) >= PERSIST_IOU
        persistent += int(seen.sum())
    per_frame = sum(len(b) for b in boxes) / len(boxes)
    return per_frame, persistent / len(boxes) if sequenced else None


def main(args: argparse.Namespace) -> int:
    """Handler of ``monopair adapt-tone``."""
    strengths = sorted(set(args.strengths))
    if not strengths or min(strengths) < 0 or max(strengths) > 1:
        raise ValueError(f"--strengths must lie in [0, 1], got {args.strengths}")
    model = Path(args.model)
    detector = Detector(model)
    layout = detector.layout
    size = (layout.input_width, layout.input_height)
    ds = KittiDataset(Path(args.data))
    target_frames = ds.frames(args.target_split)[:: args.target_every]
    target = target_cdf([ds.image_path(f) for f in target_frames], size)
    frames = ds.frames(args.choose_split)[: args.limit]
    drive = None
    if args.real_frames:  # decoded once, read at every strength
        calib = Path(args.real_calib or Path(args.real_frames) / "calib.txt")
        drive = read_drive(Path(args.real_frames), calib)
    sums, cars = {}, {}
    for strength in strengths:
        detector.model.info.tone_match = ToneMatch(target, strength)
        sums[strength] = rendered_sum(detector, ds, frames, f"strength {strength:g}")
        line = f"strength {strength:g}: Car M+H sum {sums[strength]:.2f} on {len(frames)} frames"
        if drive is not None:
            found, kept = real_cars(detector, drive)
            cars[strength] = {"per_frame": round(found, 3)}
            line += f"; unlabelled real frames: {found:.2f} cars per frame"
            if kept is not None:
                cars[strength]["persistent_per_frame"] = round(kept, 3)
                line += f", {kept:.2f} seen in an adjacent frame too"
            line += " (reported only)"
        print(line, flush=True)
    best = max(strengths, key=lambda s: (round(sums[s], 6), -s))  # ties: the weaker blend
    record = {
        "target_from": f"{Path(args.data).name} {args.target_split}, every "
        f"{args.target_every}th frame ({len(target_frames)})",
        "chosen_on": f"{Path(args.choose_split).name}, {len(frames)} frames",
        "car_mh_sums": {f"{s:g}": round(v, 3) for s, v in sums.items()},
    }
    if cars:
        record["real_cars"] = {f"{s:g}": v for s, v in cars.items()}
    entry = ToneMatch(target, best).to_json(**record)
    out = Path(args.out) if args.out else model
    write_metadata(model, out, {f"{METADATA_PREFIX}tone_match": entry})
    print(f"wrote tone_match (strength {best:g}) into {out}")
    if args.json:
        summary = json.loads(entry)
        del summary["target_cdf"]
        Path(args.json).write_text(json.dumps(summary, indent=1) + "\n")
    return 0
