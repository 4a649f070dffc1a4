"""``monopair gallery``: render a few rendered val frames with refinement off and on, side by
side, into ``docs/img/gallery/`` and write ``docs/gallery.md``. Renderings are drawn at their
own depth scale, 1 (``RENDERED_DEPTH_SCALE``), not the model's for photographs.

Frames are chosen from the ground truth alone (evenly spread over the split among frames
with at least ``min_objects`` objects and one same-class pair), never by how well the
model does on them.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from kitti.dataset import KittiDataset
from kitti.io import KittiObject
from kitti.iou import box2d_overlap
from models.pairs import match_pairs
from models.types import Detections

from .draw import RenderOptions, render_result, write_image

if TYPE_CHECKING:
    from monopair.pipeline import DetectionResult, Detector

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA_ENV = "MONOPAIR_SYNTH"
DEFAULT_OUT = REPO / "docs" / "img" / "gallery"
DEFAULT_DOC = REPO / "docs" / "gallery.md"
TITLE_HEIGHT = 28
MATCH_IOU = 0.5  # 2D IoU for matching a detection to a ground-truth object of its class
RENDER_REPEATS = 5  # render time: the fastest of this many renderings (the CPUs are shared)


def default_data_root() -> Path:
    """The rendered data set: ``$MONOPAIR_SYNTH``, else ``data/kitti_synth`` beside the repo."""
    env = os.environ.get(DEFAULT_DATA_ENV)
    return Path(env) if env else REPO.parent / "data" / "kitti_synth"


def select_frames(
    dataset: KittiDataset,
    split: str | None,
    count: int,
    classes: Sequence[str],
    min_objects: int = 3,
) -> list[str]:
    """``count`` frames spread evenly over the split, among those whose labels hold at least
    ``min_objects`` objects of ``classes`` and at least one pair (paper section 3.4 rule)."""
    eligible = []
    for frame in dataset.frames(split):
        rows = [o for o in dataset.label(frame) if o.type in classes]
        if len(rows) < min_objects:
            continue
        boxes = np.array([o.bbox for o in rows])
        centres = 0.5 * (boxes[:, :2] + boxes[:, 2:])
        kinds = np.array([classes.index(o.type) for o in rows])
        if len(match_pairs(centres, kinds)):
            eligible.append(frame)
    if len(eligible) <= count:
        return eligible
    picks = np.linspace(0, len(eligible) - 1, count).round().astype(int)
    return [eligible[k] for k in picks]


def match_to_ground_truth(
    detections: Detections, truth: Sequence[KittiObject], classes: Sequence[str]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Greedy one-to-one matching by score: detection k -> ground truth g of the same class
    with the highest 2D IoU >= MATCH_IOU. Returns matched (detection, truth) indices."""
    n, m = len(detections), len(truth)
    if n == 0 or m == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    gt_boxes = np.array([o.bbox for o in truth], dtype=np.float64)
    gt_cls = np.array([classes.index(o.type) if o.type in classes else -1 for o in truth])
    iou = box2d_overlap(np.repeat(detections.bbox, m, axis=0), np.tile(gt_boxes, (n, 1)))
    iou = iou.reshape(n, m) * (detections.cls[:, None] == gt_cls[None, :])
    det_idx, gt_idx, taken = [], [], np.zeros(m, bool)
    for k in np.argsort(-detections.score, kind="stable"):
        scores = np.where(taken, -1.0, iou[k])
        g = int(np.argmax(scores))
        if scores[g] >= MATCH_IOU:
            taken[g] = True
            det_idx.append(int(k))
            gt_idx.append(g)
    return np.array(det_idx, np.int64), np.array(gt_idx, np.int64)


def titled(image: NDArray[np.uint8], title: str) -> NDArray[np.uint8]:
    """The image under a dark title bar."""
    bar = np.full((TITLE_HEIGHT, image.shape[1], 3), 40, dtype=np.uint8)
    cv2.putText(bar, title, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (235, 235, 235), 1, cv2.LINE_AA)
    return np.concatenate([bar, image], axis=0)


def side_by_side(
    left: NDArray[np.uint8], right: NDArray[np.uint8], max_width: int | None = None, gap: int = 8
) -> NDArray[np.uint8]:
    """Two renderings of equal height next to each other, scaled down to ``max_width``."""
    if left.shape[0] != right.shape[0]:
        raise ValueError(f"heights differ: {left.shape[0]} and {right.shape[0]}")
    spacer = np.full((left.shape[0], gap, 3), 255, dtype=np.uint8)
    both = np.concatenate([left, spacer, right], axis=1)
    if max_width is not None and both.shape[1] > max_width:
        scale = max_width / both.shape[1]
        size = (max_width, max(1, round(both.shape[0] * scale)))
        both = cv2.resize(both, size, interpolation=cv2.INTER_AREA)
    return both


@dataclass(frozen=True)
class FrameEntry:
    """One gallery row: counts, matched depth errors (m) and times (ms)."""

    frame: str
    image: str  # path relative to the document
    n_truth: int
    n_detections: int
    n_pairs: int
    n_refined: int
    n_matched: int
    depth_error_off: float  # mean |z - z_gt| of matched detections, refinement off
    depth_error_on: float
    pair_solve_ms: float
    render_ms: float


def _mean_abs_depth_error(
    detections: Detections, truth: Sequence[KittiObject], det_idx: NDArray, gt_idx: NDArray
) -> float:
    if len(det_idx) == 0:
        return float("nan")
    z_gt = np.array([truth[g].location[2] for g in gt_idx])
    return float(np.mean(np.abs(detections.location[det_idx, 2] - z_gt)))


def render_frame(
    detector: Detector,
    dataset: KittiDataset,
    frame: str,
    out_path: Path,
    doc_dir: Path,
    score_threshold: float | None,
    max_width: int,
    jpeg_quality: int,
) -> FrameEntry:
    """Detect with refinement off and on, render both with the ground truth, write a JPEG."""
    from monopair.images import decode_image
    from monopair.pipeline import RENDERED_DEPTH_SCALE, PipelineOptions

    image = decode_image(dataset.image_path(frame).read_bytes())
    calib = dataset.calib(frame).camera
    truth = [o for o in dataset.label(frame) if not o.is_dontcare]
    results: list[DetectionResult] = []
    renderings = []
    for refine in (False, True):
        options = PipelineOptions(
            score_threshold=score_threshold, refine=refine, depth_scale=RENDERED_DEPTH_SCALE
        )
        result = detector.detect(image, calib, options)
        results.append(result)
        renderings.append(render_result(image, result, calib, detector.classes, truth))
    render_ms = []
    for _ in range(RENDER_REPEATS):
        tic = time.perf_counter()
        render_result(image, results[1], calib, detector.classes, truth, RenderOptions())
        render_ms.append((time.perf_counter() - tic) * 1000.0)
    off, on = results[0].detections, results[1].detections
    if len(off) != len(on):  # refinement moves objects, it never adds or drops one
        raise RuntimeError(f"{frame}: {len(off)} detections without refinement, {len(on)} with")
    n_refined = int(on.refined.sum())
    left = titled(renderings[0], f"{frame}  refinement off")
    right = titled(renderings[1], f"{frame}  refinement on: {n_refined} of {len(on)} refined")
    write_image(out_path, side_by_side(left, right, max_width), jpeg_quality)
    det_idx, gt_idx = match_to_ground_truth(off, truth, detector.classes)
    timings = results[1].timings_ms
    return FrameEntry(
        frame=frame,
        image=os.path.relpath(out_path, doc_dir),
        n_truth=len(truth),
        n_detections=len(on),
        n_pairs=len(results[1].pairs),
        n_refined=n_refined,
        n_matched=len(det_idx),
        depth_error_off=_mean_abs_depth_error(off, truth, det_idx, gt_idx),
        depth_error_on=_mean_abs_depth_error(on, truth, det_idx, gt_idx),
        pair_solve_ms=float(timings.get("pair_solve", float("nan"))),
        render_ms=float(np.min(render_ms)),
    )


def _fmt(value: float, digits: int = 2) -> str:
    return "–" if not np.isfinite(value) else f"{value:.{digits}f}"


def gallery_markdown(
    entries: Sequence[FrameEntry], model_line: str, data_line: str, command: str
) -> str:
    """The text of docs/gallery.md."""
    lines = [
        "# Gallery: refinement off vs on",
        "",
        f"<!-- generated by `{command}`; edit viz/gallery.py, not this file -->",
        "",
        "Each picture shows one val frame twice: **left** the network's boxes alone",
        "(`PipelineOptions(refine=False)`), **right** after the pair-constraint refinement of",
        "paper section 3.6. Each half is the image with the projected 3D boxes (class colour,",
        "front face crossed, tag = class, score, depth of the 3D centre; `*` = refined) beside a",
        "bird's-eye view in metres (camera at the bottom, x right, z up, rings every 10 m,",
        "footprints with a heading tick, 1-sigma location ellipses from `sigma_location`). In the",
        "BEV, yellow lines join refined pairs; dashed grey lines are predicted pairs that were not",
        "applied (all of them with refinement off). Ground truth is dashed white.",
        "",
        f"- Model: {model_line}",
        f"- Data: {data_line}",
        "- Frames: chosen from the labels only (evenly over the split among frames with at",
        "  least 3 objects and a pair), not by the model's results.",
        f"- Regenerate: `{command}`",
        "",
        "The depth columns compare the two halves on the few objects of each frame matched to",
        "the ground truth (same class, 2D IoU >= 0.5, the same objects for both): an",
        "illustration of what refinement does on these frames, not an evaluation (that is",
        "`monopair eval`).",
        "",
        "| frame | GT objects | detections | pairs | refined | matched (2D IoU >= 0.5) "
        "| mean abs depth error off (m) | on (m) | pair solve (ms) | render (ms) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e in entries:
        lines.append(
            f"| {e.frame} | {e.n_truth} | {e.n_detections} | {e.n_pairs} | {e.n_refined} "
            f"| {e.n_matched} | {_fmt(e.depth_error_off)} | {_fmt(e.depth_error_on)} "
            f"| {_fmt(e.pair_solve_ms, 1)} | {_fmt(e.render_ms, 1)} |"
        )
    lines += [
        "",
        f"Render time: `viz.draw.render_result` on one {platform.machine()} CPU thread, the",
        f"fastest of {RENDER_REPEATS} renderings of the refined result (image panel, BEV, ground",
        "truth), so that other work on the machine counts as little as possible.",
        "",
    ]
    for e in entries:
        lines += [f"## {e.frame}", "", f"![{e.frame}: refinement off vs on]({e.image})", ""]
    return "\n".join(lines)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main(args: argparse.Namespace) -> int:
    """Handler of ``monopair gallery``."""
    from models.runtime import DEFAULT_MODEL, RuntimeOptions
    from monopair.pipeline import Detector, PipelineOptions

    data = Path(args.data) if args.data else default_data_root()
    if not (data / "training" / "image_2").is_dir():
        raise FileNotFoundError(
            f"no KITTI-layout images under {data}/training/image_2 "
            f"(give --data or set ${DEFAULT_DATA_ENV})"
        )
    model_path = Path(args.model) if args.model else DEFAULT_MODEL
    # no spinning ORT threads left competing with the timed renderings
    detector = Detector(model_path, RuntimeOptions(allow_spinning=False))
    dataset = KittiDataset(data)
    frames = (
        [f.strip() for f in args.frames.split(",") if f.strip()]
        if args.frames
        else select_frames(dataset, args.split, args.count, detector.classes)
    )
    if not frames:
        raise ValueError(f"no frames with enough objects and a pair in split {args.split!r}")
    out_dir, doc = Path(args.out), Path(args.doc)
    out_dir.mkdir(parents=True, exist_ok=True)
    doc.parent.mkdir(parents=True, exist_ok=True)
    for stale in sorted(out_dir.glob("*.jpg")):
        if stale.stem not in frames:
            stale.unlink()
            print(f"removed {stale} (not in this gallery)")
    entries = []
    for frame in frames:
        path = out_dir / f"{frame}.jpg"
        entry = render_frame(
            detector, dataset, frame, path, doc.parent, args.score_threshold, args.max_width,
            args.jpeg_quality,
        )  # fmt: skip
        entries.append(entry)
        print(
            f"{frame}: {entry.n_detections} detections, {entry.n_refined} refined, "
            f"render {entry.render_ms:.1f} ms -> {path} ({path.stat().st_size // 1024} KiB)"
        )
    info = detector.model.info
    model_line = (
        f"`{model_path.name}` (sha256 {_sha256(model_path)[:12]}, variant {info.variant}, "
        f"score threshold {detector.score_threshold(PipelineOptions(args.score_threshold)):g})"
    )
    data_line = f"`{data.name}`, split `{args.split}`"
    command = "monopair gallery" + (f" --data {args.data}" if args.data else "")
    if args.frames:
        command += f" --frames {args.frames}"
    if args.model:
        command += f" --model {args.model}"
    doc.write_text(gallery_markdown(entries, model_line, data_line, command))
    total = sum((out_dir / f"{e.frame}.jpg").stat().st_size for e in entries)
    print(f"wrote {doc} and {len(entries)} images ({total / 1e6:.2f} MB)")
    return 0
