"""bench.accuracy's real-frame report: recall and false positives by score threshold."""

from bench.accuracy import car_recall, threshold_sweep
from kitti.io import KittiObject


def _row(kind, box, score=None):
    return KittiObject(kind, 0.0, 0, 0.0, box, (1.5, 1.6, 3.9), (0.0, 1.6, 20.0), 0.0, score)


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
