"""``monopair calibrate MODEL.onnx --data ROOT``: calibrate the uncertainties and decide the
refinement default and the score's depth confidence and NMS, measured, and record them in the
model's ONNX metadata.

1. On calibration frames (``--train-split``; ``scripts/build_model.sh`` uses one half of
   val, ``configs/splits/val_calib.txt``, and measures on the other: the network has fitted
   its train frames, so scales fitted there are over-confident elsewhere), detections are
   matched to labels (same class, 2D IoU >= 0.5) and the network's errors divided by its
   sigmas: depth |z~ - z| / sigma_z, projected centre |uv~ - uv| / sigma_uv, pair distance
   |k~ - k| / sigma^k per axis. Each sigma's scale is the 68.27% quantile of its ratios, so
   1 scaled sigma covers 68% of the errors.
2. With those scales, the refined objects' posterior location sigma gets its own scale the
   same way (calibration frames again).
3. On val frames (held out from step 1): coverage at 1/2/3 sigma of every calibrated sigma,
   and Car AP40 with the refinement off and on. The refinement becomes the default only if
   it raised the sum of the moderate and hard BEV/3D @0.5/0.7 cells; every cell's change is
   recorded.

Then the score's depth confidence is chosen on the calibration frames: the detector's score
becomes the heatmap peak x exp(-c sigma_z / z_ref) (``DecodeConfig.depth_confidence``), so
that detections whose depth the network is unsure of rank lower; z_ref is the object's own
depth (the relative error) or a fixed 20 m (the absolute error, ``depth_reference``), and
(c, z_ref) is the candidate of ``DEPTH_CONFIDENCES`` (c 0: the heatmap alone) with the
largest moderate+hard Car AP there (BEV/3D and 2D, refinement off). Under it, the class-wise
2D NMS IoU (``DecodeConfig.nms_iou``) is chosen the same way from ``NMS_IOUS`` (None: the 3x3
peak rule alone): at low thresholds one car can give two peaks. Both are measured on the val
frames, against the paper's score (heatmap alone, no NMS) and the NMS against none. The score
threshold recommended to the service is the one that keeps the Car recall that a heatmap
threshold of 0.3 had on the calibration frames (the depth confidence lowers every score, so
0.3 would now find fewer cars).

Before steps 2-3 the solve is chosen on the calibration frames: each ``solver.Weighting``
(the paper's 1/sigma, inverse variance) times each discount of sigma^k in the solve
(``PAIR_SIGMA_FACTORS`` on all three axes of k^v, or with its y axis left out; the pair
head's errors are correlated with the detections' own, so its constraint is worth less than
independent sigmas say). The model records the one with
the largest gain there, and the refinement uses it; steps 2-3 are measured with it. Solves
and verdict pair only the detections at or above the recommended score threshold
(``paired_above``), as the model then records (``pair_score_threshold``) and the detector does.

Metadata written: ``monopair.sigma_scale`` (``SigmaScale`` JSON), ``monopair.refinement``
(``{"default": bool, "weighting": str, "pair_sigma_factor": [x, y, z],
"pair_score_threshold": t, "delta": {...},
"frames": N, ...}``), ``monopair.scoring`` (``{"depth_confidence": c, "depth_reference":
z_ref or null, "nms_iou": iou, "score_threshold": t, "delta": {...}, "nms_delta": {...},
...}``), ``monopair.calibration`` (coverage report). Needs the ``onnx`` package (train
extra) to rewrite the file.

``--refinement-only`` keeps all of that and measures step 3's refinement verdict again with the
given file's outputs (``remeasure_refinement``): ``scripts/build_model.sh`` runs it on the int8
file, whose outputs differ from the fp32 file's the calibration was fitted on.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from kitti.dataset import KittiDataset
from kitti.evaluate import OVERLAPS, evaluate_kitti
from kitti.io import KittiObject
from kitti.iou import box2d_overlap_matrix
from models import geometry
from models.decode import SigmaScale
from models.runtime import METADATA_PREFIX
from models.types import Calibration, Detections, PairConstraints, sigma_per_axis
from solver import Weighting

from .images import decode_image
from .pipeline import (
    RENDERED_DEPTH_SCALE,
    DetectionResult,
    Detector,
    PipelineOptions,
    to_kitti_objects,
)

ONE_SIGMA = 0.6827
SHARES = ("1sigma", "2sigma", "3sigma")  # the coverage keys
CELLS = (("loose", "bev"), ("loose", "3d"), ("strict", "bev"), ("strict", "3d"))  # @0.5, @0.7


@dataclass
class Ratios:
    """|error| / sigma samples per calibrated quantity."""

    depth: list[float] = field(default_factory=list)
    offset_3d: list[float] = field(default_factory=list)
    pair: list[list[float]] = field(default_factory=list)  # (n, 3)
    location: list[list[float]] = field(default_factory=list)  # (n, 3) refined objects

    def coverage(self) -> dict[str, dict[str, float | int | None]]:
        """Share of samples within 1, 2, 3 sigma, per quantity (pair and location per axis)."""
        out: dict[str, dict[str, float | int | None]] = {}
        series = {"sigma_z": np.asarray(self.depth), "sigma_uv": np.asarray(self.offset_3d)}
        for name, values in (("sigma_k", self.pair), ("location_sigma", self.location)):
            arr = np.asarray(values).reshape(-1, 3)
            for a, axis in enumerate("xyz"):
                series[f"{name}_{axis}"] = arr[:, a]
        for name, r in series.items():
            out[name] = {"n": int(r.size)} | {
                f"{k}sigma": float(np.mean(r <= k)) if r.size else None for k in (1, 2, 3)
            }
        return out


def match(detections: Detections, labels: list[KittiObject], classes: tuple[str, ...]) -> NDArray:
    """For each detection the index of its label (same class, 2D IoU >= 0.5, greedy by
    score), or -1."""
    out = np.full(len(detections), -1, dtype=np.int64)
    if not labels or not len(detections):
        return out
    gt_boxes = np.array([g.bbox for g in labels], dtype=np.float64)
    gt_cls = np.array([classes.index(g.type) if g.type in classes else -1 for g in labels])
    iou = box2d_overlap_matrix(detections.bbox, gt_boxes)
    iou[detections.cls[:, None] != gt_cls[None, :]] = 0.0
    taken = np.zeros(len(labels), dtype=bool)
    for d in np.argsort(-detections.score, kind="stable"):
        row = np.where(taken, 0.0, iou[d])
        g = int(np.argmax(row))
        if row[g] >= 0.5:
            out[d], taken[g] = g, True
    return out


def label_centres(labels: list[KittiObject]) -> NDArray:
    """The labels' 3D box centres (n, 3), camera frame."""
    loc = np.array([g.location for g in labels], dtype=np.float64).reshape(-1, 3)
    h = np.array([g.dims[0] for g in labels], dtype=np.float64)
    return geometry.bottom_to_center(loc, h)


def collect(
    result: DetectionResult,
    labels: list[KittiObject],
    calib: Calibration,
    classes: tuple[str, ...],
    ratios: Ratios,
) -> None:
    """Add one frame's |error| / sigma samples (location only for refined objects)."""
    det, pairs = result.detections, result.pairs
    gi = match(det, labels, classes)
    ok = np.flatnonzero(gi >= 0)
    if ok.size == 0:
        return
    centre = label_centres(labels)
    truth_uv, _ = geometry.project(calib.P, centre)
    g = gi[ok]
    ratios.depth += list(np.abs(det.depth[ok] - centre[g, 2]) / det.sigma_depth[ok])
    uv_err = np.abs(det.center_uv[ok] - truth_uv[g]) / det.sigma_uv[ok, None]
    ratios.offset_3d += list(uv_err.reshape(-1))
    refined = ok[det.refined[ok]]
    if refined.size:
        err = np.abs(det.center[refined] - centre[gi[refined]]) / det.sigma_location[refined]
        ratios.location += err.tolist()
    _collect_pairs(pairs, gi, centre, ratios)


def _collect_pairs(pairs: PairConstraints, gi: NDArray, centre: NDArray, ratios: Ratios) -> None:
    if not len(pairs):
        return
    both = (gi[pairs.i] >= 0) & (gi[pairs.j] >= 0) & (gi[pairs.i] != gi[pairs.j])
    if not both.any():
        return
    truth = geometry.pair_distance(centre[gi[pairs.i[both]]], centre[gi[pairs.j[both]]])
    sigma = sigma_per_axis(pairs.sigma, len(pairs))[both]
    ratios.pair += (np.abs(pairs.distance[both] - truth) / sigma).tolist()


def _quantile(
    values: list[float] | list[list[float]] | NDArray, axis: int | None = None
) -> NDArray:
    """The 68.27% quantile (per column with ``axis=0``); ones when there are no samples."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        return np.ones(3 if axis is not None else ())
    return np.asarray(np.quantile(arr, ONE_SIGMA, axis=axis))


class Frames:
    """Network outputs of a split's frames, computed once and decoded many times."""

    def __init__(self, detector: Detector, ds: KittiDataset, frames: list[str], desc: str) -> None:
        self.detector, self.ds, self.frames = detector, ds, frames
        self.items = []
        for frame in tqdm(frames, desc=desc, unit="frame"):
            image = decode_image(ds.image_path(frame).read_bytes())
            outputs, affine = detector.infer(image)
            calib = ds.calib(frame).camera
            self.items.append((frame, outputs, affine, (image.shape[1], image.shape[0]), calib))

    def results(self, options: PipelineOptions):
        for frame, outputs, affine, size, calib in self.items:
            result = self.detector.postprocess(outputs, affine, size, calib, options)
            yield frame, result, calib


def fit_scales(train: Frames, options: PipelineOptions) -> tuple[SigmaScale, Ratios]:
    """Step 1: the network sigmas' scales from calibration frames (location scale 1), and the
    raw ratios they come from."""
    detector, classes = train.detector, train.detector.classes
    set_scale(detector, SigmaScale())
    raw = Ratios()
    for frame, result, calib in train.results(replace(options, refine=False)):
        collect(result, train.ds.label(frame), calib, classes, raw)
    pair = _quantile(raw.pair, axis=0) if raw.pair else np.ones(3)
    scale = SigmaScale(
        depth=float(_quantile(raw.depth)),
        offset_3d=float(_quantile(raw.offset_3d)),
        pair=tuple(float(v) for v in pair),  # type: ignore[arg-type]
    )
    return scale, raw


def fit_location_scale(train: Frames, options: PipelineOptions, scale: SigmaScale) -> SigmaScale:
    """Step 2: ``scale`` plus the refined objects' posterior location scale per axis, under
    the detector's current refine options."""
    set_scale(train.detector, replace(scale, location=(1.0, 1.0, 1.0)))
    posterior = Ratios()
    for frame, result, calib in train.results(replace(options, refine=True)):
        collect(result, train.ds.label(frame), calib, train.detector.classes, posterior)
    x, y, z = (float(v) for v in _quantile(posterior.location, axis=0))
    return replace(scale, location=(x, y, z))


def set_scale(detector: Detector, scale: SigmaScale) -> None:
    detector.model.info.sigma_scale = scale


def evaluate_val(
    val: Frames, options: PipelineOptions, refine: bool, ratios: Ratios | None = None
) -> dict:
    """Step 3: the KITTI report of val with the refinement ``refine``; with ``ratios``, the
    coverage samples too (scales as the detector has them)."""
    ds, classes = val.ds, val.detector.classes
    preds: dict[str, list[KittiObject]] = {}
    for frame, result, calib in val.results(replace(options, refine=refine)):
        if ratios is not None:
            collect(result, ds.label(frame), calib, classes, ratios)
        preds[frame] = to_kitti_objects(result.detections, classes)
    gt = {f: ds.label(f) for f in val.frames}
    return evaluate_kitti(gt, preds, val.frames)


def ap_change(before: dict, after: dict) -> tuple[dict[str, dict[str, list[float]]], float]:
    """Per-class, per-cell AP changes (after - before) of the BEV/3D @0.5/0.7 cells, and their
    Car moderate + hard sum (the criterion of every choice here)."""
    delta: dict[str, dict[str, list[float]]] = {}
    for cls in before:
        delta[cls] = {}
        for setting, metric in CELLS:
            iou = OVERLAPS[setting][cls][1 if metric == "bev" else 2]  # (bbox, bev, 3d)
            was, now = before[cls][setting][metric]["AP40"], after[cls][setting][metric]["AP40"]
            delta[cls][f"{metric}@{iou:g}"] = [
                round(b - a, 3) for a, b in zip(was, now, strict=True)
            ]
    return delta, round(sum(sum(v[1:]) for v in delta["Car"].values()), 3)


def refinement_verdict(reports: dict, frames: int) -> dict:
    """Per-class, per-cell AP changes (on - off) and the default they imply (Car, the sum of
    the moderate and hard BEV/3D @0.5/0.7 cells)."""
    delta, car_gain = ap_change(reports["off"], reports["on"])
    return {"default": bool(car_gain > 0), "car_gain_sum": car_gain, "delta": delta,
            "frames": frames}  # fmt: skip


# candidates for (DecodeConfig.depth_confidence, DecodeConfig.depth_reference): the heatmap
# score alone (the paper's), the relative depth error's c (reference None: the object's own
# depth) and the absolute error's, against 20 m (stage 13, held-out val: absolute c 5 +6 BEV/3D
# and -3.3 2D@0.7 against relative c 10)
DEPTH_CONFIDENCES = (
    (0.0, None), (5.0, None), (10.0, None), (20.0, None), (40.0, None),
    (2.5, 20.0), (5.0, 20.0), (10.0, 20.0),
)  # fmt: skip
# candidates for DecodeConfig.nms_iou (None: the 3x3 peak rule alone, the paper's)
NMS_IOUS = (None, 0.8, 0.7, 0.6, 0.5)
# the cells the score's settings are chosen by: the refinement's, plus Car 2D@0.7 (the score
# ranks the 2D boxes too)
SCORE_CELLS = (*CELLS, ("strict", "bbox"))


def depth_score(confidence: float, reference: float | None) -> dict[str, float | None]:
    """The scoring entries of one ``DEPTH_CONFIDENCES`` candidate."""
    return {"depth_confidence": confidence, "depth_reference": reference}


def setting_name(entries: dict[str, float | None]) -> str:
    """How a candidate is named in the recorded sums: ``none``/``0.7`` (NMS), ``10`` (relative
    depth confidence), ``5@20m`` (absolute, against 20 m)."""
    value = next(iter(entries.values()))
    name = "none" if value is None else f"{value:g}"
    reference = entries.get("depth_reference")
    return name if reference is None else f"{name}@{reference:g}m"


def set_scoring(detector: Detector, **entries: float | None) -> None:
    """Put score settings (``depth_confidence``, ``depth_reference``, ``nms_iou``) in force, the
    others kept."""
    info = detector.model.info
    info.scoring = info.scoring | entries


def choose_score_setting(
    train: Frames, options: PipelineOptions, candidates: list[dict[str, float | None]]
) -> tuple[dict[str, float | None], dict[str, float]]:
    """Of ``candidates`` (scoring entries), the one whose detections of the calibration frames
    score best: the largest sum of the moderate+hard ``SCORE_CELLS``, refinement off. Left in
    force; also every candidate's sum, by ``setting_name``."""
    sums = []
    for entries in candidates:
        set_scoring(train.detector, **entries)
        report = evaluate_val(train, options, refine=False)
        sums.append(sum(sum(report["Car"][st][m]["AP40"][1:]) for st, m in SCORE_CELLS))
    best = candidates[int(np.argmax(sums))]  # ties: the first, the paper's
    set_scoring(train.detector, **best)
    return best, {
        setting_name(e): round(total, 3) for e, total in zip(candidates, sums, strict=True)
    }


# the heatmap score threshold the service used before the depth confidence (CenterNet's 0.3):
# the recommended threshold keeps its Car recall on the calibration frames
HEATMAP_THRESHOLD = 0.3


def matched_car_scores(frames: Frames, options: PipelineOptions) -> NDArray:
    """Scores of the Car detections matched to a label (refinement off); the labels found at
    threshold t are the scores >= t (greedy matching in score order keeps its matches when
    lower-scoring detections are dropped)."""
    classes = frames.detector.classes
    car = classes.index("Car")
    scores: list[float] = []
    for frame, result, _ in frames.results(replace(options, refine=False)):
        det = result.detections
        gi = match(det, frames.ds.label(frame), classes)
        scores += det.score[(gi >= 0) & (det.cls == car)].tolist()
    return np.sort(np.asarray(scores))[::-1]


def recommended_threshold(
    train: Frames, options: PipelineOptions, chosen: dict[str, float | None]
) -> dict:
    """The score threshold that keeps the Car recall heatmap >= ``HEATMAP_THRESHOLD`` had on
    the calibration frames, under the depth score ``chosen`` (``depth_score`` entries; rounded
    down to 0.01, at least ``options.score_threshold``); leaves ``chosen`` in force."""
    set_scoring(train.detector, **depth_score(0.0, None))
    kept = int(np.sum(matched_car_scores(train, options) >= HEATMAP_THRESHOLD))
    set_scoring(train.detector, **chosen)
    scores = matched_car_scores(train, options)
    floor = float(options.score_threshold or 0.0)
    threshold = (
        HEATMAP_THRESHOLD if kept == 0 or not len(scores) else scores[min(kept, len(scores)) - 1]
    )
    threshold = max(floor, np.floor(threshold * 100) / 100)
    return {"score_threshold": float(threshold), "cars_found_at_heatmap_threshold": kept,
            "heatmap_threshold": HEATMAP_THRESHOLD}  # fmt: skip


def scoring_record(
    val: Frames, options: PipelineOptions, chosen: dict, sums: dict
) -> tuple[dict, dict]:
    """``monopair.scoring``: the ``chosen`` settings (depth confidence and reference, NMS IoU),
    the sums they were chosen by, and on the held-out frames the AP change of both against the
    paper's score (the heatmap alone, no NMS) and of the NMS alone (BEV/3D cells, plus Car
    2D@0.7); and the held-out report with them (refinement off). Leaves ``chosen`` in force."""
    reports = {}
    chosen_depth = depth_score(chosen["depth_confidence"], chosen["depth_reference"])
    for name, depth, nms in (
        ("paper", depth_score(0.0, None), None),
        ("no_nms", chosen_depth, None),
        ("chosen", chosen_depth, chosen["nms_iou"]),
    ):
        set_scoring(val.detector, **depth, nms_iou=nms)
        reports[name] = evaluate_val(val, options, refine=False)
    record = dict(chosen)
    for key, before in (("delta", "paper"), ("nms_delta", "no_nms")):
        delta, car_gain = ap_change(reports[before], reports["chosen"])
        was, now = (
            r["Car"]["strict"]["bbox"]["AP40"] for r in (reports[before], reports["chosen"])
        )
        delta["Car"]["bbox@0.7"] = [round(b - a, 3) for a, b in zip(was, now, strict=True)]
        record[key] = delta
        record[key.replace("delta", "car_gain_sum")] = car_gain
    record |= {"car_sum_by_setting_on_calibration_frames": sums, "frames": len(val.frames)}
    return record, reports["chosen"]


def write_metadata(path: Path, out: Path, entries: dict[str, str]) -> None:
    import onnx

    proto = onnx.load(str(path))
    keep = [p for p in proto.metadata_props if p.key not in entries]
    del proto.metadata_props[:]
    proto.metadata_props.extend(keep)
    for key, value in entries.items():
        item = proto.metadata_props.add()
        item.key, item.value = key, value
    onnx.save(proto, str(out))


# candidates for RefineOptions.pair_sigma_factor (1: the paper's objective), each on all three
# axes of k^v and with y left out in effect (x Y_LEFT_OUT: weight <= 1e-3 of the pair's)
PAIR_SIGMA_FACTORS = (1.0, 2.0, 4.0, 8.0)
Y_LEFT_OUT = 1000.0


@dataclass(frozen=True)
class Solve:
    """How the refinement is solved: the weighting and the discount of sigma^k per axis."""

    weighting: Weighting
    pair_sigma_factor: tuple[float, float, float] = (1.0, 1.0, 1.0)

    @property
    def name(self) -> str:
        fx, fy, fz = self.pair_sigma_factor
        factor = f"x{fx:g}" if fx == fy == fz else f"x{fx:g}/{fy:g}/{fz:g}"
        return f"{self.weighting.value} {factor}"

    def apply(self, detector: Detector) -> None:
        detector.refine_options = replace(
            detector.refine_options,
            weighting=self.weighting,
            pair_sigma_factor=self.pair_sigma_factor,
        )


def solve_candidates() -> list[Solve]:
    """Every solve ``choose_solve`` measures: weighting x factor x (y kept, y left out)."""
    return [
        Solve(w, (f, fy, f))
        for w in Weighting
        for f in PAIR_SIGMA_FACTORS
        for fy in (f, Y_LEFT_OUT)
    ]


def paired_above(options: PipelineOptions, score_threshold: float) -> PipelineOptions:
    """``options`` with pairs (and so the refinement) among the detections at or above the
    recommended ``score_threshold`` only: the paper's "effective objects". At the low
    thresholds AP is measured with, unsure detections would otherwise join the graph and pull
    real cars (model card: held-out gain +0.54 with every detection paired, +1.90 with these)."""
    return replace(options, pair_score_threshold=score_threshold)


def choose_solve(train: Frames, options: PipelineOptions, scale: SigmaScale) -> tuple[Solve, dict]:
    """The solve whose refinement gains most (moderate+hard Car cells) on the calibration
    frames, never on the frames it is reported on; also every candidate's gain."""
    set_scale(train.detector, scale)
    off = evaluate_val(train, options, refine=False)
    gains = {}
    for solve in solve_candidates():
        solve.apply(train.detector)
        on = evaluate_val(train, options, refine=True)
        gains[solve] = refinement_verdict({"off": off, "on": on}, len(train.frames))["car_gain_sum"]
    best = max(gains, key=lambda solve: gains[solve])  # ties: the first, the paper's
    return best, {solve.name: gain for solve, gain in gains.items()}


@dataclass
class SolveRun:
    """Steps 2-3 under one solve."""

    scale: SigmaScale
    ratios: Ratios
    verdict: dict


def run_solve(
    train: Frames,
    val: Frames,
    options: PipelineOptions,
    solve: Solve,
    scale: SigmaScale,
    report_off: dict,
) -> SolveRun:
    """Steps 2-3 with the refinement solved as ``solve``: the location scale on top of step
    1's ``scale``, then coverage and the refinement's AP change against ``report_off``."""
    detector = train.detector
    solve.apply(detector)
    scale = fit_location_scale(train, options, scale)
    set_scale(detector, scale)  # the posterior's location scale too, as the decoder applies it
    ratios = Ratios()
    report_on = evaluate_val(val, options, refine=True, ratios=ratios)
    verdict = refinement_verdict({"off": report_off, "on": report_on}, len(val.frames))
    return SolveRun(scale, ratios, verdict)


def remeasure_refinement(args: argparse.Namespace) -> int:
    """``--refinement-only``: the refinement default measured again on ``--val-split`` with
    this file's own outputs, everything else the model records (sigma scales, score, solve)
    kept. For the int8 file of a calibrated fp32 export: it copies the fp32 file's verdict,
    but its outputs differ, and so can the refinement's value. ``--choose-solve`` also chooses
    the solve again on ``--train-split`` with this file's outputs (the solver may have changed
    since the export's calibration) and refits the posterior location scale under it. The
    report also holds this file's coverage on ``--val-split`` under the recorded scales."""
    model = Path(args.model)
    detector = Detector(model)
    before = detector.model.info.refinement
    if "weighting" not in before:
        raise SystemExit(
            f"{model} records no calibration to keep (monopair.refinement has no solve): "
            "run monopair calibrate without --refinement-only first"
        )
    ds = KittiDataset(Path(args.data))
    options = paired_above(
        PipelineOptions(score_threshold=args.score_threshold, depth_scale=RENDERED_DEPTH_SCALE),
        detector.model.info.score_threshold,
    )
    val_ids = ds.frames(args.val_split)[: args.val_frames]
    val = Frames(detector, ds, val_ids, f"infer {args.val_split}")
    entries: dict[str, str] = {}
    verdict: dict[str, Any]
    if args.choose_solve:  # the solve again, from this file's outputs on --train-split
        train = Frames(detector, ds, _train_ids(ds, args), f"infer {args.train_split}")
        scale = detector.model.info.sigma_scale
        solve, gains = choose_solve(train, options, scale)
        run = run_solve(train, val, options, solve, scale, evaluate_val(val, options, refine=False))
        verdict = (
            before
            | run.verdict
            | {
                "weighting": solve.weighting.value,
                "pair_sigma_factor": list(solve.pair_sigma_factor),
                "car_gain_sum_by_solve_on_calibration_frames": gains,
                "solve_chosen_on": "this file",
            }
        )
        entries[f"{METADATA_PREFIX}sigma_scale"] = run.scale.to_json()
        ratios = run.ratios
        print(f"solve: {solve.name} (gain on the calibration frames by solve: {gains})")
        print(f"posterior location scale {run.scale.location}")
    else:
        ratios = Ratios()
        reports = {
            "off": evaluate_val(val, options, refine=False),
            "on": evaluate_val(val, options, refine=True, ratios=ratios),
        }
        verdict = before | refinement_verdict(reports, len(val_ids))
    # this file's own sigmas under the recorded scales: an int8 file's outputs differ from
    # those of the fp32 file the scales were fitted on
    coverage = ratios.coverage()
    verdict["pair_score_threshold"] = options.pair_score_threshold
    # run again on a file it already re-measured, the calibrated file's verdict stays the one kept
    calibrated = before.get("calibrated_file_verdict") or {
        k: before.get(k) for k in ("default", "car_gain_sum")
    }
    verdict["calibrated_file_verdict"] = calibrated
    entries[f"{METADATA_PREFIX}refinement"] = json.dumps(verdict, sort_keys=True)
    write_metadata(model, Path(args.out or model), entries)
    print_coverage(coverage)
    print(f"refinement on - off (Car AP40 E/M/H): {json.dumps(verdict['delta']['Car'])}")
    print(
        f"refinement default: {verdict['default']} (moderate+hard gain {verdict['car_gain_sum']};"
        f" the calibrated file's: {calibrated['default']}, {calibrated['car_gain_sum']})"
    )
    if args.json:
        report: dict[str, Any] = {"refinement": verdict, "coverage_val": coverage}
        if args.choose_solve:
            report["sigma_scale"] = json.loads(entries[f"{METADATA_PREFIX}sigma_scale"])
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


def print_coverage(coverage: dict[str, dict[str, float | int | None]]) -> None:
    """``Ratios.coverage()`` as a table on stdout."""
    print("coverage on val (1 / 2 / 3 sigma):")
    for name, c in coverage.items():
        shares = " / ".join("-" if c[k] is None else f"{c[k]:.3f}" for k in SHARES)
        print(f"  {name:18s} n={c['n']:6d}  {shares}")


def _train_ids(ds: KittiDataset, args: argparse.Namespace) -> list[str]:
    """``--train-frames`` frames of ``--train-split``, drawn at random (seed 0), sorted."""
    ids = ds.frames(args.train_split)
    rng = np.random.default_rng(0)
    return sorted(rng.choice(ids, min(args.train_frames, len(ids)), replace=False))


def main(args: argparse.Namespace) -> int:
    """Handler of ``monopair calibrate``."""
    if args.refinement_only:
        return remeasure_refinement(args)
    if args.choose_solve:
        raise SystemExit("--choose-solve goes with --refinement-only")
    model = Path(args.model)
    detector = Detector(model)
    ds = KittiDataset(Path(args.data))
    # sigma scales and score: pairs of every detection, whatever the file records; the solves
    # and the verdict pair as the model will (``paired_above``)
    options = PipelineOptions(
        score_threshold=args.score_threshold,
        pair_score_threshold=0.0,
        depth_scale=RENDERED_DEPTH_SCALE,
    )
    train_ids = _train_ids(ds, args)
    val_ids = ds.frames(args.val_split)[: args.val_frames]
    train = Frames(detector, ds, list(train_ids), f"infer {args.train_split}")
    val = Frames(detector, ds, val_ids, f"infer {args.val_split}")
    detector.model.info.scoring = {}  # the sigmas are fitted on the heatmap's ranking
    base, raw = fit_scales(train, options)
    set_scale(detector, base)
    depth, sums_depth = choose_score_setting(
        train, options, [depth_score(c, r) for c, r in DEPTH_CONFIDENCES]
    )  # left in force while the NMS is chosen
    nms, sums_nms = choose_score_setting(train, options, [{"nms_iou": v} for v in NMS_IOUS])
    chosen = depth | nms
    sums = {"depth_confidence": sums_depth, "nms_iou": sums_nms}
    threshold = recommended_threshold(train, options, depth)
    refining = paired_above(options, threshold["score_threshold"])
    solve, gains = choose_solve(train, refining, base)  # leaves ``base`` in force
    scoring, report_off = scoring_record(val, options, chosen, sums)
    scoring |= threshold
    run = run_solve(train, val, refining, solve, base, report_off)
    scale, ratios = run.scale, run.ratios
    verdict: dict[str, Any] = run.verdict | {
        "pair_score_threshold": refining.pair_score_threshold,
        "weighting": solve.weighting.value,
        "pair_sigma_factor": list(solve.pair_sigma_factor),
        "car_gain_sum_by_solve_on_calibration_frames": gains,
    }
    calibration = {
        "train_frames": len(train_ids),
        "val_frames": len(val_ids),
        "score_threshold": args.score_threshold,
        "raw_coverage_train": raw.coverage(),
        "coverage_val": ratios.coverage(),
    }
    entries = {
        f"{METADATA_PREFIX}sigma_scale": scale.to_json(),
        f"{METADATA_PREFIX}refinement": json.dumps(verdict, sort_keys=True),
        f"{METADATA_PREFIX}calibration": json.dumps(calibration, sort_keys=True),
        f"{METADATA_PREFIX}scoring": json.dumps(scoring, sort_keys=True),
    }
    write_metadata(model, Path(args.out or model), entries)
    print(f"sigma scales: {scale.to_json()}")
    print(
        f"score: depth confidence {setting_name(depth)}, NMS IoU {chosen['nms_iou']} "
        f"(Car moderate+hard sums on the calibration frames: {sums}); on val against the "
        f"paper's score {scoring['car_gain_sum']:+.2f} (2D@0.7 "
        f"{scoring['delta']['Car']['bbox@0.7']}), of the NMS alone "
        f"{scoring['nms_car_gain_sum']:+.2f} (2D@0.7 {scoring['nms_delta']['Car']['bbox@0.7']})"
    )
    print(
        f"recommended score threshold: {scoring['score_threshold']:g} (keeps the "
        f"{threshold['cars_found_at_heatmap_threshold']} cars the heatmap found at "
        f"{HEATMAP_THRESHOLD:g} on the calibration frames)"
    )
    print_coverage(calibration["coverage_val"])
    print(f"refinement on - off (Car AP40 E/M/H): {json.dumps(verdict['delta']['Car'])}")
    print(f"solve: {solve.name} (gain on the calibration frames by solve: {gains})")
    print(
        f"refinement default: {verdict['default']} (moderate+hard gain {verdict['car_gain_sum']})"
    )
    if args.json:
        Path(args.json).write_text(json.dumps({"sigma_scale": json.loads(scale.to_json()),
                                               "scoring": scoring, "refinement": verdict}
                                              | calibration, indent=1))  # fmt: skip
    return 0
