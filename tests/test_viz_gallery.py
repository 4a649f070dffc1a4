"""The gallery command: frame choice from labels, ground-truth matching, composition, the
markdown page, and (with the default model) the whole command on rendered frames."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from kitti.dataset import KittiDataset
from kitti.io import KittiObject, write_label
from models.types import Detections
from viz.gallery import (
    FrameEntry,
    gallery_markdown,
    match_to_ground_truth,
    select_frames,
    side_by_side,
)

CLASSES = ("Car", "Pedestrian", "Cyclist")


def row(kind: str, bbox: tuple[float, float, float, float], z: float = 20.0) -> KittiObject:
    return KittiObject(kind, 0.0, 0, 0.0, bbox, (1.5, 1.6, 4.0), (0.0, 1.65, z), 0.0)


def three_cars_in_a_row() -> list[KittiObject]:
    # centres at x = 100, 300, 500: (100, 300) and (300, 500) are pairs, (100, 500) is not
    return [row("Car", (x - 40, 150, x + 40, 210)) for x in (100, 300, 500)]


def test_frames_are_chosen_from_labels_evenly_over_the_split(tmp_path):
    labels = tmp_path / "training" / "label_2"
    labels.mkdir(parents=True)
    frames = [f"{k:06d}" for k in range(10)]
    for k, frame in enumerate(frames):
        if k in (2, 5):  # too few objects of the layout's classes
            objects = [row("Car", (0, 0, 50, 50)), row("Van", (100, 0, 150, 50))]
            objects.append(row("DontCare", (200, 0, 250, 50)))
        elif k == 7:  # three objects, but each of its own class: no pair
            objects = [
                row(c, (x, 0, x + 50, 50)) for c, x in zip(CLASSES, (0, 200, 400), strict=True)
            ]
        else:
            objects = three_cars_in_a_row()
        write_label(labels / f"{frame}.txt", objects)
    (tmp_path / "ImageSets").mkdir()
    (tmp_path / "ImageSets" / "val.txt").write_text("\n".join(frames) + "\n")
    ds = KittiDataset(tmp_path)
    eligible = ["000000", "000001", "000003", "000004", "000006", "000008", "000009"]
    assert select_frames(ds, "val", 10, CLASSES) == eligible
    assert select_frames(ds, "val", 3, CLASSES) == ["000000", "000004", "000009"]
    assert select_frames(ds, "val", 1, CLASSES) == ["000000"]


def detections(cls: list[int], score: list[float], bbox: list[list[float]], z: list[float]):
    n = len(cls)
    return Detections(
        cls=np.array(cls, np.int64),
        score=np.array(score, float),
        bbox=np.array(bbox, float).reshape(-1, 4),
        dims=np.ones((n, 3)),
        location=np.stack([np.zeros(n), np.zeros(n), np.array(z, float)], 1).reshape(-1, 3),
        rotation_y=np.zeros(n),
        alpha=np.zeros(n),
    )


def test_matching_is_one_to_one_by_score_same_class_and_iou_at_least_half():
    truth = [row("Car", (100, 100, 200, 200)), row("Pedestrian", (300, 100, 340, 200))]
    det = detections(
        [0, 0, 1, 0],
        [0.5, 0.9, 0.8, 0.7],
        [
            [100, 100, 200, 200],  # exact, but lower score than the next one
            [110, 100, 210, 200],  # IoU 0.82 with the car: taken first
            [300, 100, 340, 200],  # pedestrian
            [300, 100, 340, 200],  # a car on the pedestrian: wrong class
        ],
        [20, 21, 30, 30],
    )
    det_idx, gt_idx = match_to_ground_truth(det, truth, CLASSES)
    assert det_idx.tolist() == [1, 2] and gt_idx.tolist() == [0, 1]
    far = detections([0], [0.9], [[150, 100, 250, 200]], [20])  # IoU 1/3
    assert len(match_to_ground_truth(far, truth, CLASSES)[0]) == 0
    assert len(match_to_ground_truth(Detections.empty(), truth, CLASSES)[0]) == 0


def test_side_by_side_puts_left_then_right_and_scales_to_the_width():
    left = np.full((100, 300, 3), 10, np.uint8)
    right = np.full((100, 200, 3), 200, np.uint8)
    both = side_by_side(left, right, gap=8)
    assert both.shape == (100, 508, 3)
    assert (both[:, :300] == 10).all() and (both[:, 308:] == 200).all()
    assert (both[:, 300:308] == 255).all()
    small = side_by_side(left, right, max_width=254, gap=8)
    assert small.shape == (50, 254, 3)
    assert abs(int(small[25, 50, 0]) - 10) <= 1 and abs(int(small[25, 220, 0]) - 200) <= 1
    with pytest.raises(ValueError, match="heights"):
        side_by_side(left, right[:50])


def test_markdown_lists_every_frame_with_its_numbers_and_image():
    entries = [
        FrameEntry("000042", "img/gallery/000042.jpg", 7, 5, 4, 3, 4, 1.234, 0.987, 12.34, 8.76),
        FrameEntry("000077", "img/gallery/000077.jpg", 3, 0, 0, 0, 0, math.nan, math.nan, 0.1, 5.0),
    ]
    text = gallery_markdown(entries, "`m.onnx`", "`synth`", "monopair gallery")
    assert "| 000042 | 7 | 5 | 4 | 3 | 4 | 1.23 | 0.99 | 12.3 | 8.8 |" in text
    assert "| 000077 | 3 | 0 | 0 | 0 | 0 | – | – | 0.1 | 5.0 |" in text
    assert "![000042: refinement off vs on](img/gallery/000042.jpg)" in text
    assert text.index("## 000042") < text.index("## 000077")
    assert "Regenerate: `monopair gallery`" in text


def test_gallery_command_renders_frames_and_writes_the_page(tmp_path):
    from models.runtime import DEFAULT_MODEL
    from monopair.cli import main

    if not DEFAULT_MODEL.is_file():
        pytest.skip(f"default model {DEFAULT_MODEL} not built yet")
    data, out, doc = tmp_path / "data", tmp_path / "img", tmp_path / "gallery.md"
    args = ["synth", str(data), "--frames", "6", "--seed", "1", "--workers", "1"]
    assert main(args) == 0
    out.mkdir()
    (out / "999999.jpg").write_bytes(b"stale")
    args = ["gallery", "--data", str(data), "--count", "2", "--out", str(out), "--doc", str(doc)]
    assert main([*args, "--max-width", "1600"]) == 0
    images = sorted(out.glob("*.jpg"))
    assert 1 <= len(images) <= 2 and not (out / "999999.jpg").exists()
    text = doc.read_text()
    for path in images:
        picture = cv2.imread(str(path))
        assert picture is not None and picture.shape[1] == 1600
        assert f"](img/{path.name})" in text
        assert f"| {path.stem} |" in text
