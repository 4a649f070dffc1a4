"""Benchmark of the pair-graph refinement (paper section 3.6): accuracy and solve time.

(a) Accuracy on simulated scenes: KITTI-like cars 5-60 m ahead (or the real layouts of
    KITTI labels with ``--kitti ROOT``), paired by the circle rule on their 2D box centres,
    observed with Gaussian noise of the per-object sigma_uv / sigma_z the "network" reports
    (occluded-like objects get a large sigma_z) and pair distances with noise of sigma_k.
    Reports the mean 3D centre error of paired objects before and after refinement.
(b) Timing of ``refine`` for 10 objects / 15 pairs and for 2-50 objects, for the vectorised
    and the per-residual formulations side by side.

    .venv/bin/python -m bench.solver [--json OUT] [--kitti ../shared/kitti]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from models.geometry import (
    alpha_to_rotation_y,
    backproject,
    bottom_to_center,
    box_corners,
    center_to_bottom,
    pair_distance,
    project,
    projected_box_2d,
    rotation_y_to_alpha,
)
from models.pairs import match_pairs
from models.types import Calibration, Detections, PairConstraints
from solver import Formulation, RefineOptions, Weighting, location_sigma, refine

FloatArray = NDArray[np.float64]

# KITTI training frame 000000's P2 and image size.
KITTI_P2 = np.array(
    [
        [721.5377, 0.0, 609.5593, 44.85728],
        [0.0, 721.5377, 172.854, 0.2163791],
        [0.0, 0.0, 1.0, 0.002745884],
    ]
)
IMAGE_SIZE = (1242, 375)
TIMING_SIZES = ((2, 1), (5, 7), (10, 15), (20, 30), (50, 75))  # (objects, pairs)


@dataclass(frozen=True)
class NoiseModel:
    """How the simulated network errs and what uncertainty it reports.

    sigma_uv ~ U(uv_range) px; sigma_z = z * U(z_fraction_range) m, times ``occluded_factor``
    for occluded-like objects; sigma_k = U(0.5, 1.5) * (k_floor + k_fraction * z_mid) m.
    The actual noise std is the reported sigma times lognormal(0, ``misreport``): 0 means the
    network's sigmas are exactly right.
    """

    uv_range: tuple[float, float] = (1.0, 3.0)
    z_fraction_range: tuple[float, float] = (0.03, 0.07)
    occluded_factor: float = 4.0
    occluded_fraction: float = 0.3  # synthetic layouts only; KITTI uses the labels' flags
    k_floor: float = 0.1
    k_fraction: float = 0.02
    misreport: float = 0.0


@dataclass(frozen=True)
class Layout:
    """Ground-truth cars of one frame."""

    P: FloatArray
    dims: FloatArray  # (N, 3) h w l
    location: FloatArray  # (N, 3) bottom centre
    rotation_y: FloatArray
    occluded: NDArray[np.bool_]


@dataclass(frozen=True)
class Scene:
    layout: Layout
    detections: Detections
    pairs: PairConstraints
    truth: FloatArray  # (N, 3) true 3D centres


def synthetic_layout(
    rng: np.random.Generator, n_cars: int, noise: NoiseModel, min_gap: float = 4.5
) -> Layout:
    """Up to ``n_cars`` cars on the road plane, 5-60 m ahead, in the field of view, centres at
    least ``min_gap`` m apart in bird's-eye view."""
    fx, cx = KITTI_P2[0, 0], KITTI_P2[0, 2]
    cars: list[tuple[float, float]] = []
    for _ in range(50 * n_cars):
        if len(cars) == n_cars:
            break
        z = rng.uniform(5.0, 60.0)
        half_fov = 0.9 * min(cx, IMAGE_SIZE[0] - cx) / fx
        x = rng.uniform(-half_fov, half_fov) * z
        if all((x - a) ** 2 + (z - b) ** 2 > min_gap**2 for a, b in cars):
            cars.append((x, z))
    n = len(cars)
    xz = np.array(cars).reshape(n, 2)
    dims = np.stack(
        [rng.normal(1.53, 0.1, n), rng.normal(1.63, 0.08, n), rng.normal(3.88, 0.3, n)], axis=1
    )
    location = np.stack([xz[:, 0], rng.normal(1.65, 0.08, n), xz[:, 1]], axis=1)
    return Layout(
        P=KITTI_P2,
        dims=dims,
        location=location,
        rotation_y=rng.uniform(-np.pi, np.pi, n),
        occluded=rng.random(n) < noise.occluded_fraction,
    )


def kitti_layouts(root: Path, split: str | None) -> Iterator[Layout]:
    """The cars 5-60 m ahead in real KITTI labels (occluded >= 1 or truncated > 0.3 counts as
    occluded-like), with each frame's own camera."""
    from kitti.dataset import KittiDataset  # only here: the default run needs no data

    data = KittiDataset(root)
    for frame in data.frames(split):
        cars = [o for o in data.label(frame) if o.type == "Car" and 5.0 <= o.location[2] <= 60.0]
        if len(cars) < 2:
            continue
        yield Layout(
            P=data.calib(frame).camera.P,
            dims=np.array([o.dims for o in cars], dtype=np.float64),
            location=np.array([o.location for o in cars], dtype=np.float64),
            rotation_y=np.array([o.rotation_y for o in cars], dtype=np.float64),
            occluded=np.array([o.occluded >= 1 or o.truncated > 0.3 for o in cars]),
        )


def observe(rng: np.random.Generator, layout: Layout, noise: NoiseModel) -> Scene:
    """What a network would report for ``layout``: noisy (u, v, z), sigmas and pair constraints
    on the pairs the circle rule finds between the cars' projected 2D box centres."""
    P, n = layout.P, layout.dims.shape[0]
    truth = bottom_to_center(layout.location, layout.dims[:, 0])
    uv = project(P, truth)[0]
    z = truth[:, 2]
    boxes = projected_box_2d(P, box_corners(layout.dims, layout.location, layout.rotation_y))[0]
    ij = match_pairs(0.5 * (boxes[:, :2] + boxes[:, 2:]), np.zeros(n))

    def misreported(sigma: FloatArray) -> FloatArray:
        return sigma * np.exp(noise.misreport * rng.normal(size=sigma.shape))

    sigma_uv = np.asarray(rng.uniform(*noise.uv_range, size=n), dtype=np.float64)
    sigma_z = z * rng.uniform(*noise.z_fraction_range, n)
    sigma_z[layout.occluded] *= noise.occluded_factor
    uv_obs = uv + rng.normal(size=(n, 2)) * misreported(sigma_uv)[:, None]
    z_obs = np.maximum(z + rng.normal(size=n) * misreported(sigma_z), 1.0)
    centre = backproject(P, uv_obs[:, 0], uv_obs[:, 1], z_obs)
    z_mid = 0.5 * (z[ij[:, 0]] + z[ij[:, 1]])
    sigma_k = rng.uniform(0.5, 1.5, len(ij)) * (noise.k_floor + noise.k_fraction * z_mid)
    k_true = pair_distance(truth[ij[:, 0]], truth[ij[:, 1]])
    k_obs = np.abs(k_true + rng.normal(size=k_true.shape) * misreported(sigma_k)[:, None])
    alpha = rotation_y_to_alpha(layout.rotation_y, truth[:, 0], truth[:, 2])
    detections = Detections(
        cls=np.zeros(n, np.int64),
        score=np.ones(n),
        bbox=boxes,
        dims=layout.dims,
        location=center_to_bottom(centre, layout.dims[:, 0]),
        rotation_y=alpha_to_rotation_y(alpha, centre[:, 0], centre[:, 2]),
        alpha=alpha,
        center_uv=uv_obs,
        depth=z_obs,
        sigma_depth=sigma_z,
        sigma_uv=sigma_uv,
        sigma_location=location_sigma(P, uv_obs[:, 0], uv_obs[:, 1], z_obs, sigma_uv, sigma_z),
        refined=np.zeros(n, dtype=bool),
    )
    pairs = PairConstraints(ij[:, 0].copy(), ij[:, 1].copy(), k_obs, sigma_k)
    return Scene(layout, detections, pairs, truth)


def accuracy(scenes: Sequence[Scene], options: RefineOptions) -> dict[str, float]:
    """Mean 3D centre errors (m) of paired objects before/after, overall and by observation
    quality, and how often the reported 1-sigma z interval holds the truth."""
    err0: list[FloatArray] = []
    err1: list[FloatArray] = []
    bad: list[NDArray[np.bool_]] = []
    cover0: list[NDArray[np.bool_]] = []
    cover1: list[NDArray[np.bool_]] = []
    usable = attempted = 0
    per_frame: list[int] = []
    for scene in scenes:
        out, summary = refine(scene.detections, scene.pairs, Calibration(scene.layout.P), options)
        attempted += summary.attempted
        usable += summary.usable
        paired = np.unique(np.concatenate([scene.pairs.i, scene.pairs.j]))
        per_frame.append(int(paired.size))
        if paired.size == 0:
            continue
        err0.append(np.linalg.norm(scene.detections.center - scene.truth, axis=1)[paired])
        err1.append(np.linalg.norm(out.center - scene.truth, axis=1)[paired])
        bad.append(scene.layout.occluded[paired])
        dz0 = np.abs(scene.detections.depth - scene.truth[:, 2])[paired]
        dz1 = np.abs(out.depth - scene.truth[:, 2])[paired]
        cover0.append(dz0 <= scene.detections.sigma_location[paired, 2])
        cover1.append(dz1 <= out.sigma_location[paired, 2])
    e0, e1, b = np.concatenate(err0), np.concatenate(err1), np.concatenate(bad)
    return {
        "scenes": len(scenes),
        "attempted": attempted,
        "usable": usable,
        "paired_objects": int(e0.size),
        "occluded_like": int(b.sum()),
        "paired_per_frame_mean": float(np.mean(per_frame)),
        "paired_per_frame_max": int(np.max(per_frame)),
        "err_before": float(e0.mean()),
        "err_after": float(e1.mean()),
        "err_before_occluded": float(e0[b].mean()) if b.any() else float("nan"),
        "err_after_occluded": float(e1[b].mean()) if b.any() else float("nan"),
        "err_before_visible": float(e0[~b].mean()) if (~b).any() else float("nan"),
        "err_after_visible": float(e1[~b].mean()) if (~b).any() else float("nan"),
        "improved_fraction": float(np.mean(e1 < e0)),
        "z_coverage_before": float(np.concatenate(cover0).mean()),
        "z_coverage_after": float(np.concatenate(cover1).mean()),
    }


def timing_scene(rng: np.random.Generator, n: int, m: int, noise: NoiseModel) -> Scene:
    """``n`` cars joined by ``m`` pairs: a random spanning tree plus random extra edges."""
    layout = synthetic_layout(rng, n, noise, min_gap=1.0)  # 50 cars do not fit at 4.5 m
    scene = observe(rng, layout, noise)
    edges = {(int(rng.integers(k)), k) for k in range(1, n)}
    all_pairs = [(i, j) for i in range(n) for j in range(i + 1, n) if (i, j) not in edges]
    extra = rng.permutation(len(all_pairs))[: max(0, m - len(edges))]
    edges |= {all_pairs[e] for e in extra}
    ij = np.array(sorted(edges), dtype=np.int64).reshape(-1, 2)
    truth = scene.truth
    sigma_k = rng.uniform(0.3, 1.0, len(ij))
    k = pair_distance(truth[ij[:, 0]], truth[ij[:, 1]])
    k = np.abs(k + rng.normal(size=k.shape) * sigma_k[:, None])
    return Scene(layout, scene.detections, PairConstraints(ij[:, 0], ij[:, 1], k, sigma_k), truth)


def timing(
    sizes: Sequence[tuple[int, int]],
    repeats: int,
    seed: int,
    base: RefineOptions = RefineOptions(),
) -> list[dict[str, float | int]]:
    """Median / p99 of the Ceres solve (wall) and of the whole ``refine`` call (wall and this
    thread's CPU time, which a busy machine inflates less), both formulations on the same
    problems, interleaved so that machine noise hits both alike."""
    rng = np.random.default_rng(seed)
    rows: list[dict[str, float | int]] = []
    noise = NoiseModel()
    formulations = (Formulation.VECTORISED, Formulation.PER_RESIDUAL)
    for n, m in sizes:
        reps = min(repeats, max(50, 3000 // n))
        scenes = [timing_scene(rng, n, m, noise) for _ in range(reps)]
        samples: dict[str, list[float]] = {}
        iterations = []
        for k, scene in enumerate([scenes[0]] * 3 + scenes):  # three warm-up calls
            calib = Calibration(scene.layout.P)
            for f in formulations if k % 2 else formulations[::-1]:
                options = replace(base, formulation=f)
                wall, cpu = time.perf_counter(), time.thread_time()
                _, summary = refine(scene.detections, scene.pairs, calib, options)
                cpu, wall = time.thread_time() - cpu, time.perf_counter() - wall
                if k < 3:
                    continue
                for key, value in (
                    ("solve", summary.solve_time_s),
                    ("solve_cpu", summary.solve_cpu_s),
                    ("wall", wall),
                    ("cpu", cpu),
                ):
                    samples.setdefault(f"{f.value}_{key}", []).append(value)
                if f is Formulation.VECTORISED:
                    iterations.append(summary.iterations)
        row: dict[str, float | int] = {
            "objects": n,
            "pairs": m,
            "runs": reps,
            "iterations": float(np.median(iterations)),
        }
        for key, values in samples.items():
            row[f"{key}_median_ms"] = 1e3 * float(np.median(values))
            row[f"{key}_p99_ms"] = 1e3 * float(np.percentile(values, 99))
        for key in ("solve", "solve_cpu", "wall", "cpu"):
            row[f"ratio_{key}"] = (
                row[f"per_residual_{key}_median_ms"] / row[f"vectorised_{key}_median_ms"]
            )
        rows.append(row)
    return rows


def _accuracy_table(rows: list[dict[str, float | str]]) -> str:
    head = (
        "| scenes | condition | paired (per frame: mean, max) | occl.-like | usable | mean err before -> after (m) "
        "| occluded-like | visible | improved | z 1-sigma coverage before -> after |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n"
    )
    body = "".join(
        f"| {r['source']} x{r['scenes']} | {r['condition']} | {r['paired_objects']} "
        f"({float(r['paired_per_frame_mean']):.1f}, {r['paired_per_frame_max']}) "
        f"| {r['occluded_like']} | {r['usable']}/{r['attempted']} "
        f"| {r['err_before']:.3f} -> {r['err_after']:.3f} "
        f"| {r['err_before_occluded']:.3f} -> {r['err_after_occluded']:.3f} "
        f"| {r['err_before_visible']:.3f} -> {r['err_after_visible']:.3f} "
        f"| {100 * float(r['improved_fraction']):.0f}% "
        f"| {100 * float(r['z_coverage_before']):.0f}% -> {100 * float(r['z_coverage_after']):.0f}% |\n"
        for r in rows
    )
    return head + body


def _timing_table(rows: list[dict[str, float | int]]) -> str:
    head = (
        "| objects | pairs | runs | LM iters "
        "| Ceres solve CPU, vectorised: median / p99 | per-residual: median / p99 | ratio "
        "| refine() CPU, vectorised: median / p99 | per-residual: median | ratio "
        "| wall, vectorised: solve median / refine() median / refine() p99 |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    body = "".join(
        f"| {r['objects']} | {r['pairs']} | {r['runs']} | {r['iterations']:.0f} "
        f"| {r['vectorised_solve_cpu_median_ms']:.2f} / {r['vectorised_solve_cpu_p99_ms']:.2f} "
        f"| {r['per_residual_solve_cpu_median_ms']:.2f} / {r['per_residual_solve_cpu_p99_ms']:.2f} "
        f"| {r['ratio_solve_cpu']:.1f}x "
        f"| {r['vectorised_cpu_median_ms']:.2f} / {r['vectorised_cpu_p99_ms']:.2f} "
        f"| {r['per_residual_cpu_median_ms']:.2f} | {r['ratio_cpu']:.1f}x "
        f"| {r['vectorised_solve_median_ms']:.2f} / {r['vectorised_wall_median_ms']:.2f} "
        f"/ {r['vectorised_wall_p99_ms']:.2f} |\n"
        for r in rows
    )
    note = "\n(ms; CPU = this thread's CPU time, which other processes inflate less than wall)\n"
    return head + body + note


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=300, help="simulated scenes (default 300)")
    parser.add_argument("--cars", type=int, default=8, help="cars per synthetic scene")
    parser.add_argument("--repeats", type=int, default=300, help="timing runs per size (max)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kitti", type=Path, default=None, help="also run on real KITTI layouts")
    parser.add_argument("--split", default="val", help="KITTI split for --kitti (default val)")
    parser.add_argument("--no-timing", action="store_true")
    parser.add_argument(
        "--sizes",
        default=",".join(f"{n}:{m}" for n, m in TIMING_SIZES),
        help="timing sizes as objects:pairs,... (default %(default)s)",
    )
    parser.add_argument("--json", type=Path, default=None, help="write all results here")
    parser.add_argument(
        "--weighting", type=Weighting, choices=list(Weighting), default=Weighting.PAPER,
        help="W of the solve: paper (1/sigma) or inverse_variance (1/sigma^2)",
    )  # fmt: skip
    parser.add_argument(
        "--pair-sigma-factor", type=float, nargs="+", default=[1.0], metavar="F",
        help="the solve's factor on sigma^k: one, or x y z (RefineOptions.pair_sigma_factor)",
    )  # fmt: skip
    parser.add_argument(
        "--tolerances", type=float, nargs=3, default=None, metavar=("FUNCTION", "GRADIENT", "PARAMETER"),
        help="Ceres' stopping tolerances (default: RefineOptions', Ceres' own defaults)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    factor = args.pair_sigma_factor
    tolerances = {}
    if args.tolerances is not None:
        names = ("function_tolerance", "gradient_tolerance", "parameter_tolerance")
        tolerances = dict(zip(names, args.tolerances, strict=True))
    try:
        base = RefineOptions(
            weighting=args.weighting,
            pair_sigma_factor=factor[0] if len(factor) == 1 else factor,
            **tolerances,
        )
    except ValueError as exc:
        parser.error(str(exc))

    results: dict[str, object] = {
        "command": "python -m bench.solver " + " ".join(argv or []),
        "machine": f"{platform.processor() or platform.machine()}, python {platform.python_version()}",
    }
    conditions = {
        "sigmas right": NoiseModel(),
        "sigmas off x e^N(0,0.5)": NoiseModel(misreport=0.5),
    }
    acc_rows: list[dict[str, float | str]] = []
    sources: list[tuple[str, list[Layout]]] = []
    rng = np.random.default_rng(args.seed)
    sources.append(
        ("synthetic", [synthetic_layout(rng, args.cars, NoiseModel()) for _ in range(args.scenes)])
    )
    if args.kitti is not None:
        sources.append((f"KITTI {args.split}", list(kitti_layouts(args.kitti, args.split))))
    for source, layouts in sources:
        for condition, noise in conditions.items():
            rng = np.random.default_rng(args.seed + 1)
            scenes = [observe(rng, layout, noise) for layout in layouts]
            row: dict[str, float | str] = {"source": source, "condition": condition}
            row.update(accuracy(scenes, base))
            acc_rows.append(row)
    results["accuracy"] = acc_rows
    print("## Accuracy: mean 3D centre error of paired cars\n")
    print(_accuracy_table(acc_rows))

    if not args.no_timing:
        sizes = [tuple(int(v) for v in size.split(":")) for size in args.sizes.split(",")]
        rows = timing([(n, m) for n, m in sizes], args.repeats, args.seed, base)
        results["timing"] = rows
        print("## Timing per frame, single thread\n")
        print(_timing_table(rows))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
