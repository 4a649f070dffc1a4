"""The camera's height as a label-free check of depth, and as a per-frame depth correction.

    python -m bench.ground_height --raw ../shared/kitti_raw/2011_09_26_drive_0052 \
        --data data/kitti_synth_v2 --split configs/splits/val_calib.txt --limit 400 \
        --real ../shared/kitti_real_dev

KITTI's camera is 1.65 m above a mostly flat road, so the bottom-centre y of the cars a model
places tells its depth bias without a label: y scales with the depth along each ray. Reports
the median predicted y of the cars at or above ``--score`` by range on unlabelled frames
(``--raw``: a drive folder with ``calib.txt`` and images), and on labelled ones the matched
labels' y and depth ratio beside it. Then the per-frame correction: each frame's detections
moved along their rays by s = 1 + w (median(r) - 1), w = n / (n + n0), over the depth factors
r that put its n cars at or above 0.3 on a flat road (``ground_ratios``; s clipped to
0.8-1.25), Car AP40 of the labelled sets by n0 (refinement off).
Measured once and not adopted (model card, "Adaptation to real appearance"); one scale for
all real photographs is ``monopair adapt-depth``.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from kitti.dataset import KittiDataset
from kitti.evaluate import evaluate_kitti
from kitti.io import read_calib
from models import geometry
from models.dataset import image_files
from models.runtime import DEFAULT_MODEL
from models.types import Detections
from monopair.calibrate import match
from monopair.depth_scale import GroundPrior, ground_ratios
from monopair.images import decode_image
from monopair.pipeline import Detector, PipelineOptions, to_kitti_objects

RANGES = ((0.0, 15.0), (15.0, 30.0), (30.0, 80.0))


def along_rays(detections: Detections, P: np.ndarray, scale: float) -> Detections:
    """The detections with their 3D centres moved along their rays to ``scale`` x depth (eq. 2)."""
    depth = detections.depth * scale
    uv = detections.center_uv
    centre = geometry.backproject(P, uv[:, 0], uv[:, 1], depth)
    return replace(
        detections,
        depth=depth,
        location=geometry.center_to_bottom(centre, detections.dims[:, 0]),
        rotation_y=geometry.alpha_to_rotation_y(detections.alpha, centre[:, 0], centre[:, 2]),
    )


def frame_scale(detections: Detections, height: float, n0: float, score: float = 0.3) -> float:
    """s = 1 + w (median(r) - 1), w = n / (n + n0), over the depth factors r of the frame's n
    cars >= score beyond 4 m (``monopair.depth_scale.ground_ratios``, a flat road at
    ``height``)."""
    ratios = ground_ratios(detections, GroundPrior(height), score, depth_range=(4.0, np.inf))
    if ratios.size == 0:
        return 1.0
    seen = float(np.median(ratios))
    return float(np.clip(1.0 + ratios.size / (ratios.size + n0) * (seen - 1.0), 0.8, 1.25))


def height_rows(
    detections: Detections, labels: list | None, classes: tuple[str, ...], score: float
):
    """(predicted y, predicted z, label y, label z) of each car >= score (NaN where unmatched)."""
    cars = np.flatnonzero((detections.cls == 0) & (detections.score >= score))
    found = match(detections, labels, classes) if labels else np.full(len(detections), -1)
    rows = []
    for n in cars:
        label = labels[found[n]].location if labels and found[n] >= 0 else (np.nan,) * 3
        rows.append((*detections.location[n, 1:], label[1], label[2]))
    return rows


def height_table(name: str, rows: list, height: float) -> str:
    y, z, label_y, label_z = np.array(rows, dtype=np.float64).reshape(-1, 4).T
    lines = [f"{name}: {len(y)} cars; median predicted y {np.median(y):.2f} m (camera {height} m)"]
    for lo, hi in RANGES:
        s = (z >= lo) & (z < hi)
        m = s & np.isfinite(label_z)
        text = (
            f"  z {lo:.0f}-{hi:.0f} m: {s.sum()} cars, predicted y {np.median(y[s]):.2f}"
            if s.any()
            else ""
        )
        if m.any():
            text += (
                f"; {m.sum()} matched: label y {np.median(label_y[m]):.2f}, predicted "
                f"{np.median(y[m]):.2f}, depth / label {np.median(z[m] / label_z[m]):.3f}"
            )
        if text:
            lines.append(text)
    return "\n".join(lines)


def car_cells(report: dict) -> str:
    car = report["Car"]
    cells = [
        car["strict"]["bbox"],
        car["loose"]["bev"],
        car["loose"]["3d"],
        car["strict"]["bev"],
        car["strict"]["3d"],
    ]
    return " ".join(f"{c['AP40'][1]:6.2f}" for c in cells)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    parser.add_argument("--raw", type=Path, help="unlabelled drive: calib.txt and images below it")
    parser.add_argument("--data", type=Path, help="labelled KITTI-layout root (rendered val)")
    parser.add_argument("--split", default="val")
    parser.add_argument("--limit", type=int)
    parser.add_argument("--real", type=Path, help="labelled real frames (measured only)")
    parser.add_argument("--camera-height", type=float, default=1.65)
    parser.add_argument("--score", type=float, default=0.2, help="cars whose heights are read")
    parser.add_argument("--n0", type=float, nargs="*", default=[0.0, 2.0, 5.0])
    args = parser.parse_args(argv)
    detector = Detector(args.model)
    options = PipelineOptions(score_threshold=0.1, refine=False, depth_scale=1.0)  # as read
    classes = detector.classes
    if args.raw:
        camera = read_calib(args.raw / "calib.txt").camera
        rows = []
        for path in image_files(args.raw):
            result = detector.detect(decode_image(path.read_bytes()), camera, options)
            rows += height_rows(result.detections, None, classes, args.score)
        print(height_table(f"{args.raw} (unlabelled)", rows, args.camera_height))
    labelled = [(args.data, args.split, args.limit), (args.real, None, None)]
    for root, split, limit in [entry for entry in labelled if entry[0] is not None]:
        ds = KittiDataset(root)
        frames = ds.frames(split)[:limit]
        gt = {frame: ds.label(frame) for frame in frames}
        items, rows = [], []
        for frame in frames:
            camera = ds.calib(frame).camera
            result = detector.detect(
                decode_image(ds.image_path(frame).read_bytes()), camera, options
            )
            items.append((frame, result.detections, camera))
            rows += height_rows(result.detections, gt[frame], classes, args.score)
        print(height_table(f"{root} ({len(frames)} frames)", rows, args.camera_height))
        print("  per-frame correction, Car AP40 moderate 2D@0.7 BEV@0.5 3D@0.5 BEV@0.7 3D@0.7:")
        for n0 in [None, *args.n0]:
            pred = {}
            for frame, detections, camera in items:
                s = 1.0 if n0 is None else frame_scale(detections, args.camera_height, n0)
                pred[frame] = to_kitti_objects(along_rays(detections, camera.P, s), classes)
            name = "none" if n0 is None else f"n0 {n0:g}"
            print(f"    {name:8s} {car_cells(evaluate_kitti(gt, pred, frames))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
