"""Renderings: pixels where projected box edges, BEV footprints, ellipses and pair lines must
be (and must not be), near-plane clipping, the ground-truth overlay and the PNG file."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest

from kitti.io import KittiObject
from models.geometry import box_corners, rotation_y_to_alpha
from models.types import Calibration, Detections, PairConstraints
from monopair.pipeline import DetectionResult
from viz.draw import (
    BEV_BACKGROUND,
    CLASS_COLORS,
    DRAWN_EDGES,
    GT_COLOR,
    PAIR_COLOR,
    RenderOptions,
    projected_box_edges,
    render_layout,
    render_result,
    save_rendering,
)

CLASSES = ("Car", "Pedestrian", "Cyclist")
WIDTH, HEIGHT = 1242, 375
# KITTI's P2 for frame 000000, baseline column included.
P2 = np.array(
    [
        [721.5377, 0.0, 609.5593, 44.85728],
        [0.0, 721.5377, 172.854, 0.2163791],
        [0, 0, 1, 0.002745884],
    ]
)
CALIB = Calibration(P2)
BACKGROUND = 100
NO_LABELS = RenderOptions(labels=False)


def blank_image() -> np.ndarray:
    return np.full((HEIGHT, WIDTH, 3), BACKGROUND, dtype=np.uint8)


def make_result(
    cls: list[int],
    location: list[list[float]],
    dims: list[list[float]],
    rotation_y: list[float],
    sigma: list[list[float]] | None = None,
    refined: list[bool] | None = None,
    pairs: tuple[list[int], list[int]] | None = None,
) -> DetectionResult:
    loc, ry = np.array(location, float).reshape(-1, 3), np.array(rotation_y, float)
    n = len(cls)
    det = Detections(
        cls=np.array(cls, np.int64),
        score=np.linspace(0.9, 0.5, n),
        bbox=np.zeros((n, 4)),
        dims=np.array(dims, float).reshape(-1, 3),
        location=loc,
        rotation_y=ry,
        alpha=rotation_y_to_alpha(ry, loc[:, 0], loc[:, 2]),
        sigma_location=np.array(sigma if sigma else [[0.0, 0.0, 0.0]] * n, float),
        refined=np.array(refined if refined else [False] * n),
    )
    if pairs is None:
        constraints = PairConstraints.empty()
    else:
        m = len(pairs[0])
        constraints = PairConstraints(
            np.array(pairs[0]), np.array(pairs[1]), np.ones((m, 3)), np.ones(m)
        )
    return DetectionResult(det, constraints, None, (WIDTH, HEIGHT))


def pinhole(points: np.ndarray) -> np.ndarray:
    """Project camera points (..., 3) with P2, written out independently of models.geometry."""
    hom = np.concatenate([points, np.ones(points.shape[:-1] + (1,))], axis=-1) @ P2.T
    return hom[..., :2] / hom[..., 2:3]


def car_along_x_segments(x: float, y: float, z: float, h: float, w: float, l: float) -> np.ndarray:
    """The 12 edges + 2 front-face diagonals (front = +x) of a box with rotation_y = 0, as
    (14, 2, 3) camera points, built from first principles."""
    corners = {
        (sx, sy, sz): (x + sx * l / 2, y - sy * h, z + sz * w / 2)
        for sx, sy, sz in itertools.product((1, -1), (0, 1), (1, -1))
    }
    edges = [
        (a, b)
        for a, b in itertools.combinations(corners, 2)
        if sum(p != q for p, q in zip(a, b, strict=True)) == 1
    ]
    edges += [((1, 0, 1), (1, 1, -1)), ((1, 0, -1), (1, 1, 1))]  # the front face's cross
    return np.array([[corners[a], corners[b]] for a, b in edges], dtype=float)


def near(img: np.ndarray, u: float, v: float, color: tuple[int, int, int], radius: int = 1) -> bool:
    """Whether a pixel within ``radius`` of (u, v) has ``color`` (anti-aliasing tolerated)."""
    ui, vi = round(u), round(v)
    patch = img[vi - radius : vi + radius + 1, ui - radius : ui + radius + 1].astype(int)
    return bool((np.abs(patch - np.array(color)).max(axis=-1) <= 40).any())


def tinted(img: np.ndarray, u: float, v: float, color, background, radius: int = 1) -> bool:
    """Whether a pixel near (u, v) is at least half-way from ``background`` to ``color``
    (what a 1 px anti-aliased line leaves)."""
    ui, vi = round(u), round(v)
    patch = img[vi - radius : vi + radius + 1, ui - radius : ui + radius + 1].reshape(-1, 3)
    direction = np.array(color, float) - np.array(background, float)
    offset = patch.astype(float) - np.array(background, float)
    share = offset @ direction / (direction @ direction)
    residual = np.linalg.norm(offset - share[:, None] * direction, axis=1)
    return bool(((share > 0.5) & (residual < 40)).any())


def distance_to_segments(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distance (P,) from pixels (P, 2) to the nearest of 2D segments (S, 2, 2)."""
    a, b = segments[:, 0][None], segments[:, 1][None]
    d = b - a
    t = np.clip(((points[:, None] - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0, 1)
    return np.linalg.norm(points[:, None] - (a + t[..., None] * d), axis=-1).min(axis=1)


def changed_pixels(panel: np.ndarray) -> np.ndarray:
    vs, us = np.nonzero((panel != BACKGROUND).any(axis=-1))
    return np.stack([us, vs], axis=1).astype(float)


# --- the image panel --------------------------------------------------------------------


def test_box_edges_are_drawn_where_the_camera_projects_them_and_nowhere_else():
    car = make_result([0], [[1.0, 1.65, 12.0]], [[1.5, 1.6, 4.0]], [0.0])
    out = render_result(blank_image(), car, CALIB, CLASSES, options=NO_LABELS)
    panel = out[:HEIGHT, :WIDTH]
    expected = pinhole(car_along_x_segments(1.0, 1.65, 12.0, 1.5, 1.6, 4.0))  # (14, 2, 2)
    for (u0, v0), (u1, v1) in expected:
        for t in (0.2, 0.5, 0.8):
            u, v = u0 + t * (u1 - u0), v0 + t * (v1 - v0)
            assert near(panel, u, v, CLASS_COLORS["Car"]), (u, v)
    changed = changed_pixels(panel)
    assert len(changed) > 300
    assert distance_to_segments(changed, expected).max() < 3.5
    # the middle of the near side face is crossed by no edge: left untouched
    u, v = pinhole(np.array([-0.5, 0.9, 12.0 - 0.8]))
    assert distance_to_segments(np.array([[u, v]]), expected)[0] > 20
    assert (panel[round(v) - 3 : round(v) + 4, round(u) - 3 : round(u) + 4] == BACKGROUND).all()


def test_front_face_is_crossed_and_the_back_face_is_not():
    # rotation_y = pi/2: the car faces the camera, front face at z = 10, back face at z = 14
    car = make_result([0], [[-4.0, 1.65, 12.0]], [[1.5, 1.6, 4.0]], [np.pi / 2])
    panel = render_result(blank_image(), car, CALIB, CLASSES, options=NO_LABELS)[:HEIGHT, :WIDTH]
    front_centre = pinhole(np.array([-4.0, 1.65 - 0.75, 10.0]))
    back_centre = pinhole(np.array([-4.0, 1.65 - 0.75, 14.0]))
    assert near(panel, *front_centre, CLASS_COLORS["Car"])
    assert not near(panel, *back_centre, CLASS_COLORS["Car"], radius=3)


def test_labels_carry_class_score_and_depth_above_the_box():
    car = make_result([0], [[1.0, 1.65, 12.0]], [[1.5, 1.6, 4.0]], [0.0])
    labelled = render_result(blank_image(), car, CALIB, CLASSES)[:HEIGHT, :WIDTH]
    bare = render_result(blank_image(), car, CALIB, CLASSES, options=NO_LABELS)[:HEIGHT, :WIDTH]
    corners = pinhole(car_along_x_segments(1.0, 1.65, 12.0, 1.5, 1.6, 4.0).reshape(-1, 3))
    top, left = corners[:, 1].min(), corners[:, 0].min()
    diff = np.nonzero((labelled != bare).any(axis=-1))
    assert diff[0].max() <= top and diff[0].min() > top - 30  # a tag just above the box
    assert abs(diff[1].min() - left) < 3
    tag = labelled[diff]
    car_colored = (np.abs(tag.astype(int) - CLASS_COLORS["Car"]).max(-1) <= 10).mean()
    dark_text = (tag.max(-1) < 60).mean()
    assert car_colored > 0.5 and dark_text > 0.05
    # "Car 0.90 12.0m" is 14 characters: the tag is about that wide at this font size
    assert 80 < diff[1].max() - diff[1].min() < 160


def test_box_partly_behind_the_camera_is_cut_at_the_near_plane():
    # 4 m long, turned 0.4 rad off the optical axis, centred 1 m ahead: its rear is behind
    # the camera and its edges cross z = 0.1 (models.geometry.NEAR_PLANE) obliquely.
    location, dims, ry = [0.5, 1.65, 1.0], [1.5, 1.6, 4.0], -np.pi / 2 + 0.4
    uv, visible = projected_box_edges(P2, [dims], [location], [ry])
    corners = box_corners([dims], [location], [ry])[0]
    expected_visible = []
    for (a, b), (uv_a, uv_b), seen in zip(DRAWN_EDGES, uv[0], visible[0], strict=True):
        pa, pb = corners[a], corners[b]
        expected_visible.append(max(pa[2], pb[2]) >= 0.1)
        if not seen:
            continue
        cut = [
            p if p[2] >= 0.1 else q + (0.1 - q[2]) / (p[2] - q[2]) * (p - q)
            for p, q in ((pa, pb), (pb, pa))
        ]
        np.testing.assert_allclose([uv_a, uv_b], pinhole(np.array(cut)), atol=1e-6)
    assert visible[0].tolist() == expected_visible
    assert 0 < visible.sum() < 14 and np.isnan(uv[~visible]).all()
    # drawn: every changed pixel lies on a clipped edge (no wrap-around from z < 0)
    result = make_result([0], [location], [dims], [ry])
    panel = render_result(blank_image(), result, CALIB, CLASSES, options=NO_LABELS)
    changed = changed_pixels(panel[:HEIGHT, :WIDTH])
    assert len(changed) > 100
    assert distance_to_segments(changed, uv[0][visible[0]]).max() < 3.5


def test_boxes_behind_the_camera_or_outside_the_view_draw_nothing_not_even_a_label():
    result = make_result(
        [0, 0, 1], [[0.0, 1.65, -8.0], [-30.0, 1.65, 10.0], [0.0, -40.0, 20.0]],
        [[1.5, 1.6, 4.0], [1.5, 1.6, 4.0], [1.7, 0.6, 0.8]], [0.0, 0.0, 0.0],
    )  # fmt: skip
    out = render_result(blank_image(), result, CALIB, CLASSES)
    assert (out[:HEIGHT, :WIDTH] == BACKGROUND).all()
    layout = render_layout((WIDTH, HEIGHT))
    assert near(out, *layout.bev_to_canvas(-30.0 + 2.0, 10.0), CLASS_COLORS["Car"])  # BEV: yes


def test_nearer_boxes_are_drawn_over_farther_ones_whatever_the_input_order():
    # a cyclist 10 m ahead whose front vertical edge crosses a car's far bottom edge at 20.8 m
    cls, dims = [0, 2], [[1.5, 1.6, 4.0], [1.7, 0.6, 1.8]]
    location = [[0.0, 1.65, 20.0], [-0.7, 1.65, 10.0]]
    first = make_result(cls, location, dims, [0.0, 0.0])
    swapped = make_result(cls[::-1], location[::-1], dims[::-1], [0.0, 0.0])
    a = render_result(blank_image(), first, CALIB, CLASSES, options=NO_LABELS)
    b = render_result(blank_image(), swapped, CALIB, CLASSES, options=NO_LABELS)
    assert np.array_equal(a, b)
    u_cyclist = pinhole(np.array([0.2, 1.0, 9.7]))[0]
    v_car = pinhole(np.array([0.0, 1.65, 20.8]))[1]
    assert near(a, pinhole(np.array([-1.0, 1.65, 20.8]))[0], v_car, CLASS_COLORS["Car"])
    assert near(a, u_cyclist, v_car, CLASS_COLORS["Cyclist"], radius=0)


# --- the bird's-eye view --------------------------------------------------------------------


def test_bev_footprint_heading_tick_and_ellipse_sit_at_their_metric_positions():
    result = make_result(
        [0, 1],
        [[2.0, 1.65, 20.0], [-8.0, 1.7, 30.0]],
        [[1.5, 1.6, 4.0], [1.7, 0.6, 0.8]],
        [0.0, 0.0],
        sigma=[[0.0, 0.0, 0.0], [1.5, 0.2, 3.0]],  # no ellipse for the car
    )
    out = render_result(blank_image(), result, CALIB, CLASSES)
    layout = render_layout((WIDTH, HEIGHT))
    car, ped = CLASS_COLORS["Car"], CLASS_COLORS["Pedestrian"]
    at = layout.bev_to_canvas
    # footprint: x in [0, 4], z in [19.2, 20.8]; heading tick from the centre to x = +4 (front)
    for x, z in [(2.0, 19.2), (2.0, 20.8), (0.0, 20.0), (4.0, 20.0), (3.0, 20.0)]:
        assert near(out, *at(x, z), car), (x, z)
    assert not near(out, *at(1.0, 20.0), car)  # rear half of the footprint is hollow
    # the pedestrian's 1-sigma ellipse: semi-axes 1.5 m (x) and 3 m (z)
    for dx, dz in [(1.5, 0), (-1.5, 0), (0, 3.0), (0, -3.0), (1.5 * 0.7071, 3.0 * 0.7071)]:
        assert tinted(out, *at(-8.0 + dx, 30.0 + dz), ped, BEV_BACKGROUND), (dx, dz)
    assert not tinted(out, *at(-8.0, 31.5), ped, BEV_BACKGROUND)  # inside the ellipse, off the box
    assert not tinted(out, *at(-8.0 + 2.5, 30.0), ped, BEV_BACKGROUND)  # outside it
    assert not tinted(out, *at(2.0 + 1.0, 20.0 + 2.0), car, BEV_BACKGROUND)  # no sigma: none


def test_bev_geometry_camera_at_the_bottom_x_right_z_up_rings_every_10_m():
    layout = render_layout((WIDTH, HEIGHT))
    assert layout.bev_offset == (WIDTH, 0)
    assert layout.size == (WIDTH + layout.bev.size[0], HEIGHT)
    ox, oy = layout.bev_to_canvas(0.0, 0.0)
    assert ox == pytest.approx(WIDTH + layout.bev.size[0] / 2)
    assert HEIGHT - 20 < oy < HEIGHT
    # 60 m forward fills the panel's height, 30 m either side its width
    assert oy - layout.bev_to_canvas(0.0, 60.0)[1] == pytest.approx(HEIGHT - 18, abs=1)
    assert layout.bev_to_canvas(30.0, 0.0)[0] == pytest.approx(WIDTH + layout.bev.size[0], abs=1)
    out = render_result(blank_image(), make_result([], [], [], []), CALIB, CLASSES)
    for r in (10.0, 20.0, 30.0):
        for angle in (np.radians(60), np.radians(120)):
            u, v = layout.bev_to_canvas(r * np.cos(angle), r * np.sin(angle))
            patch = out[round(v) - 1 : round(v) + 2, round(u) - 1 : round(u) + 2]
            assert (np.abs(patch.astype(int) - BEV_BACKGROUND).max(-1) > 25).any(), (r, angle)
    u, v = layout.bev_to_canvas(15.0 * np.cos(np.radians(60)), 15.0 * np.sin(np.radians(60)))
    assert (out[round(v), round(u)] == BEV_BACKGROUND).all()  # between rings


def test_refined_pairs_are_joined_and_unrefined_ones_are_not_in_yellow():
    args = (
        [0, 0],
        [[-6.0, 1.65, 15.0], [6.0, 1.65, 25.0]],
        [[1.5, 1.6, 4.0], [1.5, 1.6, 4.0]],
        [0.0, 0.0],
    )
    layout = render_layout((WIDTH, HEIGHT))
    midpoint = layout.bev_to_canvas(0.0, 20.0)
    quarter = layout.bev_to_canvas(-3.0, 17.5)
    refined = render_result(
        blank_image(), make_result(*args, refined=[True, True], pairs=([0], [1])), CALIB, CLASSES
    )
    assert near(refined, *midpoint, PAIR_COLOR) and near(refined, *quarter, PAIR_COLOR)
    one_refined = render_result(
        blank_image(), make_result(*args, refined=[True, False], pairs=([0], [1])), CALIB, CLASSES
    )
    assert not near(one_refined, *midpoint, PAIR_COLOR, radius=3)
    unpaired = render_result(
        blank_image(), make_result(*args, refined=[True, True]), CALIB, CLASSES
    )
    assert not near(unpaired, *midpoint, PAIR_COLOR, radius=3)


def test_pair_indices_out_of_range_are_ignored():
    result = make_result(
        [0], [[0.0, 1.65, 15.0]], [[1.5, 1.6, 4.0]], [0.0], refined=[True], pairs=([0], [5])
    )
    out = render_result(blank_image(), result, CALIB, CLASSES)
    assert out.shape == (HEIGHT, render_layout((WIDTH, HEIGHT)).size[0], 3)


# --- ground truth, empty results, files --------------------------------------------------------


def gt_row(kind: str, location: tuple[float, float, float]) -> KittiObject:
    return KittiObject(kind, 0.0, 0, 0.0, (0, 0, 0, 0), (1.5, 1.6, 4.0), location, 0.0)


def test_ground_truth_is_drawn_dashed_in_white_and_dontcare_rows_are_skipped():
    empty = make_result([], [], [], [])
    truth = [gt_row("Car", (1.0, 1.65, 12.0)), gt_row("DontCare", (-6.0, 1.65, 25.0))]
    out = render_result(blank_image(), empty, CALIB, CLASSES, ground_truth=truth)
    panel = out[:HEIGHT, :WIDTH]
    expected = pinhole(car_along_x_segments(1.0, 1.65, 12.0, 1.5, 1.6, 4.0))[:12]
    (u0, v0), (u1, v1) = expected[
        [e for e in range(12) if abs(expected[e, 0, 0] - expected[e, 1, 0]) > 100][0]
    ]
    samples = [(u0 + t * (u1 - u0), v0 + t * (v1 - v0)) for t in np.linspace(0.05, 0.95, 60)]
    white = np.mean([near(panel, u, v, GT_COLOR, radius=0) for u, v in samples])
    assert 0.3 < white < 0.9  # dashed: partly drawn, partly gaps
    changed = changed_pixels(panel)
    assert len(changed) > 50 and distance_to_segments(changed, expected).max() < 3.5
    # in the BEV too, and nothing for the DontCare row
    layout = render_layout((WIDTH, HEIGHT))
    bev_edge = [layout.bev_to_canvas(1.0 + t, 11.2) for t in np.linspace(-1.8, 1.8, 30)]
    assert 0.3 < np.mean([near(out, u, v, GT_COLOR, radius=0) for u, v in bev_edge]) < 0.9
    assert not near(out, *layout.bev_to_canvas(-6.0, 24.2), GT_COLOR, radius=2)
    without = render_result(blank_image(), empty, CALIB, CLASSES)[:HEIGHT, :WIDTH]
    assert (without == BACKGROUND).all()


def test_empty_result_leaves_the_image_untouched_and_draws_the_bev_grid():
    image = np.random.default_rng(0).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    result = DetectionResult(Detections.empty(), PairConstraints.empty(), None, (WIDTH, HEIGHT))
    out = render_result(image, result, CALIB, CLASSES)
    layout = render_layout((WIDTH, HEIGHT))
    assert out.dtype == np.uint8 and out.shape == (layout.size[1], layout.size[0], 3)
    assert np.array_equal(out[:HEIGHT, :WIDTH], image)
    bev = out[:, WIDTH:]
    assert (bev == BEV_BACKGROUND).all(axis=-1).mean() > 0.8  # mostly background
    assert not (bev == BEV_BACKGROUND).all()  # rings, axis, legend


def test_small_images_get_a_bev_of_the_minimum_height_and_grey_images_are_accepted():
    grey = np.full((96, 320), 50, dtype=np.uint8)
    result = make_result([0], [[0.0, 1.65, 15.0]], [[1.5, 1.6, 4.0]], [0.0])
    out = render_result(grey, result, CALIB.transformed(np.diag([0.25, 0.25, 1.0])), CLASSES)
    layout = render_layout((320, 96))
    assert layout.size[1] > 96 and out.shape == (layout.size[1], layout.size[0], 3)
    assert (out[96:, :320] == 0).all()  # below the image: canvas background


def test_wrong_images_are_refused():
    result = make_result([], [], [], [])
    with pytest.raises(ValueError, match="uint8"):
        render_result(np.zeros((10, 10, 3), np.float32), result, CALIB, CLASSES)
    with pytest.raises(ValueError, match="3 channels"):
        render_result(np.zeros((10, 10, 4), np.uint8), result, CALIB, CLASSES)


def test_save_rendering_writes_the_rendering_as_png(tmp_path):
    car = make_result([0], [[1.0, 1.65, 12.0]], [[1.5, 1.6, 4.0]], [0.0])
    path = save_rendering(tmp_path / "sub" / "000001.png", blank_image(), car, CALIB, CLASSES)
    assert path.read_bytes().startswith(b"\x89PNG")
    back = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    assert np.array_equal(back, render_result(blank_image(), car, CALIB, CLASSES))
