"""bench.refined_score: re-scoring raises a refined object's score by how much the posterior
narrowed its depth, in the score's own units, and leaves unrefined ones alone."""

import numpy as np

from bench.refined_score import rescored
from models.types import Detections


def test_rescoring_uses_the_posterior_depth_sigma_of_refined_objects_only():
    n = 3
    detections = Detections(
        cls=np.zeros(n, dtype=np.int64), score=np.array([0.5, 0.4, 0.3]), bbox=np.zeros((n, 4)),
        dims=np.ones((n, 3)), location=np.zeros((n, 3)), rotation_y=np.zeros(n),
        alpha=np.zeros(n), center_uv=np.zeros((n, 2)), depth=np.full(n, 20.0),
        sigma_depth=np.array([2.0, 2.0, 2.0]), sigma_uv=np.ones(n),
        sigma_location=np.array([[0.1, 0.1, 1.0], [0.1, 0.1, np.nan], [0.1, 0.1, 0.5]]),
        refined=np.array([True, True, False]),
    )  # fmt: skip
    out = rescored(detections, strength=1.0, confidence=2.5, reference=20.0)
    # the score exp(-2.5 sigma / 20) would have had with sigma 1.0 instead of 2.0
    np.testing.assert_allclose(out.score, [0.5 * np.exp(2.5 * 1.0 / 20.0), 0.4, 0.3])
    np.testing.assert_array_equal(rescored(detections, 0.0, 2.5, 20.0).score, detections.score)
    # the relative form (no reference): against each object's own depth, 20 m here
    np.testing.assert_allclose(rescored(detections, 1.0, 2.5, None).score, out.score)
