"""KITTI object evaluation with the rules of the official devkit (``evaluate_object.cpp``).

What is reproduced, rule by rule (``docs/evaluation.md`` has the details and the sources):

- Classes Car, Pedestrian, Cyclist, matched case-insensitively. Van ground truth is ignored
  for Car and Person_sitting for Pedestrian: a detection on one is neither TP nor FP.
- Difficulties: a ground-truth object counts for easy / moderate / hard when its 2D height
  is at least 40 / 25 / 25 px, its occlusion at most 0 / 1 / 2 and its truncation at most
  0.15 / 0.3 / 0.5; otherwise it is ignored (a detection may still be assigned to it).
  Detections under the minimum height are ignored too, whatever their class.
- A detection matches when the overlap is strictly above the threshold. Scores are first
  collected from the true positives (highest score per object), up to 41 score thresholds
  are chosen from them at evenly spaced recall, and at each threshold the assignment is
  redone taking the largest overlap. Unassigned detections are false positives, except
  (2D and AOS only: DontCare rows carry no 3D box) those inside a DontCare region by more
  than the threshold of their own area.
- Precision is interpolated as the max over all higher-recall thresholds; AP11 averages the
  41-point curve at indices 0, 4, ..., 40, AP40 at 1..40 (recall 0 excluded). AOS replaces
  each TP by (1 + cos(delta alpha)) / 2.

Everything runs on all frames at once: overlaps only for pairs whose extents overlap, and
the greedy assignment runs over the n-th object of every frame together.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TypeAlias

import numpy as np
from numpy.typing import NDArray

from models.layout import CLASSES

from . import iou
from .io import KittiFormatError, KittiObject, parse_label_line, read_label

DIFFICULTIES = ("easy", "moderate", "hard")
MIN_HEIGHT = (40, 25, 25)  # px, ground truth and detections
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
N_SAMPLE_PTS = 41  # recall positions 0, 1/40, ..., 1
NEIGHBOURS = {"car": "van", "pedestrian": "person_sitting"}  # ignored, not false positives
METRICS = ("bbox", "bev", "3d", "aos")
SETTINGS = ("strict", "loose")
# Minimum overlaps (bbox, bev, 3d): "strict" is the devkit's official set, "loose" its
# second set (the 0.5 / 0.25 results of most papers). AOS uses the bbox overlap.
OVERLAPS: dict[str, dict[str, tuple[float, float, float]]] = {
    "strict": {"Car": (0.7, 0.7, 0.7), "Pedestrian": (0.5, 0.5, 0.5), "Cyclist": (0.5, 0.5, 0.5)},
    "loose": {"Car": (0.7, 0.5, 0.5), "Pedestrian": (0.5, 0.25, 0.25), "Cyclist": (0.5, 0.25, 0.25)},
}  # fmt: skip

Labels: TypeAlias = Mapping[str, Sequence[KittiObject]]
LabelSource: TypeAlias = "str | os.PathLike[str] | Labels"
Report: TypeAlias = dict[str, dict[str, dict[str, dict[str, list[float]]]]]
Metric = Literal["bbox", "bev", "3d"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
_NONE = np.iinfo(np.int64).max  # "no candidate" in the first-valid-edge reductions


# --- loading -------------------------------------------------------------------------------


def read_split(path: str | os.PathLike[str]) -> list[str]:
    """Frame ids listed in a split file (one per line, blank lines skipped)."""
    return [line.strip() for line in Path(path).read_text().splitlines() if line.strip()]


def _read_predictions(path: Path) -> list[KittiObject]:
    if not path.exists():
        return []  # the devkit's rule: no file, no detections
    objects = []
    for n, row in enumerate(path.read_text().splitlines(), start=1):
        if not row.strip():
            continue
        obj = parse_label_line(row, str(path), n)
        if obj.score is None:
            raise KittiFormatError(str(path), n, "a detection needs a score (16th column)")
        objects.append(obj)
    return objects


def load_labels(
    source: LabelSource, frames: Sequence[str] | None = None, *, predictions: bool = False
) -> dict[str, list[KittiObject]]:
    """Labels per frame from a directory of ``FRAME.txt`` files or a frame -> objects mapping.

    ``frames=None`` takes every frame of the source. Ground truth must exist for every frame;
    a missing prediction file or key means no detections. Predictions must carry a score.
    """
    if isinstance(source, Mapping):
        keys = list(source) if frames is None else list(frames)
        out: dict[str, list[KittiObject]] = {}
        for frame in keys:
            if frame not in source and not predictions:
                raise ValueError(f"ground truth has no frame {frame!r}")
            objects = list(source.get(frame, ()))
            if predictions:
                for k, obj in enumerate(objects):
                    if obj.score is None:
                        raise ValueError(f"frame {frame!r} detection {k}: no score")
            out[frame] = objects
        return out
    root = Path(source)
    if not root.is_dir():
        raise FileNotFoundError(f"label directory {root} does not exist")
    keys = sorted(p.stem for p in root.glob("*.txt")) if frames is None else list(frames)
    if predictions:
        return {f: _read_predictions(root / f"{f}.txt") for f in keys}
    for f in keys:
        if not (root / f"{f}.txt").is_file():
            raise FileNotFoundError(f"ground truth {root / f'{f}.txt'} does not exist")
    return {f: read_label(root / f"{f}.txt") for f in keys}


# --- struct-of-arrays view of all frames ------------------------------------------------------


@dataclass(frozen=True)
class _Boxes:
    """All objects of all frames, frame by frame in file order."""

    frame: IntArray
    kind: NDArray[np.str_]  # lower-case type
    truncated: FloatArray
    occluded: FloatArray
    alpha: FloatArray
    bbox: FloatArray  # (N, 4)
    dims: FloatArray  # (N, 3) h, w, l
    location: FloatArray  # (N, 3) bottom centre
    rotation_y: FloatArray
    score: FloatArray  # NaN for ground truth

    @classmethod
    def build(cls, per_frame: Sequence[Sequence[KittiObject]]) -> _Boxes:
        objs = [o for frame in per_frame for o in frame]
        counts = [len(frame) for frame in per_frame]

        def col(values: Iterable[object], width: int = 0) -> FloatArray:
            arr = np.array(list(values), dtype=np.float64)
            return arr.reshape(-1, width) if width else arr.reshape(-1)

        return cls(
            frame=np.repeat(np.arange(len(per_frame), dtype=np.int64), counts),
            kind=np.array([o.type.lower() for o in objs] or [""], dtype=str)[: len(objs)],
            truncated=col(o.truncated for o in objs),
            occluded=col(o.occluded for o in objs),
            alpha=col(o.alpha for o in objs),
            bbox=col((o.bbox for o in objs), 4),
            dims=col((o.dims for o in objs), 3),
            location=col((o.location for o in objs), 3),
            rotation_y=col(o.rotation_y for o in objs),
            score=col(np.nan if o.score is None else o.score for o in objs),
        )

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    @property
    def height(self) -> FloatArray:
        return self.bbox[:, 3] - self.bbox[:, 1]


def _frame_pairs(frame_a: IntArray, frame_b: IntArray, n_frames: int) -> tuple[IntArray, IntArray]:
    """All index pairs (i, j) with frame_a[i] == frame_b[j]; both inputs sorted by frame."""
    count_b = np.bincount(frame_b, minlength=n_frames)
    start_b = np.cumsum(count_b) - count_b
    reps = count_b[frame_a]
    ia = np.repeat(np.arange(len(frame_a), dtype=np.int64), reps)
    local = np.arange(len(ia), dtype=np.int64) - np.repeat(np.cumsum(reps) - reps, reps)
    return ia, start_b[frame_a][ia] + local


@dataclass(frozen=True)
class _Overlaps:
    """Ground truth x detection pairs of the same frame with any overlap, and DontCare hits."""

    gt: IntArray  # edge -> ground-truth row
    det: IntArray  # edge -> detection row
    values: dict[str, FloatArray]  # metric -> overlap per edge
    dontcare: FloatArray  # per detection: max over DontCare boxes of intersection / own area

    @classmethod
    def build(cls, gt: _Boxes, det: _Boxes, n_frames: int, gt_kinds: set[str]) -> _Overlaps:
        relevant = np.flatnonzero(np.isin(gt.kind, sorted(gt_kinds)))
        gi, di = _frame_pairs(gt.frame[relevant], det.frame, n_frames)
        gi = relevant[gi]
        box = iou.box2d_overlap(det.bbox[di], gt.bbox[gi])
        near = iou.bev_extent_overlap(
            gt.location[gi], gt.dims[gi], gt.rotation_y[gi],
            det.location[di], det.dims[di], det.rotation_y[di],
        )  # fmt: skip
        keep = (box > 0) | near
        gi, di, box, near = gi[keep], di[keep], box[keep], near[keep]
        bev, box3d = np.zeros(len(gi)), np.zeros(len(gi))
        k = np.flatnonzero(near)
        args = (
            det.location[di[k]], det.dims[di[k]], det.rotation_y[di[k]],
            gt.location[gi[k]], gt.dims[gi[k]], gt.rotation_y[gi[k]],
        )  # fmt: skip
        bev[k], box3d[k] = iou.bev_and_3d_iou(*args)
        dontcare = np.zeros(len(det))
        dc = np.flatnonzero(gt.kind == "dontcare")
        ci, dj = _frame_pairs(gt.frame[dc], det.frame, n_frames)
        if len(ci):
            inside = iou.box2d_overlap(det.bbox[dj], gt.bbox[dc[ci]], criterion="a")
            np.maximum.at(dontcare, dj, inside)
        return cls(gi, di, {"bbox": box, "bev": bev, "3d": box3d}, dontcare)


# --- the devkit's statistics ---------------------------------------------------------------


def ignored_ground_truth(kind: NDArray[np.str_], truncated: FloatArray, occluded: FloatArray,
                         height: FloatArray, cls: str, difficulty: int) -> IntArray:  # fmt: skip
    """The devkit's ``ignored_gt``: 0 counts, 1 ignored (neighbour class or too hard), -1 other."""
    name = cls.lower()
    own = kind == name
    neighbour = kind == NEIGHBOURS.get(name, "\0")
    too_hard = (
        (occluded > MAX_OCCLUSION[difficulty])
        | (truncated > MAX_TRUNCATION[difficulty])
        | (height < MIN_HEIGHT[difficulty])
    )
    return np.where(own & ~too_hard, 0, np.where(neighbour | own, 1, -1)).astype(np.int64)


def ignored_detections(
    kind: NDArray[np.str_], height: FloatArray, cls: str, difficulty: int
) -> IntArray:
    """The devkit's ``ignored_det``: 1 under the minimum height (any class), 0 own class, -1 other."""
    too_small = np.trunc(np.abs(height)) < MIN_HEIGHT[difficulty]  # the devkit keeps an int32
    return np.where(too_small, 1, np.where(kind == cls.lower(), 0, -1)).astype(np.int64)


def score_thresholds(tp_scores: Sequence[float] | FloatArray, n_gt: int) -> FloatArray:
    """The devkit's ``getThresholds``: scores of TPs at (about) evenly spaced recall.

    Scores are sorted descending; score i is taken unless the recall after the next score,
    (i + 2) / n_gt, is closer to the current recall step than (i + 1) / n_gt. The last score is
    always taken; each taken score moves the step on by 1/40.
    """
    v = np.sort(np.asarray(tp_scores, dtype=np.float64))[::-1]
    n = len(v)
    if n == 0 or n_gt <= 0:
        return np.zeros(0)
    i = np.arange(n, dtype=np.float64)
    l_recall = (i + 1.0) / float(n_gt)
    r_recall = np.where(i < n - 1, (i + 2.0) / float(n_gt), l_recall)
    taken: list[float] = []
    current, start = 0.0, 0
    while start < n:
        take = ~((r_recall[start:] - current) < (current - l_recall[start:]))
        take[-1] = True
        j = start + int(np.argmax(take))
        taken.append(float(v[j]))
        current += 1.0 / (N_SAMPLE_PTS - 1.0)
        start = j + 1
    return np.array(taken)


def _edge_rank(gt_of_edge: IntArray, gt_frame: IntArray) -> IntArray:
    """For each edge, the rank of its ground truth among its frame's gts that have edges.

    Ground truth of one frame is processed in file order, and objects of the same rank in
    different frames never share a detection, so one rank of all frames runs at once.
    """
    unique_gt, inverse = np.unique(gt_of_edge, return_inverse=True)
    frame = gt_frame[unique_gt]
    idx = np.arange(len(unique_gt), dtype=np.int64)
    first = np.r_[True, frame[1:] != frame[:-1]] if len(frame) else np.zeros(0, bool)
    return (idx - np.maximum.accumulate(np.where(first, idx, 0)))[inverse]


def _rank_slices(rank: IntArray) -> list[tuple[int, int]]:
    if len(rank) == 0:
        return []
    bounds = np.searchsorted(rank, np.arange(int(np.max(rank)) + 2))
    return [(int(bounds[r]), int(bounds[r + 1])) for r in range(len(bounds) - 1)]


def _group_starts(gt_sorted: IntArray) -> IntArray:
    return np.flatnonzero(np.r_[True, gt_sorted[1:] != gt_sorted[:-1]])


@dataclass(frozen=True)
class PrecisionCurve:
    """One class / difficulty / metric / overlap: the devkit's 41-point curves."""

    n_gt: int  # ground truth that counts (recall denominator)
    thresholds: FloatArray  # (T,) score thresholds, T <= 41
    tp: IntArray  # (T,) true positives at each threshold
    fp: IntArray  # (T,) false positives at each threshold
    precision: FloatArray  # (41,) interpolated precision
    orientation: FloatArray | None  # (41,) interpolated orientation similarity (AOS)

    def ap(self, kind: Literal["AP40", "AP11"] = "AP40", aos: bool = False) -> float:
        """Average precision (or AOS) in percent."""
        curve = self.orientation if aos else self.precision
        if curve is None:
            raise ValueError("no orientation curve for this metric")
        return average_precision(curve, kind)


def average_precision(curve: FloatArray, kind: Literal["AP40", "AP11"]) -> float:
    """AP in percent of an interpolated 41-point curve: AP11 at 0, 0.1, ..., 1; AP40 at 1/40..1."""
    c = np.asarray(curve, dtype=np.float64)
    if c.shape != (N_SAMPLE_PTS,):
        raise ValueError(f"expected a {N_SAMPLE_PTS}-point curve, got shape {c.shape}")
    if kind == "AP11":
        return float(c[0::4].sum() / 11.0 * 100.0)
    if kind == "AP40":
        return float(c[1:].sum() / 40.0 * 100.0)
    raise ValueError(f"unknown AP kind {kind!r}")


def _interpolate(values: FloatArray) -> FloatArray:
    """Max over this and all later (higher-recall) entries, on the zero-padded 41 points."""
    curve = np.zeros(N_SAMPLE_PTS)
    curve[: len(values)] = values
    return np.maximum.accumulate(curve[::-1])[::-1]


def _curve(
    gt: _Boxes,
    det: _Boxes,
    overlaps: _Overlaps,
    ig_gt: IntArray,
    ig_det: IntArray,
    metric: Metric,
    min_overlap: float,
    with_aos: bool,
) -> PrecisionCurve:
    n_gt = int(np.count_nonzero(ig_gt == 0))
    value = overlaps.values[metric]
    sel = (ig_gt[overlaps.gt] != -1) & (ig_det[overlaps.det] != -1) & (value > min_overlap)
    g, d, ov = overlaps.gt[sel], overlaps.det[sel], value[sel]
    det_ids, dc = np.unique(d, return_inverse=True)  # compact detection index per edge
    score = det.score[d]
    counts = (ig_gt[g] == 0) & (ig_det[d] == 0)  # a match here is a true positive
    rank = _edge_rank(g, gt.frame)

    # Pass 1 (compute_fp=false): each object takes the unassigned candidate of highest score.
    order = np.lexsort((d, -score, g, rank))
    assigned = np.zeros(len(det_ids), dtype=bool)
    tp_scores = []
    for lo, hi in _rank_slices(rank[order]):
        e = order[lo:hi]
        idx = np.where(assigned[dc[e]], _NONE, np.arange(hi - lo))
        first = np.minimum.reduceat(idx, _group_starts(g[e]))
        chosen = e[first[first != _NONE]]
        assigned[dc[chosen]] = True
        tp_scores.append(score[chosen[counts[chosen]]])
    thresholds = score_thresholds(np.concatenate(tp_scores) if tp_scores else [], n_gt)
    T = len(thresholds)

    # Pass 2 (compute_fp=true) at every threshold: largest overlap among counting
    # detections, else the first ignored (too small) one, as the devkit's candidate loop.
    normal = ig_det[d] == 0
    order = np.lexsort((d, np.where(normal, -ov, 0.0), ~normal, g, rank))
    assigned_t = np.zeros((T, len(det_ids)), dtype=bool)
    tp = np.zeros(T, dtype=np.int64)
    similarity = np.zeros(T)
    cos_term = (1.0 + np.cos(gt.alpha[g] - det.alpha[d])) / 2.0
    for lo, hi in _rank_slices(rank[order]) if T else []:
        e = order[lo:hi]
        valid = ~assigned_t[:, dc[e]] & (score[e][None, :] >= thresholds[:, None])
        idx = np.where(valid, np.arange(hi - lo)[None, :], _NONE)
        first = np.minimum.reduceat(idx, _group_starts(g[e]), axis=1)
        t_idx, grp = np.nonzero(first != _NONE)
        chosen = e[first[t_idx, grp]]
        assigned_t[t_idx, dc[chosen]] = True
        hit = counts[chosen]
        tp += np.bincount(t_idx[hit], minlength=T)
        if with_aos:
            similarity += np.bincount(t_idx[hit], weights=cos_term[chosen[hit]], minlength=T)

    # False positives: counting detections above the threshold that were not assigned,
    # less those inside a DontCare region (2D only: DontCare has no 3D box to overlap).
    eligible = ig_det == 0
    if metric == "bbox":
        eligible &= ~(overlaps.dontcare > min_overlap)
    ranked = np.sort(det.score[eligible])
    above = len(ranked) - np.searchsorted(ranked, thresholds, side="left")
    fp = above - (assigned_t & eligible[det_ids][None, :]).sum(axis=1)
    denom = tp + fp
    precision = np.divide(tp, denom, out=np.zeros(T), where=denom > 0)
    orientation = None
    if with_aos:
        orientation = _interpolate(np.divide(similarity, denom, out=np.zeros(T), where=denom > 0))
    return PrecisionCurve(
        n_gt, thresholds, tp, fp.astype(np.int64), _interpolate(precision), orientation
    )


# --- the public entry points ----------------------------------------------------------------


def evaluate_curves(
    gt: LabelSource,
    pred: LabelSource,
    frames: Sequence[str] | None = None,
    classes: Sequence[str] = CLASSES,
) -> dict[tuple[str, str, str, float], PrecisionCurve]:
    """Curves keyed by (class, difficulty, metric in bbox/bev/3d, min overlap).

    The bbox curves carry the AOS curve too. ``frames=None`` evaluates every ground-truth frame.
    """
    for cls in classes:
        if cls not in OVERLAPS["strict"]:
            raise ValueError(
                f"unknown class {cls!r}; the devkit evaluates {tuple(OVERLAPS['strict'])}"
            )
    gt_labels = load_labels(gt, frames)
    order = list(gt_labels)
    pred_labels = load_labels(pred, order, predictions=True)
    gt_boxes = _Boxes.build([gt_labels[f] for f in order])
    det_boxes = _Boxes.build([pred_labels[f] for f in order])
    kinds = {c.lower() for c in classes} | {
        NEIGHBOURS[c.lower()] for c in classes if c.lower() in NEIGHBOURS
    }
    overlaps = _Overlaps.build(gt_boxes, det_boxes, len(order), kinds)
    curves: dict[tuple[str, str, str, float], PrecisionCurve] = {}
    metrics: tuple[Metric, ...] = ("bbox", "bev", "3d")
    for cls in classes:
        for di, difficulty in enumerate(DIFFICULTIES):
            ig_gt = ignored_ground_truth(gt_boxes.kind, gt_boxes.truncated, gt_boxes.occluded,
                                         gt_boxes.height, cls, di)  # fmt: skip
            ig_det = ignored_detections(det_boxes.kind, det_boxes.height, cls, di)
            for mi, metric in enumerate(metrics):
                for setting in SETTINGS:
                    thr = OVERLAPS[setting][cls][mi]
                    key = (cls, difficulty, metric, thr)
                    if key not in curves:
                        curves[key] = _curve(gt_boxes, det_boxes, overlaps, ig_gt, ig_det,
                                             metric, thr, with_aos=metric == "bbox")  # fmt: skip
    return curves


def evaluate_kitti(
    gt: LabelSource,
    pred: LabelSource,
    frames: Sequence[str] | None = None,
    classes: Sequence[str] = CLASSES,
) -> Report:
    """Evaluate predictions against ground truth with the devkit's rules.

    ``gt`` and ``pred`` are label directories or mappings frame -> list[KittiObject]
    (predictions with scores). Returns percentages shaped
    ``{class: {"strict"|"loose": {"bbox"|"bev"|"3d"|"aos": {"AP40"|"AP11": [easy, moderate, hard]}}}}``.
    """
    curves = evaluate_curves(gt, pred, frames, classes)
    report: Report = {}
    for cls in classes:
        report[cls] = {}
        for setting in SETTINGS:
            thr_bbox, thr_bev, thr_3d = OVERLAPS[setting][cls]
            entry: dict[str, dict[str, list[float]]] = {}
            for metric, thr, aos in (("bbox", thr_bbox, False), ("bev", thr_bev, False),
                                     ("3d", thr_3d, False), ("aos", thr_bbox, True)):  # fmt: skip
                base = "bbox" if aos else metric
                entry[metric] = {
                    kind: [curves[(cls, d, base, thr)].ap(kind, aos) for d in DIFFICULTIES]
                    for kind in ("AP40", "AP11")
                }
            report[cls][setting] = entry
    return report


def format_table(report: Report) -> str:
    """The familiar text table (the layout of the devkit's Python port), AP11 then AP40."""
    lines = []
    for cls, settings in report.items():
        for setting in SETTINGS:
            thr = ", ".join(f"{t:.2f}" for t in OVERLAPS[setting][cls])
            for kind, tag in (("AP11", "AP"), ("AP40", "AP_R40")):
                lines.append(f"{cls} {tag}@{thr}:")
                for metric in METRICS:
                    values = ", ".join(f"{v:.4f}" for v in settings[setting][metric][kind])
                    lines.append(f"{metric:<4} AP:{values}")
    return "\n".join(lines)


def eval_command(args: argparse.Namespace) -> int:
    """``monopair eval``: print the table; with ``--json`` also write the report."""
    frames = read_split(args.split) if args.split else None
    start = time.perf_counter()
    gt = load_labels(args.gt, frames)
    pred = load_labels(args.pred, list(gt), predictions=True)
    report = evaluate_kitti(gt, pred)
    elapsed = time.perf_counter() - start
    with_pred = sum(1 for f in gt if (Path(args.pred) / f"{f}.txt").exists())
    print(format_table(report))
    print(f"\n{len(gt)} frames ({with_pred} with a prediction file), {elapsed:.2f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0
