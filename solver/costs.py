"""Residuals of the pair-graph problem (paper section 3.6) and their analytic Jacobians.

The variables are one vertex s_i = (u_i, v_i, z_i) per paired object: the projected 3D
centre in image pixels and the centre depth in metres. The 3D centre c_i is eq. 2 with the
camera's full 3x4 P (``models.geometry.backproject``).

The math lives in pure vectorised functions (``pair_residuals`` = ``pair_geometry`` then
``pair_jacobian``, ``location_residuals``); ``PairDistanceCost`` (a Python
``pyceres.CostFunction``) is a thin adapter over the first,
and ``location_prior`` is Ceres' C++ ``NormalPrior`` (the location term is linear).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyceres
from numpy.typing import ArrayLike, NDArray

from models.geometry import backproject

from .uncertainty import backproject_jacobian_entries

FloatArray = NDArray[np.float64]
_END_SIGN = np.array([[1.0], [-1.0]])  # t of dq/dc = t R + ... for the ends c_i, c_j


@dataclass(frozen=True)
class PairGeometry:
    """What the pair residuals and their Jacobian share at one point (``pair_geometry``)."""

    uvz: FloatArray  # (2, M, 3) the vertices s_i, then s_j
    q: FloatArray  # (M, 3) R(gamma_ij) (c_i - c_j)
    rho: FloatArray  # (M,) |(p_x, p_z)| of the midpoint p
    cos: FloatArray  # (M,) cos(gamma_ij) = p_z / rho
    sin: FloatArray  # (M,) sin(gamma_ij) = p_x / rho


def pair_geometry(P: FloatArray, s_i: ArrayLike, s_j: ArrayLike) -> PairGeometry:
    """k^v_ij = |q|, q = R(gamma_ij) d, d = c_i - c_j (eq. 3-4), gamma_ij = arctan(p_x / p_z)
    of the midpoint p = (c_i + c_j) / 2. For p_z < 0 this is gamma + pi, which flips q_x, q_z
    and so leaves k unchanged."""
    si = np.asarray(s_i, dtype=np.float64).reshape(-1, 3)
    M = si.shape[0]
    uvz = np.concatenate([si, np.asarray(s_j, dtype=np.float64).reshape(-1, 3)]).reshape(2, M, 3)
    c = backproject(P, uvz[..., 0], uvz[..., 1], uvz[..., 2])  # eq. 2, (2, M, 3)
    d = c[0] - c[1]
    p = 0.5 * (c[0] + c[1])
    rho = np.hypot(p[:, 0], p[:, 2])
    cos, sin = p[:, 2] / rho, p[:, 0] / rho
    q = np.empty((M, 3))
    q[:, 0] = cos * d[:, 0] - sin * d[:, 2]
    q[:, 1] = d[:, 1]
    q[:, 2] = sin * d[:, 0] + cos * d[:, 2]
    return PairGeometry(uvz, q, rho, cos, sin)


def pair_jacobian(P: FloatArray, g: PairGeometry) -> tuple[FloatArray, FloatArray]:
    """dr/ds_i, dr/ds_j (M, 3, 3) of r = k~^v - |q| (``pair_geometry``).

    gamma depends on the variables: dq/dc_i = R + 1/2 (dR/dgamma d) (dgamma/dp)^T,
    dq/dc_j = -R + 1/2 (...), where dR/dgamma d = (-q_z, 0, q_x) and dgamma/dp =
    (p_z, 0, -p_x) / rho^2; then dr/ds = -sgn(q) dq/dc dc/ds (d|q|/dq = sgn(q), 0 at the kink
    q = 0). With t = +1 for c_i and -1 for c_j (rows of _END_SIGN), a = -q_z / (2 rho) and
    b = q_x / (2 rho): G = dq/dc = [[cos (a + t), 0, -sin (a + t)], [0, t, 0],
    [b cos + t sin, 0, t cos - b sin]], J = -sgn(q) G B (B = dc/ds, eq. 2). Both ends in one
    (2, M) pass: small arrays, so the cost is the number of numpy calls.
    """
    q, rho, cos, sin, t = g.q, g.rho, g.cos, g.sin, _END_SIGN
    a_t = (-0.5 / rho) * q[:, 2] + t
    b = (0.5 / rho) * q[:, 0]
    g00, g02 = cos * a_t, -sin * a_t
    g20, g22 = b * cos + t * sin, t * cos - b * sin
    u, v, z = g.uvz[..., 0], g.uvz[..., 1], g.uvz[..., 2]
    dx_du, dx_dv, dx_dz, dy_dv, dy_dz = backproject_jacobian_entries(P, u, v, z)
    J = np.zeros(g.uvz.shape + (3,))
    J[..., 0, 0], J[..., 0, 1], J[..., 0, 2] = g00 * dx_du, g00 * dx_dv, g00 * dx_dz + g02
    J[..., 1, 1], J[..., 1, 2] = t * dy_dv, t * dy_dz
    J[..., 2, 0], J[..., 2, 1], J[..., 2, 2] = g20 * dx_du, g20 * dx_dv, g20 * dx_dz + g22
    J *= -np.sign(q)[:, :, None]
    return J[0], J[1]


def pair_residuals(
    P: ArrayLike,
    s_i: ArrayLike,
    s_j: ArrayLike,
    distance: ArrayLike,
    jacobian: bool = True,
) -> tuple[FloatArray, FloatArray | None, FloatArray | None]:
    """Raw pair residuals r = k~^v_ij - k^v_ij (M, 3) and dr/ds_i, dr/ds_j (M, 3, 3)
    (``pair_geometry``, ``pair_jacobian``)."""
    P = np.asarray(P, dtype=np.float64)
    g = pair_geometry(P, s_i, s_j)
    r = np.asarray(distance, dtype=np.float64).reshape(-1, 3) - np.abs(g.q)
    if not jacobian:
        return r, None, None
    return (r, *pair_jacobian(P, g))


def location_residuals(s: ArrayLike, s_observed: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Raw vertex residuals (u~ - u, v~ - v, z~ - z) (V, 3) and their Jacobian -I (V, 3, 3)."""
    sv = np.asarray(s, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(s_observed, dtype=np.float64).reshape(-1, 3) - sv
    return r, np.broadcast_to(-np.eye(3), (sv.shape[0], 3, 3))


def cauchy_edges(
    r: FloatArray, J: FloatArray | None, c2: FloatArray
) -> tuple[FloatArray, FloatArray | None]:
    """Per-edge Cauchy loss folded into the residuals, so one stacked cost can be robust per
    pair (Ceres' LossFunction acts per residual block).

    Each edge's 3 residuals r_e become g r_e with s = |r_e|^2, rho(s) = c^2 log(1 + s / c^2)
    and g = sqrt(rho(s) / s): the squared norm is exactly rho(s). The Jacobian is Ceres'
    corrector form (Triggs et al., Bundle Adjustment: A Modern Synthesis, sec. 4.3)
    sqrt(rho') (I - alpha r^ r^T) J_e with alpha = 1 - sqrt(rho') / g and r^ = r_e / |r_e|:
    the gradient J'^T r' = rho' J_e^T r_e is exact and the curvature is rho' J_e^T J_e across
    r_e, as with Ceres' own loss. (The derivative of g r_e would overstate that curvature by
    rho / (s rho'), about 2x at two sigmas, and shorten every Levenberg-Marquardt step.)
    """
    M = c2.shape[0]
    re = r.reshape(M, 3)
    s = np.einsum("ij,ij->i", re, re)
    x = s / c2
    small = x < 1e-8
    safe = np.where(small, 1.0, x)
    g = np.sqrt(np.where(small, 1.0 - 0.5 * x, np.log1p(safe) / safe))  # sqrt(rho(s) / s)
    out = (g[:, None] * re).reshape(-1)
    if J is None:
        return out, None
    sqrt_rho1 = 1.0 / np.sqrt(1.0 + x)
    # sqrt(rho') alpha / s; alpha -> x / 4 as x -> 0
    beta = sqrt_rho1 * np.where(small, 0.25 / c2, (1.0 - sqrt_rho1 / g) / np.where(small, 1.0, s))
    Je = J.reshape(M, 3, -1)
    rJ = np.einsum("ia,iak->ik", re, Je)
    Jt = sqrt_rho1[:, None, None] * Je - beta[:, None, None] * re[:, :, None] * rJ[:, None, :]
    return out, Jt.reshape(3 * M, -1)


class PairDistanceCost(pyceres.CostFunction):
    """Pair residuals sqrt(1/sigma^k_ij) (k~^v_ij - |R(gamma_ij)(c_i - c_j)|), 3 per pair.

    Eq. 3-4 and the paper's pairwise constraint error, weighted by W = 1/sigma^k so that the
    squared residuals sum to e^T W e. The parameter blocks, concatenated, are the stacked
    (V, 3) vertices; ``vertices_per_block`` says how many each block holds, and
    ``edge_i``/``edge_j`` index rows of the stack. So one class serves a residual block per
    pair (blocks [s_i], [s_j], edge (0, 1)) and one block for all pairs on a single stacked
    parameter block.
    """

    def __init__(
        self,
        P: ArrayLike,
        edge_i: ArrayLike,
        edge_j: ArrayLike,
        distance: ArrayLike,
        sigma: ArrayLike,
        vertices_per_block: Sequence[int],
        robust_scale: float | None = None,
        weight_power: int = 1,
    ) -> None:
        super().__init__()
        self.P = np.asarray(P, dtype=np.float64)
        self.edge_i = np.asarray(edge_i, dtype=np.int64).reshape(-1)
        self.edge_j = np.asarray(edge_j, dtype=np.int64).reshape(-1)
        self.distance = np.asarray(distance, dtype=np.float64).reshape(-1, 3)
        sigma3 = np.broadcast_to(
            np.asarray(sigma, np.float64).reshape(self.edge_i.shape[0], -1),
            (self.edge_i.shape[0], 3),
        )
        # W = sigma^-weight_power: 1 is the paper's 1/sigma, 2 inverse variance (Weighting)
        self.sqrt_weight = (sigma3 ** (-0.5 * weight_power)).reshape(-1)
        # Cauchy scale per edge, squared: the edge's s = |r_w|^2 when every axis is off by
        # robust_scale sigmas (s = robust_scale^2 sum_a sigma_a^(2 - weight_power)).
        self.cauchy_c2 = (
            None
            if robust_scale is None
            else robust_scale**2 * (sigma3 ** (2 - weight_power)).sum(axis=1)
        )
        self.n_vertices = int(sum(vertices_per_block))
        self._cols = np.cumsum([0, *(3 * n for n in vertices_per_block)])
        # flat positions of the (2M, 3, 3) blocks dr_e/ds_i, dr_e/ds_j in the dense (3M, 3V)
        # Jacobian, and the row weights of those blocks (edges join two distinct vertices)
        M, n3 = self.edge_i.shape[0], 3 * self.n_vertices
        row = 3 * np.tile(np.arange(M), 2)[:, None, None] + np.arange(3)[None, :, None]
        col = 3 * np.concatenate([self.edge_i, self.edge_j])[:, None, None] + np.arange(3)
        self._scatter = (row * n3 + col).reshape(-1)
        self._block_weight = np.tile(self.sqrt_weight.reshape(M, 3), (2, 1))[:, :, None]
        self._jacobian_shape = (3 * M, n3)
        self._geometry_key = b""  # the point ``_geometry`` was computed at (x.tobytes())
        self._geometry: PairGeometry | None = None
        self.set_num_residuals(3 * self.edge_i.shape[0])
        self.set_parameter_block_sizes([3 * n for n in vertices_per_block])

    def weighted(self, x: FloatArray, jacobian: bool) -> tuple[FloatArray, FloatArray | None]:
        """Weighted residuals (3M,) and their dense Jacobian (3M, 3V) at stacked vertices x."""
        # Ceres evaluates the residuals at a trial step, then, once it accepts the step, the
        # Jacobian at the same point: the geometry is kept for that second call
        key = x.tobytes()
        geometry = self._geometry
        if geometry is None or key != self._geometry_key:
            geometry = pair_geometry(self.P, x[self.edge_i], x[self.edge_j])
            self._geometry, self._geometry_key = geometry, key
        r = self.distance - np.abs(geometry.q)
        rw = self.sqrt_weight * r.reshape(-1)
        J = None
        if jacobian:
            J_i, J_j = pair_jacobian(self.P, geometry)
            J = np.zeros(self._jacobian_shape)
            blocks = self._block_weight * np.concatenate([J_i, J_j])
            J.reshape(-1)[self._scatter] = blocks.reshape(-1)
        if self.cauchy_c2 is not None:
            return cauchy_edges(rw, J, self.cauchy_c2)
        return rw, J

    def Evaluate(  # noqa: N802 (the pyceres override name)
        self,
        parameters: list[FloatArray],
        residuals: FloatArray,
        jacobians: list[FloatArray | None] | None,
    ) -> bool:
        x = parameters[0] if len(parameters) == 1 else np.concatenate(parameters)
        want = jacobians is not None and any(j is not None for j in jacobians)
        r, J = self.weighted(x.reshape(-1, 3), want)
        if not np.all(np.isfinite(r)):
            return False
        residuals[:] = r
        if jacobians is not None and J is not None:
            for b, out in enumerate(jacobians):
                if out is not None:
                    out[:] = J[:, self._cols[b] : self._cols[b + 1]].ravel()
        return True


def location_prior(
    observed: ArrayLike, sigma_uv: ArrayLike, sigma_z: ArrayLike, weight_power: int = 1
) -> pyceres.CostFunction:
    """Vertex residuals (s - s~) / sqrt(sigma), 3 per vertex, on one stacked (3V,) block
    (``weight_power=2``: (s - s~) / sigma, inverse-variance weights).

    The paper's object location error (u~ - u, v~ - v, z~ - z) with W = 1/sigma^uv on u and v
    and 1/sigma^z on z (the sign is flipped, which changes neither cost nor optimum). It is
    linear, so it is Ceres' C++ ``NormalPrior`` with covariance diag(sigma): residual
    A (x - b), A = chol(diag(1/sigma)) = diag(1/sqrt(sigma)), Jacobian A. Keeping it out of
    Python saves one callback per evaluation.
    """
    mean = np.asarray(observed, dtype=np.float64).reshape(-1)
    uv = np.asarray(sigma_uv, np.float64).reshape(-1)
    z = np.asarray(sigma_z, np.float64).reshape(-1)
    sigma = np.stack([uv, uv, z], axis=1).reshape(-1)
    return pyceres.factors.NormalPrior(mean, np.diag(sigma**weight_power))
