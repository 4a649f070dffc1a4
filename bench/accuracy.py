"""Accuracy report in the paper's formats, from the committed model and a rendered val split.

    python -m bench.accuracy --data data/kitti_synth [--split val] [--json docs/accuracy.json]

Runs the model once per frame and decodes twice: pair refinement off (the paper's "+sigma"
row) and on ("MonoPair"), then evaluates with the official-rules evaluator:
- Table 2: Car AP40, BEV and 3D at IoU 0.5 and 0.7, easy/moderate/hard, plus runtime;
- Table 6: val frames grouped by ground-truth pair count (0-1, 2-4, 5-8, 9-), Car AP40 BEV
  and 3D at IoU 0.7, moderate, refinement off vs on;
- Pedestrian and Cyclist: AP40 BEV and 3D at IoU 0.5 and 0.25.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from kitti.dataset import KittiDataset
from kitti.evaluate import evaluate_kitti
from kitti.io import KittiObject
from kitti.stats import PairStats
from monopair.images import decode_image
from monopair.pipeline import Detector, PipelineOptions, to_kitti_objects
from solver.refine import refine

PAIR_GROUPS = ((0, 1), (2, 4), (5, 8), (9, 10**6))


def run_detector(ds: KittiDataset, frames: list[str], detector: Detector, threshold: float):
    """Predictions without and with refinement, plus per-stage times (ms)."""
    off: dict[str, list[KittiObject]] = {}
    on: dict[str, list[KittiObject]] = {}
    times: dict[str, list[float]] = {
        "network_and_decode": [],
        "pair_solve": [],
        "refined_objects": [],
        "detections": [],
    }
    options = PipelineOptions(score_threshold=threshold, refine=False)
    for frame in tqdm(frames, desc="detect", unit="frame"):
        image = decode_image(ds.image_path(frame).read_bytes())
        camera = ds.calib(frame).camera
        result = detector.detect(image, camera, options)
        times["network_and_decode"].append(sum(result.timings_ms.values()))
        tic = time.perf_counter()
        refined, _ = refine(result.detections, result.pairs, camera, detector.refine_options)
        times["pair_solve"].append((time.perf_counter() - tic) * 1000)
        times["refined_objects"].append(float(refined.refined.sum()))
        times["detections"].append(float(len(refined)))
        off[frame] = to_kitti_objects(result.detections, detector.classes)
        on[frame] = to_kitti_objects(refined, detector.classes)
    return off, on, times


def car_pair_count(rows: list[KittiObject]) -> int:
    stats = PairStats()
    stats.add_frame(rows)
    return stats.pairs["Car"]


def table2(report_off: dict, report_on: dict, times: dict) -> str:
    def row(name: str, rep: dict, ms: float) -> str:
        car = rep["Car"]
        cells = (
            car["loose"]["bev"]["AP40"]
            + car["loose"]["3d"]["AP40"]
            + car["strict"]["bev"]["AP40"]
            + car["strict"]["3d"]["AP40"]
        )
        return f"| {name} | " + " | ".join(f"{v:.2f}" for v in cells) + f" | {ms:.1f} |"

    base = float(np.median(times["network_and_decode"]))
    solve = float(np.median(times["pair_solve"]))
    lines = [
        "| Method | BEV@0.5 E | M | H | 3D@0.5 E | M | H | BEV@0.7 E | M | H | 3D@0.7 E | M | H | RT (ms) |",
        "|---|" + "---|" * 13,
        row("+sigma (refinement off)", report_off, base),
        row("MonoPair (refinement on)", report_on, base + solve),
    ]
    return "\n".join(lines)


def table6(groups: dict[str, tuple[dict, dict, int]]) -> str:
    lines = [
        "| GT pairs in frame | frames | BEV@0.7 off | BEV@0.7 on | 3D@0.7 off | 3D@0.7 on |",
        "|---|---|---|---|---|---|",
    ]
    for name, (rep_off, rep_on, n) in groups.items():
        b0, b1 = (
            rep_off["Car"]["strict"]["bev"]["AP40"][1],
            rep_on["Car"]["strict"]["bev"]["AP40"][1],
        )
        d0, d1 = rep_off["Car"]["strict"]["3d"]["AP40"][1], rep_on["Car"]["strict"]["3d"]["AP40"][1]
        lines.append(f"| {name} | {n} | {b0:.2f} | {b1:.2f} | {d0:.2f} | {d1:.2f} |")
    return "\n".join(lines)


def ped_cyc(report_off: dict, report_on: dict) -> str:
    lines = [
        "| Class | refinement | BEV@0.5 E/M/H | 3D@0.5 E/M/H | BEV@0.25 E/M/H | 3D@0.25 E/M/H |",
        "|---|---|---|---|---|---|",
    ]
    for cls in ("Pedestrian", "Cyclist"):
        for name, rep in (("off", report_off), ("on", report_on)):
            r = rep[cls]
            cells = [r["strict"]["bev"], r["strict"]["3d"], r["loose"]["bev"], r["loose"]["3d"]]
            lines.append(
                f"| {cls} | {name} | "
                + " | ".join("/".join(f"{v:.2f}" for v in c["AP40"]) for c in cells)
                + " |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--data", required=True, help="rendered KITTI-layout root (monopair synth --layouts)"
    )
    parser.add_argument("--split", default="val")
    parser.add_argument("--model", default=None, help="ONNX model (default: the embedded one)")
    parser.add_argument("--limit", type=int, default=None, help="first N frames only")
    parser.add_argument("--score-threshold", type=float, default=0.1)
    parser.add_argument("--json", default=None, help="write all reports here")
    args = parser.parse_args(argv)

    ds = KittiDataset(Path(args.data))
    frames = ds.frames(args.split)[: args.limit] if args.limit else ds.frames(args.split)
    detector = Detector(args.model) if args.model else Detector()
    off, on, times = run_detector(ds, frames, detector, args.score_threshold)
    gt = {f: ds.label(f) for f in frames}
    report_off, report_on = evaluate_kitti(gt, off, frames), evaluate_kitti(gt, on, frames)
    counts = {f: car_pair_count(gt[f]) for f in frames}
    groups = {}
    for lo, hi in PAIR_GROUPS:
        sel = [f for f in frames if lo <= counts[f] <= hi]
        name = f"{lo}-{hi}" if hi < 10**6 else f"{lo}-"
        if sel:
            groups[name] = (evaluate_kitti(gt, off, sel), evaluate_kitti(gt, on, sel), len(sel))
    print(f"## Table 2 layout: Car AP40 on {len(frames)} rendered {args.split} frames\n")
    print(table2(report_off, report_on, times))
    print(
        f"\nmedian ms per frame: network+decode {np.median(times['network_and_decode']):.1f}, pair solve {np.median(times['pair_solve']):.2f}"
    )
    print(
        f"detections per frame {np.mean(times['detections']):.2f}, of which refined (paired) {np.mean(times['refined_objects']):.2f}"
    )
    print("\n## Table 6 layout: Car AP40 moderate by ground-truth pair count\n")
    print(table6(groups))
    print("\n## Pedestrian and Cyclist AP40\n")
    print(ped_cyc(report_off, report_on))
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "frames": len(frames),
                    "split": args.split,
                    "score_threshold": args.score_threshold,
                    "refinement_off": report_off,
                    "refinement_on": report_on,
                    "by_pair_count": {
                        k: {"frames": n, "off": a, "on": b} for k, (a, b, n) in groups.items()
                    },
                    "median_per_frame": {
                        k: float(np.median(v)) for k, v in times.items()
                    },  # ms, or counts
                },
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
