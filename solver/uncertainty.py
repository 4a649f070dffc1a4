"""First-order propagation of (u, v, z) uncertainty through the back-projection (eq. 2).

Pure numpy, vectorised over N objects. P is the full 3x4 projection matrix, exactly as in
``models.geometry.backproject``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def backproject_jacobian_entries(
    P: FloatArray, u: FloatArray, v: FloatArray, z: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The non-constant entries (dx/du, dx/dv, dx/dz, dy/dv, dy/dz) of eq. 2's Jacobian, each
    shaped like u; the others are dy/du = dz/du = dz/dv = 0 and dz/dz = 1.

    With w = P22 z + P23 (the depth seen by this camera), y = (v w - P12 z - P13) / P11 and
    x = (u w - P01 y - P02 z - P03) / P00.
    """
    w = z * P[2, 2] + P[2, 3]
    dy_dv = w / P[1, 1]
    dy_dz = (v * P[2, 2] - P[1, 2]) / P[1, 1]
    dx_du = w / P[0, 0]
    dx_dv = (-P[0, 1] / P[0, 0]) * dy_dv
    dx_dz = (u * P[2, 2] - P[0, 1] * dy_dz - P[0, 2]) / P[0, 0]
    return dx_du, dx_dv, dx_dz, dy_dv, dy_dz


def backproject_jacobian(P: ArrayLike, u: ArrayLike, v: ArrayLike, z: ArrayLike) -> FloatArray:
    """d(x, y, z) / d(u, v, z) of eq. 2 with the full 3x4 P, shape (N, 3, 3).

    Rows are (x, y, z), columns (u, v, z) (entries: ``backproject_jacobian_entries``).
    """
    P = np.asarray(P, dtype=np.float64)
    u, v, z = np.broadcast_arrays(*(np.atleast_1d(np.asarray(a, np.float64)) for a in (u, v, z)))
    J = np.zeros(u.shape + (3, 3))
    (J[..., 0, 0], J[..., 0, 1], J[..., 0, 2], J[..., 1, 1], J[..., 1, 2]) = (
        backproject_jacobian_entries(P, u, v, z)
    )
    J[..., 2, 2] = 1.0
    return J


def propagate_covariance(P: ArrayLike, uvz: ArrayLike, cov_uvz: ArrayLike) -> FloatArray:
    """Covariance (N, 3, 3) of (x, y, z) = eq. 2 (u, v, z) from that of (u, v, z): B C B^T."""
    s = np.asarray(uvz, dtype=np.float64).reshape(-1, 3)
    B = backproject_jacobian(P, s[:, 0], s[:, 1], s[:, 2])
    C = np.asarray(cov_uvz, dtype=np.float64).reshape(-1, 3, 3)
    return np.einsum("nab,nbc,ndc->nad", B, C, B)


def location_sigma(
    P: ArrayLike,
    u: ArrayLike,
    v: ArrayLike,
    z: ArrayLike,
    sigma_uv: ArrayLike,
    sigma_z: ArrayLike,
) -> FloatArray:
    """Metric std (N, 3) of (x, y, z) from independent std ``sigma_uv`` (px, on both u and v)
    and ``sigma_z`` (m), propagated to first order through eq. 2."""
    u, v, z, s_uv, s_z = np.broadcast_arrays(
        *(np.atleast_1d(np.asarray(a, np.float64)) for a in (u, v, z, sigma_uv, sigma_z))
    )
    B = backproject_jacobian(P, u, v, z)
    var_in = np.stack([s_uv**2, s_uv**2, s_z**2], axis=-1)  # diagonal input covariance
    var_out = np.einsum("...ab,...b->...a", B**2, var_in)  # diag(B diag(var) B^T)
    return np.sqrt(var_out)
