"""bench.accuracy's real-frame report: recall and false positives by score threshold, the
size bias of found cars, and the library versions and CPU every report records."""

import cv2
import numpy as np
import onnxruntime

from bench.accuracy import car_recall, size_bias, threshold_sweep
from bench.environment import library_versions
from kitti.io import KittiObject
from models.cpu import cpu_facts, int8_products_saturate


def _row(kind, box, score=None, z=20.0):
    return KittiObject(kind, 0.0, 0, 0.0, box, (1.5, 1.6, 3.9), (0.0, 1.6, z), 0.0, score)


def test_sweep_counts_found_cars_and_false_positives_per_threshold():
    gt = {"a": [_row("Car", (100, 100, 200, 180)), _row("Car", (400, 100, 500, 180)),
                _row("DontCare", (700, 100, 800, 180))]}  # fmt: skip
    pred = {"a": [
        _row("Car", (102, 101, 201, 181), 0.5),  # finds car 1
        _row("Car", (398, 100, 500, 182), 0.18),  # finds car 2, low score
        _row("Car", (900, 100, 960, 160), 0.35),  # a false positive
        _row("Car", (702, 102, 798, 178), 0.6),  # on DontCare: not a false positive
    ]}  # fmt: skip
    assert car_recall(gt["a"], pred["a"], 0.1) == (2, 2)
    assert car_recall(gt["a"], pred["a"], 0.2) == (1, 2)
    rows = {r["threshold"]: r for r in threshold_sweep(gt, pred, ["a"])}
    assert rows[0.15]["car_recall"] == 1.0 and rows[0.2]["car_recall"] == 0.5
    assert rows[0.3]["fp_per_frame"] == 1.0 and rows[0.4]["fp_per_frame"] == 0.0


def test_size_bias_is_the_median_ratio_over_found_cars_only():
    gt = {"a": [_row("Car", (100, 100, 200, 200)), _row("Car", (400, 100, 500, 200)),
                _row("Car", (700, 100, 800, 200))], "b": []}  # fmt: skip
    pred = {"a": [
        _row("Car", (105, 105, 195, 195), 0.5, z=22.0),  # 0.9 x the height, 1.1 x the depth
        _row("Car", (405, 110, 495, 190), 0.2, z=24.0),  # 0.8 x, 1.2 x
        _row("Pedestrian", (700, 100, 800, 200), 0.9, z=10.0),  # another class: not a car
        _row("Car", (1000, 100, 1100, 200), 0.9, z=10.0),  # overlaps no car
    ], "b": [_row("Car", (0, 0, 50, 50), 0.9)]}  # fmt: skip
    bias = size_bias(gt, pred, ["a", "b"])
    assert bias["cars"] == 2
    assert abs(bias["box_height"] - 0.85) < 1e-9 and abs(bias["depth"] - 1.15) < 1e-9
    assert size_bias(gt, {"a": [], "b": []}, ["a", "b"]) == {"cars": 0, "box_height": None,
                                                              "depth": None}  # fmt: skip


def test_reports_name_the_library_versions_they_were_measured_with():
    versions = library_versions()
    assert versions["numpy"] == np.__version__
    assert versions["onnxruntime"] == onnxruntime.__version__
    # the wheel's version has a fourth, build number, field: 5.1.0.95 is OpenCV 5.1.0
    assert versions["opencv-python-headless"].split(".")[:3] == cv2.__version__.split(".")[:3]


def test_real_report_gives_recall_and_false_positives_at_the_default_threshold(tmp_path):
    import pytest

    from bench.accuracy import real_report, real_table
    from kitti.dataset import KittiDataset
    from models.runtime import DEFAULT_MODEL
    from monopair.cli import main
    from monopair.pipeline import Detector

    if not DEFAULT_MODEL.exists():
        pytest.skip("default model not present")
    root = tmp_path / "d"  # any labelled KITTI-layout root stands in for the real frames
    assert main(["synth", str(root), "--frames", "3", "--seed", "5", "--workers", "1"]) == 0
    report = real_report(root, Detector(DEFAULT_MODEL), 0.1, 0.25)
    ds = KittiDataset(root)
    gt = {f: ds.label(f) for f in ds.frames(None)}
    assert report["default_score_threshold"] == 0.25
    cars = sum(g.type == "Car" for labels in gt.values() for g in labels)
    for mode in ("off", "on"):
        recall = report[mode]["car_recall"]
        assert 0.0 <= recall <= 1.0 and (recall * cars) == pytest.approx(round(recall * cars))
    # the sweep's row at a threshold equal to the default gives the same recall (refinement off)
    report_at_sweep_point = real_report(root, Detector(DEFAULT_MODEL), 0.1, 0.2)
    row = next(r for r in report_at_sweep_point["sweep_off"] if r["threshold"] == 0.2)
    assert report_at_sweep_point["off"]["car_recall"] == row["car_recall"]
    assert report_at_sweep_point["off"]["fp_per_frame"] == row["fp_per_frame"]
    table = real_table({"Car": _ap_cells()}, {"Car": _ap_cells()}, report)
    assert (
        f"{100 * report['off']['car_recall']:.0f}% / {report['off']['fp_per_frame']:.2f}" in table
    )


def _ap_cells() -> dict:
    cell = {"AP40": [1.0, 2.0, 3.0]}
    return {"strict": {"bbox": cell, "3d": cell}, "loose": {"bev": cell, "3d": cell}}


def test_jpeg_round_trip_is_the_frame_a_camera_would_upload(tmp_path):
    """--jpeg Q: the frame comes back the same size, close to the original, and closer at a
    higher quality; without Q it is the file's own pixels."""
    from bench.accuracy import load_image

    rng = np.random.default_rng(0)
    smooth = cv2.GaussianBlur(rng.integers(0, 255, (96, 160, 3), dtype=np.uint8), (9, 9), 3)
    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), cv2.cvtColor(smooth, cv2.COLOR_RGB2BGR))
    np.testing.assert_array_equal(load_image(path), smooth)
    errors = []
    for quality in (50, 95):
        image = load_image(path, quality)
        assert image.shape == smooth.shape and image.dtype == np.uint8
        errors.append(np.abs(image.astype(int) - smooth).mean())
    assert 0 < errors[1] < errors[0] < 8


def test_scalar_pair_sigma_refines_with_the_mean_of_each_pairs_three(tmp_path):
    """--scalar-pair-sigma: the solve gets one sigma^k per pair, the mean of its per-axis
    ones, and nothing else changes; with per-axis sigma^k that differ the boxes move
    differently."""
    from dataclasses import replace

    import pytest

    from bench.accuracy import ScalarPairSigmaDetector
    from kitti.dataset import KittiDataset
    from models.runtime import DEFAULT_MODEL
    from monopair.cli import main
    from monopair.pipeline import Detector, PipelineOptions

    if not DEFAULT_MODEL.exists():
        pytest.skip("default model not present")
    root = tmp_path / "d"
    assert main(["synth", str(root), "--frames", "4", "--seed", "7", "--workers", "1"]) == 0
    ds = KittiDataset(root)
    per_axis, scalar = Detector(DEFAULT_MODEL), ScalarPairSigmaDetector(DEFAULT_MODEL)
    options = PipelineOptions(score_threshold=0.1, refine=False, pair_score_threshold=0.1)
    refined = 0
    for frame in ds.frames(None):
        image = cv2.cvtColor(cv2.imread(str(ds.image_path(frame))), cv2.COLOR_BGR2RGB)
        calib = ds.calib(frame).camera
        found = per_axis.detect(image, calib, options)
        pairs = found.pairs
        if not len(pairs):
            continue
        assert pairs.sigma.shape == (len(pairs), 3)
        got, _ = scalar.refine(found.detections, pairs, calib)
        want, _ = per_axis.refine(
            found.detections, replace(pairs, sigma=pairs.sigma.mean(1)), calib
        )
        np.testing.assert_array_equal(got.location, want.location)
        own, _ = per_axis.refine(found.detections, pairs, calib)
        if got.refined.any():
            refined += 1
            assert not np.allclose(got.location[got.refined], own.location[got.refined])
    assert refined  # the frames had pairs to refine


def test_accuracy_report_end_to_end_names_its_cpu(tmp_path, capsys):
    """python -m bench.accuracy on a few rendered frames with the embedded model: the tables
    print, and the markdown and the JSON say which CPU measured them (an int8 file computes
    differently with and without VNNI)."""
    import json

    import pytest

    from bench.accuracy import main
    from models.runtime import DEFAULT_MODEL
    from monopair.cli import main as cli_main

    if not DEFAULT_MODEL.exists():
        pytest.skip("default model not present")
    root = tmp_path / "d"
    assert cli_main(["synth", str(root), "--frames", "4", "--seed", "5", "--workers", "1"]) == 0
    out = tmp_path / "acc.json"
    assert main(["--data", str(root), "--split", "val", "--limit", "2", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "## Table 2 layout: Car AP40 on 2 rendered val frames" in printed
    cpu = cpu_facts()
    assert f"CPU: {cpu['model']}, VNNI: " in printed
    report = json.loads(out.read_text())
    assert report["frames"] == 2 and report["cpu"] == cpu
    assert report["exact_int8"] is int8_products_saturate()  # auto: exact where it saturates
    assert report["libraries"] == library_versions()
