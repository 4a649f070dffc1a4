"""Sigma calibration (``monopair calibrate``): scales, coverage, the refinement verdict, and
the decoder applying what the model's metadata says."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from test_targets import H_IN, LAYOUT, P_IN, W_IN, outputs_from_targets, scene

from kitti.io import KittiObject
from models.decode import DecodeConfig, SigmaScale, decode
from models.runtime import DEFAULT_MODEL
from models.targets import encode
from models.types import Calibration
from monopair.calibrate import Ratios, _collect_pairs, match, refinement_verdict


def _decode(scale: SigmaScale):
    t = encode(scene(), P_IN, LAYOUT)
    config = DecodeConfig(score_threshold=0.5, sigma_scale=scale)
    return decode(
        outputs_from_targets(t), LAYOUT, Calibration(P_IN), np.eye(3), (W_IN, H_IN), config
    )


def test_decoder_applies_the_sigma_scales():
    plain, plain_pairs = _decode(SigmaScale())
    scaled, pairs = _decode(SigmaScale(depth=2.0, offset_3d=0.5, pair=(1.0, 3.0, 0.25)))
    np.testing.assert_allclose(scaled.sigma_depth, 2.0 * plain.sigma_depth)
    np.testing.assert_allclose(scaled.sigma_uv, 0.5 * plain.sigma_uv)
    assert pairs.sigma.shape == (len(pairs), 3)
    np.testing.assert_allclose(pairs.sigma, plain_pairs.sigma * [1.0, 3.0, 0.25])
    np.testing.assert_allclose(scaled.location, plain.location)  # sigmas only


def test_sigma_scale_json_round_trip_and_validation():
    scale = SigmaScale(depth=0.6, offset_3d=1.4, pair=(0.3, 0.5, 0.9), location=(1.2, 0.8, 1.1))
    assert SigmaScale.from_json(scale.to_json()) == scale
    older = json.loads(scale.to_json()) | {"location": 1.2}  # one scale for all axes
    assert SigmaScale.from_json(json.dumps(older)).location == (1.2, 1.2, 1.2)
    for bad in ({"depth": -1}, {"pair": [1, 1]}, {"location": float("nan")},
                {"location": [1, 1]}, {"location": [1, -1, 1]}):  # fmt: skip
        raw = json.loads(scale.to_json()) | bad
        with pytest.raises(ValueError):
            SigmaScale.from_json(json.dumps(raw))


def test_coverage_counts_ratios_within_k_sigma():
    ratios = Ratios(depth=[0.5, 1.5, 2.5, 3.5], offset_3d=[0.1] * 4, pair=[[0.5, 2.0, 4.0]] * 2)
    cov = ratios.coverage()
    assert cov["sigma_z"] == {"n": 4, "1sigma": 0.25, "2sigma": 0.5, "3sigma": 0.75}
    assert cov["sigma_k_x"]["1sigma"] == 1.0 and cov["sigma_k_y"]["1sigma"] == 0.0
    assert cov["sigma_k_z"]["3sigma"] == 0.0 and cov["location_sigma_x"]["n"] == 0
    assert cov["location_sigma_x"]["1sigma"] is None  # no samples: JSON null, not NaN


def test_perfect_pairs_have_zero_error():
    dets, pairs = _decode(SigmaScale())
    objs = scene()
    labels = [
        KittiObject(
            type=["Car", "Pedestrian", "Cyclist"][c], truncated=0.0, occluded=0, alpha=float(a),
            bbox=tuple(b), dims=tuple(d), location=tuple(l), rotation_y=float(r),
        )
        for c, a, b, d, l, r in zip(objs.cls, objs.alpha, objs.bbox, objs.dims, objs.location,
                                    objs.rotation_y, strict=True)
    ]  # fmt: skip
    gi = match(dets, labels, LAYOUT.classes)
    assert sorted(gi.tolist()) == [0, 1, 2, 3]
    from monopair.calibrate import label_centres

    ratios = Ratios()
    _collect_pairs(pairs, gi, label_centres(labels), ratios)
    assert len(ratios.pair) == len(pairs) > 0
    np.testing.assert_allclose(ratios.pair, 0.0, atol=1e-3)


def test_match_is_greedy_by_score_and_same_class():
    from models.types import Detections

    det = Detections.empty()
    det = type(det)(
        cls=np.array([0, 0, 1]), score=np.array([0.5, 0.9, 0.8]),
        bbox=np.array([[0, 0, 10, 10], [1, 1, 10, 10], [0, 0, 10, 10]], float),
        dims=np.ones((3, 3)), location=np.ones((3, 3)), rotation_y=np.zeros(3), alpha=np.zeros(3),
    )  # fmt: skip
    gt = [KittiObject("Car", 0.0, 0, 0.0, (0, 0, 10, 10), (1, 1, 1), (0, 0, 5), 0.0)]
    assert match(det, gt, ("Car", "Pedestrian", "Cyclist")).tolist() == [-1, 0, -1]


def _report(ap: float) -> dict:
    cells = {"AP40": [ap, ap, ap]}
    metric = {"bev": cells, "3d": cells}
    return {"Car": {"loose": metric, "strict": metric}}


def _model_with(tmp_path, key: str, entry: dict):
    """The default model with its ``monopair.<key>`` metadata replaced by ``entry``."""
    from models.runtime import METADATA_PREFIX
    from monopair.calibrate import write_metadata

    out = tmp_path / "m.onnx"
    write_metadata(DEFAULT_MODEL, out, {f"{METADATA_PREFIX}{key}": json.dumps(entry)})
    return out


def _noise_frame():
    """A random 1242x375 image and a KITTI camera: noise gives many low peaks."""
    image = np.random.default_rng(0).integers(0, 255, (375, 1242, 3), dtype=np.uint8)
    camera = Calibration(
        np.array([[721.5, 0.0, 609.6, 44.9], [0.0, 721.5, 172.9, 0.2], [0.0, 0.0, 1.0, 0.003]])
    )
    return image, camera


def test_refinement_default_follows_the_measured_gain():
    better = refinement_verdict({"off": _report(10.0), "on": _report(11.0)}, 100)
    assert better["default"] is True and better["car_gain_sum"] == pytest.approx(8.0)
    worse = refinement_verdict({"off": _report(10.0), "on": _report(9.5)}, 100)
    assert worse["default"] is False and worse["delta"]["Car"]["3d@0.7"] == [-0.5] * 3


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not present")
def test_the_refinement_solves_as_the_model_records(tmp_path):
    pytest.importorskip("onnx")  # the train extra rewrites metadata
    from models.runtime import ModelError
    from monopair.pipeline import Detector
    from solver import Weighting

    def model_with(refinement: dict):
        return _model_with(tmp_path, "refinement", refinement)

    measured = model_with(
        {"default": False, "weighting": "inverse_variance", "pair_sigma_factor": 2.0}
    )
    options = Detector(measured).refine_options
    assert options.weighting is Weighting.INVERSE_VARIANCE
    assert options.pair_sigma_factor == (2.0, 2.0, 2.0)  # one number (older models): all axes
    per_axis = model_with({"default": False, "pair_sigma_factor": [2.0, 1000.0, 4.0]})
    assert Detector(per_axis).refine_options.pair_sigma_factor == (2.0, 1000.0, 4.0)
    unmeasured = Detector(model_with({"default": False})).refine_options
    assert unmeasured.weighting is Weighting.PAPER
    assert unmeasured.pair_sigma_factor == (1.0, 1.0, 1.0)
    with pytest.raises(ModelError, match="bad refinement metadata.*'bogus'"):
        Detector(model_with({"default": False, "weighting": "bogus"}))
    for factor in (0, -1, "x", None, [1.0, 2.0], [1.0, 0.0, 1.0]):
        with pytest.raises(ModelError, match="bad refinement metadata"):
            Detector(model_with({"default": False, "pair_sigma_factor": factor}))


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not present")
def test_only_detections_at_the_recorded_pair_threshold_join_pairs(tmp_path):
    """The refinement pairs the detections its default was measured with (``monopair
    calibrate``: those at the recommended threshold), whatever threshold a request reports."""
    pytest.importorskip("onnx")
    from models.runtime import ModelError, describe
    from monopair.pipeline import Detector, PipelineOptions

    image, camera = _noise_frame()
    detector = Detector(_model_with(tmp_path, "refinement", {"pair_score_threshold": 0.3}))
    assert detector.model.info.refine_pair_score_threshold == 0.3
    assert describe(detector.model.info)["pair_score_threshold"] == 0.3
    outputs, affine = detector.infer(image)
    everything = PipelineOptions(score_threshold=0.0, refine=False, max_detections=64)
    unpaired = replace(everything, pair_score_threshold=0.0)  # a request can still pair all
    result = detector.postprocess(outputs, affine, (1242, 375), camera, unpaired)
    dets, pairs = result.detections, result.pairs
    threshold = float(np.sort(dets.score)[::-1][20])  # between many detections
    assert np.any(dets.score[np.concatenate([pairs.i, pairs.j])] < threshold)
    for pair_threshold, recorded in ((threshold, 0.0), (None, threshold)):  # asked, recorded
        detector.model.info.refinement["pair_score_threshold"] = recorded
        options = replace(everything, pair_score_threshold=pair_threshold)
        pairs = detector.postprocess(outputs, affine, (1242, 375), camera, options).pairs
        assert len(pairs) > 0
        assert np.all(dets.score[pairs.i] >= threshold) and np.all(dets.score[pairs.j] >= threshold)
    # files calibrated before the rule were measured pairing every detection
    older = Detector(_model_with(tmp_path, "refinement", {})).model.info
    assert older.refine_pair_score_threshold == 0.0
    for bad in (-0.1, 1.5, "0.2", True, float("nan")):
        with pytest.raises(ModelError, match="bad calibration metadata.*pair_score_threshold"):
            Detector(_model_with(tmp_path, "refinement", {"pair_score_threshold": bad}))


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not present")
def test_the_score_uses_the_depth_confidence_the_model_records(tmp_path):
    pytest.importorskip("onnx")
    from models.runtime import ModelError, describe
    from monopair.pipeline import RENDERED_DEPTH_SCALE, Detector, PipelineOptions

    def model_with(scoring: dict):
        return _model_with(tmp_path, "scoring", scoring)

    image, camera = _noise_frame()
    detector = Detector(model_with({"depth_confidence": 0.0}))
    # every peak kept, so both rankings see the same detections; depths as the network reads
    # them, before the model's depth scale for photographs (the score is computed before it)
    options = PipelineOptions(
        score_threshold=0.0, refine=False, max_detections=64, depth_scale=RENDERED_DEPTH_SCALE
    )
    outputs, affine = detector.infer(image)
    plain = detector.postprocess(outputs, affine, (1242, 375), camera, options).detections
    ranked_model = Detector(model_with({"depth_confidence": 10.0}))
    assert ranked_model.model.info.depth_confidence == 10.0
    assert describe(ranked_model.model.info)["depth_confidence"] == 10.0
    ranked = ranked_model.postprocess(outputs, affine, (1242, 375), camera, options).detections
    assert len(ranked) == len(plain) > 0
    expected = np.sort(plain.score * np.exp(-10.0 * plain.sigma_depth / plain.depth))[::-1]
    assert ranked.score == pytest.approx(expected)
    for bad in (-1.0, "x", None, True, float("inf")):
        with pytest.raises(ModelError, match="bad calibration metadata.*depth_confidence"):
            Detector(model_with({"depth_confidence": bad}))
    # against a fixed depth: the absolute depth error ranks
    absolute = Detector(model_with({"depth_confidence": 5.0, "depth_reference": 20.0}))
    assert describe(absolute.model.info)["depth_reference"] == 20.0
    assert describe(ranked_model.model.info)["depth_reference"] is None
    by_metres = absolute.postprocess(outputs, affine, (1242, 375), camera, options).detections
    expected = np.sort(plain.score * np.exp(-5.0 * plain.sigma_depth / 20.0))[::-1]
    assert by_metres.score == pytest.approx(expected)
    for bad in (0, -20.0, "20", True, float("nan")):
        with pytest.raises(ModelError, match="bad calibration metadata.*depth_reference"):
            Detector(model_with({"depth_confidence": 5.0, "depth_reference": bad}))
    # the recommended threshold is the default of every request that gives none
    assert detector.score_threshold(PipelineOptions()) == 0.3  # unmeasured: the old default
    recommending = Detector(model_with({"depth_confidence": 10.0, "score_threshold": 0.17}))
    assert recommending.score_threshold(PipelineOptions()) == 0.17
    assert recommending.score_threshold(PipelineOptions(score_threshold=0.5)) == 0.5
    shown = recommending.postprocess(outputs, affine, (1242, 375), camera, PipelineOptions())
    assert np.all(shown.detections.score >= 0.17)
    assert len(shown.detections) == np.sum(ranked.score >= 0.17)
    for bad in (-0.1, 1.5, "0.2", float("nan")):
        with pytest.raises(ModelError, match="bad calibration metadata.*score_threshold"):
            Detector(model_with({"score_threshold": bad}))
    # the NMS the model records is the default of every decode
    assert detector.model.info.nms_iou is None and describe(detector.model.info)["nms_iou"] is None
    folding = Detector(model_with({"depth_confidence": 10.0, "nms_iou": 0.5}))
    assert folding.decode_config(options).nms_iou == 0.5
    folded = folding.postprocess(outputs, affine, (1242, 375), camera, options).detections
    assert 0 < len(folded) < len(ranked)  # noise gives overlapping peaks
    for bad in (0, 1.5, "0.5", True):
        with pytest.raises(ModelError, match="bad calibration metadata.*nms_iou"):
            Detector(model_with({"nms_iou": bad}))
    with pytest.raises(ModelError, match="scoring must be a JSON object"):
        Detector(model_with([1]))  # type: ignore[arg-type]


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not present")
def test_val_is_measured_with_every_fitted_scale_applied(tmp_path):
    from kitti.dataset import KittiDataset
    from monopair.calibrate import Frames, Solve, evaluate_val, fit_scales, run_solve, set_scale
    from monopair.cli import main
    from monopair.pipeline import Detector, PipelineOptions
    from solver import Weighting

    root = tmp_path / "d"
    assert main(["synth", str(root), "--frames", "4", "--seed", "2", "--workers", "1"]) == 0
    detector, ds = Detector(DEFAULT_MODEL), KittiDataset(root)
    frames = Frames(detector, ds, ds.frames(None), "infer")
    options = PipelineOptions(score_threshold=0.1)
    base, _ = fit_scales(frames, options)
    set_scale(detector, base)
    off = evaluate_val(frames, options, refine=False)
    run = run_solve(frames, frames, options, Solve(Weighting.PAPER, (2.0, 2.0, 2.0)), base, off)
    # the posterior's location scale (fitted last) is in force while val is measured
    assert detector.model.info.sigma_scale == run.scale
    assert detector.refine_options.weighting is Weighting.PAPER
    assert detector.refine_options.pair_sigma_factor == (2.0, 2.0, 2.0)


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not present")
def test_calibrate_chooses_the_score_depth_confidence_and_records_it(tmp_path):
    pytest.importorskip("onnx")
    from monopair.calibrate import DEPTH_CONFIDENCES, NMS_IOUS, depth_score, setting_name
    from monopair.cli import main
    from monopair.pipeline import Detector

    root = tmp_path / "d"
    assert main(["synth", str(root), "--frames", "6", "--seed", "3", "--workers", "1"]) == 0
    out, report = tmp_path / "calibrated.onnx", tmp_path / "calibration.json"
    args = ["calibrate", str(DEFAULT_MODEL), "--data", str(root), "--out", str(out)]
    assert main([*args, "--train-frames", "3", "--json", str(report)]) == 0
    scoring = json.loads(report.read_text())["scoring"]
    sums = scoring["car_sum_by_setting_on_calibration_frames"]["depth_confidence"]
    names = [setting_name(depth_score(c, r)) for c, r in DEPTH_CONFIDENCES]
    assert list(sums) == names and "10" in names and "5@20m" in names
    # the best sum wins; ties go to the first candidate (the heatmap score alone)
    best = next(
        c_ref
        for c_ref, n in zip(DEPTH_CONFIDENCES, names, strict=True)
        if sums[n] == max(sums.values())
    )
    assert (scoring["depth_confidence"], scoring["depth_reference"]) == best
    nms_sums = scoring["car_sum_by_setting_on_calibration_frames"]["nms_iou"]
    names = ["none" if v is None else f"{v:g}" for v in NMS_IOUS]
    assert list(nms_sums) == names
    best_nms = next(
        v for v, n in zip(NMS_IOUS, names, strict=True) if nms_sums[n] == max(nms_sums.values())
    )
    assert scoring["nms_iou"] == best_nms
    cells = {"bev@0.5", "3d@0.5", "bev@0.7", "3d@0.7", "bbox@0.7"}
    assert set(scoring["delta"]["Car"]) == set(scoring["nms_delta"]["Car"]) == cells
    # the recommended threshold: never under calibrate's own (0.1), recorded with its rule
    assert 0.1 <= scoring["score_threshold"] <= 1.0 and scoring["heatmap_threshold"] == 0.3
    info = Detector(out).model.info
    assert (info.depth_confidence, info.depth_reference) == best and info.scoring == scoring
    assert info.nms_iou == best_nms
    assert info.score_threshold == scoring["score_threshold"]
    # the refinement was measured, and is run, pairing the detections at that threshold
    assert info.refine_pair_score_threshold == scoring["score_threshold"]


def test_recommended_threshold_keeps_the_cars_the_heatmap_found(monkeypatch):
    from types import SimpleNamespace

    import monopair.calibrate as calibrate
    from monopair.pipeline import PipelineOptions

    info = SimpleNamespace(scoring={})
    frames = SimpleNamespace(detector=SimpleNamespace(model=SimpleNamespace(info=info)))

    def matched(frames, options):  # Car scores matched to labels, by depth confidence
        ranked = frames.detector.model.info.scoring["depth_confidence"] > 0
        return np.array([0.6, 0.3, 0.228, 0.15, 0.1] if ranked else [0.9, 0.5, 0.35, 0.2])

    monkeypatch.setattr(calibrate, "matched_car_scores", matched)
    chosen = calibrate.depth_score(10.0, None)
    found = calibrate.recommended_threshold(frames, PipelineOptions(score_threshold=0.1), chosen)
    # three cars at heatmap >= 0.3; the third best ranked score, rounded down
    assert found["cars_found_at_heatmap_threshold"] == 3 and found["score_threshold"] == 0.22
    assert info.scoring == chosen  # the chosen depth score stays in force
    floor = calibrate.recommended_threshold(frames, PipelineOptions(score_threshold=0.25), chosen)
    assert floor["score_threshold"] == 0.25  # never under the threshold calibrate decoded at


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not present")
def test_refined_posterior_sigma_carries_the_models_location_scale():
    """``Detector.refine`` (the service's and bench.accuracy's refinement step): the solve,
    then the refined objects' posterior location sigma times the recorded per-axis scale."""
    from monopair.pipeline import Detector, with_location_sigma
    from solver.refine import refine

    detector = Detector()
    scale = np.asarray(detector.model.info.sigma_scale.location)
    assert not np.allclose(scale, 1.0)  # the default model is calibrated
    dets, pairs = _decode(SigmaScale())
    dets = with_location_sigma(dets, Calibration(P_IN))
    plain, _ = refine(dets, pairs, Calibration(P_IN), detector.refine_options)
    scaled, summary = detector.refine(dets, pairs, Calibration(P_IN))
    assert summary.usable and scaled.refined.any() and not scaled.refined.all()
    r = scaled.refined
    np.testing.assert_allclose(scaled.sigma_location[r], plain.sigma_location[r] * scale)
    np.testing.assert_array_equal(scaled.sigma_location[~r], plain.sigma_location[~r])
    np.testing.assert_array_equal(scaled.location, plain.location)


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not present")
def test_refinement_only_remeasures_the_default_and_keeps_the_calibration(tmp_path):
    pytest.importorskip("onnx")
    from kitti.dataset import KittiDataset
    from models.runtime import METADATA_PREFIX
    from monopair.calibrate import Frames, evaluate_val, refinement_verdict, write_metadata
    from monopair.cli import main
    from monopair.pipeline import RENDERED_DEPTH_SCALE, Detector, PipelineOptions

    root = tmp_path / "d"
    assert main(["synth", str(root), "--frames", "5", "--seed", "4", "--workers", "1"]) == 0
    # the verdict the file copies says the opposite of what its own outputs will measure
    shipped = Detector(DEFAULT_MODEL).model.info
    ds = KittiDataset(root)
    frames = Frames(Detector(DEFAULT_MODEL), ds, ds.frames("val"), "infer")
    # pairs among the detections at the recommended threshold, renderings at their own depth
    # scale, as calibrate measures
    options = PipelineOptions(
        score_threshold=0.1,
        pair_score_threshold=shipped.score_threshold,
        depth_scale=RENDERED_DEPTH_SCALE,
    )
    reports = {r: evaluate_val(frames, options, refine=r == "on") for r in ("off", "on")}
    measured = refinement_verdict(reports, len(frames.frames))
    fp32_verdict = {k: v for k, v in shipped.refinement.items() if k != "calibrated_file_verdict"}
    copied = fp32_verdict | {"default": not measured["default"], "car_gain_sum": 99.0}
    model = tmp_path / "int8.onnx"
    write_metadata(DEFAULT_MODEL, model, {f"{METADATA_PREFIX}refinement": json.dumps(copied)})
    args = ["calibrate", str(model), "--data", str(root), "--refinement-only"]
    assert main([*args, "--json", str(tmp_path / "r.json")]) == 0
    info = Detector(model).model.info
    # the report holds this file's own coverage under the recorded scales, the posterior's too
    coverage = json.loads((tmp_path / "r.json").read_text())["coverage_val"]
    assert {"sigma_z", "sigma_uv", "location_sigma_z"} <= set(coverage)
    assert coverage["sigma_z"]["n"] > 0 and coverage["location_sigma_z"]["n"] > 0
    assert info.refine_pair_score_threshold == shipped.score_threshold
    assert info.refine_default == measured["default"]
    assert info.refinement["delta"] == measured["delta"]
    assert info.refinement["calibrated_file_verdict"] == {
        "default": copied["default"],
        "car_gain_sum": 99.0,
    }
    # measured again, the file keeps the calibrated file's verdict, not its own first one
    assert main(args) == 0
    assert Detector(model).model.info.refinement["calibrated_file_verdict"] == {
        "default": copied["default"],
        "car_gain_sum": 99.0,
    }
    # the calibration it was made with is kept: the solve, the sigma scales, the score
    assert info.refine_weighting == shipped.refine_weighting
    assert info.refinement["pair_sigma_factor"] == shipped.refinement["pair_sigma_factor"]
    assert info.sigma_scale == shipped.sigma_scale and info.scoring == shipped.scoring
    # a file with no calibration to keep is refused with a reason
    bare = tmp_path / "bare.onnx"
    write_metadata(DEFAULT_MODEL, bare, {f"{METADATA_PREFIX}refinement": "{}"})
    with pytest.raises(SystemExit, match="no calibration to keep"):
        main(["calibrate", str(bare), "--data", str(root), "--refinement-only"])


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not present")
def test_refinement_only_can_choose_the_solve_again_from_the_files_own_outputs(tmp_path):
    """--choose-solve: the solve that gains most on --train-split with this file's outputs is
    recorded with every candidate's gain, the posterior location scale is refitted under it,
    and the rest of the calibration (depth, offset and pair scales, score) is kept."""
    pytest.importorskip("onnx")
    from monopair.calibrate import solve_candidates
    from monopair.cli import main
    from monopair.pipeline import Detector

    root = tmp_path / "d"
    assert main(["synth", str(root), "--frames", "5", "--seed", "4", "--workers", "1"]) == 0
    shipped = Detector(DEFAULT_MODEL).model.info
    model = tmp_path / "int8.onnx"
    args = ["calibrate", str(DEFAULT_MODEL), "--data", str(root), "--refinement-only"]
    args += ["--choose-solve", "--train-split", "val", "--out", str(model)]
    assert main([*args, "--json", str(tmp_path / "r.json")]) == 0
    info = Detector(model).model.info
    gains = info.refinement["car_gain_sum_by_solve_on_calibration_frames"]
    names = [s.name for s in solve_candidates()]
    assert set(gains) == set(names)  # the metadata sorts its keys
    best = max(names, key=lambda n: gains[n])
    chosen = next(s for s in solve_candidates() if s.name == best)
    assert info.refinement["solve_chosen_on"] == "this file"
    assert info.refine_weighting == chosen.weighting
    assert tuple(info.refinement["pair_sigma_factor"]) == chosen.pair_sigma_factor
    kept = ("depth", "offset_3d", "pair")
    assert all(getattr(info.sigma_scale, k) == getattr(shipped.sigma_scale, k) for k in kept)
    assert info.scoring == shipped.scoring
    report = json.loads((tmp_path / "r.json").read_text())
    assert tuple(report["sigma_scale"]["location"]) == info.sigma_scale.location
    coverage = report["coverage_val"]
    assert {f"location_sigma_{a}" for a in "xyz"} <= set(coverage)
    measured = [c for c in coverage.values() if c["n"]]
    assert measured and all(0 <= c["1sigma"] <= c["2sigma"] <= 1 for c in measured)
    with pytest.raises(SystemExit, match="goes with --refinement-only"):
        main(["calibrate", str(DEFAULT_MODEL), "--data", str(root), "--choose-solve"])
