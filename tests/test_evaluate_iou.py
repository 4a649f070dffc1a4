"""The devkit's overlap measures against independent references."""

import math

import numpy as np
import pytest

from kitti import iou


def _signed_area(poly):
    """Shoelace area; exact when the coordinates are Fractions."""
    return (
        sum(
            poly[i][0] * poly[(i + 1) % len(poly)][1] - poly[(i + 1) % len(poly)][0] * poly[i][1]
            for i in range(len(poly))
        )
        / 2
    )


def _ccw(poly):
    poly = [tuple(p) for p in poly]
    return poly if _signed_area(poly) >= 0 else poly[::-1]


def sutherland_hodgman_area(subject, clip):
    """Area of the intersection of two convex polygons by Sutherland-Hodgman clipping."""
    out, clip = _ccw(subject), _ccw(clip)
    for i in range(len(clip)):
        (ax, ay), (bx, by) = clip[i], clip[(i + 1) % len(clip)]

        def side(p, ax=ax, ay=ay, bx=bx, by=by):
            return (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax)

        src, out = out, []
        for j in range(len(src)):
            p, q = src[j], src[(j + 1) % len(src)]
            sp, sq = side(p), side(q)
            if sp >= 0:
                out.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
        if not out:
            return 0.0
    return abs(_signed_area(out))


def rectangle(x, z, l, w, ry):
    """Ground-plane corners written out from the devkit's toPolygon, one box at a time."""
    c, s = math.cos(ry), math.sin(ry)
    local = [(l / 2, w / 2), (l / 2, -w / 2), (-l / 2, -w / 2), (-l / 2, w / 2)]
    return [(c * u + s * v + x, -s * u + c * v + z) for u, v in local]


def reference_bev_iou(a, b):
    """a, b = (x, z, l, w, ry)."""
    inter = sutherland_hodgman_area(rectangle(*a), rectangle(*b))
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)


def _boxes(params):
    """(x, z, l, w, ry) rows -> (location, dims hwl, ry) arrays with y = 1.5, h = 1.5."""
    p = np.asarray(params, dtype=np.float64).reshape(-1, 5)
    loc = np.stack([p[:, 0], np.full(len(p), 1.5), p[:, 1]], axis=1)
    dims = np.stack([np.full(len(p), 1.5), p[:, 3], p[:, 2]], axis=1)
    return loc, dims, p[:, 4]


def test_box2d_iou_and_intersection_over_own_area():
    a = [[0, 0, 10, 10], [0, 0, 10, 10], [0, 0, 10, 10], [0, 0, 10, 10]]
    b = [[5, 0, 15, 10], [10, 0, 20, 10], [2, 2, 4, 4], [20, 20, 30, 30]]
    np.testing.assert_allclose(iou.box2d_overlap(a, b), [50 / 150, 0.0, 4 / 100, 0.0])
    # detection (a) inside a DontCare region (b): intersection over the detection's area
    np.testing.assert_allclose(iou.box2d_overlap(b, a, criterion="a"), [0.5, 0.0, 1.0, 0.0])


def test_bev_corners_follow_the_devkit_rotation():
    # rotation_y = pi/2: the heading (+x of the object) points to -z, as in KITTI.
    corners = iou.bev_corners([[0.0, 0.0, 0.0]], [[1.5, 2.0, 4.0]], [math.pi / 2])[0]
    np.testing.assert_allclose(corners, rectangle(0.0, 0.0, 4.0, 2.0, math.pi / 2), atol=1e-12)
    assert corners[:, 1].min() == pytest.approx(-2.0) and corners[:, 0].max() == pytest.approx(1.0)


def test_rotated_iou_matches_polygon_clipping_on_random_boxes():
    rng = np.random.default_rng(7)
    n = 600
    a = np.column_stack(
        [rng.uniform(-2, 2, (n, 2)), rng.uniform(0.3, 5, (n, 2)), rng.uniform(-4, 4, n)]
    )
    b = np.column_stack(
        [rng.uniform(-2, 2, (n, 2)), rng.uniform(0.3, 5, (n, 2)), rng.uniform(-4, 4, n)]
    )
    b[:100] = a[:100] + rng.normal(0, 0.05, (100, 5))  # near-coincident pairs
    got = iou.bev_iou(*_boxes(a), *_boxes(b))
    want = np.array([reference_bev_iou(p, q) for p, q in zip(a, b, strict=True)])
    assert np.count_nonzero(want > 0) > 400 and np.count_nonzero(want == 0) > 20
    np.testing.assert_allclose(got, want, atol=1e-9)


@pytest.mark.parametrize(
    ("a", "b", "expected"),
    [
        ((0, 0, 4, 2, 0.3), (0, 0, 4, 2, 0.3), 1.0),  # identical
        ((0, 0, 4, 2, 0.3), (0, 0, 4, 2, 0.3 + math.pi), 1.0),  # same rectangle, reversed
        ((0, 0, 2, 2, 0.0), (0, 0, 2, 2, math.pi / 2), 1.0),  # square turned by 90 degrees
        ((0, 0, 4, 2, 0.0), (0, 0, 2, 1, 0.0), 2 / 8),  # contained
        ((0, 0, 2, 2, 0.0), (2, 0, 2, 2, 0.0), 0.0),  # touching edges
        ((0, 0, 2, 2, 0.0), (1, 1, 2, 2, 0.0), 1 / 7),  # quarter overlap
        (
            (0, 0, 2, 2, 0.0),
            (0, 0, 2, 2, math.pi / 4),
            (8 * (math.sqrt(2) - 1)) / (8 - 8 * (math.sqrt(2) - 1)),
        ),
        ((0, 0, 4, 2, 0.0), (30, 0, 4, 2, 0.0), 0.0),  # far apart
    ],
)
def test_rotated_iou_special_cases(a, b, expected):
    assert iou.bev_iou(*_boxes([a]), *_boxes([b]))[0] == pytest.approx(expected, abs=1e-12)


def test_3d_iou_uses_the_bottom_centre_with_y_down():
    dims_a, dims_b = [[2.0, 2.0, 4.0]], [[1.0, 2.0, 4.0]]  # h, w, l: same footprint
    # a spans y in [-1, 1], b in [0.5, 1.5]: 0.5 m shared -> 0.5 * 8 / (16 + 8 - 4)
    got = iou.iou_3d([[0.0, 1.0, 10.0]], dims_a, [0.2], [[0.0, 1.5, 10.0]], dims_b, [0.2])
    assert got[0] == pytest.approx(4 / 20)
    # (centre-based heights would share 1 m and give 8 / 16)
    same = iou.iou_3d([[0.0, 1.0, 10.0]], dims_a, [0.2], [[0.0, 1.0, 10.0]], dims_a, [0.2])
    assert same[0] == pytest.approx(1.0)
    apart = iou.iou_3d([[0.0, 1.0, 10.0]], dims_a, [0.2], [[0.0, 3.5, 10.0]], dims_b, [0.2])
    assert apart[0] == 0.0


def test_3d_iou_against_clipped_area_times_height_on_random_boxes():
    rng = np.random.default_rng(3)
    n = 200
    a = np.column_stack(
        [rng.uniform(-2, 2, (n, 2)), rng.uniform(0.5, 4, (n, 2)), rng.uniform(-4, 4, n)]
    )
    b = np.column_stack(
        [rng.uniform(-2, 2, (n, 2)), rng.uniform(0.5, 4, (n, 2)), rng.uniform(-4, 4, n)]
    )
    ya, yb = rng.uniform(0, 2, n), rng.uniform(0, 2, n)
    ha, hb = rng.uniform(0.5, 2, n), rng.uniform(0.5, 2, n)
    la, da, ra = _boxes(a)
    lb, db, rb = _boxes(b)
    la[:, 1], lb[:, 1], da[:, 0], db[:, 0] = ya, yb, ha, hb
    got = iou.iou_3d(la, da, ra, lb, db, rb)
    for k in range(n):
        area = sutherland_hodgman_area(rectangle(*a[k]), rectangle(*b[k]))
        shared = max(0.0, min(ya[k], yb[k]) - max(ya[k] - ha[k], yb[k] - hb[k]))
        vol_a, vol_b = a[k, 2] * a[k, 3] * ha[k], b[k, 2] * b[k, 3] * hb[k]
        assert got[k] == pytest.approx(area * shared / (vol_a + vol_b - area * shared), abs=1e-9)


def test_extent_prefilter_never_drops_an_overlapping_pair():
    rng = np.random.default_rng(11)
    n = 2000
    a = np.column_stack(
        [rng.uniform(-6, 6, (n, 2)), rng.uniform(0.3, 5, (n, 2)), rng.uniform(-4, 4, n)]
    )
    b = np.column_stack(
        [rng.uniform(-6, 6, (n, 2)), rng.uniform(0.3, 5, (n, 2)), rng.uniform(-4, 4, n)]
    )
    near = iou.bev_extent_overlap(*_boxes(a), *_boxes(b))
    value = iou.bev_iou(*_boxes(a), *_boxes(b))
    assert np.all(near[value > 0]) and np.count_nonzero(~near) > n // 4


def test_rotated_iou_is_exact_to_1e12_on_label_precision_boxes():
    # Boxes as label files write them (2 decimals), jittered as predictions are: our overlap
    # equals exact rational clipping of the same float corners to 1e-12. (Boost.Geometry, the
    # devkit's, is off by up to ~4e-7 on such pairs: docs/evaluation.md.)
    from fractions import Fraction

    rng = np.random.default_rng(3)
    n = 200
    gt = np.round(np.column_stack([rng.uniform(-15, 15, n), rng.uniform(5, 60, n),
                                   rng.uniform(0.5, 4.5, n), rng.uniform(0.4, 2, n),
                                   rng.uniform(-3.14, 3.14, n)]), 2)  # fmt: skip
    pred = np.round(gt + rng.normal(0, 1, (n, 5)) * [0.3, 0.6, 0.2, 0.1, 0.1], 2)
    got = iou.bev_iou(*_boxes(pred), *_boxes(gt))
    for k in range(n):
        corners = [iou.bev_corners(*(v[k : k + 1] for v in _boxes(p)))[0] for p in (pred, gt)]
        exact = [[tuple(Fraction(float(c)) for c in p) for p in poly] for poly in corners]
        inter = sutherland_hodgman_area(*exact)
        assert inter == 0 or isinstance(inter, Fraction)  # no float crept into the reference
        areas = [abs(_signed_area(poly)) for poly in exact]
        assert got[k] == pytest.approx(float(inter / (sum(areas) - inter)), abs=1e-12), k
