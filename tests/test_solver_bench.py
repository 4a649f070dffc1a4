"""bench/solver.py stays runnable and its simulation says what the docs claim."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from models.geometry import pair_distance, project

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/ is not an installed package
from bench.solver import NoiseModel, main, observe, synthetic_layout, timing_scene  # noqa: E402


def test_simulated_scene_is_consistent_with_its_truth():
    rng = np.random.default_rng(0)
    layout = synthetic_layout(rng, 8, NoiseModel())
    exact = observe(rng, layout, NoiseModel(uv_range=(1e-9, 2e-9), z_fraction_range=(0, 0)))
    np.testing.assert_allclose(exact.detections.center_uv, project(layout.P, exact.truth)[0])
    np.testing.assert_allclose(exact.detections.center, exact.truth, atol=1e-6)
    assert np.all((exact.truth[:, 2] >= 5.0) & (exact.truth[:, 2] <= 60.0))
    assert len(exact.pairs) >= 1
    p = exact.pairs
    k = pair_distance(exact.truth[p.i], exact.truth[p.j])
    assert np.all(np.abs(p.distance - k) < 8 * p.sigma[:, None])


def test_timing_scene_has_the_requested_graph():
    scene = timing_scene(np.random.default_rng(1), 10, 15, NoiseModel())
    assert len(scene.detections) == 10 and len(scene.pairs) == 15
    edges = set(zip(scene.pairs.i.tolist(), scene.pairs.j.tolist(), strict=True))
    assert len(edges) == 15 and all(i < j for i, j in edges)
    assert np.unique(np.r_[scene.pairs.i, scene.pairs.j]).size == 10  # spanning tree inside


def test_bench_runs_and_refinement_helps(tmp_path, capsys):
    out = tmp_path / "solver.json"
    assert main(["--scenes", "20", "--sizes", "5:7", "--repeats", "5", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert "| objects | pairs |" in capsys.readouterr().out
    right = result["accuracy"][0]
    assert right["condition"] == "sigmas right" and right["usable"] == right["attempted"] > 0
    assert right["err_after"] < 0.8 * right["err_before"]
    assert right["err_after_occluded"] < 0.6 * right["err_before_occluded"]
    (row,) = result["timing"]
    assert row["objects"] == 5 and row["runs"] == 5
    assert row["vectorised_solve_median_ms"] > 0 and row["per_residual_solve_median_ms"] > 0


def test_refinement_helps_on_real_kitti_layouts(kitti_root):
    from itertools import islice

    from bench.solver import accuracy, kitti_layouts
    from solver import RefineOptions

    rng = np.random.default_rng(2)
    layouts = list(islice(kitti_layouts(kitti_root, "val"), 150))
    scenes = [observe(rng, layout, NoiseModel()) for layout in layouts]
    result = accuracy(scenes, RefineOptions())
    assert result["usable"] >= 0.98 * result["attempted"] and result["paired_objects"] > 300
    assert result["err_after"] < 0.8 * result["err_before"]
    assert result["err_after_occluded"] < 0.7 * result["err_before_occluded"]
