"""Re-ranking the refined objects by their posterior depth sigma: measured, not adopted.

    python -m bench.refined_score --data data/kitti_synth_v2 \
        [--model models/weights/monopair_lite_int8.onnx] [--strengths 0 0.5 1 2]

The score carries the network's depth confidence, heatmap peak x exp(-c sigma_z / z_ref)
(``DecodeConfig.depth_confidence``). After the pair refinement a refined object's depth is
known better: its posterior sigma (``sigma_location`` z) is smaller. This re-scores the refined
objects as score x exp(k c (sigma_z - sigma_z_post) / z_ref), k the strength (k = 1: the score
the posterior sigma would have given), and reports the refinement's Car AP40 change (moderate +
hard BEV/3D @0.5/0.7, against refinement off) for each k: on the calibration half of val,
where k would be chosen, and on the held-out half, where it is reported. Pairs among the
detections at or above the model's recommended threshold, as ``monopair calibrate
--refinement-only`` measures the refinement.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from kitti.dataset import KittiDataset
from models.runtime import DEFAULT_MODEL
from models.types import Detections
from monopair.calibrate import Frames, ap_change, evaluate_val, paired_above
from monopair.pipeline import RENDERED_DEPTH_SCALE, Detector, PipelineOptions

SPLITS = ("configs/splits/val_calib.txt", "configs/splits/val_eval.txt")


def rescored(
    detections: Detections, strength: float, confidence: float, reference: float | None
) -> Detections:
    """``detections`` with each refined object's score times exp(strength x confidence x
    (sigma_depth - posterior z sigma) / reference); unrefined ones as they are. ``reference``
    None: each object's own depth, as the score's relative form has it."""
    posterior = detections.sigma_location[:, 2]
    refined = detections.refined & np.isfinite(posterior)
    change = np.where(refined, detections.sigma_depth - np.where(refined, posterior, 0.0), 0.0)
    scale = detections.depth if reference is None else reference
    return replace(
        detections, score=detections.score * np.exp(strength * confidence * change / scale)
    )


class RescoringDetector(Detector):
    """A ``Detector`` whose refinement re-scores the refined objects (``rescored``)."""

    strength = 0.0

    def refine(self, detections, pairs, calib):
        detections, summary = super().refine(detections, pairs, calib)
        info = self.model.info
        if self.strength and len(detections):
            detections = rescored(
                detections, self.strength, info.depth_confidence, info.depth_reference
            )
        return detections, summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="rendered KITTI-layout root")
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    parser.add_argument("--strengths", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0])
    parser.add_argument("--frames", type=int, default=None, help="first N frames of each half")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    detector = RescoringDetector(args.model)
    ds = KittiDataset(args.data)
    base = PipelineOptions(score_threshold=0.1, depth_scale=RENDERED_DEPTH_SCALE)
    options = paired_above(base, detector.model.info.score_threshold)
    report: dict[str, dict[str, dict]] = {}
    for split in SPLITS:
        frames = Frames(detector, ds, ds.frames(split)[: args.frames], f"infer {split}")
        off = evaluate_val(frames, options, refine=False)
        report[split] = {}
        for strength in args.strengths:
            detector.strength = strength
            delta, total = ap_change(off, evaluate_val(frames, options, refine=True))
            report[split][f"{strength:g}"] = {"car_gain_sum": total, "car": delta["Car"]}
            print(f"{split} strength {strength:g}: Car moderate+hard gain {total:+.2f}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
