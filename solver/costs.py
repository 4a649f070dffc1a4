"""Residuals of the pair-graph problem (paper section 3.6) and their analytic Jacobians.

The variables are one vertex s_i = (u_i, v_i, z_i) per paired object: the projected 3D
centre in image pixels and the centre depth in metres. The 3D centre c_i is eq. 2 with the
camera's full 3x4 P (``models.geometry.backproject``).

The math lives in pure vectorised functions (``pair_residuals`` = ``pair_geometry`` then
``pair_jacobian``, and ``cauchy_edges``) over eq. 2 as ``solver.camera.Backprojection``
evaluates it; ``PairDistanceCost`` (a Python ``pyceres.CostFunction``) is a thin adapter over
them, which in the vectorised formulation also carries the linear location term
(``location_term``; its Jacobian is the constant sqrt(W)). ``location_prior`` is the same
term as Ceres' C++ ``NormalPrior``, for the per-residual formulation.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyceres
from numpy.typing import ArrayLike, NDArray

from .camera import Backprojection, backprojection

FloatArray = NDArray[np.float64]
_END_SIGN = np.array([1.0, -1.0]).reshape(2, 1, 1, 1)  # t of dq/dc = t R + ... for c_i, c_j
_H_SIGN = np.array([-1.0, 0.0, 1.0])  # h = dR/dgamma d = (-q_z, 0, q_x) = q[::-1] * _H_SIGN


@dataclass(slots=True)
class PairGeometry:
    """What the pair residuals and their Jacobian share at one point (``pair_geometry``)."""

    ends: FloatArray  # (2, M, 3) the vertices s_i, then s_j
    q: FloatArray  # (M, 3) R(gamma_ij) (c_i - c_j)
    rotation: FloatArray  # (M, 3) (sin, 1, cos) of gamma_ij: (p_x / |p|, 1, p_z / |p|)
    inv_rho: FloatArray  # (M,) 1 / |(p_x, p_z)| for p = c_i + c_j, twice the midpoint
    jacobian: FloatArray | None = None  # (2, M, 3, 3) ``pair_jacobian`` here, once computed

    def subset(self, keep: NDArray[np.bool_]) -> PairGeometry:
        """The geometry of the pairs ``keep`` (M,) selects, in their order."""
        jacobian = None if self.jacobian is None else self.jacobian[:, keep]
        return PairGeometry(
            self.ends[:, keep], self.q[keep], self.rotation[keep], self.inv_rho[keep], jacobian
        )


def pair_geometry(camera: Backprojection, ends: FloatArray) -> PairGeometry:
    """k^v_ij = |q|, q = R(gamma_ij) d, d = c_i - c_j (eq. 3-4), gamma_ij = arctan(p_x / p_z)
    of the midpoint p = (c_i + c_j) / 2, for ``ends`` (2, M, 3) = (s_i, s_j). For p_z < 0
    this is gamma + pi, which flips q_x, q_z and so leaves k unchanged."""
    c = camera.centres(ends)  # eq. 2, (2, M, 3)
    d = c[0] - c[1]
    p = c[0] + c[1]  # twice the midpoint: gamma is the same
    inv_rho = 1.0 / np.hypot(p[:, 0], p[:, 2])
    rotation = p * inv_rho[:, None]
    rotation[:, 1] = 1.0
    sin, cos = rotation[:, 0], rotation[:, 2]
    q = np.empty_like(d)
    q[:, 0] = cos * d[:, 0] - sin * d[:, 2]
    q[:, 1] = d[:, 1]
    q[:, 2] = sin * d[:, 0] + cos * d[:, 2]
    return PairGeometry(ends, q, rotation, inv_rho)


def pair_jacobian(camera: Backprojection, g: PairGeometry) -> FloatArray:
    """dr/ds_i, dr/ds_j stacked, (2, M, 3, 3), of r = k~^v - |q| (``pair_geometry``).

    gamma depends on the variables: with h = dR/dgamma d = (-q_z, 0, q_x) and dgamma/dp =
    (p_z, 0, -p_x) / |p|^2 = e / |p| for p = c_i + c_j, e = (cos, 0, -sin) the first row of
    R, dq/dc = t R + h e^T / |p| (t = +1 for c_i, -1 for c_j: _END_SIGN). With B = dc/ds
    (eq. 2): dq/ds = t R B + h (R B)_x / |p|, and dr/ds = -sgn(q) dq/ds; d|q|/dq = sgn(q),
    0 at the kink q = 0. Both ends in one pass.
    """
    RB = camera.rotated_jacobian(g.ends, g.rotation)  # (2, M, 3 xyz, 3 uvz)
    h = g.q[:, ::-1] * (g.inv_rho[:, None] * _H_SIGN)  # h / |p|
    J = _END_SIGN * RB + h[:, :, None] * RB[..., :1, :]
    J *= -np.sign(g.q)[:, :, None]
    return J


def pair_residuals(
    P: ArrayLike | Backprojection,
    s_i: ArrayLike,
    s_j: ArrayLike,
    distance: ArrayLike,
    jacobian: bool = True,
) -> tuple[FloatArray, PairGeometry]:
    """Raw pair residuals r = k~^v_ij - k^v_ij (M, 3) of vertices s_i, s_j (M, 3) and their
    ``PairGeometry``, with its Jacobian dr/ds_i, dr/ds_j (``pair_jacobian``) if asked."""
    camera = P if isinstance(P, Backprojection) else backprojection(P)
    si = np.asarray(s_i, dtype=np.float64).reshape(-1, 3)
    g = pair_geometry(camera, np.stack([si, np.asarray(s_j, dtype=np.float64).reshape(-1, 3)]))
    if jacobian:
        g.jacobian = pair_jacobian(camera, g)
    return np.asarray(distance, dtype=np.float64).reshape(-1, 3) - np.abs(g.q), g


@dataclass(slots=True)
class CauchyCorrector:
    """What the per-edge Cauchy loss needs, at one point, to correct the Jacobian there
    (``cauchy_edges``; computed only when a Jacobian is asked for at that point)."""

    re: FloatArray  # (M, 3) the edges' weighted residuals before the loss
    x: FloatArray  # (M,) s / c^2, s = |r_e|^2
    g: FloatArray  # (M,) sqrt(rho(s) / s)
    c2: FloatArray  # (M,) c^2

    def jacobian(self, blocks: FloatArray) -> FloatArray:
        """The corrected Jacobian sqrt(rho') (I - alpha r^ r^T) J_e of every edge, given and
        returned as its (..., M, 3, n) blocks (the correction acts on each edge's 3 rows, so
        block by block of columns)."""
        sqrt_rho1 = 1.0 / np.sqrt(1.0 + self.x)
        # sqrt(rho') alpha / s. As x -> 0, 1 - sqrt(rho') / g cancels to ~x / 4 with an error
        # ~eps / x, which r_e r_e^T (|r_e|^2 <= x c^2) brings back to ~eps: no special case
        coef = sqrt_rho1 * (1.0 - sqrt_rho1 / self.g) / (self.x * self.c2)
        rJ = self.re[:, None, :] @ blocks  # (..., M, 1, n) r_e^T J_e
        corrected = sqrt_rho1[:, None, None] * blocks
        corrected -= (coef[:, None] * self.re)[:, :, None] * rJ
        return corrected


def cauchy_edges(r: FloatArray, c2: FloatArray) -> tuple[FloatArray, CauchyCorrector]:
    """Per-edge Cauchy loss folded into the residuals, so one stacked cost can be robust per
    pair (Ceres' LossFunction acts per residual block).

    Each edge's 3 residuals r_e become g r_e with s = |r_e|^2, rho(s) = c^2 log(1 + s / c^2)
    and g = sqrt(rho(s) / s): the squared norm is exactly rho(s). The Jacobian
    (``CauchyCorrector.jacobian``) is Ceres' corrector form (Triggs et al., Bundle
    Adjustment: A Modern Synthesis, sec. 4.3) sqrt(rho') (I - alpha r^ r^T) J_e with
    alpha = 1 - sqrt(rho') / g and r^ = r_e / |r_e|: the gradient J'^T r' = rho' J_e^T r_e is
    exact and the curvature is rho' J_e^T J_e across r_e, as with Ceres' own loss. (The
    derivative of g r_e would overstate that curvature by rho / (s rho'), about 2x at two
    sigmas, and shorten every Levenberg-Marquardt step.)
    """
    re = r.reshape(-1, 3)
    x = np.maximum((re * re).sum(axis=1) / c2, 1e-300)  # log1p(x) / x is exact
    g = np.sqrt(np.log1p(x) / x)  # sqrt(rho(s) / s); down to x -> 0, only 0 / 0 is not
    return (g[:, None] * re).reshape(-1), CauchyCorrector(re, x, g, c2)


@dataclass(slots=True)
class _Point:
    """One point's evaluation: what its residuals and its Jacobian share."""

    key: bytes  # x.tobytes()
    geometry: PairGeometry
    residuals: FloatArray  # (3M,) weighted, after the loss
    finite: bool  # all residuals finite (Ceres rejects the point otherwise)
    corrector: CauchyCorrector | None


class PairDistanceCost(pyceres.CostFunction):
    """Pair residuals sqrt(1/sigma^k_ij) (k~^v_ij - |R(gamma_ij)(c_i - c_j)|), 3 per pair.

    Eq. 3-4 and the paper's pairwise constraint error, weighted by W = 1/sigma^k so that the
    squared residuals sum to e^T W e. The parameter blocks, concatenated, are the stacked
    (V, 3) vertices; ``vertices_per_block`` says how many each block holds, and
    ``edge_i``/``edge_j`` index rows of the stack. So one class serves a residual block per
    pair (blocks [s_i], [s_j], edge (0, 1)) and one block for all pairs on a single stacked
    parameter block. On that single block, ``location`` (``location_term``) appends the
    vertices' location residuals to the same cost: building Ceres' C++ ``NormalPrior`` for
    every frame costs more than these residuals cost in Python over a whole solve.
    """

    def __init__(
        self,
        P: ArrayLike | Backprojection,
        edge_i: ArrayLike,
        edge_j: ArrayLike,
        distance: ArrayLike,
        sigma: ArrayLike,
        vertices_per_block: Sequence[int],
        robust_scale: float | None = None,
        weight_power: int = 1,
        location: LocationTerm | None = None,
    ) -> None:
        super().__init__()
        self.camera = P if isinstance(P, Backprojection) else backprojection(P)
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
        self._cols = [0, *itertools.accumulate(3 * n for n in vertices_per_block)]
        self._ends = np.stack([self.edge_i, self.edge_j])  # (2, M): x[_ends] = (s_i, s_j)
        # flat positions of the (2, M, 3, 3) blocks dr_e/ds_i, dr_e/ds_j in the dense (3M, 3V)
        # Jacobian, and the row weights of those blocks (edges join two distinct vertices)
        M, n3 = self.edge_i.shape[0], 3 * self.n_vertices
        rows = np.arange(3 * M).reshape(M, 3, 1)
        self._scatter = (rows * n3 + (3 * self._ends[..., None, None] + np.arange(3))).reshape(-1)
        self._block_weight = self.sqrt_weight.reshape(1, M, 3, 1)
        self._jacobian_shape = (3 * M, n3)
        self._point: _Point | None = None  # the last point evaluated
        self._accepted: _Point | None = None  # the last point with a Jacobian: Ceres' current x
        self.location = location
        if location is not None:
            if len(vertices_per_block) != 1 or location.observed.shape != (n3,):
                raise ValueError("a location term needs one stacked block of its vertices")
            # its Jacobian: sqrt(W) on the diagonal of the rows after the pairs'
            self._location_scatter = (3 * M + np.arange(n3)) * n3 + np.arange(n3)
        self.set_num_residuals(3 * M + (0 if location is None else n3))
        self.set_parameter_block_sizes([3 * n for n in vertices_per_block])

    def weighted(self, x: FloatArray, jacobian: bool) -> tuple[FloatArray, FloatArray | None]:
        """Weighted pair residuals (3M,) and their dense Jacobian (3M, 3V) at stacked vertices
        x (the location term's are not among them)."""
        point = self._evaluate(x)
        return point.residuals, self._dense_jacobian(point) if jacobian else None

    def _evaluate(self, x: FloatArray) -> _Point:
        """The evaluation at stacked vertices x (V, 3)."""
        # Ceres evaluates the residuals at a trial step, then, once it accepts the step, the
        # Jacobian at the same point: that point's evaluation is kept for the second call.
        # A solve ends on a trial step it does not take, so the point it returns is the one
        # before, the last with a Jacobian: that one is kept too.
        key = x.tobytes()
        for point in (self._point, self._accepted):
            if point is not None and point.key == key:
                return point
        self._point = self._point_at(key, pair_geometry(self.camera, x[self._ends]))
        return self._point

    def seed(self, x: FloatArray, geometry: PairGeometry) -> None:
        """Take ``geometry`` (and its Jacobian, if it has one) as the evaluation at stacked
        vertices x (V, 3): the gate's, at the observations the solve starts from."""
        self._point = self._point_at(x.tobytes(), geometry)

    def _point_at(self, key: bytes, geometry: PairGeometry) -> _Point:
        rw = self.sqrt_weight * (self.distance - np.abs(geometry.q)).reshape(-1)
        corrector = None
        if self.cauchy_c2 is not None:
            rw, corrector = cauchy_edges(rw, self.cauchy_c2)
        return _Point(key, geometry, rw, bool(np.isfinite(rw).all()), corrector)

    def pair_jacobian_at(self, x: FloatArray) -> FloatArray:
        """The unweighted ``pair_jacobian`` (2, M, 3, 3) at stacked vertices x (V, 3), reused
        when x is a point Ceres evaluated last (its optimum, after a solve)."""
        return self._raw_jacobian(self._evaluate(x))

    def _raw_jacobian(self, point: _Point) -> FloatArray:
        if point.geometry.jacobian is None:
            point.geometry.jacobian = pair_jacobian(self.camera, point.geometry)
        self._accepted = point
        return point.geometry.jacobian

    def _dense_jacobian(self, point: _Point) -> FloatArray:
        """The (3M, 3V) Jacobian at ``point``, zeros outside the edges' blocks."""
        J = np.zeros(self._jacobian_shape)
        J.reshape(-1)[self._scatter] = self._jacobian_blocks(point).reshape(-1)
        return J

    def _jacobian_blocks(self, point: _Point) -> FloatArray:
        """The weighted, loss-corrected (2, M, 3, 3) blocks dr_e/ds_i, dr_e/ds_j at ``point``."""
        blocks = self._block_weight * self._raw_jacobian(point)
        if point.corrector is not None:
            blocks = point.corrector.jacobian(blocks)
        return blocks

    def Evaluate(  # noqa: N802 (the pyceres override name)
        self,
        parameters: list[FloatArray],
        residuals: FloatArray,
        jacobians: list[FloatArray | None] | None,
    ) -> bool:
        x = parameters[0] if len(parameters) == 1 else np.concatenate(parameters)
        point = self._evaluate(x.reshape(-1, 3))
        if not point.finite:
            return False
        location = self.location
        if location is None:
            residuals[:] = point.residuals
        else:
            n_pair = point.residuals.shape[0]
            residuals[:n_pair] = point.residuals
            residuals[n_pair:] = (x - location.observed) * location.sqrt_weight
        if jacobians is None:
            return True
        if len(jacobians) == 1:
            if (out := jacobians[0]) is not None:
                # one stacked block: its row-major (3M [+ 3V], 3V) Jacobian, written in place
                out.fill(0.0)
                out[self._scatter] = self._jacobian_blocks(point).reshape(-1)
                if location is not None:
                    out[self._location_scatter] = location.sqrt_weight
            return True
        if all(out is None for out in jacobians):
            return True
        J = self._dense_jacobian(point)
        for b, block_out in enumerate(jacobians):
            if block_out is not None:
                block_out[:] = J[:, self._cols[b] : self._cols[b + 1]].ravel()
        return True


@dataclass(frozen=True)
class LocationTerm:
    """The location residuals (s - s~) sqrt(W) of V stacked vertices (``location_term``)."""

    observed: FloatArray  # (3V,) s~
    sqrt_weight: FloatArray  # (3V,)


def location_term(
    observed: ArrayLike, sigma_uv: ArrayLike, sigma_z: ArrayLike, weight_power: int = 1
) -> LocationTerm:
    """The paper's object location error (u~ - u, v~ - v, z~ - z) with W = 1/sigma^uv on u and
    v and 1/sigma^z on z (``weight_power=2``: 1/sigma^2, inverse variance), as residuals
    (s - s~) sqrt(W) (the sign is flipped, which changes neither cost nor optimum), for
    ``PairDistanceCost(location=...)``."""
    sigma = vertex_sigma(sigma_uv, sigma_z).reshape(-1)
    return LocationTerm(
        np.array(observed, dtype=np.float64).reshape(-1), sigma ** (-0.5 * weight_power)
    )


def location_prior(
    observed: ArrayLike, sigma_uv: ArrayLike, sigma_z: ArrayLike, weight_power: int = 1
) -> pyceres.CostFunction:
    """``location_term``'s residuals as Ceres' C++ ``NormalPrior`` on their own block (one per
    vertex in the per-residual formulation): covariance diag(sigma^weight_power), residual
    A (x - b) with A = chol(diag(sigma^-weight_power)), Jacobian A."""
    mean = np.asarray(observed, dtype=np.float64).reshape(-1)
    sigma = vertex_sigma(sigma_uv, sigma_z).reshape(-1)
    return pyceres.factors.NormalPrior(mean, np.diag(sigma**weight_power))


def vertex_sigma(sigma_uv: ArrayLike, sigma_z: ArrayLike) -> FloatArray:
    """(sigma_uv, sigma_uv, sigma_z) of each vertex (V, 3): the sigma of its (u, v, z)."""
    uv = np.asarray(sigma_uv, np.float64).reshape(-1)
    return np.stack([uv, uv, np.asarray(sigma_z, np.float64).reshape(-1)], axis=1)
