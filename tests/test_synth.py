"""The synthetic KITTI renderer: exact procedural labels, determinism, real-layout copies."""

import hashlib
import math
import time

import numpy as np
import pytest

from kitti.dataset import KittiDataset
from kitti.io import read_calib, read_label
from kitti.stats import PairStats
from models.geometry import box_corners, projected_box_2d, rotation_y_to_alpha
from monopair.cli import build_parser, main
from synth.make import render_layout, synth_layouts
from synth.render import Ground, SceneObject, compile_mesh, place
from synth.scene import (
    ProceduralConfig,
    occlusion_level,
    procedural_calib,
    procedural_rng,
    render_and_label,
    render_procedural,
)
from synth.shapes import object_parts
from synth.style import STYLES

CONFIG = ProceduralConfig()


@pytest.fixture(scope="module")
def procedural_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "d"
    assert main(["synth", str(out), "--frames", "12", "--seed", "3", "--workers", "2"]) == 0
    return KittiDataset(out)


def _labelled(frame):
    return [o for o in frame.labels if not o.is_dontcare]


def test_procedural_boxes_are_projections_of_their_3d_boxes(procedural_set):
    ds = procedural_set
    checked = 0
    for frame in ds.frames():
        P = read_calib(ds.calib_path(frame)).camera.P
        for o in ds.label(frame):
            if o.is_dontcare:
                continue
            clipped, raw = projected_box_2d(
                P, box_corners(o.dims, o.location, o.rotation_y), (1242, 375)
            )
            np.testing.assert_allclose(o.bbox, clipped[0], atol=0.0051)
            x1, y1, x2, y2 = raw[0]
            inside = x1 >= 0 and y1 >= 0 and x2 <= 1241 and y2 <= 374
            if inside:  # a non-truncated object: its box is the projection itself
                np.testing.assert_allclose(o.bbox, raw[0], atol=0.0051)
                assert o.truncated == 0.0
                checked += 1
            cx1, cy1, cx2, cy2 = clipped[0]
            outside = 1 - (cx2 - cx1) * (cy2 - cy1) / ((x2 - x1) * (y2 - y1))
            assert o.truncated == pytest.approx(outside, abs=0.0051)
            assert o.alpha == pytest.approx(
                float(rotation_y_to_alpha(o.rotation_y, o.location[0], o.location[2])), abs=0.0051
            )
    assert checked > 40


def test_procedural_occlusion_levels_match_rendered_visibility():
    levels = []
    for frame in range(4):
        result = render_procedural(CONFIG, procedural_rng(5, frame))
        for k, row in enumerate(result.label_of):
            if row is None or result.labels[row].is_dontcare:
                continue
            own = result.own[k]
            seen = int(np.count_nonzero(result.ids == k + 1))
            assert seen == result.visible[k] and 0 < seen <= own
            assert result.labels[row].occluded == occlusion_level(seen / own)
            levels.append(result.labels[row].occluded)
    assert 0 in levels and max(levels) >= 2  # the scenes do occlude


@pytest.mark.parametrize(
    ("car_x", "car_label"),
    [(0.2, ("DontCare", -1)), (2.0, ("Car", 2)), (2.5, ("Car", 1)), (4.5, ("Car", 0))],
)
def test_car_behind_a_van_is_occluded_by_how_much_it_is_hidden(car_x, car_label):
    calib = procedural_calib(CONFIG)
    ground = Ground(1.65, 0.0, 0.0, -6.0, 6.0, 3.0, 3.5)
    objects = [
        SceneObject("Car", (1.5, 1.6, 3.9), (car_x, 1.65, 22.0), -1.57, 1),
        SceneObject("Van", (2.2, 1.9, 5.0), (0.0, 1.65, 12.0), -1.57, 2),
    ]
    result = render_and_label(calib, (1242, 375), objects, ground, np.random.default_rng(0))
    car, van = result.labels
    assert (car.type, car.occluded) == car_label
    assert (van.type, van.occluded) == ("Van", 0) and result.visible[1] == result.own[1]


@pytest.mark.parametrize(
    ("fraction", "level"), [(1.0, 0), (0.8, 0), (0.79, 1), (0.5, 1), (0.49, 2), (0.2, 2), (0.1, 3)]
)
def test_occlusion_thresholds(fraction, level):
    assert occlusion_level(fraction) == level


def test_same_seed_gives_identical_bytes_whatever_the_workers(procedural_set, tmp_path):
    again = tmp_path / "again"
    assert main(["synth", str(again), "--frames", "12", "--seed", "3", "--workers", "1"]) == 0
    first = procedural_set.root
    files = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert len(files) == 12 * 3 + 3
    for rel in files:
        assert (first / rel).read_bytes() == (again / rel).read_bytes(), rel
    other = tmp_path / "other"
    assert main(["synth", str(other), "--frames", "2", "--seed", "4", "--workers", "1"]) == 0
    name = "training/image_2/000000.png"
    assert (other / name).read_bytes() != (first / name).read_bytes()


def test_split_and_calib_are_kitti_like(procedural_set):
    ds = procedural_set
    train, val = ds.frames("train"), ds.frames("val")
    assert sorted(train + val) == ds.frames() and not set(train) & set(val)
    assert len(val) == 6
    calib = read_calib(ds.calib_path("000000"))
    assert list(calib.matrices) == [
        "P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"
    ]  # fmt: skip
    P2 = calib.matrices["P2"]
    assert P2[0, 0] == pytest.approx(721.5377) and P2[0, 3] == pytest.approx(44.85728)


def test_camera_options_change_the_calib_and_image_size(tmp_path):
    out = tmp_path / "cam"
    args = ["synth", str(out), "--frames", "2", "--focal", "500", "--image-size", "640x480"]
    assert main([*args, "--camera-height", "1.2", "--workers", "1"]) == 0
    import cv2

    image = cv2.imread(str(out / "training/image_2/000000.png"))
    assert image.shape == (480, 640, 3)
    ds = KittiDataset(out)
    assert ds.calib("000000").camera.fx == pytest.approx(500.0)
    ys = [o.location[1] for f in ds.frames() for o in ds.label(f) if not o.is_dontcare]
    assert ys and all(y == pytest.approx(1.2) for y in ys)  # objects stand on the ground


# Pixel hashes of real-layout frames at the commit in synth/READY: the default model trains
# on these renderings, so their appearance must not drift.
FROZEN = {
    "000000": "48bcc18848c4eab3ce4184c1aa6ee9d1c97f9239837d1e8187230134c300fb45",
    "000125": "bf173eb9f8721b04bb9e2146d97a942050639e5bb45619378b0a13ef8a699a11",
    "000250": "c48a1c5a7822d835ed436d9dc671685308e7731b92677c09c55fc97d76ce22d6",
}


def test_real_layout_appearance_is_frozen(kitti_root):
    ds = KittiDataset(kitti_root)
    for frame, digest in FROZEN.items():
        image = render_layout(ds.label_path(frame), ds.calib_path(frame), frame, seed=0)
        assert image.shape == (375, 1242, 3)
        assert hashlib.sha256(image.tobytes()).hexdigest() == digest, frame


# Style 2 (synth/style.py, textured): the data the default model trains on
# (monopair synth ... --style textured); the same frames, hashed the same way.
FROZEN_TEXTURED = {
    "000000": "637848ff54ae00bf3040f9395625dd91ba3f57f35fb9d8e5f5466b811464fd70",
    "000125": "196693f862dedef4c7d20ee0338d01879518a572b1c902172581ca210295b29d",
    "000250": "7e898fb8ea9300efad25eece4b3d158838bb6529ea8f9f93263e86c0f45a2d91",
}


def _frozen_renders(kitti_root, style, frozen):
    """Each pinned frame rendered in ``style`` (its hash checked): (render args, image)."""
    pytest.importorskip("skimage", reason=f"the {style} style needs scikit-image")
    ds = KittiDataset(kitti_root)
    for frame, digest in frozen.items():
        args = (ds.label_path(frame), ds.calib_path(frame), frame)
        image = render_layout(*args, seed=0, style=style)
        assert hashlib.sha256(image.tobytes()).hexdigest() == digest, frame
        yield args, image


def test_textured_style_is_frozen_and_differs_from_flat(kitti_root):
    for args, image in _frozen_renders(kitti_root, "textured", FROZEN_TEXTURED):
        flat = render_layout(*args, seed=0)
        # texture and light: more local detail than the flat shading
        detail = lambda im: float(np.abs(np.diff(im.astype(np.int16), axis=1)).mean())  # noqa: E731
        assert detail(image) > detail(flat)


# Style 3 (detailed): style 2 with real-looking car shapes and contact shadows.
FROZEN_DETAILED = {
    "000000": "e123ff50f2cb78e98a61861f5f291fc16cdbaea93b8c4938c570588f4936e88c",
    "000125": "03bdd69c9bf243b5bd2437c78d49d3fa13fb1a4ee0058c7712db06e3cb671191",
    "000250": "a741e9f9beaa443c4a9e79ced619546297d0f0713c897e23b1fc27f2c97dc2b7",
}


def test_detailed_style_is_frozen_and_differs_from_textured(kitti_root):
    for args, image in _frozen_renders(kitti_root, "detailed", FROZEN_DETAILED):
        assert not np.array_equal(image, render_layout(*args, seed=0, style="textured"))


@pytest.mark.parametrize("seed", range(20))
def test_detailed_cars_stay_in_their_box_with_wheels_drawn_first(seed):
    rng = np.random.default_rng(seed)
    h, w, l = rng.normal((1.53, 1.63, 3.88), (0.14, 0.10, 0.43))
    parts = object_parts("Car", (h, w, l), rng, style="detailed")
    verts = np.concatenate([f for p in parts for f in p.faces] +
                           [d.verts for p in parts for d in p.decals])  # fmt: skip
    assert np.all(np.abs(verts[:, 0]) <= l / 2 + 1e-9)
    assert np.all((verts[:, 1] <= 1e-9) & (verts[:, 1] >= -h - 1e-9))
    assert np.all(np.abs(verts[:, 2]) <= w / 2 + 1e-9)
    # wheels and underbody are drawn before the body, so the body hides their tops
    underneath = [p.underneath for p in parts]
    assert sum(underneath) == 5 and not underneath[-1]
    placed = place(compile_mesh(parts), 0.3, (0.0, 1.65, 10.0), np.eye(3, 4), np.zeros(3))
    mesh = compile_mesh(parts)
    first_body = int(np.argmax(~mesh.part_underneath[mesh.part]))
    order = list(placed.order)
    assert all(order.index(k) < order.index(first_body) for k in range(first_body))


def test_cli_offers_every_render_style():
    subparsers = next(a for a in build_parser()._actions if a.dest == "command")
    synth = subparsers.choices["synth"]
    style = next(a for a in synth._actions if "--style" in a.option_strings)
    assert tuple(style.choices) == STYLES


def test_unknown_style_is_refused(kitti_root):
    ds = KittiDataset(kitti_root)
    with pytest.raises(ValueError, match="unknown render style"):
        render_layout(ds.label_path("000000"), ds.calib_path("000000"), "000000", 0, style="oil")


def test_layouts_keep_labels_calibs_and_split_byte_identical(kitti_root, tmp_path):
    out = tmp_path / "real"
    frames = synth_layouts(kitti_root, out, seed=0, workers=1, limit=4, style="textured")
    assert frames == ["000000", "000001", "000002", "000003"]
    assert (out / "STYLE").read_text() == "textured 2 seed 0\n"
    for frame in frames:
        for sub in ("label_2", "calib"):
            src = kitti_root / "training" / sub / f"{frame}.txt"
            assert (out / "training" / sub / f"{frame}.txt").read_bytes() == src.read_bytes()
        assert (out / "training" / "image_2" / f"{frame}.png").stat().st_size > 50_000
    for split in ("train", "val", "trainval"):
        src = kitti_root / "ImageSets" / f"{split}.txt"
        assert (out / "ImageSets" / f"{split}.txt").read_bytes() == src.read_bytes()


@pytest.mark.slow
def test_200_procedural_frames_in_under_a_minute(tmp_path):
    start = time.perf_counter()
    assert main(["synth", str(tmp_path / "d"), "--frames", "200", "--seed", "1"]) == 0
    elapsed = time.perf_counter() - start
    assert elapsed < 60.0, f"{elapsed:.1f} s"
    labels = list((tmp_path / "d" / "training" / "label_2").glob("*.txt"))
    assert len(labels) == 200 and sum(len(read_label(p)) for p in labels) > 200 * 3
    assert not math.isnan(elapsed)


def test_procedural_scenes_have_kitti_like_pairs_and_occlusion(procedural_set):
    stats = PairStats()
    for frame in procedural_set.frames():
        stats.add_frame(procedural_set.label(frame))
    cars = stats.objects["Car"]
    assert cars >= 3 * 12
    assert stats.paired_objects["Car"] >= 0.8 * cars  # KITTI train: 95 %
    assert 0.3 * cars <= stats.occluded["Car"] <= 0.8 * cars  # KITTI train: 54 %
    assert stats.objects["Pedestrian"] > 0
