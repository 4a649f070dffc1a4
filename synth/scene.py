"""Procedural KITTI-like street scenes with exact labels.

A scene is a straight street: lanes with traffic in both directions, cars (and some vans)
parked in rows along the kerbs, trucks, pedestrians on the sidewalks, cyclists near the
kerbs; object sizes are drawn from KITTI's per-class statistics. Labels are computed from
the geometry and the rendered image:

- bbox: ``models.geometry.projected_box_2d`` of the 3D box through P2, clipped to the image;
- truncated: the fraction of the unclipped 2D box's area outside the image;
- occluded: from the visible fraction f of the object's own in-image silhouette in the
  rendered object-id buffer: 0 if f >= 0.8, 1 if f >= 0.5, 2 if f >= 0.2, else 3;
- objects whose visible part is tiny (f < 0.05, fewer than 20 visible pixels, or a 2D box
  under 10 px tall) are labelled ``DontCare`` (they are drawn, so DontCare regions hold
  unlabelled look-alikes, as in KITTI);
- alpha = ``rotation_y_to_alpha(rotation_y, x, z)``.

Dimensions, locations and rotation_y are rounded to the labels' 2 decimals before drawing,
and P2 is read back from the written calib text, so the files describe the picture exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from kitti.io import CalibFile, KittiObject, format_calib, parse_calib_text, write_label
from models.geometry import box_corners, projected_box_2d, rotation_y_to_alpha

from .render import Ground, SceneObject, render_frame, silhouette

# KITTI training-set size statistics per class: mean and std of (h, w, l) in metres.
SIZE_STATS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "Car": ((1.53, 1.63, 3.88), (0.14, 0.10, 0.43)),
    "Van": ((2.21, 1.91, 5.07), (0.33, 0.17, 0.84)),
    "Truck": ((3.26, 2.59, 10.18), (0.44, 0.21, 2.77)),
    "Tram": ((3.52, 2.52, 16.66), (0.19, 0.21, 5.0)),
    "Pedestrian": ((1.76, 0.65, 0.84), (0.11, 0.14, 0.22)),
    "Person_sitting": ((1.32, 0.59, 0.92), (0.14, 0.10, 0.25)),
    "Cyclist": ((1.74, 0.60, 1.77), (0.09, 0.12, 0.18)),
    "Misc": ((1.85, 1.48, 3.45), (0.4, 0.4, 1.2)),
}
SIZE_LIMITS = {"Tram": (12.0, 35.0), "Truck": (5.0, 17.0)}  # plausible lengths

# Occlusion thresholds on the visible fraction of the own silhouette.
OCCLUSION_LEVELS = (0.8, 0.5, 0.2)  # f >= 0.8 -> 0, >= 0.5 -> 1, >= 0.2 -> 2, else 3
DONTCARE_VISIBLE = 0.05
DONTCARE_PIXELS = 20
DONTCARE_HEIGHT = 10.0

# KITTI's 2011_09_26 calibration, the template of procedural calib files.
KITTI_FOCAL = 721.5377
_R0_RECT = np.array(
    [[0.9999239, 0.00983776, -0.007445048], [-0.009869795, 0.9999421, -0.004278459],
     [0.007402527, 0.004351614, 0.9999631]]
)  # fmt: skip
_TR_VELO_TO_CAM = np.array(
    [[0.007533745, -0.9999714, -0.000616602, -0.004069766],
     [0.01480249, 0.0007280733, -0.9998902, -0.07631618],
     [0.9998621, 0.00752379, 0.01480755, -0.2717806]]
)  # fmt: skip
_TR_IMU_TO_VELO = np.array(
    [[0.9999976, 0.0007553071, -0.002035826, -0.8086759],
     [-0.0007854027, 0.9998898, -0.01482298, 0.3195559],
     [0.002024406, 0.01482454, 0.9998881, -0.7997231]]
)  # fmt: skip


@dataclass(frozen=True)
class ProceduralConfig:
    """Camera and split of procedural frames."""

    image_size: tuple[int, int] = (1242, 375)
    focal: float = KITTI_FOCAL
    camera_height: float = 1.65
    val_fraction: float = 0.5


def occlusion_level(visible_fraction: float) -> int:
    """KITTI occlusion level (0 fully visible .. 3 mostly hidden) of a visible fraction."""
    for level, threshold in enumerate(OCCLUSION_LEVELS):
        if visible_fraction >= threshold:
            return level
    return 3


def procedural_calib(config: ProceduralConfig) -> CalibFile:
    """KITTI-style calib (P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo) for the camera.

    Principal point and the cameras' baselines scale from KITTI's 2011_09_26 set-up; the
    matrices go through the written text so readers get exactly the same numbers.
    """
    width, height = config.image_size
    f = config.focal
    cx, cy = width * 609.5593 / 1242.0, height * 172.854 / 375.0
    s = f / KITTI_FOCAL

    def P(tx: float, ty: float, tz: float) -> NDArray[np.float64]:
        return np.array([[f, 0.0, cx, tx * s], [0.0, f, cy, ty * s], [0.0, 0.0, 1.0, tz]])

    matrices = {
        "P0": P(0.0, 0.0, 0.0),
        "P1": P(-387.5744, 0.0, 0.0),
        "P2": P(44.85728, 0.2163791, 0.002745884),
        "P3": P(-339.5242, 2.199936, 0.002729905),
        "R0_rect": _R0_RECT,
        "Tr_velo_to_cam": _TR_VELO_TO_CAM,
        "Tr_imu_to_velo": _TR_IMU_TO_VELO,
    }
    return parse_calib_text(format_calib(CalibFile(matrices)))


# --- scene sampling -------------------------------------------------------------------------


@dataclass(frozen=True)
class Placed:
    kind: str
    dims: tuple[float, float, float]
    location: tuple[float, float, float]
    rotation_y: float


def _footprint(p: Placed, margin: float = 0.15) -> NDArray[np.float64]:
    """Ground rectangle (4, 2: x, z) of a box, grown by ``margin``."""
    h, w, l = p.dims
    c = box_corners((h, w + 2 * margin, l + 2 * margin), p.location, p.rotation_y)[0]
    return c[:4][:, [0, 2]]


def _overlap(a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
    """Separating-axis test of two convex quads."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        for e in edges:
            n = np.array([-e[1], e[0]])
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _sample_dims(kind: str, rng: np.random.Generator) -> tuple[float, float, float]:
    mean, std = SIZE_STATS[kind]
    dims = np.array(mean) + np.array(std) * np.clip(rng.normal(size=3), -2.0, 2.0)
    dims = np.maximum(dims, 0.3)
    if kind in SIZE_LIMITS:
        dims[2] = float(np.clip(dims[2], *SIZE_LIMITS[kind]))
    return (float(dims[0]), float(dims[1]), float(dims[2]))


def _vehicle_kind(rng: np.random.Generator, parked: bool) -> str:
    r = rng.random()
    if parked:
        return "Car" if r < 0.92 else ("Van" if r < 0.98 else "Misc")
    if r < 0.8:
        return "Car"
    if r < 0.9:
        return "Van"
    if r < 0.97:
        return "Truck"
    return "Tram" if r < 0.985 else "Misc"


class _Street:
    """Objects placed so far, with footprint collision checks."""

    def __init__(self, ground: Ground) -> None:
        self.ground = ground
        self.objects: list[Placed] = []
        self.prints: list[NDArray[np.float64]] = []

    def add(self, kind: str, dims, x: float, z: float, ry: float) -> bool:
        y = self.ground.y_at(x, z)
        p = Placed(kind, dims, (x, y, z), ry)
        fp = _footprint(p)
        if any(_overlap(fp, q) for q in self.prints):
            return False
        self.objects.append(p)
        self.prints.append(fp)
        return True


def sample_street(
    config: ProceduralConfig, rng: np.random.Generator
) -> tuple[Ground, list[Placed]]:
    """A street layout and the objects on it (before rounding and labelling)."""
    lane = rng.uniform(3.0, 3.7)
    n_lanes = int(rng.choice([2, 2, 3, 4]))
    ego = int(rng.integers(0, n_lanes))
    left = -(ego + rng.uniform(0.35, 0.65)) * lane
    right = left + n_lanes * lane
    parking = lane * 0.75
    left -= parking if rng.random() < 0.7 else 0.0
    right += parking if rng.random() < 0.7 else 0.0
    ground = Ground(
        height=config.camera_height,
        slope_z=0.0,
        slope_x=0.0,
        road_left=left,
        road_right=right,
        sidewalk=rng.uniform(2.5, 4.5),
        lane_width=lane,
    )
    street = _Street(ground)
    lane_left = left + (parking if left < -(ego + 0.66) * lane else 0.0)

    # parked rows along the kerbs, nose along the street (mostly with the traffic)
    for side, kerb in ((-1.0, left), (1.0, right)):
        if rng.random() > 0.4:
            continue
        perpendicular = rng.random() < 0.12
        z = rng.uniform(2.0, 12.0)
        row_end = rng.uniform(20, 55)
        while z < row_end:
            kind = _vehicle_kind(rng, parked=True)
            dims = _sample_dims(kind, rng)
            along = dims[1] if perpendicular else dims[2]
            if rng.random() < 0.2:  # an empty bay
                z += along + rng.uniform(0.5, 3.0)
                continue
            if perpendicular:
                across = dims[2] / 2 + rng.uniform(0.2, 0.5)
                ry = float(rng.choice([0.0, math.pi])) + rng.normal(0, 0.05)
            else:
                across = dims[1] / 2 + rng.uniform(0.15, 0.45)
                heading = -math.pi / 2 if rng.random() < (0.8 if side > 0 else 0.5) else math.pi / 2
                ry = heading + rng.normal(0, 0.04)
            street.add(kind, dims, kerb - side * across, z + along / 2, ry)
            z += along + rng.uniform(0.4, 2.5)

    # moving traffic in the lanes: right of the centre line goes away from the camera
    centre_line = lane_left + lane * max(1, n_lanes // 2)
    for k in range(n_lanes):
        lane_x = lane_left + (k + 0.5) * lane
        oncoming = lane_x < centre_line and n_lanes > 1
        for _ in range(int(rng.choice([0, 0, 1, 1, 2]))):
            kind = _vehicle_kind(rng, parked=False)
            dims = _sample_dims(kind, rng)
            z = rng.uniform(5.0 if k != ego else 8.0, 70.0)
            ry = (math.pi / 2 if oncoming else -math.pi / 2) + rng.normal(0, 0.06)
            street.add(kind, dims, lane_x + rng.normal(0, 0.25), z, ry)

    # pedestrians on the sidewalks, some in groups, a few crossing
    for _ in range(int(rng.poisson(0.6))):
        side = float(rng.choice([-1.0, 1.0]))
        kerb = left if side < 0 else right
        x0 = kerb + side * rng.uniform(0.4, ground.sidewalk - 0.4)
        z0 = rng.uniform(4.0, 45.0)
        walk = float(rng.choice([-math.pi / 2, math.pi / 2])) + rng.normal(0, 0.3)
        for _ in range(int(rng.choice([1, 1, 1, 2, 2, 3, 4]))):
            kind = "Pedestrian" if rng.random() < 0.97 else "Person_sitting"
            dims = _sample_dims(kind, rng)
            ry = walk + rng.normal(0, 0.2) if rng.random() < 0.8 else rng.uniform(-math.pi, math.pi)
            street.add(kind, dims, x0 + rng.normal(0, 0.5), z0 + rng.normal(0, 1.5), ry)
    if rng.random() < 0.1:
        z = rng.uniform(6.0, 25.0)
        for _ in range(int(rng.integers(1, 4))):
            dims = _sample_dims("Pedestrian", rng)
            ry = float(rng.choice([0.0, math.pi])) + rng.normal(0, 0.2)
            street.add("Pedestrian", dims, rng.uniform(left, right), z + rng.normal(0, 0.8), ry)

    # cyclists near the kerbs, riding along the street
    for _ in range(int(rng.poisson(0.35))):
        side = float(rng.choice([-1.0, 1.0]))
        kerb = left if side < 0 else right
        x = kerb - side * rng.uniform(0.6, 1.6)
        if rng.random() < 0.3:
            x = kerb + side * rng.uniform(0.5, 1.5)  # on the sidewalk
        ry = (math.pi / 2 if side < 0 and rng.random() < 0.6 else -math.pi / 2) + rng.normal(0, 0.1)
        street.add("Cyclist", _sample_dims("Cyclist", rng), x, rng.uniform(4.0, 40.0), ry)
    return ground, street.objects


# --- labelling -----------------------------------------------------------------------------


@dataclass
class ProceduralFrame:
    """One rendered procedural frame, with what its labels were computed from."""

    image: NDArray[np.uint8]
    ids: NDArray[np.uint16]  # object-id buffer: labelled object k has id k + 1
    calib: CalibFile
    labels: list[KittiObject]
    objects: list[SceneObject]  # drawn objects, in id order
    visible: NDArray[np.int64]  # visible pixels per object
    own: NDArray[np.int64]  # own in-image silhouette pixels per object
    label_of: list[int | None]  # label row of each object (None: dropped, out of view)


def _r2(v: float) -> float:
    """Round as the label file will: the picture is drawn from the written values."""
    return float(f"{v:.2f}")


def render_procedural(config: ProceduralConfig, rng: np.random.Generator) -> ProceduralFrame:
    """Sample, render and label one procedural frame."""
    width, height = config.image_size
    calib = procedural_calib(config)
    ground, placed = sample_street(config, rng)
    objects = [
        SceneObject(
            p.kind,
            (_r2(p.dims[0]), _r2(p.dims[1]), _r2(p.dims[2])),
            (_r2(p.location[0]), _r2(p.location[1]), _r2(p.location[2])),
            _r2(math.remainder(p.rotation_y, 2 * math.pi)),
            k + 1,
        )
        for k, p in enumerate(placed)
    ]
    return render_and_label(calib, (width, height), objects, ground, rng)


def render_and_label(
    calib: CalibFile,
    size: tuple[int, int],
    objects: list[SceneObject],
    ground: Ground,
    rng: np.random.Generator,
) -> ProceduralFrame:
    """Render ``objects`` (ids 1..N in order) and compute their labels from the picture."""
    width, height = size
    P = calib.camera.P
    image, ids, meshes = render_frame(P, (width, height), objects, [], rng, ground=ground)
    counts = np.bincount(ids.ravel(), minlength=len(objects) + 1)
    visible = counts[1 : len(objects) + 1].astype(np.int64)
    own = np.array([int(silhouette(m, P, (width, height)).sum()) for m in meshes], np.int64)
    if not objects:
        return ProceduralFrame(image, ids, calib, [], [], visible, own, [])
    corners = box_corners(
        [o.dims for o in objects], [o.location for o in objects], [o.rotation_y for o in objects]
    )
    clipped, raw = projected_box_2d(P, corners, (width, height))
    labels: list[KittiObject] = []
    label_of: list[int | None] = []
    for k, o in enumerate(objects):
        if own[k] == 0 or not np.all(np.isfinite(raw[k])):
            label_of.append(None)
            continue
        x1, y1, x2, y2 = (float(v) for v in clipped[k])
        box = (x1, y1, x2, y2)
        raw_area = (raw[k, 2] - raw[k, 0]) * (raw[k, 3] - raw[k, 1])
        box_area = (box[2] - box[0]) * (box[3] - box[1])
        truncated = float(np.clip(1.0 - box_area / max(raw_area, 1e-9), 0.0, 1.0))
        fraction = visible[k] / own[k]
        label_of.append(len(labels))
        if (
            fraction < DONTCARE_VISIBLE
            or visible[k] < DONTCARE_PIXELS
            or box[3] - box[1] < DONTCARE_HEIGHT
        ):
            labels.append(
                KittiObject(
                    "DontCare",
                    -1.0,
                    -1,
                    -10.0,
                    box,
                    (-1.0, -1.0, -1.0),
                    (-1000.0, -1000.0, -1000.0),
                    -10.0,
                )  # fmt: skip
            )
            continue
        x, _, z = o.location
        labels.append(
            KittiObject(
                type=o.kind,
                truncated=truncated,
                occluded=occlusion_level(fraction),
                alpha=float(rotation_y_to_alpha(o.rotation_y, x, z)),
                bbox=box,
                dims=o.dims,
                location=o.location,
                rotation_y=o.rotation_y,
            )
        )
    return ProceduralFrame(image, ids, calib, labels, objects, visible, own, label_of)


def procedural_rng(seed: int, frame: int) -> np.random.Generator:
    """The generator of procedural frame ``frame`` (stream 1: unrelated to layout frames)."""
    return np.random.default_rng(np.random.SeedSequence([seed, frame, 1]))


@dataclass(frozen=True)
class ProceduralJob:
    out: Path
    seed: int
    config: ProceduralConfig

    def __call__(self, frame: int) -> str:
        name = f"{frame:06d}"
        result = render_procedural(self.config, procedural_rng(self.seed, frame))
        training = self.out / "training"
        cv2.imwrite(
            str(training / "image_2" / f"{name}.png"), result.image,
            [cv2.IMWRITE_PNG_COMPRESSION, 1],
        )  # fmt: skip
        write_label(training / "label_2" / f"{name}.txt", result.labels)
        (training / "calib" / f"{name}.txt").write_text(format_calib(result.calib))
        return name


def split_frames(n: int, seed: int, val_fraction: float) -> tuple[list[str], list[str]]:
    """A seeded train/val split of frame names 000000..n-1."""
    if not 0.0 <= val_fraction <= 1.0:
        raise ValueError(f"val fraction must be in [0, 1], got {val_fraction}")
    order = np.random.default_rng(np.random.SeedSequence([seed, 2])).permutation(n)
    n_val = int(round(n * val_fraction))
    val = sorted(f"{i:06d}" for i in order[:n_val])
    train = sorted(f"{i:06d}" for i in order[n_val:])
    return train, val


def synth_procedural(
    out: Path, n_frames: int, seed: int, config: ProceduralConfig, workers: int = 2
) -> list[str]:
    """Render ``n_frames`` procedural frames into ``out`` with labels, calibs and a split."""
    from .make import prepare_output, run_pool

    if n_frames < 1:
        raise ValueError(f"need at least one frame, got {n_frames}")
    prepare_output(out)
    train, val = split_frames(n_frames, seed, config.val_fraction)
    image_sets = out / "ImageSets"
    (image_sets / "train.txt").write_text("".join(f + "\n" for f in train))
    (image_sets / "val.txt").write_text("".join(f + "\n" for f in val))
    (image_sets / "trainval.txt").write_text("".join(f + "\n" for f in sorted(train + val)))
    run_pool(ProceduralJob(out, seed, config), list(range(n_frames)), workers, "synth frames")
    return [f"{i:06d}" for i in range(n_frames)]
