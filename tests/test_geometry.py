import numpy as np
import pytest

from kitti.dataset import KittiDataset
from models import geometry as g

P2 = np.array(
    [
        [7.070493e02, 0.0, 6.040814e02, 4.575831e01],
        [0.0, 7.070493e02, 1.805066e02, -3.454157e-01],
        [0.0, 0.0, 1.0, 4.981016e-03],
    ]
)


def test_project_hand_computed():
    uv, depth = g.project(P2, [[1.0, 2.0, 10.0]])
    w = 10.0 + 4.981016e-03
    assert depth[0] == pytest.approx(w)
    assert uv[0, 0] == pytest.approx((707.0493 * 1.0 + 604.0814 * 10.0 + 45.75831) / w)
    assert uv[0, 1] == pytest.approx((707.0493 * 2.0 + 180.5066 * 10.0 - 0.3454157) / w)


def test_backproject_inverts_project_with_fourth_column():
    rng = np.random.default_rng(0)
    pts = np.column_stack(
        [rng.uniform(-20, 20, 100), rng.uniform(-2, 3, 100), rng.uniform(2, 80, 100)]
    )
    uv, _ = g.project(P2, pts)
    back = g.backproject(P2, uv[:, 0], uv[:, 1], pts[:, 2])
    np.testing.assert_allclose(back, pts, atol=1e-9)
    # Dropping the 4th column shifts u by about P[0, 3] / z (45.76 / z px; P[2, 3] adds ~-u/200/z).
    K_only = P2.copy()
    K_only[:, 3] = 0
    on_axis = [[0.0, 0.0, 10.0]]
    shift = g.project(P2, on_axis)[0][0, 0] - g.project(K_only, on_axis)[0][0, 0]
    assert shift == pytest.approx((45.75831 - 604.0814 * 4.981016e-03) / (10 + 4.981016e-03))


def test_backprojection_matrix_is_backproject_in_one_product():
    """The solver's linear form of eq. 2 agrees with backproject, skew and 4th column kept."""
    P = P2.copy()
    P[0, 1] = 0.7  # a skewed camera exercises every entry of A
    rng = np.random.default_rng(1)
    u, v, z = rng.uniform(0, 1242, 50), rng.uniform(0, 375, 50), rng.uniform(1, 80, 50)
    w = P[2, 2] * z + P[2, 3]
    features = np.column_stack([u * w, v * w, z, np.ones_like(z)])
    np.testing.assert_allclose(
        features @ g.backprojection_matrix(P), g.backproject(P, u, v, z), rtol=1e-12, atol=1e-9
    )


def test_alpha_rotation_round_trip_and_wrap():
    ry = np.array([0.01, 3.1, -3.1, 1.57])
    x = np.array([1.84, -5.0, 5.0, 0.0])
    z = np.array([8.41, 10.0, 10.0, 20.0])
    alpha = g.rotation_y_to_alpha(ry, x, z)
    assert alpha[0] == pytest.approx(0.01 - np.arctan2(1.84, 8.41))
    assert np.all((alpha >= -np.pi) & (alpha < np.pi))
    np.testing.assert_allclose(g.wrap_angle(g.alpha_to_rotation_y(alpha, x, z) - ry), 0, atol=1e-12)
    assert g.wrap_angle(np.pi) == pytest.approx(-np.pi)


def test_box_corners_hand_computed():
    # A 1.5 x 2 x 4 box at the origin facing +x (rotation_y = 0), then rotated by 90 degrees.
    c = g.box_corners([[1.5, 2.0, 4.0]], [[0.0, 0.0, 10.0]], [0.0])[0]
    np.testing.assert_allclose(c[0], [2.0, 0.0, 11.0])
    np.testing.assert_allclose(c[6], [-2.0, -1.5, 9.0])
    r = g.box_corners([[1.5, 2.0, 4.0]], [[0.0, 0.0, 10.0]], [np.pi / 2])[0]
    # rotation_y = +90 deg turns the front (+x) towards -z (the camera).
    np.testing.assert_allclose(r[0], [1.0, 0.0, 8.0], atol=1e-12)


def test_projected_box_clips_near_plane_and_image():
    corners = g.box_corners([[1.5, 1.6, 4.0]], [[0.0, 1.6, 1.0]], [np.pi / 2])  # straddles z=0
    clipped, raw = g.projected_box_2d(P2, corners, (1242, 375))
    assert np.all(np.isfinite(raw))
    assert clipped[0, 0] == 0.0 and clipped[0, 2] == 1241.0
    behind = g.box_corners([[1.5, 1.6, 4.0]], [[0.0, 1.6, -10.0]], [0.0])
    assert np.all(np.isnan(g.projected_box_2d(P2, behind)[0]))


def test_pair_distance_matches_paper_definition():
    ci, cj = np.array([2.0, 1.0, 20.0]), np.array([-1.0, 1.5, 24.0])
    mid = (ci + cj) / 2
    gamma = np.arctan(mid[0] / mid[2])
    R = np.array([[np.cos(gamma), 0, -np.sin(gamma)], [0, 1, 0], [np.sin(gamma), 0, np.cos(gamma)]])
    np.testing.assert_allclose(g.pair_distance(ci, cj), np.abs(R @ (ci - cj)))
    np.testing.assert_allclose(g.pair_distance(ci, cj), g.pair_distance(cj, ci))
    # For a pair straight ahead (gamma = 0) k^v is the camera-frame |difference|.
    np.testing.assert_allclose(g.pair_distance([1, 0, 10], [-1, 0, 12]), [2, 0, 2], atol=1e-12)


def test_intrinsics_follow_resize_crop_pad():
    pts = np.array([[3.0, 1.0, 15.0], [-4.0, 0.5, 30.0]])
    uv, _ = g.project(P2, pts)
    A = g.pad_affine(10, 20) @ g.crop_affine(5, 7) @ g.resize_affine((1242, 375), (640, 193))
    uv2, _ = g.project(g.transform_projection(A, P2), pts)
    np.testing.assert_allclose(uv2, g.apply_affine(A, uv), atol=1e-9)
    s = 640 / 1242
    np.testing.assert_allclose(
        g.apply_affine(g.resize_affine((1242, 375), (640, 193)), [[0, 0]])[0, 0], 0.5 * s - 0.5
    )


def test_real_labels_project_to_their_2d_boxes(kitti_root):
    """Untruncated, unoccluded objects: projected 3D box median < 1.5 px, 90% < 6 px (KITTI draws 2D boxes by hand, apart from the 3D ones)."""
    ds = KittiDataset(kitti_root)
    errors = []
    for frame in ds.frames("val")[:400]:
        objs = [o for o in ds.label(frame) if o.type in ("Car", "Pedestrian", "Cyclist")]
        objs = [o for o in objs if o.truncated == 0 and o.occluded == 0]
        if not objs:
            continue
        P = ds.calib(frame).camera.P
        corners = g.box_corners(
            [o.dims for o in objs], [o.location for o in objs], [o.rotation_y for o in objs]
        )
        box, _ = g.projected_box_2d(P, corners, (1242, 375))
        errors.append(np.abs(box - np.array([o.bbox for o in objs])).max(axis=1))
    err = np.concatenate(errors)
    assert len(err) > 300
    assert np.median(err) < 1.5
    assert np.quantile(err, 0.9) < 6.0


def test_clip_boxes_keeps_boxes_to_the_pixel_extent_and_leaves_the_input():
    boxes = np.array([[-5.0, -1.0, 1300.0, 400.0], [10.0, 20.0, 30.0, 40.0]])
    clipped = g.clip_boxes(boxes, (1242, 375))
    assert clipped.tolist() == [[0.0, 0.0, 1241.0, 374.0], [10.0, 20.0, 30.0, 40.0]]
    assert boxes[0, 0] == -5.0  # a copy
