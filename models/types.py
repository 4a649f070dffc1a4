"""Typed data shared by decoding, the solver and the service (torch-free)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from . import geometry


@dataclass(frozen=True)
class Calibration:
    """A camera: the 3x4 rectified projection matrix P2 (K plus the baseline column)."""

    P: NDArray[np.float64]

    def __post_init__(self) -> None:
        P = np.asarray(self.P, dtype=np.float64)
        if P.shape != (3, 4):
            raise ValueError(f"projection matrix must be 3x4, got shape {P.shape}")
        if not np.all(np.isfinite(P)):
            raise ValueError("projection matrix has non-finite entries")
        if P[0, 0] <= 0 or P[1, 1] <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={P[0, 0]}, fy={P[1, 1]}")
        if P[2, 2] == 0:
            raise ValueError("projection matrix P[2, 2] must be non-zero")
        object.__setattr__(self, "P", P)

    @classmethod
    def from_K(cls, K: NDArray[np.float64] | list[list[float]]) -> Calibration:
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3x3, got shape {K.shape}")
        return cls(np.concatenate([K, np.zeros((3, 1))], axis=1))

    @property
    def fx(self) -> float:
        return float(self.P[0, 0])

    @property
    def fy(self) -> float:
        return float(self.P[1, 1])

    @property
    def cx(self) -> float:
        return float(self.P[0, 2])

    @property
    def cy(self) -> float:
        return float(self.P[1, 2])

    def transformed(self, affine: NDArray[np.float64]) -> Calibration:
        """The camera of an image resized/cropped/padded by ``affine``."""
        return Calibration(geometry.transform_projection(affine, self.P))


@dataclass(frozen=True)
class Objects3D:
    """A set of N 3D boxes as arrays (struct of arrays), KITTI conventions.

    ``location`` is the bottom centre in the camera frame, ``dims`` is (h, w, l) in metres,
    ``bbox`` is (x1, y1, x2, y2) in image pixels.
    """

    cls: NDArray[np.int64]  # index into the layout's classes
    score: NDArray[np.float64]
    bbox: NDArray[np.float64]  # (N, 4)
    dims: NDArray[np.float64]  # (N, 3) h, w, l
    location: NDArray[np.float64]  # (N, 3) bottom centre
    rotation_y: NDArray[np.float64]
    alpha: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.cls.shape[0])

    @property
    def center(self) -> NDArray[np.float64]:
        """3D box centres (N, 3)."""
        return geometry.bottom_to_center(self.location, self.dims[:, 0])


@dataclass(frozen=True)
class Detections(Objects3D):
    """Decoded network detections, with what the solver needs and the uncertainties.

    ``center_uv`` is the projected 3D centre (keypoint + Delta) in image pixels and ``depth``
    the 3D centre's z; ``sigma_depth`` is in metres, ``sigma_uv`` in image pixels.
    ``sigma_location`` is the metric (x, y, z) standard deviation of the location.
    """

    center_uv: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    depth: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    sigma_depth: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    sigma_uv: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    sigma_location: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    refined: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def select(self, index: NDArray[np.int64] | NDArray[np.bool_]) -> Detections:
        """A subset of detections (fancy or boolean index)."""
        return replace(self, **{k: getattr(self, k)[index] for k in _ARRAY_FIELDS})

    @classmethod
    def empty(cls) -> Detections:
        return cls(
            cls=np.zeros(0, dtype=np.int64),
            score=np.zeros(0),
            bbox=np.zeros((0, 4)),
            dims=np.zeros((0, 3)),
            location=np.zeros((0, 3)),
            rotation_y=np.zeros(0),
            alpha=np.zeros(0),
        )


_ARRAY_FIELDS = (
    "cls", "score", "bbox", "dims", "location", "rotation_y", "alpha",
    "center_uv", "depth", "sigma_depth", "sigma_uv", "sigma_location", "refined",
)  # fmt: skip


def sigma_per_axis(sigma: NDArray, n: int) -> NDArray[np.float64]:
    """sigma^k as (n, 3): one value per axis of k^v; a scalar per pair (the paper's, (n,) or
    (n, 1)) applies to all three axes."""
    if n == 0:
        return np.zeros((0, 3))
    values = np.asarray(sigma, dtype=np.float64).reshape(n, -1)
    if values.shape[1] not in (1, 3):
        raise ValueError(f"sigma^k must be (M,) or (M, 3), got {np.shape(sigma)}")
    return np.array(np.broadcast_to(values, (n, 3)))


@dataclass(frozen=True)
class PairConstraints:
    """M pair constraints between detections i and j: predicted k~^v (M, 3) and sigma^k,
    (M, 3) per axis of k^v, or (M,) for the paper's scalar (see ``sigma_per_axis``)."""

    i: NDArray[np.int64]
    j: NDArray[np.int64]
    distance: NDArray[np.float64]
    sigma: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.i.shape[0])

    @classmethod
    def empty(cls) -> PairConstraints:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
