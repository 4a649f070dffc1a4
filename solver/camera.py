"""Eq. 2 (the back-projection of (u, v, z) to the 3D centre) of one camera, in the forms the
pair solver's inner loop uses. Built once per camera (the last 8 are kept); every method is a
few numpy calls on small arrays, which is what the solver's time is made of.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.geometry import backprojection_matrix

FloatArray = NDArray[np.float64]

# R(gamma) = sin R_sin + 1 R_y + cos R_cos, the rotation about the camera's y axis (eq. 4)
ROTATION_BASIS = np.array(
    [
        [[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
        [[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]],
        [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
    ]
)


@dataclass(frozen=True)
class Backprojection:
    """Eq. 2 of one camera with the full 3x4 P (``backprojection``), for s = (u, v, z).

    * c(s) = (u w, v w, z) A3 + a3, w = P22 z + P23 (A3, a3: the rows of
      ``models.geometry.backprojection_matrix``), computed as (s * (z slope + offset)) @ A3.
    * B(s) = dc/ds = (w A0, w A1, P22 (u A0 + v A1) + A2) is affine in s.
    * So is R_k B(s) for each term of R(gamma) = sin R_sin + R_y + cos R_cos.
    """

    scale_slope: FloatArray  # (3,) (P22, P22, 0): s * (z slope + offset) = (u w, v w, z)
    scale_offset: FloatArray  # (3,) (P23, P23, 1)
    A3: FloatArray  # (3, 3)
    a3: FloatArray  # (3,)
    jacobian_slope: FloatArray  # (3, 9): B(s) = s @ slope + offset, row-major (3 xyz, 3 uvz)
    jacobian_offset: FloatArray  # (9,)
    rotated_slope: FloatArray  # (3, 27): (R_sin B, R_y B, R_cos B)(s), each row-major 3x3
    rotated_offset: FloatArray  # (27,)

    def centres(self, s: FloatArray) -> FloatArray:
        """3D centres (..., 3) of vertices s (..., 3)."""
        return (s * (s[..., 2:] * self.scale_slope + self.scale_offset)) @ self.A3 + self.a3

    def jacobian(self, s: FloatArray) -> FloatArray:
        """B = d(x, y, z) / d(u, v, z) (..., 3, 3) at vertices s (..., 3)."""
        return (s @ self.jacobian_slope + self.jacobian_offset).reshape(s.shape + (3,))

    def rotated_jacobian(self, s: FloatArray, rotation: FloatArray) -> FloatArray:
        """R(gamma) B(s) (E, M, 3, 3) for vertices s (E, M, 3) and ``rotation`` (M, 3) =
        (sin gamma, 1, cos gamma) of each of the M rows."""
        terms = (s @ self.rotated_slope + self.rotated_offset).reshape(s.shape[:-1] + (3, 9))
        return (rotation[:, None, :] @ terms).reshape(s.shape + (3,))


def backprojection(P: ArrayLike) -> Backprojection:
    """``Backprojection`` of the full 3x4 camera matrix P. A stream's frames share one camera,
    so the last few are kept (read-only)."""
    return _backprojection(np.ascontiguousarray(P, dtype=np.float64).reshape(3, 4).tobytes())


@functools.lru_cache(maxsize=8)
def _backprojection(P_bytes: bytes) -> Backprojection:
    P = np.frombuffer(P_bytes, dtype=np.float64).reshape(3, 4)
    A = backprojection_matrix(P)
    P22, P23 = P[2, 2], P[2, 3]
    slope = np.zeros((3, 3, 3))  # [s component, xyz, uvz]
    slope[2, :, 0] = P22 * A[0]  # u column: w A0
    slope[2, :, 1] = P22 * A[1]  # v column: w A1
    slope[0, :, 2] = P22 * A[0]  # z column: P22 (u A0 + v A1) + A2
    slope[1, :, 2] = P22 * A[1]
    offset = np.stack([P23 * A[0], P23 * A[1], A[2]], axis=1)
    rotated_slope = np.einsum("kab,sbc->skac", ROTATION_BASIS, slope)
    rotated_offset = ROTATION_BASIS @ offset
    arrays = {
        "scale_slope": np.array([P22, P22, 0.0]),
        "scale_offset": np.array([P23, P23, 1.0]),
        "A3": A[:3].copy(),
        "a3": A[3].copy(),
        "jacobian_slope": slope.reshape(3, 9),
        "jacobian_offset": offset.reshape(9),
        "rotated_slope": rotated_slope.reshape(3, 27),
        "rotated_offset": rotated_offset.reshape(27),
    }
    for array in arrays.values():
        array.flags.writeable = False
    return Backprojection(**arrays)
