"""The KITTI evaluator: known answers, the devkit's edge cases, and a literal reference port."""

import json
import math
import time
from dataclasses import replace

import numpy as np
import pytest
from test_evaluate_iou import rectangle, sutherland_hodgman_area

from kitti.evaluate import (
    DIFFICULTIES,
    MAX_OCCLUSION,
    MAX_TRUNCATION,
    MIN_HEIGHT,
    NEIGHBOURS,
    OVERLAPS,
    evaluate_curves,
    evaluate_kitti,
    format_table,
    load_labels,
    read_split,
    score_thresholds,
)
from kitti.io import KittiFormatError, KittiObject, format_label_line, write_label
from monopair.cli import main as cli_main


def obj(kind="Car", box=(100, 150, 200, 200), loc=(-5.0, 1.6, 20.0), dims=(1.5, 1.6, 3.9),
        ry=0.0, alpha=None, trunc=0.0, occ=0, score=None):  # fmt: skip
    a = ry - math.atan2(loc[0], loc[2]) if alpha is None else alpha
    return KittiObject(kind, trunc, occ, a, tuple(map(float, box)), dims, loc, ry, score)


def det(score, **kw):
    return obj(score=score, **kw)


FAR = {"box": (800, 150, 900, 200), "loc": (8.0, 1.6, 40.0)}  # nowhere near the default gt
DONTCARE = KittiObject(
    "DontCare", -1, -1, -10, (500, 100, 700, 300), (-1, -1, -1), (-1000, -1000, -1000), -10
)


# --- a literal port of the devkit's loops, one frame and one detection at a time --------------


def _clean(gts, dets, cls, diff):
    name = cls.lower()
    ig_gt, ig_det, dc = [], [], []
    for g in gts:
        kind = g.type.lower()
        height = g.bbox[3] - g.bbox[1]
        valid = 1 if kind == name else 0 if NEIGHBOURS.get(name) == kind else -1
        ignore = (
            g.occluded > MAX_OCCLUSION[diff]
            or g.truncated > MAX_TRUNCATION[diff]
            or height < MIN_HEIGHT[diff]
        )
        ig_gt.append(
            0 if valid == 1 and not ignore else 1 if valid == 0 or (ignore and valid == 1) else -1
        )
        if kind == "dontcare":
            dc.append(g)
    for d in dets:
        height = int(abs(d.bbox[1] - d.bbox[3]))
        ig_det.append(1 if height < MIN_HEIGHT[diff] else 0 if d.type.lower() == name else -1)
    return ig_gt, ig_det, dc


def _box_overlap(a, b, criterion=-1):
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    if w <= 0 or h <= 0:
        return 0.0
    inter = w * h
    area_a = (a[2] - a[0]) * (a[3] - a[1])
    area_b = (b[2] - b[0]) * (b[3] - b[1])
    return inter / area_a if criterion == 0 else inter / (area_a + area_b - inter)


def _overlap(d, g, metric):
    if metric == "bbox":
        return _box_overlap(d.bbox, g.bbox)
    pd = rectangle(d.location[0], d.location[2], d.dims[2], d.dims[1], d.rotation_y)
    pg = rectangle(g.location[0], g.location[2], g.dims[2], g.dims[1], g.rotation_y)
    inter = sutherland_hodgman_area(pd, pg)
    if metric == "bev":
        return inter / (d.dims[1] * d.dims[2] + g.dims[1] * g.dims[2] - inter)
    shared = max(
        0.0,
        min(d.location[1], g.location[1])
        - max(d.location[1] - d.dims[0], g.location[1] - g.dims[0]),
    )
    vd, vg = d.dims[0] * d.dims[1] * d.dims[2], g.dims[0] * g.dims[1] * g.dims[2]
    return inter * shared / (vd + vg - inter * shared)


def _statistics(gts, dets, dc, ig_gt, ig_det, ov, dc_ov, min_ov, compute_fp, thresh=0.0):
    no_det = -10000000.0
    assigned = [False] * len(dets)
    below = [compute_fp and d.score < thresh for d in dets]
    tp = fp = fn = 0
    scores, deltas = [], []
    for i in range(len(gts)):
        if ig_gt[i] == -1:
            continue
        det_idx, valid, max_ov, assigned_ignored = -1, no_det, 0.0, False
        for j, d in enumerate(dets):
            if ig_det[j] == -1 or assigned[j] or below[j]:
                continue
            o = ov[j][i]
            if not compute_fp and o > min_ov and d.score > valid:
                det_idx, valid = j, d.score
            elif compute_fp and o > min_ov and (o > max_ov or assigned_ignored) and ig_det[j] == 0:
                max_ov, det_idx, valid, assigned_ignored = o, j, 1, False
            elif compute_fp and o > min_ov and valid == no_det and ig_det[j] == 1:
                det_idx, valid, assigned_ignored = j, 1, True
        if valid == no_det and ig_gt[i] == 0:
            fn += 1
        elif valid != no_det and (ig_gt[i] == 1 or ig_det[det_idx] == 1):
            assigned[det_idx] = True
        elif valid != no_det:
            tp += 1
            scores.append(dets[det_idx].score)
            deltas.append(gts[i].alpha - dets[det_idx].alpha)
            assigned[det_idx] = True
    similarity = -1.0
    if compute_fp:
        fp = sum(1 for j in range(len(dets)) if not (assigned[j] or ig_det[j] != 0 or below[j]))
        nstuff = 0
        for k in range(len(dc)):
            for j in range(len(dets)):
                if assigned[j] or ig_det[j] != 0 or below[j]:
                    continue
                if dc_ov[j][k] > min_ov:
                    assigned[j] = True
                    nstuff += 1
        fp -= nstuff
        if tp > 0 or fp > 0:
            similarity = sum((1.0 + math.cos(x)) / 2.0 for x in deltas)
    return tp, fp, fn, similarity, scores


def _thresholds(v, n_gt):
    v = sorted(v, reverse=True)
    out, current = [], 0.0
    for i in range(len(v)):
        l_recall = (i + 1) / n_gt
        r_recall = (i + 2) / n_gt if i < len(v) - 1 else l_recall
        if (r_recall - current) < (current - l_recall) and i < len(v) - 1:
            continue
        out.append(v[i])
        current += 1.0 / 40.0
    return out


def reference_curves(gt_frames, det_frames, cls, diff, metric, min_ov):
    """(precision, aos) 41-point curves from the devkit's eval_class, line by line."""
    frames, n_gt, v = [], 0, []
    for gts, dets in zip(gt_frames, det_frames, strict=True):
        ig_gt, ig_det, dc = _clean(gts, dets, cls, diff)
        n_gt += ig_gt.count(0)
        ov = [[_overlap(d, g, metric) for g in gts] for d in dets]
        # DontCare rows carry a box at -1000 m, so only the 2D metric can overlap them.
        dc_ov = [
            [_box_overlap(d.bbox, c.bbox, 0) if metric == "bbox" else 0.0 for c in dc] for d in dets
        ]
        frames.append((gts, dets, dc, ig_gt, ig_det, ov, dc_ov))
        v += _statistics(gts, dets, dc, ig_gt, ig_det, ov, dc_ov, min_ov, False)[4]
    thresholds = _thresholds(v, n_gt)
    pr = [[0, 0, 0.0] for _ in thresholds]
    for f in frames:
        for t, thresh in enumerate(thresholds):
            tp, fp, _, sim, _ = _statistics(*f, min_ov, True, thresh)
            pr[t][0] += tp
            pr[t][1] += fp
            if sim != -1:
                pr[t][2] += sim
    precision, aos = [0.0] * 41, [0.0] * 41
    for t, (tp, fp, sim) in enumerate(pr):
        precision[t] = tp / (tp + fp)
        aos[t] = sim / (tp + fp)
    for t in range(len(thresholds)):
        precision[t] = max(precision[t:])
        aos[t] = max(aos[t:])
    return precision, aos


# --- scenes --------------------------------------------------------------------------------


def random_scenes(seed, n_frames=30):
    """Crowded random frames: every class, neighbours, DontCare, all difficulty levels, and
    detections that are jittered, duplicated, too small, of the wrong class or false."""
    rng = np.random.default_rng(seed)
    kinds = [
        "Car",
        "Car",
        "Car",
        "Van",
        "Pedestrian",
        "Pedestrian",
        "Person_sitting",
        "Cyclist",
        "Truck",
    ]
    gt, pred = {}, {}
    for f in range(n_frames):
        gts, dets = [], []
        for _ in range(rng.integers(2, 9)):
            kind = kinds[rng.integers(len(kinds))]
            h = rng.uniform(18, 90)
            x1, y1 = rng.uniform(0, 300), rng.uniform(100, 250)
            ww = h * rng.uniform(0.5, 2.0)
            dims = (rng.uniform(1.2, 2), rng.uniform(0.5, 2), rng.uniform(0.6, 4.5))
            loc = (rng.uniform(-6, 6), rng.uniform(1.2, 2.0), rng.uniform(8, 20))
            g = obj(kind, (x1, y1, x1 + ww, y1 + h), loc, dims, rng.uniform(-3, 3),
                    trunc=float(rng.choice([0.0, 0.1, 0.2, 0.4, 0.8])), occ=int(rng.integers(0, 4)))  # fmt: skip
            gts.append(g)
            for _ in range(rng.choice([0, 1, 1, 1, 2])):
                jit = rng.normal(0, 1, 8)
                box = tuple(np.add(g.bbox, jit[:4] * 0.06 * h))
                dloc = (loc[0] + 0.15 * jit[4], loc[1] + 0.05 * jit[5], loc[2] + 0.3 * jit[6])
                dkind = kind if rng.random() > 0.1 else "Pedestrian"
                dets.append(det(round(rng.uniform(0, 1), 2), kind=dkind, box=box, loc=dloc, dims=dims,
                                ry=g.rotation_y + 0.3 * jit[7], alpha=g.alpha + 0.3 * jit[7]))  # fmt: skip
        if rng.random() < 0.5:
            gts.insert(
                int(rng.integers(len(gts) + 1)), replace(DONTCARE, bbox=(0.0, 120.0, 150.0, 260.0))
            )
        for _ in range(rng.integers(0, 4)):  # false positives, some inside the DontCare area
            x1, y1, h = rng.uniform(0, 300), rng.uniform(100, 250), rng.uniform(15, 80)
            kind = ["Car", "Pedestrian", "Cyclist"][rng.integers(3)]
            loc = (rng.uniform(-6, 6), 1.6, rng.uniform(8, 20))
            dets.append(det(round(rng.uniform(0, 1), 2), kind=kind, box=(x1, y1, x1 + h, y1 + h),
                            loc=loc, dims=(1.5, 1.6, 3.9), ry=rng.uniform(-3, 3)))  # fmt: skip
        order = rng.permutation(len(dets))
        gt[f"{f:06d}"] = gts
        pred[f"{f:06d}"] = [dets[k] for k in order]
    return gt, pred


def perturbed(gt, seed, drop=0.1, false_per_frame=2.0):
    """Noisy predictions from ground truth: jittered boxes, dropped objects, false positives."""
    rng = np.random.default_rng(seed)
    out = {}
    for frame, objects in gt.items():
        dets = []
        for o in objects:
            if o.is_dontcare or rng.random() < drop:
                continue
            z = o.location[2]
            jit = rng.normal(0, 1, 9)
            loc = (
                o.location[0] + 0.1 * jit[0],
                o.location[1] + 0.05 * jit[1],
                z + 0.03 * z * jit[2],
            )
            dims = tuple(float(d * (1 + 0.05 * j)) for d, j in zip(o.dims, jit[3:6], strict=True))
            box = tuple(
                float(b + 2.0 * j) for b, j in zip(o.bbox, rng.normal(0, 1, 4), strict=True)
            )
            dry = 0.15 * jit[6]
            score = float(np.clip(0.9 - 0.01 * z + 0.1 * jit[7], 0.01, 1.0))
            dets.append(replace(o, bbox=box, dims=dims, location=loc, rotation_y=o.rotation_y + dry,
                                alpha=o.alpha + dry, score=score))  # fmt: skip
        for _ in range(rng.poisson(false_per_frame)):
            x1, y1, h = rng.uniform(0, 1100), rng.uniform(120, 250), rng.uniform(20, 120)
            kind = ["Car", "Pedestrian", "Cyclist"][rng.integers(3)]
            loc = (float(rng.uniform(-15, 15)), 1.7, float(rng.uniform(5, 60)))
            dets.append(det(float(rng.uniform(0, 0.6)), kind=kind, box=(x1, y1, x1 + 1.5 * h, y1 + h),
                            loc=loc, dims=(1.5, 1.6, 3.9), ry=float(rng.uniform(-3, 3))))  # fmt: skip
        out[frame] = dets
    return out


# --- tests ---------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1])
def test_matches_a_literal_port_of_the_devkit_on_crowded_random_scenes(seed):
    gt, pred = random_scenes(seed)
    curves = evaluate_curves(gt, pred)
    frames = list(gt)
    checked = 0
    for (cls, difficulty, metric, min_ov), curve in curves.items():
        diff = DIFFICULTIES.index(difficulty)
        precision, aos = reference_curves(
            [gt[f] for f in frames], [pred[f] for f in frames], cls, diff, metric, min_ov
        )
        np.testing.assert_allclose(
            curve.precision, precision, atol=1e-12, err_msg=str((cls, difficulty, metric))
        )
        if metric == "bbox":
            np.testing.assert_allclose(curve.orientation, aos, atol=1e-12)
        checked += curve.n_gt > 0 and 0 < curve.precision[0] < 1
    assert checked >= 20  # most curves are neither empty nor trivial


def spread_scenes(n_frames):
    """Frames of five objects side by side (no two overlap) cycling through classes and the
    difficulty levels, with DontCare, Van and Person_sitting rows in between."""
    kinds = ["Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Car", "Cyclist"]
    levels = [(0.0, 0, 50), (0.2, 1, 30), (0.4, 2, 27), (0.0, 0, 45), (0.3, 1, 60)]
    gt = {}
    for f in range(n_frames):
        objects = []
        for k in range(5):
            trunc, occ, h = levels[(f + k) % len(levels)]
            x1 = 20 + 240 * k
            objects.append(obj(kinds[(f + 2 * k) % len(kinds)], (x1, 150, x1 + 1.5 * h, 150 + h),
                               (-12.0 + 6 * k, 1.6, 25.0), ry=0.3 * k, trunc=trunc, occ=occ))  # fmt: skip
        objects.insert(
            f % 5,
            replace(DONTCARE, bbox=(20.0 + 240 * (f % 5), 300.0, 100.0 + 240 * (f % 5), 360.0)),
        )
        gt[f"{f:06d}"] = objects
    return gt


def test_perfect_predictions_give_100_everywhere():
    gt = spread_scenes(160)
    pred = {f: [replace(o, score=1.0) for o in objs if not o.is_dontcare] for f, objs in gt.items()}
    curves = evaluate_curves(gt, pred)
    assert min(c.n_gt for c in curves.values()) >= 41  # (fewer objects cannot reach 100)
    report = evaluate_kitti(gt, pred)
    for cls in report:
        for setting in report[cls].values():
            for metric in setting.values():
                assert metric == {"AP40": [100.0] * 3, "AP11": [100.0] * 3}


def test_perfect_predictions_on_the_real_val_split(kitti_root):
    frames = read_split(kitti_root / "ImageSets" / "val.txt")
    gt = load_labels(kitti_root / "training" / "label_2", frames)
    pred = {f: [replace(o, score=1.0) for o in objs if not o.is_dontcare] for f, objs in gt.items()}
    report = evaluate_kitti(gt, pred)
    values = [
        v for c in report.values() for s in c.values() for m in s.values() for v in m.values()
    ]
    assert values == [[100.0] * 3] * len(values)


def _hand_built():
    """40 easy cars (one per frame), 30 found at scores 0.99, 0.98, ..., 0.70, 10 missed.

    False positives at 0.995, 0.905, 0.805, 0.755, 0.705 (and one at 0.005, below every
    threshold). Ignored at 0.999: a car on a Van, a car in a DontCare region (2D only), a car
    30 px tall (easy only), a pedestrian over a car, a car on an occluded car (easy, moderate).
    """
    gt, pred = {}, {}
    for k in range(40):
        frame = f"{k:06d}"
        gt[frame] = [obj(alpha=0.0)]
        if k < 30:
            turned = 1.57 if k in (2, 5) else 0.0  # orientation similarity ~0.5 for these
            pred[frame] = [det(round(0.99 - 0.01 * k, 2), alpha=turned)]
        elif k < 35:
            pred[frame] = []  # (frames 36..39 get no entry at all: missing files)
    for k, score in enumerate([0.995, 0.905, 0.805, 0.755, 0.705, 0.005]):
        pred[f"{30 + k:06d}"] = [det(score, **FAR)]
    van = obj("Van", box=(400, 150, 500, 200), loc=(2.0, 1.6, 25.0))
    gt["000000"].append(van)
    pred["000000"].append(det(0.999, box=van.bbox, loc=van.location))
    gt["000001"].append(DONTCARE)
    pred["000001"].append(det(0.999, box=(550, 150, 650, 200), loc=(0.5, 1.6, 30.0)))
    pred["000002"].append(det(0.999, box=(800, 150, 840, 180), loc=(9.0, 1.6, 45.0)))  # 30 px
    pred["000003"].append(det(0.999, kind="Pedestrian", box=(100, 150, 200, 200)))
    occluded = obj(box=(400, 150, 500, 200), loc=(2.0, 1.6, 25.0), occ=2)
    gt["000004"].append(occluded)
    pred["000004"].append(det(0.999, box=occluded.bbox, loc=occluded.location))
    return gt, pred


def _expected_ap(tp_fp, n_sample=41):
    """By hand: the curve at one threshold per TP (n_gt = 40), max over higher recall."""
    precision = [tp / (tp + fp) for tp, fp in tp_fp] + [0.0] * (n_sample - len(tp_fp))
    interpolated = [max(precision[k:]) for k in range(n_sample)]
    return sum(interpolated[1:]) / 40 * 100, sum(interpolated[0::4]) / 11 * 100, interpolated


def test_hand_built_case_gives_the_exact_ap():
    gt, pred = _hand_built()
    report = evaluate_kitti(gt, pred, classes=["Car"])["Car"]
    fp_at = [0.995, 0.905, 0.805, 0.755, 0.705]
    scores = [round(0.99 - 0.01 * k, 2) for k in range(30)]  # with n_gt = 40 each TP is a threshold
    counted = [(k + 1, sum(f >= s for f in fp_at)) for k, s in enumerate(scores)]
    ap40, ap11, _ = _expected_ap(counted)
    easy = report["strict"]["bbox"]
    assert easy["AP40"][0] == pytest.approx(ap40, abs=1e-12)
    assert easy["AP11"][0] == pytest.approx(ap11, abs=1e-12)
    # BEV / 3D: the detection in the DontCare region is a false positive (no 3D DontCare box).
    ap40_3d, ap11_3d, _ = _expected_ap([(tp, fp + 1) for tp, fp in counted])
    for metric in ("bev", "3d"):
        for setting in ("strict", "loose"):
            assert report[setting][metric]["AP40"][0] == pytest.approx(ap40_3d, abs=1e-12)
            assert report[setting][metric]["AP11"][0] == pytest.approx(ap11_3d, abs=1e-12)
    # Moderate: the 30 px car now counts and is a false positive at 0.999 everywhere.
    assert report["strict"]["bbox"]["AP40"][1] == pytest.approx(
        _expected_ap([(tp, fp + 1) for tp, fp in counted])[0]
    )
    assert report["strict"]["3d"]["AP40"][1] == pytest.approx(
        _expected_ap([(tp, fp + 2) for tp, fp in counted])[0]
    )
    # AOS: the two TPs turned by 90 degrees count 0.5 each.
    half = (1 + math.cos(1.57)) / 2
    sims = [sum(half if j in (2, 5) else 1.0 for j in range(k + 1)) for k in range(30)]
    aos = [s / (tp + fp) for s, (tp, fp) in zip(sims, counted, strict=True)] + [0.0] * 11
    aos_ap40 = sum(max(aos[k:]) for k in range(1, 41)) / 40 * 100
    assert report["strict"]["aos"]["AP40"][0] == pytest.approx(aos_ap40, abs=1e-12)
    assert report["strict"]["aos"]["AP40"][0] < easy["AP40"][0]


def test_hand_built_counts_per_threshold():
    gt, pred = _hand_built()
    curves = evaluate_curves(gt, pred, classes=["Car"])
    easy = curves[("Car", "easy", "bbox", 0.7)]
    assert easy.n_gt == 40
    np.testing.assert_array_equal(easy.thresholds, [round(0.99 - 0.01 * k, 2) for k in range(30)])
    np.testing.assert_array_equal(easy.tp, np.arange(1, 31))
    assert easy.fp[0] == 1 and easy.fp[9] == 2 and easy.fp[-1] == 5
    hard = curves[("Car", "hard", "bbox", 0.7)]
    assert hard.n_gt == 41 and hard.thresholds[0] == 0.999  # the occluded car counts when hard


def test_small_sets_follow_the_devkit_recall_discretisation():
    # 3 objects, all found: only 3 score thresholds, so the 41-point curve is 1, 1, 1, 0, ...
    gt = {f"{k}": [obj()] for k in range(3)}
    pred = {f"{k}": [det(0.9 - 0.1 * k)] for k in range(3)}
    ap = evaluate_kitti(gt, pred, classes=["Car"])["Car"]["strict"]["bbox"]
    assert ap["AP40"][0] == pytest.approx(2 / 40 * 100)
    assert ap["AP11"][0] == pytest.approx(1 / 11 * 100)


def test_score_thresholds_take_the_devkit_recall_steps():
    np.testing.assert_array_equal(score_thresholds([0.7, 0.9], 3), [0.9, 0.7])
    scores = np.linspace(1.0, 0.001, 400)
    chosen = score_thresholds(scores, 400)
    assert len(chosen) == 41
    index = [int(np.flatnonzero(scores == c)[0]) for c in chosen]
    assert index[:3] == [0, 9, 19] and index[-1] == 399  # recall 1/400 ~ 0, then 10/400, 20/400
    assert len(score_thresholds(scores[:200], 400)) == 21  # half the objects: recall 0 .. 0.5
    assert len(score_thresholds([], 10)) == 0


def test_overlap_must_exceed_the_threshold_strictly():
    # 2D IoU exactly 0.7 (a 100 x 50 box against one 70 px wide inside it) is not a match.
    gt = {f"{k}": [obj()] for k in range(50)}
    pred = {f"{k}": [det(0.5, box=(100, 150, 170, 200))] for k in range(50)}
    curve = evaluate_curves(gt, pred, classes=["Car"])[("Car", "easy", "bbox", 0.7)]
    assert curve.tp.sum() == 0 and curve.precision.max() == 0
    pred = {f"{k}": [det(0.5, box=(100, 150, 171, 200))] for k in range(50)}
    assert evaluate_kitti(gt, pred, classes=["Car"])["Car"]["strict"]["bbox"]["AP40"][0] == 100.0


def test_bev_and_3d_overlaps_exactly_at_the_threshold_are_not_matches():
    # A car with twice the ground truth's length on the same centre: BEV and 3D IoU are
    # exactly 0.5 (dyadic numbers, no rounding), the loose Car threshold, so no match; a
    # hair shorter and it matches. 50 frames so the curve has its 41 points.
    gt = {f"{k}": [obj(loc=(0.0, 1.5, 20.0), dims=(1.5, 2.0, 4.0))] for k in range(50)}
    for length, found in ((8.0, False), (7.99, True)):
        pred = {f: [det(0.5, loc=(0.0, 1.5, 20.0), dims=(1.5, 2.0, length))] for f in gt}
        loose = evaluate_kitti(gt, pred, classes=["Car"])["Car"]["loose"]
        for metric in ("bev", "3d"):
            assert loose[metric]["AP40"][0] == (100.0 if found else 0.0), (length, metric)


def test_difficulty_filters_on_height_occlusion_truncation():
    boxes = {"h40": (100, 150, 200, 190), "h39": (100, 150, 200, 189.99)}
    cases = [
        (obj(box=boxes["h40"]), (1, 1, 1)),  # exactly 40 px tall: easy (the devkit's "<")
        (obj(box=boxes["h39"]), (0, 1, 1)),
        (obj(occ=1), (0, 1, 1)),
        (obj(occ=2), (0, 0, 1)),
        (obj(occ=3), (0, 0, 0)),
        (obj(trunc=0.15), (1, 1, 1)),
        (obj(trunc=0.16), (0, 1, 1)),
        (obj(trunc=0.5), (0, 0, 1)),
        (obj(trunc=0.51), (0, 0, 0)),
        (obj(box=(100, 150, 200, 174.9)), (0, 0, 0)),
    ]
    for g, counted in cases:
        curves = evaluate_curves({"a": [g]}, {"a": [det(0.8, box=g.bbox)]}, classes=["Car"])
        got = tuple(curves[("Car", d, "bbox", 0.7)].n_gt for d in DIFFICULTIES)
        assert got == counted, (g, got)
        # An ignored object takes its detection without a TP or a FP.
        for d, c in zip(DIFFICULTIES, counted, strict=True):
            curve = curves[("Car", d, "bbox", 0.7)]
            assert (curve.tp.tolist(), curve.fp.tolist()) == (([1], [0]) if c else ([], []))


def test_small_detections_are_ignored_and_shield_their_object():
    big = obj(box=(100, 150, 200, 200))
    small = det(0.9, box=(100, 150, 200, 189.9))  # 39.9 px: ignored for easy, counts for moderate
    gt = {"a": [big], "b": [obj()]}
    pred = {"a": [small], "b": [det(0.5), det(0.95, box=(100, 300, 150, 339.5))]}
    curves = evaluate_curves(gt, pred, classes=["Car"])
    easy, moderate = curves[("Car", "easy", "bbox", 0.7)], curves[("Car", "moderate", "bbox", 0.7)]
    # easy: the small detection is assigned to "a" (neither TP nor FN); 39.5 px FP ignored too
    assert (easy.n_gt, easy.thresholds.tolist(), easy.tp.tolist(), easy.fp.tolist()) == (
        2,
        [0.5],
        [1],
        [0],
    )
    assert moderate.thresholds.tolist() == [0.9, 0.5]
    assert (moderate.tp.tolist(), moderate.fp.tolist()) == ([1, 2], [1, 1])


def test_neighbour_classes_and_dontcare_are_not_false_positives():
    van = obj("Van")
    sitting = obj(
        "Person_sitting", box=(300, 150, 330, 220), loc=(1.0, 1.6, 15.0), dims=(1.2, 0.6, 0.8)
    )
    truck = obj("Truck", box=(250, 230, 350, 330), loc=(4.0, 1.6, 18.0))
    ped = obj("Pedestrian", box=(400, 150, 430, 220), loc=(3.0, 1.6, 15.0), dims=(1.7, 0.6, 0.8))
    cyclist = obj("Cyclist", box=(600, 150, 640, 220), loc=(6.0, 1.6, 15.0), dims=(1.7, 0.6, 1.8))
    gt = {"a": [van, sitting, truck, DONTCARE], "b": [obj(), ped, cyclist]}
    pred = {
        "a": [
            det(0.9, box=van.bbox, loc=van.location),  # Car on a Van: ignored
            det(0.9, kind="Pedestrian", box=sitting.bbox, loc=sitting.location, dims=sitting.dims),
            det(0.9, box=truck.bbox, loc=truck.location),  # Car on a Truck: a false positive
            det(0.9, kind="Cyclist", box=(520, 120, 690, 280), loc=(30.0, 1.6, 5.0)),  # in DontCare
        ],
        "b": [det(0.8), replace(ped, score=0.7), replace(cyclist, score=0.6)],
    }
    curves = evaluate_curves(gt, pred)
    for key, n_tp_fp in [
        (("Car", "easy", "bbox", 0.7), (1, [1], [1])),
        (("Car", "easy", "3d", 0.7), (1, [1], [1])),
        (("Pedestrian", "easy", "bbox", 0.5), (1, [1], [0])),
        (("Pedestrian", "hard", "3d", 0.25), (1, [1], [0])),
        (("Cyclist", "easy", "bbox", 0.5), (1, [1], [0])),  # the DontCare detection is not a FP
        (("Cyclist", "easy", "3d", 0.5), (1, [1], [1])),  # ... except in 3D
    ]:
        curve = curves[key]
        assert (curve.n_gt, curve.tp.tolist(), curve.fp.tolist()) == n_tp_fp, key


def test_dontcare_applies_to_2d_only():
    gt = {f"{k}": [obj(), DONTCARE] for k in range(60)}
    pred = {
        f"{k}": [det(0.9), det(0.95, box=(550, 150, 650, 200), loc=(0.5, 1.6, 30.0))]
        for k in range(60)
    }
    report = evaluate_kitti(gt, pred, classes=["Car"])["Car"]["strict"]
    assert report["bbox"]["AP40"] == [100.0] * 3
    assert report["3d"]["AP40"] == pytest.approx([50.0] * 3)  # every frame: one TP, one FP above it


def test_recall_pass_takes_the_highest_score_and_precision_pass_the_best_overlap():
    # One car, two candidates: a (IoU 0.98, score 0.5, right heading) and b (IoU 0.76, score
    # 0.9, heading reversed); a second frame adds a TP at 0.4 so there is a low threshold.
    gt = {"a": [obj(alpha=0.0)], "b": [obj(alpha=0.0)]}
    a = det(0.5, box=(100, 150, 198, 200), alpha=0.0)
    b = det(0.9, box=(100, 150, 176, 200), alpha=math.pi)
    pred = {"a": [a, b], "b": [det(0.4, alpha=0.0)]}
    curve = evaluate_curves(gt, pred, classes=["Car"])[("Car", "easy", "bbox", 0.7)]
    # thresholds from the recall pass: b (highest score) for "a", then 0.4
    assert (curve.thresholds.tolist(), curve.tp.tolist(), curve.fp.tolist()) == (
        [0.9, 0.4],
        [1, 2],
        [0, 1],
    )
    # at 0.9 only b is there (similarity 0); at 0.4 a wins on overlap: similarity 2 over 3
    assert curve.orientation[:3].tolist() == pytest.approx([2 / 3, 2 / 3, 0.0])
    # Ties: a false positive with exactly the TP's score is counted at that threshold.
    pred = {"a": [det(0.9), det(0.9, **FAR)]}
    curve = evaluate_curves({"a": gt["a"]}, pred, classes=["Car"])[("Car", "easy", "bbox", 0.7)]
    assert (curve.tp.tolist(), curve.fp.tolist()) == ([1], [1])


def test_classes_are_matched_case_insensitively():
    gt = {f"{k}": [obj("car")] for k in range(50)}
    pred = {f"{k}": [det(0.9, kind="CAR")] for k in range(50)}
    assert evaluate_kitti(gt, pred, classes=["Car"])["Car"]["loose"]["3d"]["AP11"] == [100.0] * 3


def test_directories_split_missing_files_and_bad_lines(tmp_path):
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    gt, pred = _hand_built()
    for frame, objects in gt.items():
        write_label(gt_dir / f"{frame}.txt", objects)
    for frame, objects in pred.items():
        write_label(pred_dir / f"{frame}.txt", objects)
    assert not (pred_dir / "000039.txt").exists()  # a missing file: no detections
    from_dirs = evaluate_kitti(gt_dir, pred_dir, classes=["Car"])
    assert from_dirs == evaluate_kitti(gt, pred, classes=["Car"])
    # --split restricts the frames: without the 10 missed cars the recall reaches 30/30
    split = tmp_path / "split.txt"
    split.write_text("".join(f"{k:06d}\n" for k in range(30)))
    assert read_split(split) == [f"{k:06d}" for k in range(30)]
    sub = evaluate_kitti(gt_dir, pred_dir, read_split(split), classes=["Car"])
    assert sub["Car"]["strict"]["bbox"]["AP40"][0] > from_dirs["Car"]["strict"]["bbox"]["AP40"][0]
    # malformed and score-less lines fail with file and line
    lines = (pred_dir / "000003.txt").read_text().splitlines()
    (pred_dir / "000003.txt").write_text(lines[0] + "\nCar 0.00 0 x 1 2 3 4 1 1 1 1 1 1 0 0.5\n")
    with pytest.raises(KittiFormatError, match=r"000003\.txt:2: field 'alpha'"):
        evaluate_kitti(gt_dir, pred_dir)
    (pred_dir / "000003.txt").write_text("\n" + format_label_line(obj()) + "\n")
    with pytest.raises(KittiFormatError, match=r"000003\.txt:2: a detection needs a score"):
        evaluate_kitti(gt_dir, pred_dir)
    with pytest.raises(FileNotFoundError, match="000099"):
        load_labels(gt_dir, ["000099"])
    with pytest.raises(ValueError, match="no score"):
        evaluate_kitti(gt, {"000000": [obj()]})


def test_cli_prints_the_table_and_writes_the_json_shape(tmp_path, capsys):
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    gt, pred = _hand_built()
    for frame, objects in gt.items():
        write_label(gt_dir / f"{frame}.txt", objects)
    for frame, objects in pred.items():
        write_label(pred_dir / f"{frame}.txt", objects)
    out = tmp_path / "ap.json"
    assert cli_main(["eval", "--gt", str(gt_dir), "--pred", str(pred_dir), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    report = json.loads(out.read_text())
    assert list(report) == ["Car", "Pedestrian", "Cyclist"]
    for cls in report:
        assert list(report[cls]) == ["strict", "loose"]
        for setting in report[cls].values():
            assert list(setting) == ["bbox", "bev", "3d", "aos"]
            assert all(
                list(m) == ["AP40", "AP11"] and all(len(v) == 3 for v in m.values())
                for m in setting.values()
            )
    easy = report["Car"]["strict"]["bbox"]["AP40"][0]
    assert f"Car AP_R40@0.70, 0.70, 0.70:\nbbox AP:{easy:.4f}" in text
    assert (
        "Pedestrian AP@0.50, 0.25, 0.25:" in text
        and "40 frames (36 with a prediction file)" in text
    )
    assert format_table(report) in text
    # bad input: the error names the file and line, exit status 2
    (pred_dir / "000001.txt").write_text("Car 1 2\n")
    assert cli_main(["eval", "--gt", str(gt_dir), "--pred", str(pred_dir)]) == 2
    assert "000001.txt:1: expected 15 or 16 columns" in capsys.readouterr().err


def test_overlap_settings_are_the_devkit_sets():
    assert OVERLAPS["strict"] == {
        "Car": (0.7, 0.7, 0.7),
        "Pedestrian": (0.5, 0.5, 0.5),
        "Cyclist": (0.5, 0.5, 0.5),
    }
    assert OVERLAPS["loose"] == {
        "Car": (0.7, 0.5, 0.5),
        "Pedestrian": (0.5, 0.25, 0.25),
        "Cyclist": (0.5, 0.25, 0.25),
    }


def test_real_val_split_against_perturbed_copies(kitti_root):
    """The whole 3,769-frame val split in seconds, and the reference port agrees on a slice."""
    frames = read_split(kitti_root / "ImageSets" / "val.txt")
    gt = load_labels(kitti_root / "training" / "label_2", frames)
    pred = perturbed(gt, seed=0)
    start = time.perf_counter()
    report = evaluate_kitti(gt, pred)
    elapsed = time.perf_counter() - start
    assert len(frames) == 3769 and elapsed < 30.0
    car = report["Car"]
    # 10 % of the objects dropped: recall stays under 0.9, so AP40 can't pass 90
    assert 75 < car["strict"]["bbox"]["AP40"][1] < 90
    # depth jittered by 3 % hurts 3D at IoU 0.7 far more than 2D boxes jittered by 2 px
    assert car["strict"]["3d"]["AP40"][1] < 15 < 40 < car["loose"]["3d"]["AP40"][1]
    for cls in report:
        for metric in ("bev", "3d"):
            strict, loose = (
                report[cls]["strict"][metric]["AP40"],
                report[cls]["loose"][metric]["AP40"],
            )
            assert all(0 < s < lo for s, lo in zip(strict, loose, strict=True))
    subset = frames[:150]
    curves = evaluate_curves(gt, pred, subset)
    for key in [
        ("Car", "moderate", "3d", 0.7),
        ("Car", "easy", "bbox", 0.7),
        ("Pedestrian", "hard", "bev", 0.25),
    ]:
        cls, difficulty, metric, min_ov = key
        precision, _ = reference_curves([gt[f] for f in subset], [pred[f] for f in subset], cls,
                                        DIFFICULTIES.index(difficulty), metric, min_ov)  # fmt: skip
        np.testing.assert_allclose(curves[key].precision, precision, atol=1e-12)
