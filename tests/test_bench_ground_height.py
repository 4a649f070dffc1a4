"""bench.ground_height: detections moved along their rays keep their image position and heading
in the image; the per-frame scale reads the cars' heights and shrinks towards 1 with few cars."""

import numpy as np

from bench.ground_height import along_rays, frame_scale
from models import geometry
from models.types import Detections

P2 = np.array([[721.5, 0.0, 609.6, 44.9], [0.0, 721.5, 172.9, 0.2], [0.0, 0.0, 1.0, 0.003]])


def _cars(y, z, score=0.5):
    n = len(z)
    dims = np.tile([1.5, 1.6, 3.9], (n, 1))
    location = np.stack([np.linspace(-4, 4, n), np.asarray(y, float), np.asarray(z, float)], 1)
    centre = geometry.bottom_to_center(location, dims[:, 0])
    uv, depth = geometry.project(P2, centre)
    alpha = np.full(n, 0.3)
    return Detections(
        cls=np.zeros(n, dtype=np.int64), score=np.full(n, score), bbox=np.zeros((n, 4)),
        dims=dims, location=location, alpha=alpha,
        rotation_y=geometry.alpha_to_rotation_y(alpha, centre[:, 0], centre[:, 2]),
        center_uv=uv, depth=centre[:, 2],
    )  # fmt: skip


def test_moved_along_rays_keeps_the_projection_and_alpha():
    cars = _cars([1.65, 1.7, 1.8], [10.0, 20.0, 35.0])
    assert np.allclose(along_rays(cars, P2, 1.0).location, cars.location)
    moved = along_rays(cars, P2, 0.9)
    assert np.allclose(moved.depth, 0.9 * cars.depth)
    uv, _ = geometry.project(P2, moved.center)
    assert np.allclose(uv, cars.center_uv, atol=1e-6)
    ray = np.arctan2(moved.center[:, 0], moved.center[:, 2])
    assert np.allclose(moved.rotation_y - ray, cars.alpha)


def test_frame_scale_reads_heights_and_shrinks_with_few_cars():
    high = _cars([1.8, 1.8, 1.8, 1.8], [10.0, 15.0, 20.0, 25.0])
    on_road = (1.65 - 0.75) / (1.8 - 0.75)  # the centre's y, 0.75 m above the bottom, scales
    assert np.isclose(frame_scale(high, 1.65, n0=0.0), on_road)
    assert np.isclose(frame_scale(high, 1.65, n0=4.0), 1.0 + 0.5 * (on_road - 1.0))
    assert frame_scale(_cars([1.8], [10.0], score=0.2), 1.65, n0=0.0) == 1.0  # none confident
    assert frame_scale(_cars([0.5], [10.0]), 1.65, n0=0.0) == 1.0  # implausible height: ignored
    assert frame_scale(_cars([3.0, 3.0], [10.0, 12.0]), 1.65, n0=0.0) == 0.8  # clipped
