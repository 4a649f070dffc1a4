"""``monopair pseudo-label``: unlabelled real frames -> a KITTI-layout set of the model's own
confident detections, for self-training (``TrainConfig.pseudo_labels``).

Rule per frame: detections at or above ``keep`` (after a class-wise 2D NMS that folds the
near-duplicate peaks of one car) become label rows; those in ``[ignore, keep)`` become
DontCare rows, so the heatmap is told neither "car" nor "background" where the model is
unsure. Training uses only the 2D branches of these frames: their 3D boxes are the model's
own guesses, and the errors are 2-3x the rendered ones on real photographs.
"""

from __future__ import annotations

import argparse
import json
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from kitti.io import KittiObject, read_calib, write_label
from models.dataset import image_files
from models.decode import suppress_duplicates
from models.types import Detections

from .images import decode_image
from .pipeline import Detector, PipelineOptions, to_kitti_objects


@dataclass(frozen=True)
class PseudoLabelRule:
    keep: float = 0.25  # score of a pseudo label
    ignore: float = 0.1  # DontCare from here up to keep
    nms_iou: float = 0.5  # 2D IoU above which the lower-scored box of a class is dropped

    def __post_init__(self) -> None:
        if not 0.0 < self.ignore <= self.keep <= 1.0:
            raise ValueError(f"need 0 < ignore <= keep <= 1, got {self.ignore}, {self.keep}")


def pseudo_label_rows(
    detections: Detections, classes: tuple[str, ...], rule: PseudoLabelRule
) -> list[KittiObject]:
    """Label rows for one frame: confident detections, then DontCare for the unsure ones."""
    detections = detections.select(detections.score >= rule.ignore)
    kept = suppress_duplicates(detections.bbox, detections.cls, detections.score, rule.nms_iou)
    detections = detections.select(np.sort(kept))
    rows = to_kitti_objects(detections.select(detections.score >= rule.keep), classes)
    unsure = detections.select(detections.score < rule.keep)
    rows += [
        KittiObject(
            type="DontCare", truncated=-1.0, occluded=-1, alpha=-10.0,
            bbox=tuple(float(v) for v in box),  # type: ignore[arg-type]
            dims=(-1.0, -1.0, -1.0), location=(-1000.0, -1000.0, -1000.0), rotation_y=-10.0,
        )
        for box in unsure.bbox
    ]  # fmt: skip
    return [replace(r, score=None) for r in rows]  # label files, not predictions


def build(
    detector: Detector, images: list[Path], calib: Path, out: Path, rule: PseudoLabelRule
) -> dict:
    """Write ``out/training/{image_2,label_2,calib}`` and ``out/ImageSets/train.txt``;
    returns the manifest (also written as ``out/pseudo_labels.json``)."""
    camera = read_calib(calib).camera
    training = out / "training"
    for sub in ("image_2", "label_2", "calib"):
        (training / sub).mkdir(parents=True, exist_ok=True)
    options = PipelineOptions(score_threshold=rule.ignore, refine=False)
    counts = {"labels": 0, "dontcare": 0}
    names = []
    for path in tqdm(images, desc="pseudo-label", unit="frame"):
        name = path.stem
        data = path.read_bytes()
        result = detector.detect(decode_image(data), camera, options)
        rows = pseudo_label_rows(result.detections, detector.classes, rule)
        counts["dontcare"] += sum(r.is_dontcare for r in rows)
        counts["labels"] += sum(not r.is_dontcare for r in rows)
        shutil.copyfile(path, training / "image_2" / f"{name}{path.suffix.lower()}")
        shutil.copyfile(calib, training / "calib" / f"{name}.txt")
        write_label(training / "label_2" / f"{name}.txt", rows)
        names.append(name)
    (out / "ImageSets").mkdir(exist_ok=True)
    (out / "ImageSets" / "train.txt").write_text("".join(f"{n}\n" for n in names))
    manifest = {
        "model_sha256": detector.model.info.sha256,
        "rule": rule.__dict__,
        "frames": len(names),
        **counts,
    }
    (out / "pseudo_labels.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def main(args: argparse.Namespace) -> int:
    images = image_files(args.images)
    detector = Detector(args.model) if args.model else Detector()
    rule = PseudoLabelRule(keep=args.keep, ignore=args.ignore, nms_iou=args.nms_iou)
    manifest = build(detector, images, Path(args.calib), Path(args.out), rule)
    print(
        f"{manifest['frames']} frames: {manifest['labels']} pseudo labels, "
        f"{manifest['dontcare']} DontCare regions -> {args.out}"
    )
    return 0
