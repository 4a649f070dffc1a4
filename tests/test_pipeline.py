"""The library pipeline and `monopair detect` on the committed default model."""

from dataclasses import replace

import numpy as np
import pytest

from models.decode import DecodeConfig, decode
from models.layout import Layout
from models.runtime import DEFAULT_MODEL
from models.types import Calibration

LAYOUT = Layout()
P = np.array([[707.05, 0.0, 604.08, 45.76], [0.0, 707.05, 180.51, -0.35], [0.0, 0.0, 1.0, 0.005]])
AFFINE = np.array([[0.512, 0.0, 2.0], [0.0, 0.512, 0.0], [0.0, 0.0, 1.0]])


def dense_outputs(fill: float = 0.0) -> dict[str, np.ndarray]:
    H, W = LAYOUT.output_height, LAYOUT.output_width
    out = {b.name: np.full((1, b.channels, H, W), fill, np.float32) for b in LAYOUT.branches}
    for name in ("depth", "sigma_depth", "sigma_offset_3d", "sigma_pair"):
        out[name][:] = 10.0 if name == "depth" else 1.0
    out["dimensions"][:] = np.array([1.5, 1.6, 3.9], np.float32)[None, :, None, None]
    return out


def with_peaks(out, cells):
    for c, y, x in cells:
        out["heatmap"][0, c, y, x] = 0.9
    return out


def test_no_peaks_gives_no_detections():
    dets, pairs = decode(dense_outputs(), LAYOUT, Calibration(P), AFFINE, (1242, 375))
    assert len(dets) == 0 and len(pairs) == 0


def test_non_finite_outputs_are_dropped_not_raised():
    out = with_peaks(dense_outputs(), [(0, 20, 40), (0, 20, 80), (0, 30, 120)])
    out["depth"][0, 0, 20, 40] = np.nan
    out["sigma_depth"][0, 0, 20, 80] = np.inf
    out["pair_distance"][:] = np.nan
    dets, pairs = decode(out, LAYOUT, Calibration(P), AFFINE, (1242, 375))
    assert len(dets) == 1  # NaN depth and infinite sigma_z are both dropped
    assert np.all(np.isfinite(dets.location)) and np.all(np.isfinite(dets.sigma_depth))
    assert len(pairs) == 0  # NaN pair distances never reach the solver


def test_depth_near_zero_and_duplicate_centres():
    out = with_peaks(dense_outputs(), [(0, 20, 40), (0, 20, 42)])
    out["depth"][0, 0, 20, 40] = 1e-4  # behind the near plane: dropped
    dets, _ = decode(out, LAYOUT, Calibration(P), AFFINE, (1242, 375))
    assert len(dets) == 1 and dets.depth[0] == pytest.approx(10.0)
    # Two classes at the same cell: both kept, never paired (different classes).
    out = with_peaks(dense_outputs(), [(0, 20, 40), (1, 20, 40)])
    dets, pairs = decode(
        out, LAYOUT, Calibration(P), AFFINE, (1242, 375), DecodeConfig(score_threshold=0.5)
    )
    assert len(dets) == 2 and len(pairs) == 0


def test_depth_confidence_ranks_sure_depths_first_and_thresholds_the_final_score():
    out = with_peaks(dense_outputs(), [(0, 20, 40), (0, 20, 80), (0, 30, 120)])
    out["heatmap"][0, 0, 20, 40] = 0.95  # the best heatmap peak, with the least sure depth
    out["sigma_depth"][0, 0, 20, 40] = 2.0  # sigma_z / z = 0.2; the others 0.1
    calib = Calibration(P)
    plain, _ = decode(out, LAYOUT, calib, AFFINE, (1242, 375))
    assert plain.score.tolist() == pytest.approx([0.95, 0.9, 0.9])
    config = DecodeConfig(score_threshold=0.3, depth_confidence=5.0)
    ranked, _ = decode(out, LAYOUT, calib, AFFINE, (1242, 375), config)
    # score = peak x exp(-5 sigma_z / z), in descending order
    assert ranked.score.tolist() == pytest.approx([0.9 * np.exp(-0.5)] * 2 + [0.95 * np.exp(-1.0)])
    assert ranked.depth.tolist() == pytest.approx([10.0, 10.0, 10.0])
    assert np.all(ranked.bbox[:2, 0] > ranked.bbox[2, 0])  # the peak at x=40 went last
    # the threshold applies to the final score, and max_detections keeps the best of those
    strict = DecodeConfig(score_threshold=0.5, depth_confidence=5.0, max_detections=1)
    best, _ = decode(out, LAYOUT, calib, AFFINE, (1242, 375), strict)
    assert best.score.tolist() == pytest.approx([0.9 * np.exp(-0.5)])
    none, _ = decode(out, LAYOUT, calib, AFFINE, (1242, 375), replace(strict, score_threshold=0.6))
    assert len(none) == 0


def test_depth_reference_ranks_far_unsure_depths_below_near_sure_ones():
    # the same relative depth error (sigma_z / z = 0.1) at 10 m and at 40 m
    out = with_peaks(dense_outputs(), [(0, 20, 40), (0, 20, 80)])
    out["depth"][0, 0, 20, 80], out["sigma_depth"][0, 0, 20, 80] = 40.0, 4.0
    out["heatmap"][0, 0, 20, 80] = 0.95  # the far one has the better heatmap peak
    calib = Calibration(P)
    relative = DecodeConfig(score_threshold=0.1, depth_confidence=5.0)
    by_relative, _ = decode(out, LAYOUT, calib, AFFINE, (1242, 375), relative)
    assert by_relative.depth.tolist() == pytest.approx([40.0, 10.0])  # the heatmap decides
    absolute = replace(relative, depth_reference=20.0)
    by_absolute, _ = decode(out, LAYOUT, calib, AFFINE, (1242, 375), absolute)
    # score = peak x exp(-5 sigma_z / 20 m): the sure metre beats the unsure four
    assert by_absolute.depth.tolist() == pytest.approx([10.0, 40.0])
    assert by_absolute.score.tolist() == pytest.approx(
        [0.9 * np.exp(-5.0 / 20.0), 0.95 * np.exp(-20.0 / 20.0)]
    )


def test_nms_drops_the_weaker_copy_of_a_car_before_pairs_are_formed():
    # two Car peaks two cells apart (20-cell boxes: IoU 0.82) and a third car far away
    out = with_peaks(dense_outputs(), [(0, 20, 40), (0, 20, 42), (0, 20, 100)])
    out["heatmap"][0, 0, 20, 42] = 0.8
    out["box_size"][:] = 20.0
    calib = Calibration(P)
    both, pairs = decode(out, LAYOUT, calib, AFFINE, (1242, 375))
    assert len(both) == 3
    config = DecodeConfig(nms_iou=0.7)
    kept, kept_pairs = decode(out, LAYOUT, calib, AFFINE, (1242, 375), config)
    assert kept.score.tolist() == pytest.approx([0.9, 0.9])  # the 0.8 copy went
    assert np.all(np.abs(kept.bbox[:, 0] - both.bbox[2, 0]) > 1)  # ... not the far car
    assert np.all(kept_pairs.i < 2) and np.all(kept_pairs.j < 2)  # pairs index kept ones
    # other classes on the same pixels are not duplicates
    out["heatmap"][0, 1, 20, 42], out["heatmap"][0, 0, 20, 42] = 0.8, 0.0
    mixed, _ = decode(out, LAYOUT, calib, AFFINE, (1242, 375), config)
    assert sorted(mixed.cls.tolist()) == [0, 0, 1]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    from monopair.cli import main

    root = tmp_path_factory.mktemp("rendered")
    assert (
        main(
            [
                "synth",
                str(root),
                "--frames",
                "6",
                "--seed",
                "5",
                "--workers",
                "1",
                "--val-fraction",
                "0.5",
            ]
        )
        == 0
    )
    return root


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not present")
def test_detect_data_writes_files_the_evaluator_reads(rendered, tmp_path):
    from kitti.evaluate import evaluate_kitti
    from kitti.io import read_label
    from monopair.cli import main

    out = tmp_path / "pred"
    assert main(["detect", "--data", str(rendered), "--split", "val", "--out", str(out)]) == 0
    frames = (rendered / "ImageSets" / "val.txt").read_text().split()
    assert sorted(p.stem for p in out.glob("*.txt")) == sorted(frames)
    for frame in frames:
        assert all(o.score is not None for o in read_label(out / f"{frame}.txt"))
    report = evaluate_kitti(rendered / "training" / "label_2", out, frames)
    assert set(report) == {"Car", "Pedestrian", "Cyclist"}
    # On its own kind of frames the default model finds cars.
    assert report["Car"]["strict"]["bbox"]["AP40"][2] > 10.0
