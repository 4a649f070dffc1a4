"""Where a model's 3D error comes from: each part of its boxes replaced by the truth in turn.

    python -m bench.error_budget --data data/kitti_synth_v2 --split val \
        [--model models/weights/monopair_lite_int8.onnx] [--limit N] [--exact-int8 auto|on|off] \
        [--json out.json]

For every Car detection at or above ``--score`` that matches a label (same class, 2D IoU >=
0.5, ``monopair.calibrate.match``), refinement off, rendered frames at their own depth scale:

1. **Oracle table**: the share of those cars whose box reaches 3D IoU 0.5 / 0.7 and BEV IoU 0.5
   with the label as predicted, and with one part at a time taken from the label instead:
   the depth z, the projected 3D centre (u, v), the dimensions, the yaw (the observation
   angle alpha as the label has it), depth and centre together, and everything but depth.
   The part whose oracle raises the shares most is the one that holds the 3D AP back.
2. **Depth table** by labelled distance: the network's median |z error| and bias, its sigma_z
   coverage at 1 sigma, and beside it the depth the box's own 2D height gives with the
   predicted dimensions and yaw (``box_height_depth``): how far it is from the truth and how
   its error correlates with the network's (a second depth cue is only worth fusing when it
   is about as good and its errors are independent).
3. **Refinement table**: the same cars the pair refinement moved (refinement on, the model's
   solve and pair threshold), before and after: their share at 3D IoU 0.5 / 0.7 and median
   |z error|, and the share whose depth error it lowered; then the same solve with an oracle
   pair head (``label_pairs``: the labels' k^v, with the head's sigma^k and with 0.1 m): how
   much a better pair head could give with these unaries.
4. **Pair table**: for the decoded pairs of two matched cars, each axis of k^v (eq. 5, in the
   pair's local frame) as the pair head reads it and as the difference of the two cars' own
   decoded centres gives it, against the labels' k^v. The refinement can only gain where
   the head knows the pair's geometry better than the two objects do apart.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from kitti.dataset import KittiDataset
from kitti.io import KittiObject
from kitti.iou import bev_and_3d_iou
from models import geometry
from models.cpu import cpu_facts
from models.runtime import DEFAULT_MODEL, RuntimeOptions
from models.types import Detections, PairConstraints
from monopair.calibrate import label_centres, match
from monopair.images import decode_image
from monopair.pipeline import RENDERED_DEPTH_SCALE, Detector, PipelineOptions

from .environment import EXACT_INT8_CHOICES, add_exact_int8_argument, library_versions

ORACLES = ("predicted", "depth", "centre_uv", "dimensions", "yaw", "depth+centre_uv",
           "all_but_depth")  # fmt: skip
DEPTH_BINS = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 80.0)
# the refinement again with an oracle pair head (``label_pairs``): its sigma^k (m; None: the
# head's own) per variant
LABEL_PAIR_SIGMAS = {"label_kv_head_sigma": None, "label_kv_sigma_0.1m": 0.1}


def box_height_depth(
    P: NDArray,
    center_uv: NDArray,
    dims: NDArray,
    alpha: NDArray,
    box_height: NDArray,
    depth: NDArray,
    image_size: tuple[int, int],
    iterations: int = 8,
) -> NDArray[np.float64]:
    """The depth at which the 3D box (``dims``, observation angle ``alpha``, centre on the ray
    of ``center_uv``) projects to a 2D box ``box_height`` pixels tall inside an image of
    ``image_size`` (w, h; boxes are clipped to it, as KITTI's are), from ``depth`` by fixed
    point (the projected height falls about as 1 / z), clipped to 0.5-200 m."""
    z = np.asarray(depth, dtype=np.float64).copy()
    for _ in range(iterations):
        centre = geometry.backproject(P, center_uv[:, 0], center_uv[:, 1], z)
        yaw = geometry.alpha_to_rotation_y(alpha, centre[:, 0], centre[:, 2])
        corners = geometry.box_corners(dims, geometry.center_to_bottom(centre, dims[:, 0]), yaw)
        box, _ = geometry.projected_box_2d(P, corners, image_size)
        z = np.clip(z * (box[:, 3] - box[:, 1]) / box_height, 0.5, 200.0)
    return z


def oracle_ious(
    detections: Detections, labels: list[KittiObject], P: NDArray
) -> dict[str, NDArray[np.float64]]:
    """(n, 2) 3D and BEV IoU with its label of each detection (all matched, ``labels[n]``)
    as predicted and under each oracle of ``ORACLES``."""
    truth_loc = np.array([g.location for g in labels], dtype=np.float64).reshape(-1, 3)
    truth_dims = np.array([g.dims for g in labels], dtype=np.float64).reshape(-1, 3)
    truth_yaw = np.array([g.rotation_y for g in labels], dtype=np.float64)
    truth_centre = label_centres(labels)
    truth_uv, _ = geometry.project(P, truth_centre)
    truth_alpha = geometry.rotation_y_to_alpha(truth_yaw, truth_centre[:, 0], truth_centre[:, 2])
    d = detections
    parts = {  # (centre uv, depth, dims, alpha)
        "predicted": (d.center_uv, d.depth, d.dims, d.alpha),
        "depth": (d.center_uv, truth_centre[:, 2], d.dims, d.alpha),
        "centre_uv": (truth_uv, d.depth, d.dims, d.alpha),
        "dimensions": (d.center_uv, d.depth, truth_dims, d.alpha),
        "yaw": (d.center_uv, d.depth, d.dims, truth_alpha),
        "depth+centre_uv": (truth_uv, truth_centre[:, 2], d.dims, d.alpha),
        "all_but_depth": (truth_uv, d.depth, truth_dims, truth_alpha),
    }
    out = {}
    for name, (uv, z, dims, alpha) in parts.items():
        centre = geometry.backproject(P, uv[:, 0], uv[:, 1], z)
        yaw = geometry.alpha_to_rotation_y(alpha, centre[:, 0], centre[:, 2])
        location = geometry.center_to_bottom(centre, dims[:, 0])
        bev, iou3d = bev_and_3d_iou(location, dims, yaw, truth_loc, truth_dims, truth_yaw)
        out[name] = np.stack([iou3d, bev], axis=1)
    return out


def matched_cars(
    detections: Detections, found: NDArray, labels: list[KittiObject], score: float
) -> tuple[NDArray[np.int64], list[KittiObject]]:
    """The indices of the Car detections at or above ``score`` that ``found`` (``match``)
    gives a label, and those labels."""
    keep = np.flatnonzero((found >= 0) & (detections.cls == 0) & (detections.score >= score))
    return keep, [labels[g] for g in found[keep]]


def frame_rows(
    cars: Detections, labels: list[KittiObject], P: NDArray, image_size: tuple[int, int]
) -> tuple[dict[str, NDArray], NDArray]:
    """Oracle IoUs and depth rows (truth z, network z, sigma_z, box-height z; box-height z
    NaN where the box touches the top or bottom of the image) of matched detections
    ``cars`` (``labels[n]`` is the label of car n)."""
    if not len(cars):
        return {name: np.zeros((0, 2)) for name in ORACLES}, np.zeros((0, 4))
    ious = oracle_ious(cars, labels, P)
    height = cars.bbox[:, 3] - cars.bbox[:, 1]
    box_z = box_height_depth(P, cars.center_uv, cars.dims, cars.alpha, height, cars.depth,
                             image_size)  # fmt: skip
    cut = (cars.bbox[:, 1] <= 1.0) | (cars.bbox[:, 3] >= image_size[1] - 2.0)
    box_z[cut | (height <= 1.0)] = np.nan
    truth_z = label_centres(labels)[:, 2]
    return ious, np.stack([truth_z, cars.depth, cars.sigma_depth, box_z], axis=1)


def refinement_rows(
    before: Detections, after: Detections, labels: list[KittiObject], P: NDArray
) -> NDArray:
    """(3D IoU before, after, |z error| before, after) of the matched detections ``before``
    (``labels[n]`` is car n's) that the refinement moved (``after``: the same cars refined)."""
    moved = np.flatnonzero(after.refined)
    if moved.size == 0:
        return np.zeros((0, 4))
    matched = [labels[n] for n in moved]
    truth_z = label_centres(matched)[:, 2]
    cars = (before.select(moved), after.select(moved))
    iou = [oracle_ious(d, matched, P)["predicted"][:, 0] for d in cars]
    return np.stack([*iou, *(np.abs(d.depth - truth_z) for d in cars)], axis=1)


def matched_pairs(detections: Detections, pairs: PairConstraints, found: NDArray) -> NDArray:
    """Mask of the decoded pairs whose two members ``found`` (``match``) gives two different
    labels, both detected as Car."""
    i, j = pairs.i, pairs.j
    both = (found[i] >= 0) & (found[j] >= 0) & (found[i] != found[j])
    return both & (detections.cls[i] == 0) & (detections.cls[j] == 0)


def label_pairs(
    detections: Detections,
    pairs: PairConstraints,
    found: NDArray,
    labels: list[KittiObject],
    sigma: float | None = None,
) -> PairConstraints:
    """``pairs`` with the labels' k^v (eq. 3) wherever both members match a Car label
    (``matched_pairs``), and there sigma^k ``sigma`` m on every axis (None: the head's): the
    pair head an oracle would be. Other pairs keep the head's reading."""
    both = matched_pairs(detections, pairs, found)
    if not both.any():
        return pairs
    truth = label_centres(labels)
    i, j = pairs.i[both], pairs.j[both]
    distance, spread = pairs.distance.copy(), pairs.sigma.copy()
    distance[both] = geometry.pair_distance(truth[found[i]], truth[found[j]])
    if sigma is not None:
        spread[both] = sigma
    return replace(pairs, distance=distance, sigma=spread)


def pair_rows(
    detections: Detections, pairs: PairConstraints, found: NDArray, labels: list[KittiObject]
) -> NDArray:
    """(k^v truth, k^v from the two decoded centres, k^v of the pair head), 3 axes each, of
    the decoded pairs whose two members ``found`` (``match``) gives two different Car labels."""
    both = matched_pairs(detections, pairs, found)
    if not both.any():
        return np.zeros((0, 9))
    i, j, centre = pairs.i[both], pairs.j[both], detections.center
    truth = label_pairs(detections, pairs, found, labels).distance[both]
    own = geometry.pair_distance(centre[i], centre[j])
    return np.concatenate([truth, own, pairs.distance[both]], axis=1)


def pair_table(rows: NDArray) -> dict[str, dict[str, float]]:
    """Per axis of k^v: median |error| of the pair head and of the two centres' difference,
    the share of pairs where the head is closer, and the correlation of the two errors."""
    if len(rows) < 2:
        return {}
    out = {}
    for a, axis in enumerate("xyz"):
        truth, own, head = rows[:, a], rows[:, 3 + a], rows[:, 6 + a]
        out[axis] = {
            "pairs": len(rows),
            "head_median_abs_m": float(np.median(np.abs(head - truth))),
            "centres_median_abs_m": float(np.median(np.abs(own - truth))),
            "head_closer": float(np.mean(np.abs(head - truth) < np.abs(own - truth))),
            "error_correlation": float(np.corrcoef(head - truth, own - truth)[0, 1]),
        }
    return out


def refinement_table(rows: NDArray) -> dict[str, float | int]:
    """The refined cars' shares at 3D IoU 0.5 / 0.7 and median |z error|, before and after."""
    if not len(rows):
        return {"cars": 0}
    before, after, err_before, err_after = rows.T
    return {
        "cars": len(rows),
        "3d@0.5_before": float(np.mean(before >= 0.5)),
        "3d@0.5_after": float(np.mean(after >= 0.5)),
        "3d@0.7_before": float(np.mean(before >= 0.7)),
        "3d@0.7_after": float(np.mean(after >= 0.7)),
        "median_abs_z_before_m": float(np.median(err_before)),
        "median_abs_z_after_m": float(np.median(err_after)),
        "z_error_lowered": float(np.mean(err_after < err_before)),
    }


def oracle_table(ious: dict[str, NDArray]) -> dict[str, dict[str, float]]:
    """Share of cars at 3D IoU >= 0.5 and 0.7 and BEV IoU >= 0.5, per oracle."""
    return {
        name: {
            "3d@0.5": float(np.mean(v[:, 0] >= 0.5)) if len(v) else float("nan"),
            "3d@0.7": float(np.mean(v[:, 0] >= 0.7)) if len(v) else float("nan"),
            "bev@0.5": float(np.mean(v[:, 1] >= 0.5)) if len(v) else float("nan"),
        }
        for name, v in ious.items()
    }


def depth_table(rows: NDArray) -> list[dict[str, float]]:
    """Per labelled-distance bin: the network's and the box height's depth errors."""
    truth, net, sigma, box = rows.T if len(rows) else np.zeros((4, 0))
    out = []
    for lo, hi in zip(DEPTH_BINS[:-1], DEPTH_BINS[1:], strict=True):
        s = (truth >= lo) & (truth < hi)
        b = s & np.isfinite(box)
        if not s.any():
            continue
        entry = {
            "from_m": lo,
            "to_m": hi,
            "cars": int(s.sum()),
            "network_median_abs_m": float(np.median(np.abs(net[s] - truth[s]))),
            "network_median_bias_m": float(np.median(net[s] - truth[s])),
            "sigma_z_coverage_1sigma": float(np.mean(np.abs(net[s] - truth[s]) <= sigma[s])),
        }
        if b.sum() >= 2:
            entry |= {
                "box_height_median_abs_m": float(np.median(np.abs(box[b] - truth[b]))),
                "box_height_median_bias_m": float(np.median(box[b] - truth[b])),
                "error_correlation": float(np.corrcoef(net[b] - truth[b], box[b] - truth[b])[0, 1]),
            }
        out.append(entry)
    return out


def print_tables(
    oracles: dict[str, dict[str, float]],
    depth: list[dict],
    refined: dict,
    label_refined: dict[str, dict],
    pairs: dict[str, dict[str, float]],
    cars: int,
) -> None:
    print(f"{cars} matched cars; share of them at or above each IoU")
    print("| oracle (from the label) | 3D@0.5 | 3D@0.7 | BEV@0.5 |\n|---|---|---|---|")
    for name, v in oracles.items():
        print(f"| {name} | {v['3d@0.5']:.3f} | {v['3d@0.7']:.3f} | {v['bev@0.5']:.3f} |")
    print("\n| z (m) | cars | network |err| / bias | sigma_z 1-sigma coverage "
          "| box-height |err| / bias | error correlation |\n|---|---|---|---|---|---|")  # fmt: skip
    for e in depth:
        box = (
            f"{e['box_height_median_abs_m']:.2f} / {e['box_height_median_bias_m']:+.2f} | "
            f"{e['error_correlation']:.2f}"
            if "box_height_median_abs_m" in e
            else "- | -"
        )
        print(
            f"| {e['from_m']:.0f}-{e['to_m']:.0f} | {e['cars']} | "
            f"{e['network_median_abs_m']:.2f} / {e['network_median_bias_m']:+.2f} | "
            f"{e['sigma_z_coverage_1sigma']:.3f} | {box} |"
        )
    if refined["cars"]:
        print(f"\nRefined by the pair graph: {refined['cars']} of these cars\n"
              "| pair head | 3D@0.5 | 3D@0.7 | median abs z error (m) | z error lowered |\n"
              "|---|---|---|---|---|")  # fmt: skip
        heads = {"the network's": refined} | label_refined
        for name, e in heads.items():
            if e["cars"]:
                print(
                    f"| {name} | {e['3d@0.5_before']:.3f} -> {e['3d@0.5_after']:.3f} | "
                    f"{e['3d@0.7_before']:.3f} -> {e['3d@0.7_after']:.3f} | "
                    f"{e['median_abs_z_before_m']:.2f} -> {e['median_abs_z_after_m']:.2f} | "
                    f"{e['z_error_lowered']:.1%} |"
                )
    if pairs:
        n = pairs["x"]["pairs"]
        print(f"\n| k^v axis ({n} pairs of matched cars) | pair head median abs err (m) "
              "| the two centres' difference | head closer | error correlation |\n"
              "|---|---|---|---|---|")  # fmt: skip
        for axis, e in pairs.items():
            print(
                f"| {axis} | {e['head_median_abs_m']:.3f} | {e['centres_median_abs_m']:.3f} | "
                f"{e['head_closer']:.1%} | {e['error_correlation']:.2f} |"
            )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    parser.add_argument("--data", type=Path, required=True, help="labelled KITTI-layout root")
    parser.add_argument("--split", default="val")
    parser.add_argument("--limit", type=int)
    parser.add_argument("--score", type=float, default=0.2, help="cars at or above this score")
    parser.add_argument("--depth-scale", type=float, default=RENDERED_DEPTH_SCALE,
                        help="1 for renderings (default); the model's own for photographs")  # fmt: skip
    add_exact_int8_argument(parser)
    parser.add_argument("--json", type=Path, help="write the tables here")
    args = parser.parse_args(argv)
    detector = Detector(args.model, RuntimeOptions(exact_int8=EXACT_INT8_CHOICES[args.exact_int8]))
    ds = KittiDataset(args.data)
    frames = ds.frames(args.split)[: args.limit]
    options = PipelineOptions(
        score_threshold=args.score, refine=False, depth_scale=args.depth_scale
    )
    ious: dict[str, list[NDArray]] = {name: [] for name in ORACLES}
    rows, paired = [], []
    moved: dict[str, list[NDArray]] = {name: [] for name in ("served", *LABEL_PAIR_SIGMAS)}
    for frame in tqdm(frames, desc="frames", unit="frame"):
        image = decode_image(ds.image_path(frame).read_bytes())
        calib, labels = ds.calib(frame).camera, ds.label(frame)
        size = (image.shape[1], image.shape[0])
        outputs, affine = detector.infer(image)
        result = detector.postprocess(outputs, affine, size, calib, options)
        found = match(result.detections, labels, detector.classes)
        keep, matched = matched_cars(result.detections, found, labels, args.score)
        cars = result.detections.select(keep)
        frame_ious, frame_depth = frame_rows(cars, matched, calib.P, size)
        for name in ORACLES:
            ious[name].append(frame_ious[name])
        rows.append(frame_depth)
        paired.append(pair_rows(result.detections, result.pairs, found, labels))
        if detector.refines(replace(options, refine=True)):  # the served solve, then oracles
            solves = [("served", result.pairs)] + [
                (name, label_pairs(result.detections, result.pairs, found, labels, sigma))
                for name, sigma in LABEL_PAIR_SIGMAS.items()
            ]
            for name, pairs in solves:
                refined, _ = detector.refine(result.detections, pairs, calib)
                moved[name].append(refinement_rows(cars, refined.select(keep), matched, calib.P))
    joined = {name: np.concatenate(v) for name, v in ious.items()}
    oracles, depth = oracle_table(joined), depth_table(np.concatenate(rows))
    solved = {
        name: refinement_table(np.concatenate(v) if v else np.zeros((0, 4)))
        for name, v in moved.items()
    }
    refinement = solved.pop("served")  # what is left: the oracle pair heads
    pair_errors = pair_table(np.concatenate(paired))
    print_tables(oracles, depth, refinement, solved, pair_errors, len(joined["predicted"]))
    if args.json:
        report = {
            "model": args.model.name,  # a file name and its hash: no machine's folders
            "model_sha256": detector.model.info.sha256,
            "data": str(args.data),
            "split": str(args.split),
            "frames": len(frames),
            "score": args.score,
            "depth_scale": args.depth_scale,
            "exact_int8": detector.model.exact_int8,  # as the session ran
            "cars": len(joined["predicted"]),
            "oracles": oracles,
            "depth": depth,
            "refinement": refinement,
            "refinement_label_pairs": solved,
            "pairs": pair_errors,
            "libraries": library_versions(),
            "cpu": cpu_facts(),
        }
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
