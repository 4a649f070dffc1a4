"""Targets encode ground truth so that decoding them gives the ground truth back."""

import numpy as np
import pytest

from models import geometry
from models.decode import DecodeConfig, decode, find_peaks
from models.layout import Layout
from models.targets import (
    MAX_PAIRS,
    decode_orientation,
    encode,
    encode_orientation,
    flip_horizontal,
)
from models.types import Calibration, Objects3D

LAYOUT = Layout()
W_IN, H_IN = LAYOUT.input_width, LAYOUT.input_height
# A KITTI camera letterboxed to the network input (scale 0.512).
P_IN = np.array([[362.0, 0.0, 309.3, 23.4], [0.0, 362.0, 96.4, -0.18], [0.0, 0.0, 1.0, 0.005]])


def scene() -> Objects3D:
    dims = np.array([[1.5, 1.6, 3.9], [1.5, 1.7, 4.2], [1.7, 0.6, 0.8], [1.6, 1.6, 4.0]])
    loc = np.array([[-4.0, 1.7, 15.0], [3.0, 1.6, 22.0], [1.0, 1.7, 9.0], [-6.0, 1.7, 30.0]])
    ry = np.array([0.3, -1.4, 2.8, -3.0])
    corners = geometry.box_corners(dims, loc, ry)
    bbox, _ = geometry.projected_box_2d(P_IN, corners, (W_IN, H_IN))
    center = geometry.bottom_to_center(loc, dims[:, 0])
    return Objects3D(
        cls=np.array([0, 0, 1, 0]),
        score=np.ones(4),
        bbox=bbox,
        dims=dims,
        location=loc,
        rotation_y=ry,
        alpha=geometry.rotation_y_to_alpha(ry, center[:, 0], center[:, 2]),
    )


def outputs_from_targets(t: dict) -> dict:
    """Dense 'network outputs' that are exactly the targets at their keypoints."""
    H, W = LAYOUT.output_height, LAYOUT.output_width
    out = {b.name: np.zeros((1, b.channels, H * W), np.float32) for b in LAYOUT.branches}
    out["sigma_depth"][:] = out["sigma_offset_3d"][:] = out["sigma_pair"][:] = 1.0
    for k in np.flatnonzero(t["mask"]):
        i = t["index"][k]
        out["box_size"][0, :, i] = t["box_size"][k]
        out["offset_2d"][0, :, i] = t["offset_2d"][k]
        out["depth"][0, :, i] = t["depth"][k]
        out["offset_3d"][0, :, i] = t["offset_3d"][k]
        out["dimensions"][0, :, i] = t["dimensions"][k]
        b, r = t["rot_bin"][k], t["rot_res"][k]
        out["orientation"][0, :, i] = [
            0,
            b[0],
            np.sin(r[0]),
            np.cos(r[0]),
            0,
            b[1],
            np.sin(r[1]),
            np.cos(r[1]),
        ]
    for p in np.flatnonzero(t["pair_mask"]):
        out["pair_distance"][0, :, t["pair_index"][p]] = t["pair_distance"][p]
    out = {k: v.reshape(1, -1, H, W) for k, v in out.items()}
    out["heatmap"] = t["heatmap"][None]
    return out


def test_encode_decode_round_trip_is_exact():
    objs = scene()
    t = encode(objs, P_IN, LAYOUT)
    assert t["mask"].sum() == 4 and t["mask_3d"].sum() == 4
    assert t["heatmap"].max() == 1.0 and (t["heatmap"] == 1.0).sum() == 4
    dets, pairs = decode(
        outputs_from_targets(t),
        LAYOUT,
        Calibration(P_IN),
        np.eye(3),
        (W_IN, H_IN),
        DecodeConfig(score_threshold=0.5),
    )
    order = np.argsort(dets.location[:, 2])
    truth = np.argsort(objs.location[:, 2])
    np.testing.assert_allclose(dets.bbox[order], objs.bbox[truth], atol=1e-3)
    np.testing.assert_allclose(dets.location[order], objs.location[truth], atol=1e-4)
    np.testing.assert_allclose(dets.dims[order], objs.dims[truth], atol=1e-6)
    np.testing.assert_allclose(
        geometry.wrap_angle(dets.rotation_y[order] - objs.rotation_y[truth]), 0, atol=1e-5
    )
    np.testing.assert_array_equal(dets.cls[order], objs.cls[truth])
    # Inference pairs use the same rule and read k^v at the same rounded midpoint.
    assert len(pairs) == t["pair_mask"].sum() > 0
    for i, j, dist in zip(pairs.i, pairs.j, pairs.distance, strict=True):
        np.testing.assert_allclose(
            dist, geometry.pair_distance(dets.center[i], dets.center[j]), atol=1e-4
        )


def test_multibin_round_trip():
    alpha = np.linspace(-np.pi, np.pi, 73, endpoint=False)
    bins, res = encode_orientation(alpha)
    assert np.all(bins.sum(axis=1) >= 1)
    rot = np.zeros((len(alpha), 8))
    rot[:, 1], rot[:, 5] = bins[:, 0] + 0.1 * (alpha < 0), bins[:, 1]
    rot[:, 2], rot[:, 3] = np.sin(res[:, 0]), np.cos(res[:, 0])
    rot[:, 6], rot[:, 7] = np.sin(res[:, 1]), np.cos(res[:, 1])
    np.testing.assert_allclose(geometry.wrap_angle(decode_orientation(rot) - alpha), 0, atol=1e-6)


def test_horizontal_flip_transforms_every_target_consistently():
    objs = scene()
    flipped, P_f = flip_horizontal(objs, P_IN, W_IN)
    # The mirrored 3D boxes project onto the mirrored 2D boxes through the mirrored camera.
    corners = geometry.box_corners(flipped.dims, flipped.location, flipped.rotation_y)
    bbox, _ = geometry.projected_box_2d(P_f, corners, (W_IN, H_IN))
    np.testing.assert_allclose(bbox, flipped.bbox, atol=1e-6)
    center = flipped.center
    np.testing.assert_allclose(
        geometry.wrap_angle(
            geometry.rotation_y_to_alpha(flipped.rotation_y, center[:, 0], center[:, 2])
            - flipped.alpha
        ),
        0,
        atol=1e-9,
    )
    t, tf = encode(objs, P_IN, LAYOUT), encode(flipped, P_f, LAYOUT)
    W = LAYOUT.output_width
    np.testing.assert_allclose(tf["heatmap"], t["heatmap"][:, :, ::-1], atol=0.02)
    np.testing.assert_allclose(np.sort(tf["depth"].ravel()), np.sort(t["depth"].ravel()), atol=1e-5)

    # Pair keypoints mirror and their k^v targets do not change.
    def kp(tt):
        return {
            (int(i % W), int(i // W))
            for i, m in zip(tt["pair_index"], tt["pair_mask"], strict=True)
            if m
        }

    mirrored = {(W - 1 - x, y) for x, y in kp(t)}
    assert len(kp(tf) & mirrored) >= len(kp(t)) - 1  # rounding at .5 may move one cell
    np.testing.assert_allclose(
        np.sort(tf["pair_distance"][tf["pair_mask"] > 0], axis=0),
        np.sort(t["pair_distance"][t["pair_mask"] > 0], axis=0),
        atol=1e-5,
    )
    assert MAX_PAIRS >= 1


def test_with_3d_false_masks_3d_and_pairs():
    t = encode(scene(), P_IN, LAYOUT, with_3d=False)
    assert t["mask"].sum() == 4 and t["mask_3d"].sum() == 0 and t["pair_mask"].sum() == 0


@pytest.mark.parametrize("k", [1, 5])
def test_find_peaks_picks_local_maxima(k):
    hm = np.zeros((3, 10, 10), np.float32)
    hm[0, 2, 3], hm[0, 2, 4], hm[2, 7, 7] = 0.9, 0.5, 0.8
    scores, idx = find_peaks(hm, k)
    assert scores[0] == pytest.approx(0.9) and idx[0] == 0 * 100 + 2 * 10 + 3
    if k > 1:
        assert scores[1] == pytest.approx(0.8) and idx[1] == 2 * 100 + 77
        assert 0.5 not in scores  # suppressed by its neighbour


def test_flip_test_mirror_rules_undo_the_training_flip():
    """The mirrored frame's targets, brought back by the flip test's rules (export.mirror_back:
    x positions reflected within the cell, MultiBin sines negated), decode to the frame's own
    boxes, so averaging them with the image's maps averages predictions of the same boxes."""
    torch = pytest.importorskip("torch")
    from models.export import mirror_back

    objs = scene()
    flipped, P_f = flip_horizontal(objs, P_IN, W_IN)
    mirror = {
        name: mirror_back(name, torch.from_numpy(np.ascontiguousarray(maps)), LAYOUT).numpy()
        for name, maps in outputs_from_targets(encode(flipped, P_f, LAYOUT)).items()
    }
    dets, _ = decode(
        mirror,
        LAYOUT,
        Calibration(P_IN),
        np.eye(3),
        (W_IN, H_IN),
        DecodeConfig(score_threshold=0.5),
    )
    order, truth = np.argsort(dets.location[:, 2]), np.argsort(objs.location[:, 2])
    np.testing.assert_allclose(dets.bbox[order], objs.bbox[truth], atol=1e-3)
    np.testing.assert_allclose(dets.location[order], objs.location[truth], atol=1e-4)
    np.testing.assert_allclose(
        geometry.wrap_angle(dets.alpha[order] - objs.alpha[truth]), 0, atol=1e-5
    )
