"""First-order propagation of (u, v, z) uncertainty through the back-projection (eq. 2).

Pure numpy, vectorised over N objects. P is the full 3x4 projection matrix, exactly as in
``models.geometry.backproject``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .camera import backprojection

FloatArray = NDArray[np.float64]


def backproject_jacobian(P: ArrayLike, u: ArrayLike, v: ArrayLike, z: ArrayLike) -> FloatArray:
    """d(x, y, z) / d(u, v, z) of eq. 2 with the full 3x4 P, shape (N, 3, 3): rows (x, y, z),
    columns (u, v, z) (``solver.camera.Backprojection.jacobian``)."""
    u, v, z = np.broadcast_arrays(*(np.atleast_1d(np.asarray(a, np.float64)) for a in (u, v, z)))
    return backprojection(P).jacobian(np.stack([u, v, z], axis=-1))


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
