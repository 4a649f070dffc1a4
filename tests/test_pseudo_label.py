"""Self-training data: ``monopair pseudo-label`` and its 2D-only use in training."""

import json

import numpy as np
import pytest

from kitti.io import read_label
from models.dataset import image_files
from models.decode import suppress_duplicates
from models.layout import Layout
from models.runtime import DEFAULT_MODEL
from models.types import Detections
from monopair.pseudo_label import PseudoLabelRule, pseudo_label_rows

CLASSES = ("Car", "Pedestrian", "Cyclist")


def detections(cls, score, bbox) -> Detections:
    n = len(cls)
    return Detections(
        cls=np.array(cls, dtype=np.int64),
        score=np.array(score, dtype=np.float64),
        bbox=np.array(bbox, dtype=np.float64).reshape(n, 4),
        dims=np.tile([1.5, 1.6, 3.9], (n, 1)),
        location=np.tile([0.0, 1.6, 10.0], (n, 1)),
        rotation_y=np.zeros(n),
        alpha=np.zeros(n),
        center_uv=np.zeros((n, 2)),
        depth=np.full(n, 10.0),
        sigma_depth=np.ones(n),
        sigma_uv=np.ones(n),
        sigma_location=np.ones((n, 3)),
        refined=np.zeros(n, dtype=bool),
    )


def test_nms_folds_duplicates_of_one_class_only():
    car = [100, 100, 200, 200]
    near_copy = [105, 102, 205, 200]  # IoU ~0.9 with car
    dets = detections(
        [0, 0, 1, 0], [0.3, 0.4, 0.5, 0.2], [car, near_copy, car, [400, 100, 450, 150]]
    )
    kept = suppress_duplicates(dets.bbox, dets.cls, dets.score, 0.5)
    # the lower-scored car copy goes; the pedestrian on the same pixels and the far car stay
    assert kept.tolist() == [2, 1, 3]  # by descending score
    assert suppress_duplicates(dets.bbox, dets.cls, dets.score, 0.95).tolist() == [2, 1, 0, 3]


def test_rows_keep_confident_ignore_unsure_and_drop_the_rest():
    rule = PseudoLabelRule(keep=0.3, ignore=0.1)
    dets = detections(
        [0, 0, 1, 0],
        [0.5, 0.2, 0.05, 0.3],
        [[0, 0, 50, 50], [100, 0, 150, 50], [200, 0, 250, 50], [300, 0, 350, 50]],
    )
    rows = pseudo_label_rows(dets, CLASSES, rule)
    labels = [r for r in rows if not r.is_dontcare]
    dontcare = [r for r in rows if r.is_dontcare]
    assert [r.bbox[0] for r in labels] == [0.0, 300.0]  # 0.3 is at the keep threshold: kept
    assert [r.bbox[0] for r in dontcare] == [100.0]  # 0.05 is below ignore: background
    assert all(r.score is None for r in rows)  # label files, not predictions


def test_rule_refuses_thresholds_out_of_order():
    with pytest.raises(ValueError, match="ignore <= keep"):
        PseudoLabelRule(keep=0.1, ignore=0.3)


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="default model not present")
def test_pseudo_labelled_frames_train_the_2d_branches_only(tmp_path):
    from models.dataset import load_frames, make_sample
    from monopair.cli import main

    rendered = tmp_path / "rendered"
    assert main(["synth", str(rendered), "--frames", "2", "--seed", "3", "--workers", "1"]) == 0
    images = rendered / "training" / "image_2"
    calib = next((rendered / "training" / "calib").glob("*.txt"))
    out = tmp_path / "pseudo"
    args = ["pseudo-label", str(images), "--calib", str(calib), "--out", str(out)]
    assert main([*args, "--keep", "0.3", "--ignore", "0.1"]) == 0

    manifest = json.loads((out / "pseudo_labels.json").read_text())
    assert manifest["frames"] == 2 and manifest["rule"]["keep"] == 0.3
    frames = (out / "ImageSets" / "train.txt").read_text().split()
    rows = [r for f in frames for r in read_label(out / "training" / "label_2" / f"{f}.txt")]
    assert manifest["labels"] == sum(not r.is_dontcare for r in rows) > 0  # it finds cars here

    layout = Layout()
    loaded = load_frames(out, "train", layout, progress=False, with_3d=False)
    rng = np.random.default_rng(0)
    sample = make_sample(loaded[0], layout, rng, augment=None)
    assert sample["mask"].sum() == len(loaded[0].objects)  # 2D targets for every pseudo label
    assert sample["mask_3d"].sum() == 0 and sample["pair_mask"].sum() == 0


def test_image_folders_are_listed_recursively_and_an_empty_one_is_an_error(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    for name in ("a/b/2.PNG", "a/1.jpg", "notes.txt", "a/3.jpeg"):
        (tmp_path / name).write_bytes(b"")
    assert [p.relative_to(tmp_path).as_posix() for p in image_files(tmp_path)] == [
        "a/1.jpg",
        "a/3.jpeg",
        "a/b/2.PNG",
    ]
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no .png/.jpg/.jpeg images"):
        image_files(tmp_path / "empty")
