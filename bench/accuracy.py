"""Accuracy report in the paper's formats, from the committed model and a rendered val split.

    python -m bench.accuracy --data data/kitti_synth [--split val] [--json docs/accuracy.json]

Runs the model once per frame and decodes twice: pair refinement off (the paper's "+sigma"
row) and on ("MonoPair"), then evaluates with the official-rules evaluator:
- Table 2: Car AP40, BEV and 3D at IoU 0.5 and 0.7, easy/moderate/hard, plus runtime;
- Table 6: val frames grouped by ground-truth pair count (0-1, 2-4, 5-8, 9-), Car AP40 BEV
  and 3D at IoU 0.7, moderate, refinement off vs on;
- Pedestrian and Cyclist: AP40 BEV and 3D at IoU 0.5 and 0.25;
- with ``--real ROOT`` (a labelled set of real photographs, e.g. ``../shared/kitti_real_dev``),
  the same model on the real frames beside the rendered ones: Car 2D AP40@0.7, BEV and 3D
  @0.5 (moderate), refinement off and on, and false positives per frame at the service's
  default score threshold. Real frames are only measured here, never trained or tuned on.
  They get the model's depth scale (``monopair adapt-depth``), and are reported without it
  too; rendered frames are measured at ``RENDERED_DEPTH_SCALE``;
- with ``--jpeg Q``, every frame (rendered and real) is first encoded as a JPEG of quality Q
  and decoded by the service's decoder, as a camera's upload would arrive;
- with ``--scalar-pair-sigma``, the refinement solves with the paper's scalar sigma^k: each
  pair's per-axis sigma^k replaced by their mean (``ScalarPairSigmaDetector``), the rest as
  the model says: what the per-axis form buys in the solve, from one network.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from bench.environment import EXACT_INT8_CHOICES, add_exact_int8_argument, library_versions
from kitti.dataset import KittiDataset
from kitti.evaluate import evaluate_kitti
from kitti.io import KittiObject
from kitti.iou import box2d_overlap_matrix
from kitti.stats import PairStats
from models.cpu import cpu_facts
from models.runtime import DEFAULT_MODEL, RuntimeOptions
from models.types import Calibration, Detections, PairConstraints
from monopair.images import decode_image
from monopair.pipeline import (
    RENDERED_DEPTH_SCALE,
    Detector,
    PipelineOptions,
    to_kitti_objects,
)
from solver.refine import RefineSummary

PAIR_GROUPS = ((0, 1), (2, 4), (5, 8), (9, 10**6))


class ScalarPairSigmaDetector(Detector):
    """A ``Detector`` that refines with one sigma^k per pair, the mean of its per-axis ones:
    the paper's scalar form, which a scalar head trained with the uncertainty-aware L1 would
    approach (its optimum is the mean absolute error over the three axes)."""

    def refine(
        self, detections: Detections, pairs: PairConstraints, calib: Calibration
    ) -> tuple[Detections, RefineSummary]:
        if pairs.sigma.ndim == 2:
            pairs = replace(pairs, sigma=pairs.sigma.mean(axis=1))
        return super().refine(detections, pairs, calib)


# Labels a detection of a class may overlap without being a false positive (the devkit's
# neighbouring classes, plus DontCare regions).
ALLOWED_OVERLAP = {
    "Car": ("Car", "Van", "DontCare"),
    "Pedestrian": ("Pedestrian", "Person_sitting", "DontCare"),
    "Cyclist": ("Cyclist", "DontCare"),
}


def scored(pred: list[KittiObject], threshold: float) -> list[KittiObject]:
    """The detections scoring >= threshold (a detection without a score is none)."""
    return [d for d in pred if d.score is not None and d.score >= threshold]


def false_positives(gt: list[KittiObject], pred: list[KittiObject], threshold: float) -> int:
    """Detections scoring >= threshold that overlap no label of their class (or a neighbour
    class or DontCare) at 2D IoU >= 0.5."""
    count = 0
    for det in scored(pred, threshold):
        boxes = [g.bbox for g in gt if g.type in ALLOWED_OVERLAP.get(det.type, (det.type,))]
        if not boxes or box2d_overlap_matrix([det.bbox], boxes).max() < 0.5:
            count += 1
    return count


SWEEP_THRESHOLDS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.4)


def car_recall(gt: list[KittiObject], pred: list[KittiObject], threshold: float) -> tuple[int, int]:
    """(labelled cars found, labelled cars): found = a Car detection scoring >= threshold at
    2D IoU >= 0.5, whatever its 3D box."""
    cars = [g.bbox for g in gt if g.type == "Car"]
    boxes = [d.bbox for d in scored(pred, threshold) if d.type == "Car"]
    if not cars or not boxes:
        return 0, len(cars)
    return int((box2d_overlap_matrix(cars, boxes).max(axis=1) >= 0.5).sum()), len(cars)


def threshold_sweep(gt: dict, pred: dict, frames: list[str]) -> list[dict]:
    """Car recall (2D IoU 0.5) and FP per frame at each of ``SWEEP_THRESHOLDS``: where the
    operating point of real photographs lies (a report, not a tuning step)."""
    rows = []
    for t in SWEEP_THRESHOLDS:
        found = np.sum([car_recall(gt[f], pred[f], t) for f in frames], axis=0)
        fps = [false_positives(gt[f], pred[f], t) for f in frames]
        rows.append({"threshold": t, "car_recall": float(found[0] / max(found[1], 1)),
                     "fp_per_frame": float(np.mean(fps))})  # fmt: skip
    return rows


def sweep_table(rows: list[dict]) -> str:
    lines = ["| score threshold | Car recall (2D IoU 0.5) | FP/frame |", "|---|---|---|"]
    lines += [
        f"| {r['threshold']:g} | {100 * r['car_recall']:.0f}% | {r['fp_per_frame']:.2f} |"
        for r in rows
    ]
    return "\n".join(lines)


def size_bias(gt: dict, pred: dict, frames: list[str]) -> dict:
    """How much larger and farther the model sees cars than they are: medians of detected /
    labelled 2D box height and depth over labelled cars with a Car detection at 2D IoU >=
    0.5 (the best-overlapping one, any score in ``pred``)."""
    height, depth = [], []
    for f in frames:
        cars = [g for g in gt[f] if g.type == "Car"]
        dets = [d for d in pred[f] if d.type == "Car"]
        if not cars or not dets:
            continue
        iou = box2d_overlap_matrix([c.bbox for c in cars], [d.bbox for d in dets])
        for car, row in zip(cars, iou, strict=True):
            det = dets[int(row.argmax())]
            if row.max() >= 0.5:
                height.append((det.bbox[3] - det.bbox[1]) / max(car.bbox[3] - car.bbox[1], 1e-6))
                depth.append(det.location[2] / car.location[2])
    median = lambda v: float(np.median(v)) if v else None  # noqa: E731
    return {"cars": len(height), "box_height": median(height), "depth": median(depth)}


def bias_text(bias: dict) -> str:
    if not bias["cars"]:
        return "no car found"
    return f"box height x{bias['box_height']:.3f}, depth x{bias['depth']:.3f} ({bias['cars']} cars)"


def real_report(
    root: Path,
    detector: Detector,
    threshold: float,
    default_threshold: float,
    depth_scale: float | None = None,
    jpeg_quality: int | None = None,
) -> dict:
    """The model on labelled real frames: Car AP40 (2D@0.7, BEV/3D@0.5) and FP per frame, at
    ``depth_scale`` (None: the model's, measured for real photographs)."""
    ds = KittiDataset(root)
    frames = ds.frames(None)
    off, on, _ = run_detector(ds, frames, detector, threshold, depth_scale, jpeg_quality)
    gt = {f: ds.label(f) for f in frames}
    out: dict = {
        "frames": len(frames),
        "default_score_threshold": default_threshold,
        "depth_scale": detector.depth_scale(PipelineOptions(depth_scale=depth_scale)),
    }
    for name, pred in (("off", off), ("on", on)):
        rep = evaluate_kitti(gt, pred, frames)["Car"]
        fps = [false_positives(gt[f], pred[f], default_threshold) for f in frames]
        found = np.sum([car_recall(gt[f], pred[f], default_threshold) for f in frames], axis=0)
        out[name] = {
            "car_2d_ap40_0.7": rep["strict"]["bbox"]["AP40"],
            "car_bev_ap40_0.5": rep["loose"]["bev"]["AP40"],
            "car_3d_ap40_0.5": rep["loose"]["3d"]["AP40"],
            "fp_per_frame": float(np.mean(fps)),
            "car_recall": float(found[0] / max(found[1], 1)),  # at the default threshold
        }
    out["sweep_off"] = threshold_sweep(gt, off, frames)
    out["size_bias_off"] = size_bias(gt, off, frames)
    return out


def real_table(rendered_off: dict, rendered_on: dict, *reals: dict) -> str:
    """Rendered val beside the real frames (one row pair per depth scale), Car AP40 moderate."""
    lines = [
        "| data | refinement | Car 2D@0.7 M | Car BEV@0.5 M | Car 3D@0.5 M | Car 3D@0.7 M "
        "| Car recall / FP per frame |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, rep in (("off", rendered_off), ("on", rendered_on)):
        car = rep["Car"]
        lines.append(
            f"| rendered val | {name} | {car['strict']['bbox']['AP40'][1]:.2f} | "
            f"{car['loose']['bev']['AP40'][1]:.2f} | {car['loose']['3d']['AP40'][1]:.2f} | "
            f"{car['strict']['3d']['AP40'][1]:.2f} | |"
        )
    for real in reals:
        for name in ("off", "on"):
            r = real[name]
            lines.append(
                f"| real ({real['frames']} frames), depth x{real['depth_scale']:g} | {name} | "
                f"{r['car_2d_ap40_0.7'][1]:.2f} | "
                f"{r['car_bev_ap40_0.5'][1]:.2f} | {r['car_3d_ap40_0.5'][1]:.2f} | | "
                f"{100 * r['car_recall']:.0f}% / {r['fp_per_frame']:.2f} |"
            )
    return "\n".join(lines)


def load_image(path: Path, jpeg_quality: int | None = None) -> np.ndarray:
    """The frame at ``path`` as the service decodes it; with ``jpeg_quality``, after a round
    trip through a JPEG of that quality (OpenCV's encoder, the service's decoder)."""
    data = path.read_bytes()
    if jpeg_quality is not None:
        bgr = cv2.cvtColor(decode_image(data), cv2.COLOR_RGB2BGR)
        ok, encoded = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        if not ok:
            raise RuntimeError(f"JPEG encoding of {path} failed")
        data = encoded.tobytes()
    return decode_image(data)


def run_detector(
    ds: KittiDataset,
    frames: list[str],
    detector: Detector,
    threshold: float,
    depth_scale: float | None = RENDERED_DEPTH_SCALE,
    jpeg_quality: int | None = None,
):
    """Predictions without and with refinement, plus per-stage times (ms)."""
    off: dict[str, list[KittiObject]] = {}
    on: dict[str, list[KittiObject]] = {}
    times: dict[str, list[float]] = {
        "network_and_decode": [],
        "pair_solve": [],
        "refined_objects": [],
        "detections": [],
    }
    options = PipelineOptions(score_threshold=threshold, refine=False, depth_scale=depth_scale)
    for frame in tqdm(frames, desc="detect", unit="frame"):
        image = load_image(ds.image_path(frame), jpeg_quality)
        camera = ds.calib(frame).camera
        result = detector.detect(image, camera, options)
        times["network_and_decode"].append(sum(result.timings_ms.values()))
        tic = time.perf_counter()
        refined, _ = detector.refine(result.detections, result.pairs, camera)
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


TABLE2_HEADER = (
    "| Method | BEV@0.5 E | M | H | 3D@0.5 E | M | H | BEV@0.7 E | M | H | 3D@0.7 E | M | H |"
)


def table2_cells(report: dict) -> list[float]:
    """Car AP40 in the paper's Table 2 order: BEV@0.5, 3D@0.5, BEV@0.7, 3D@0.7, each E/M/H."""
    car = report["Car"]
    return (
        car["loose"]["bev"]["AP40"]
        + car["loose"]["3d"]["AP40"]
        + car["strict"]["bev"]["AP40"]
        + car["strict"]["3d"]["AP40"]
    )


def table2(report_off: dict, report_on: dict, times: dict) -> str:
    def row(name: str, rep: dict, ms: float) -> str:
        return f"| {name} | " + " | ".join(f"{v:.2f}" for v in table2_cells(rep)) + f" | {ms:.1f} |"

    base = float(np.median(times["network_and_decode"]))
    solve = float(np.median(times["pair_solve"]))
    lines = [
        TABLE2_HEADER + " RT (ms) |",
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
    parser.add_argument(
        "--real",
        default=None,
        help="labelled real KITTI frames to report beside (e.g. ../shared/kitti_real_dev)",
    )
    parser.add_argument(
        "--jpeg",
        type=int,
        default=None,
        metavar="Q",
        help="send every frame as a JPEG of quality Q",
    )
    parser.add_argument(
        "--scalar-pair-sigma",
        action="store_true",
        help="refine with one sigma^k per pair, the mean of its three (the paper's scalar form)",
    )
    add_exact_int8_argument(parser)
    args = parser.parse_args(argv)

    ds = KittiDataset(Path(args.data))
    frames = ds.frames(args.split, args.limit)
    kind = ScalarPairSigmaDetector if args.scalar_pair_sigma else Detector
    runtime = RuntimeOptions(exact_int8=EXACT_INT8_CHOICES[args.exact_int8])
    detector = kind(args.model or DEFAULT_MODEL, runtime)
    off, on, times = run_detector(
        ds, frames, detector, args.score_threshold, jpeg_quality=args.jpeg
    )
    gt = {f: ds.label(f) for f in frames}
    report_off, report_on = evaluate_kitti(gt, off, frames), evaluate_kitti(gt, on, frames)
    rendered_bias = size_bias(gt, off, frames)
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
    cpu = cpu_facts()  # an int8 file's numbers differ with and without VNNI (models.cpu)
    print(f"CPU: {cpu['model']}, VNNI: {'unknown' if cpu['vnni'] is None else cpu['vnni']}")
    print("\n## Table 6 layout: Car AP40 moderate by ground-truth pair count\n")
    print(table6(groups))
    print("\n## Pedestrian and Cyclist AP40\n")
    print(ped_cyc(report_off, report_on))
    real = None
    if args.real:
        default = detector.score_threshold(PipelineOptions())
        real = real_report(
            Path(args.real), detector, args.score_threshold, default, jpeg_quality=args.jpeg
        )
        reals = [real]
        if real["depth_scale"] != 1.0:  # the same frames without the model's depth scale
            real["unadapted"] = real_report(
                Path(args.real), detector, args.score_threshold, default, 1.0, args.jpeg
            )
            reals.append(real["unadapted"])
        print(f"\n## Rendered {args.split} beside real photographs (Car AP40 moderate)\n")
        print(real_table(report_off, report_on, *reals))
        print(
            f"\n### Real frames by score threshold (refinement off; the default is {default:g})\n"
        )
        print(sweep_table(real["sweep_off"]))
    real_bias = f"; real {bias_text(real['size_bias_off'])}" if real else ""
    print(
        f"\nDetected / labelled cars, refinement off: rendered {bias_text(rendered_bias)}{real_bias}"
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "frames": len(frames),
                    "split": args.split,
                    "score_threshold": args.score_threshold,
                    "jpeg_quality": args.jpeg,
                    "scalar_pair_sigma": args.scalar_pair_sigma,
                    "exact_int8": detector.model.exact_int8,  # as the session ran
                    "refinement_off": report_off,
                    "refinement_on": report_on,
                    "by_pair_count": {
                        k: {"frames": n, "off": a, "on": b} for k, (a, b, n) in groups.items()
                    },
                    "size_bias_off": rendered_bias,
                    "real": real,
                    "libraries": library_versions(),
                    "cpu": cpu,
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
