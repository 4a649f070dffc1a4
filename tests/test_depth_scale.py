"""The depth scale of real photographs: read from car bottoms and the camera height
(``monopair adapt-depth``), stored in the model, applied along the viewing rays."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from models import geometry
from models.runtime import DEFAULT_MODEL, METADATA_PREFIX
from models.types import Calibration, Detections
from monopair.depth_scale import MIN_CARS, GroundPrior, estimate, ground_ratios

P = np.array([[721.5, 0.0, 609.6, 44.9], [0.0, 721.5, 172.9, 0.2], [0.0, 0.0, 1.0, 0.003]])


def _cars_on_the_road(prior: GroundPrior, depth_factor: float, n: int = 40) -> Detections:
    """Cars standing on ``prior``'s road whose depths a network read ``depth_factor`` x too far,
    plus a pedestrian, a low-scored car, a car in the air and one too near: all on the road."""
    rng = np.random.default_rng(0)
    z = rng.uniform(6.0, 35.0, n)
    x = rng.uniform(-8.0, 8.0, n)
    bottom = np.stack([x, prior.height + prior.slope * z, z], axis=1)  # true bottom centres
    h = np.full(n, 1.5)
    centre = bottom - np.stack([np.zeros(n), h / 2, np.zeros(n)], axis=1)
    uvw = np.c_[centre, np.ones(n)] @ P.T
    uv = uvw[:, :2] / uvw[:, 2:]
    depth = centre[:, 2] * depth_factor
    seen = geometry.backproject(P, uv[:, 0], uv[:, 1], depth)
    cls = np.zeros(n, np.int64)
    cls[0] = 1
    score = np.full(n, 0.5)
    score[1] = 0.2
    location = geometry.center_to_bottom(seen, h)
    location[2, 1] = 0.5  # above the road: not standing on it
    location[3, 2] = 3.0  # nearer than 4 m
    return Detections(
        cls=cls, score=score, bbox=np.zeros((n, 4)), dims=np.c_[h, h, 2 * h],
        location=location, rotation_y=np.zeros(n), alpha=np.zeros(n), center_uv=uv,
        depth=depth, sigma_depth=np.ones(n), sigma_uv=np.ones(n),
        sigma_location=np.ones((n, 3)), refined=np.zeros(n, bool),
    )  # fmt: skip


def test_car_bottoms_tell_how_far_off_the_depths_are():
    prior = GroundPrior(1.639, 0.0029)
    ratios = ground_ratios(_cars_on_the_road(prior, 1.0 / 0.95), prior, min_score=0.3)
    assert ratios.size == 40 - 4  # the pedestrian, the low score, in the air, too near: out
    # the centre (y_c, z) scales with depth along its ray: exact, the road's slope included
    assert ratios == pytest.approx(0.95, rel=1e-4)  # (P2 sits 6 cm off the label frame)
    unbiased = ground_ratios(_cars_on_the_road(prior, 1.0), prior, min_score=0.3)
    assert unbiased == pytest.approx(1.0)
    flat = ground_ratios(_cars_on_the_road(prior, 1.0), GroundPrior(1.639), min_score=0.3)
    assert flat.size == 40 - 4
    assert np.median(flat) < 1.0  # a flat road under a sloping one reads the far cars as too far


def test_a_road_or_a_depth_scale_that_cannot_be_read_is_refused():
    from monopair.pipeline import PipelineOptions

    with pytest.raises(ValueError, match="ground slope must be within"):
        GroundPrior(1.639, 0.05)  # the road would rise above the cars it reads at 40 m
    with pytest.raises(ValueError, match="camera height must be above"):
        GroundPrior(0.0)
    with pytest.raises(ValueError, match=r"depth_scale must be in \[0.5, 2.0\], got 0.0"):
        PipelineOptions(depth_scale=0.0)  # would drop every detection at the near plane
    assert PipelineOptions(depth_scale=0.92).depth_scale == 0.92


def test_the_estimate_needs_enough_cars_and_brackets_its_median():
    ratios = np.random.default_rng(1).normal(0.95, 0.05, 200)
    found = estimate(ratios, frames=20)
    assert found.scale == pytest.approx(np.median(ratios))
    assert found.interval_90[0] < found.scale < found.interval_90[1]
    assert found.interval_90[1] - found.interval_90[0] < 0.03
    assert (found.cars, found.frames) == (200, 20)
    with pytest.raises(ValueError, match=f"only {MIN_CARS - 1} confident cars on 3 frames"):
        estimate(ratios[: MIN_CARS - 1], frames=3)


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not present")
def test_the_models_depth_scale_moves_detections_along_their_rays(tmp_path):
    pytest.importorskip("onnx")  # the train extra rewrites metadata
    from models.runtime import ModelError, describe
    from monopair.calibrate import write_metadata
    from monopair.pipeline import Detector, PipelineOptions

    def model_with(entry: dict, name: str = "m.onnx"):
        out = tmp_path / name
        write_metadata(
            DEFAULT_MODEL, out, {f"{METADATA_PREFIX}depth_adaptation": json.dumps(entry)}
        )
        return out

    image = np.random.default_rng(0).integers(0, 255, (375, 1242, 3), dtype=np.uint8)
    camera = Calibration(P)
    options = PipelineOptions(score_threshold=0.0, refine=False, max_detections=64)
    adapted = Detector(model_with({"scale": 0.9, "cars": 30}))
    assert adapted.model.info.depth_scale == 0.9
    assert describe(adapted.model.info)["depth_adaptation"]["cars"] == 30
    scaled = adapted.detect(image, camera, options).detections
    plain = adapted.detect(image, camera, replace(options, depth_scale=1.0)).detections
    assert len(scaled) == len(plain) > 0
    assert scaled.depth == pytest.approx(0.9 * plain.depth)
    assert scaled.sigma_depth == pytest.approx(0.9 * plain.sigma_depth)
    # the score, its threshold and so which objects are found do not change: depths do, and
    # the 2D boxes widen by 1 / 0.9 about their centres (where the image does not clip them)
    for same in ("score", "center_uv", "dims", "alpha"):
        assert getattr(scaled, same) == pytest.approx(getattr(plain, same))
    box_centre = lambda b: 0.5 * (b[:, :2] + b[:, 2:])  # noqa: E731
    box_size = lambda b: b[:, 2:] - b[:, :2]  # noqa: E731
    inside = np.all((plain.bbox > 60) & (plain.bbox < [1180, 310, 1180, 310]), axis=1)
    assert inside.sum() > 10
    assert box_centre(scaled.bbox[inside]) == pytest.approx(box_centre(plain.bbox[inside]))
    assert box_size(scaled.bbox[inside]) == pytest.approx(box_size(plain.bbox[inside]) / 0.9)
    assert np.all((scaled.bbox >= 0) & (scaled.bbox <= [1241, 374, 1241, 374]))  # clipped
    centre = geometry.backproject(
        P, plain.center_uv[:, 0], plain.center_uv[:, 1], 0.9 * plain.depth
    )
    assert scaled.location == pytest.approx(geometry.center_to_bottom(centre, plain.dims[:, 0]))
    for bad in ({"scale": v} for v in (0.0, 3.0, "x", True, None, float("nan"))):
        with pytest.raises(ModelError, match="bad calibration metadata.*depth_adaptation.scale"):
            Detector(model_with(bad, "bad.onnx"))
    with pytest.raises(ModelError, match="depth_adaptation.scale .* got None"):  # no scale said
        Detector(model_with({"Scale": 0.9}, "typo.onnx"))
    assert Detector(model_with({}, "none.onnx")).model.info.depth_scale == 1.0


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not present")
def test_adapt_depth_measures_renderings_at_about_one_and_does_not_compound(tmp_path, capsys):
    """``monopair adapt-depth`` on renderings (where the network was trained) writes a scale
    near 1; run again on the file it wrote, it measures the same: the network's depths as
    read, not the scaled ones. Too few cars is a clear error."""
    pytest.importorskip("onnx")
    from models.runtime import OnnxModel
    from monopair.cli import main

    root = tmp_path / "d"
    assert main(["synth", str(root), "--frames", "12", "--seed", "3", "--workers", "1"]) == 0
    images, calib = root / "training" / "image_2", root / "training" / "calib" / "000000.txt"
    first, second = tmp_path / "a.onnx", tmp_path / "b.onnx"
    args = ["adapt-depth", "--frames", str(images), "--calib", str(calib), "--min-score", "0.2"]
    assert main([*args[:1], str(DEFAULT_MODEL), *args[1:], "--out", str(first)]) == 0
    measured = OnnxModel(first).info.depth_adaptation
    assert measured["cars"] >= MIN_CARS and measured["frames"] == 12
    assert 0.9 < measured["scale"] < 1.1  # procedural frames, one camera: renderings
    assert main([*args[:1], str(first), *args[1:], "--json", str(tmp_path / "r.json")]) == 0
    assert OnnxModel(first).info.depth_adaptation == measured  # rewritten in place, same
    assert json.loads((tmp_path / "r.json").read_text()) == measured
    one = tmp_path / "one"
    one.mkdir()
    (one / "000000.png").write_bytes((images / "000000.png").read_bytes())
    few = [*args[:1], str(DEFAULT_MODEL), "--frames", str(one), "--calib", str(calib)]
    assert main([*few, "--min-score", "0.99", "--out", str(second)]) == 2
    assert "only 0 confident cars on 1 frames" in capsys.readouterr().err
    assert not second.exists()
