"""bench.error_budget: the box-height depth finds the depth a box's 2D height implies, each
oracle replaces exactly its part by the label's, and the tables count the right cars."""

import json

import numpy as np
import pytest

from bench.error_budget import (
    ORACLES,
    box_height_depth,
    depth_table,
    label_pairs,
    main,
    oracle_ious,
    oracle_table,
    pair_rows,
    pair_table,
    refinement_rows,
    refinement_table,
)
from kitti.io import KittiObject
from models import geometry
from models.types import Detections

P2 = np.array([[721.5, 0.0, 609.6, 44.9], [0.0, 721.5, 172.9, 0.2], [0.0, 0.0, 1.0, 0.003]])
SIZE = (1242, 375)


def _labels(z):
    return [
        KittiObject("Car", 0.0, 0, 0.0, (0, 0, 1, 1), (1.5, 1.6, 3.9), (x, 1.7, zz), 0.4)
        for x, zz in zip(np.linspace(-5, 5, len(z)), z, strict=True)
    ]


def _as_detections(labels, depth_factor=1.0, dims=None):
    """Detections placed as the labels are; depth x ``depth_factor`` along each ray."""
    loc = np.array([g.location for g in labels])
    truth_dims = np.array([g.dims for g in labels])
    yaw = np.array([g.rotation_y for g in labels])
    centre = geometry.bottom_to_center(loc, truth_dims[:, 0])
    uv, _ = geometry.project(P2, centre)
    alpha = geometry.rotation_y_to_alpha(yaw, centre[:, 0], centre[:, 2])
    dims = truth_dims if dims is None else dims
    moved = geometry.backproject(P2, uv[:, 0], uv[:, 1], centre[:, 2] * depth_factor)
    n = len(labels)
    corners = geometry.box_corners(dims, geometry.center_to_bottom(moved, dims[:, 0]), yaw)
    return Detections(
        cls=np.zeros(n, dtype=np.int64), score=np.full(n, 0.5),
        bbox=geometry.projected_box_2d(P2, corners)[1], dims=dims,
        location=geometry.center_to_bottom(moved, dims[:, 0]),
        rotation_y=geometry.alpha_to_rotation_y(alpha, moved[:, 0], moved[:, 2]), alpha=alpha,
        center_uv=uv, depth=moved[:, 2], sigma_depth=np.ones(n), sigma_uv=np.ones(n),
        sigma_location=np.ones((n, 3)), refined=np.zeros(n, dtype=bool),
    )  # fmt: skip


def test_box_height_depth_finds_the_depth_the_box_height_implies():
    labels = _labels([8.0, 25.0, 47.0])
    truth = _as_detections(labels)
    height = truth.bbox[:, 3] - truth.bbox[:, 1]
    start = np.array([14.0, 18.0, 60.0])  # wrong by -40% .. +75%
    z = box_height_depth(P2, truth.center_uv, truth.dims, truth.alpha, height, start, SIZE)
    assert np.allclose(z, truth.depth, rtol=1e-3)
    # a 10% smaller box is about 10% farther
    far = box_height_depth(P2, truth.center_uv, truth.dims, truth.alpha, 0.9 * height, start, SIZE)
    assert np.all((far / truth.depth > 1.08) & (far / truth.depth < 1.14))
    # a near car cut by the image's left edge: its box is the clipped projection
    cut = _as_detections([KittiObject("Car", 0.5, 0, 0.0, (0, 0, 1, 1), (1.5, 1.6, 3.9),
                                      (-7.0, 1.7, 8.0), 0.4)])  # fmt: skip
    clipped = geometry.clip_boxes(cut.bbox, SIZE)
    assert cut.bbox[0, 0] < 0 < clipped[0, 2] and clipped[0, 3] < SIZE[1] - 2
    height = clipped[:, 3] - clipped[:, 1]
    z = box_height_depth(P2, cut.center_uv, cut.dims, cut.alpha, height, np.array([11.0]), SIZE)
    assert np.allclose(z, cut.depth, rtol=1e-3)


def test_each_oracle_replaces_only_its_part():
    labels = _labels([12.0, 30.0])
    exact = oracle_ious(_as_detections(labels), labels, P2)
    assert set(exact) == set(ORACLES)
    assert all(np.allclose(v, 1.0) for v in exact.values())  # nothing to replace
    far = oracle_ious(_as_detections(labels, depth_factor=1.15), labels, P2)
    assert np.all(far["predicted"][:, 0] < 0.6)
    for name in ("depth", "depth+centre_uv"):  # the only error replaced
        assert np.allclose(far[name], 1.0), name
    for name in ("centre_uv", "dimensions", "yaw", "all_but_depth"):  # depth still wrong
        assert np.all(far[name][:, 0] < 0.6), name
    big = np.array([[1.5, 1.9, 4.6]] * 2)
    wide = oracle_ious(_as_detections(labels, dims=big), labels, P2)
    assert np.allclose(wide["dimensions"], 1.0) and np.all(wide["predicted"][:, 0] < 0.9)


def test_tables_share_cars_per_oracle_and_depth_per_distance():
    ious = {name: np.array([[0.8, 0.9], [0.6, 0.7], [0.2, 0.3]]) for name in ORACLES}
    table = oracle_table(ious)
    assert table["predicted"] == pytest.approx({"3d@0.5": 2 / 3, "3d@0.7": 1 / 3, "bev@0.5": 2 / 3})
    rows = np.array([  # truth z, network z, sigma_z, box-height z
        [5.0, 5.5, 1.0, 4.0], [6.0, 5.0, 0.5, 7.0], [7.0, 7.2, 1.0, np.nan],
        [25.0, 27.0, 1.0, 29.0], [26.0, 24.0, 3.0, 23.0],
    ])  # fmt: skip
    near, mid = depth_table(rows)
    assert (near["from_m"], near["cars"], mid["from_m"], mid["cars"]) == (0.0, 3, 20.0, 2)
    assert near["network_median_abs_m"] == pytest.approx(0.5)
    assert near["sigma_z_coverage_1sigma"] == pytest.approx(2 / 3)
    assert near["box_height_median_abs_m"] == pytest.approx(1.0)  # the NaN left out
    assert near["error_correlation"] == pytest.approx(-1.0)
    assert mid["error_correlation"] == pytest.approx(1.0)


def test_refinement_rows_follow_the_refined_cars_only():
    from dataclasses import replace

    labels = _labels([12.0, 20.0, 30.0])
    exact, before = _as_detections(labels), _as_detections(labels, depth_factor=1.1)
    # the refinement moved cars 0 and 1: car 0 to its label, car 1 farther off; car 2 kept
    depth = np.array([exact.depth[0], before.depth[1] * 1.05, before.depth[2]])
    after = replace(before, depth=depth, refined=np.array([True, True, False]))
    after = replace(after, location=np.stack([exact.location[0], before.location[1],
                                              before.location[2]]))  # fmt: skip
    rows = refinement_rows(before, after, labels, P2)
    assert rows.shape == (2, 4)
    assert np.allclose(rows[:, 2], [1.2, 2.0])  # |z error| before: 10% of the centres' depth
    assert rows[0, 3] < 1e-9 and rows[1, 3] > rows[1, 2]
    table = refinement_table(rows)
    assert table["cars"] == 2 and table["z_error_lowered"] == 0.5
    assert table["3d@0.5_after"] == 0.5 and table["3d@0.7_after"] == 0.5
    assert refinement_table(np.zeros((0, 4))) == {"cars": 0}


def test_pair_rows_compare_the_head_with_the_two_centres():

    from models.types import PairConstraints

    labels = _labels([12.0, 14.0, 30.0])
    exact, found = _as_detections(labels), _as_detections(labels, depth_factor=1.05)
    centre = geometry.bottom_to_center(exact.location, exact.dims[:, 0])
    truth = geometry.pair_distance(centre[[0, 1]], centre[[1, 2]])
    head = truth + np.array([[0.1, 0.0, 0.2], [0.1, 0.0, 0.4]])
    pairs = PairConstraints(np.array([0, 1]), np.array([1, 2]), head, np.ones((2, 3)))
    rows = pair_rows(found, pairs, np.array([0, 1, 2]), labels)
    assert rows.shape == (2, 9)
    assert np.allclose(rows[:, :3], truth) and np.allclose(rows[:, 6:], head)
    assert np.allclose(rows[:, 3:6], geometry.pair_distance(found.center[[0, 1]],
                                                            found.center[[1, 2]]))  # fmt: skip
    table = pair_table(rows)
    assert table["z"]["head_median_abs_m"] == pytest.approx(0.3)
    assert table["x"]["pairs"] == 2
    assert pair_rows(found, pairs, np.array([0, -1, 2]), labels).shape == (0, 9)  # 1 unmatched
    assert pair_rows(found, PairConstraints.empty(), np.arange(3), labels).shape == (0, 9)


def test_label_pairs_give_the_solver_the_labels_geometry():
    from dataclasses import replace

    from models.types import Calibration, PairConstraints
    from solver.refine import refine

    labels = _labels([12.0, 14.0, 30.0])
    exact = _as_detections(labels)
    off = _as_detections(labels, depth_factor=1.1)  # every car 10% too far
    # car 0 sure of its (wrong) depth: the solver moves car 1 under the true pair geometry
    off = replace(off, depth=np.array([exact.depth[0], off.depth[1], off.depth[2]]),
                  sigma_depth=np.array([0.05, 3.0, 3.0]))  # fmt: skip
    centre = geometry.bottom_to_center(exact.location, exact.dims[:, 0])
    truth = geometry.pair_distance(centre[[0, 1]], centre[[1, 2]])
    head = truth + np.array([[0.5, 0.1, 2.0], [0.5, 0.1, 2.0]])
    pairs = PairConstraints(np.array([0, 1]), np.array([1, 2]), head, np.full((2, 3), 0.8))
    found = np.array([0, 1, -1])  # car 2 unmatched: its pair keeps the head's reading
    oracle = label_pairs(off, pairs, found, labels, sigma=0.1)
    assert np.allclose(oracle.distance[0], truth[0]) and np.allclose(oracle.distance[1], head[1])
    assert np.allclose(oracle.sigma, [[0.1] * 3, [0.8] * 3])
    assert np.allclose(pairs.distance, head)  # the input is not written to
    kept = label_pairs(off, pairs, found, labels)  # the head's sigma^k
    assert np.allclose(kept.sigma, 0.8) and np.allclose(kept.distance[0], truth[0])
    assert label_pairs(off, pairs, np.array([-1, -1, -1]), labels) is pairs
    one = PairConstraints(pairs.i[:1], pairs.j[:1], pairs.distance[:1], pairs.sigma[:1])
    with_head, _ = refine(off, one, Calibration(P2))
    with_label, _ = refine(off, label_pairs(off, one, found, labels, 0.1), Calibration(P2))
    err = [abs(d.depth[1] - exact.depth[1]) for d in (off, with_head, with_label)]
    assert err[2] < 0.2 < err[0] and err[2] < err[1]


def test_error_budget_end_to_end(tmp_path, capsys):
    """python -m bench.error_budget on a few rendered frames with the embedded model."""
    from models.cpu import int8_products_saturate
    from models.runtime import DEFAULT_MODEL
    from monopair.cli import main as cli_main

    if not DEFAULT_MODEL.exists():
        pytest.skip("default model not present")
    root = tmp_path / "d"
    assert cli_main(["synth", str(root), "--frames", "6", "--seed", "5", "--workers", "1"]) == 0
    out = tmp_path / "budget.json"
    assert main(["--data", str(root), "--split", "val", "--json", str(out), "--score", "0.1"]) == 0
    printed = capsys.readouterr().out
    assert "| oracle (from the label) | 3D@0.5 | 3D@0.7 | BEV@0.5 |" in printed
    report = json.loads(out.read_text())
    assert set(report["oracles"]) == set(ORACLES) and report["cars"] > 0
    assert report["model"] == DEFAULT_MODEL.name and len(report["model_sha256"]) == 64
    assert report["exact_int8"] is int8_products_saturate() and "vnni" in report["cpu"]
    assert 0 <= report["refinement"]["cars"] <= report["cars"]
    oracle_heads = report["refinement_label_pairs"]
    assert set(oracle_heads) == {"label_kv_head_sigma", "label_kv_sigma_0.1m"}
    # the gate may let other pairs through with the labels' k^v: other cars refined
    assert all(0 <= v["cars"] <= report["cars"] for v in oracle_heads.values())
    assert set(report["pairs"]) <= {"x", "y", "z"}
    shares = report["oracles"]
    assert shares["depth+centre_uv"]["3d@0.5"] >= shares["predicted"]["3d@0.5"]
