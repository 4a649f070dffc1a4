"""Tone matching: inputs' histograms moved toward the training renders' (``models.tone``),
carried in the model's metadata and applied by the detector (``monopair adapt-tone``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from models.preprocess import image_region, letterbox_affine, to_network_input
from models.runtime import DEFAULT_MODEL, METADATA_PREFIX, ModelError
from models.tone import ToneMatch, channel_cdfs, match_tone, matching_lut
from models.types import Calibration

SIZE = (640, 192)
KITTI_P2 = [[721.5, 0.0, 609.6, 44.9], [0.0, 721.5, 172.9, 0.2], [0.0, 0.0, 1.0, 0.003]]


def _photo_like(seed: int = 0) -> np.ndarray:
    """A high-contrast frame: a bright sky over dark shadows, as real KITTI photographs are."""
    rng = np.random.default_rng(seed)
    image = rng.normal(55, 20, (375, 1242, 3))
    image[:120] = rng.normal(205, 15, (120, 1242, 3))
    return np.clip(image, 0, 255).astype(np.uint8)


def _render_like(seed: int = 1) -> np.ndarray:
    """A low-contrast frame: mid greys, as the renderings are."""
    rng = np.random.default_rng(seed)
    return np.clip(rng.normal(90, 30, (375, 1242, 3)), 0, 255).astype(np.uint8)


def _tone(strength: float) -> ToneMatch:
    return ToneMatch(channel_cdfs(_render_like()), strength)


def test_full_strength_gives_an_image_the_targets_histogram():
    photo = _photo_like()
    matched = match_tone(photo, (0, 0, photo.shape[1], photo.shape[0]), _tone(1.0))
    target = _tone(1.0).target_cdf
    assert np.abs(channel_cdfs(photo) - target).max() > 0.3  # far apart before
    assert np.abs(channel_cdfs(matched) - target).max() < 0.02  # rank for rank after
    assert matched.std() < 0.5 * photo.std()  # its spread is the renders', not the photo's


def test_strength_blends_with_the_identity_and_the_map_keeps_the_order():
    photo = _photo_like()
    region = (0, 0, photo.shape[1], photo.shape[0])
    assert np.array_equal(match_tone(photo, region, _tone(0.0)), photo)
    half, full = (match_tone(photo, region, _tone(s)).astype(float) for s in (0.5, 1.0))
    assert np.abs(half - (photo + full) / 2).max() <= 1.0  # the blend, rounded once
    lut = matching_lut(channel_cdfs(photo), _tone(1.0))[0]
    assert np.all(np.diff(lut.astype(int), axis=0) >= 0)  # monotone: brighter stays brighter


def test_the_letterbox_padding_is_left_out_and_unchanged():
    photo = _photo_like()[:, :500]  # 500 x 375: padded left and right in a 640 x 192 canvas
    affine = letterbox_affine((500, 375), SIZE)
    x0, y0, x1, y1 = image_region(affine, (500, 375), SIZE)
    assert (y0, y1) == (0, 192) and 0 < x0 < x1 < 640
    plain = to_network_input(photo, affine, SIZE)[0].transpose(1, 2, 0)
    toned = to_network_input(photo, affine, SIZE, _tone(1.0))[0].transpose(1, 2, 0)
    assert np.all(toned[:, : x0 - 1] == 114) and np.all(toned[:, x1 + 1 :] == 114)
    assert not np.array_equal(toned[:, x0:x1], plain[:, x0:x1])
    # the region's histogram, not the grey bars', decides the map
    assert (
        np.abs(channel_cdfs(np.ascontiguousarray(toned[:, x0:x1])) - _tone(1).target_cdf).max()
        < 0.05
    )


def test_metadata_round_trip_and_malformed_entries_are_refused():
    tone = _tone(0.5)
    text = tone.to_json(chosen_on="x")
    back = ToneMatch.from_json(text)
    assert back.strength == 0.5 and np.abs(back.target_cdf - tone.target_cdf).max() < 1e-5
    assert json.loads(text)["chosen_on"] == "x"
    cdf = tone.target_cdf
    for bad, match in (
        ({"strength": 0.5, "target_cdf": cdf[:2].tolist()}, "3 x 256"),
        ({"strength": 0.5, "target_cdf": cdf[:, ::-1].tolist()}, "rise"),
        ({"strength": 1.5, "target_cdf": cdf.tolist()}, "strength"),
        ({"strength": True, "target_cdf": cdf.tolist()}, "strength"),
    ):
        with pytest.raises(ValueError, match=match):
            ToneMatch.from_json(json.dumps(bad))
    with pytest.raises(KeyError):
        ToneMatch.from_json(json.dumps({"strength": 0.5}))
    with pytest.raises(TypeError):
        ToneMatch.from_json("[1, 2]")


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not present")
def test_a_models_tone_match_is_what_the_detector_feeds_it(tmp_path):
    """The metadata entry reaches ``Detector.infer``; a broken one is a ModelError naming it."""
    pytest.importorskip("onnx")
    from monopair.calibrate import write_metadata
    from monopair.pipeline import Detector

    key = f"{METADATA_PREFIX}tone_match"
    toned = tmp_path / "toned.onnx"
    write_metadata(DEFAULT_MODEL, toned, {key: _tone(1.0).to_json()})
    detector = Detector(toned)
    assert detector.model.info.tone_match.strength == 1.0
    seen, run = [], detector.model.run
    detector.model.run = lambda batch: seen.append(batch) or run(batch)  # type: ignore[method-assign]
    photo = _photo_like()
    detector.detect(photo, Calibration(np.array(KITTI_P2)))
    affine = letterbox_affine((1242, 375), SIZE)
    assert np.array_equal(seen[0], to_network_input(photo, affine, SIZE, _tone(1.0)))
    assert not np.array_equal(seen[0], to_network_input(photo, affine, SIZE))
    broken = tmp_path / "broken.onnx"
    write_metadata(DEFAULT_MODEL, broken, {key: json.dumps({"strength": 2, "target_cdf": []})})
    with pytest.raises(ModelError, match="bad tone_match metadata"):
        Detector(broken)


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not present")
def test_adapt_tone_chooses_a_strength_on_renders_and_writes_it(tmp_path, capsys):
    """``monopair adapt-tone`` end to end on a small rendering: one line per strength, the
    best sum written (ties to the weaker blend), the JSON report without the CDFs."""
    pytest.importorskip("onnx")
    from models.runtime import OnnxModel
    from monopair.cli import main

    root = tmp_path / "d"
    assert main(["synth", str(root), "--frames", "8", "--seed", "3", "--workers", "1"]) == 0
    out, report = tmp_path / "t.onnx", tmp_path / "t.json"
    args = ["adapt-tone", str(DEFAULT_MODEL), "--data", str(root), "--target-every", "1"]
    args += ["--choose-split", "val", "--strengths", "0,1", "--out", str(out)]
    assert main([*args, "--json", str(report)]) == 0
    lines = [x for x in capsys.readouterr().out.splitlines() if x.startswith("strength")]
    assert len(lines) == 2
    written = json.loads(report.read_text())
    sums = written["car_mh_sums"]
    assert set(sums) == {"0", "1"} and "target_cdf" not in written
    best = 0.0 if sums["0"] >= sums["1"] else 1.0
    assert written["strength"] == best == OnnxModel(out).info.tone_match.strength
    assert main([*args[:-4], "--strengths", "0,1.5"]) == 2  # out of range: a clear error
    assert "--strengths must lie in [0, 1]" in capsys.readouterr().err


def test_real_cars_counts_the_boxes_an_adjacent_frame_sees_too(tmp_path):
    """Of a drive's frames 0, 1 and 5, a box in 0 and 1 persists; frame 5 has no neighbour,
    and a box only in 1 does not persist. Unnumbered frames are no drive: None."""
    import cv2

    from monopair.tone_match import read_drive, real_cars

    car = [100.0, 100.0, 200.0, 180.0]
    boxes = {"0000000000": [car], "0000000001": [car, [400, 90, 450, 130]], "0000000005": [car]}

    class Stub:  # a detector whose Car boxes are ``boxes`` by frame
        classes = ("Car",)

        def __init__(self) -> None:
            self.names = iter(sorted(boxes))

        def detect(self, image, camera):
            found = np.array(boxes[next(self.names)], float)
            detections = type("D", (), {"bbox": found, "cls": np.zeros(len(found), int)})
            return type("R", (), {"detections": detections})

    for name in boxes:
        assert cv2.imwrite(str(tmp_path / f"{name}.png"), np.zeros((16, 16, 3), np.uint8))
    calib = tmp_path / "calib.txt"
    calib.write_text("P2: " + " ".join(str(v) for row in KITTI_P2 for v in row) + "\n")
    per_frame, persistent = real_cars(Stub(), read_drive(tmp_path, calib))  # type: ignore[arg-type]
    assert per_frame == pytest.approx(4 / 3) and persistent == pytest.approx(2 / 3)
    for name in boxes:
        (tmp_path / f"{name}.png").rename(tmp_path / f"f{name}.png")
    boxes = {f"f{k}": v for k, v in boxes.items()}
    assert real_cars(Stub(), read_drive(tmp_path, calib)) == (pytest.approx(4 / 3), None)
