"""``refine``: the spatial constraint optimisation of paper section 3.6 on decoded detections."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from models.geometry import alpha_to_rotation_y, center_to_bottom
from models.types import Calibration, Detections, PairConstraints

from .problem import (
    Formulation,
    PairGraph,
    SolveResult,
    Weighting,
    build_graph,
    build_problem,
    posterior_covariance,
    solve_problem,
    solver_options,
)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RefineOptions:
    """Solver settings and the sanity limits a solution must pass to be applied.

    A refined centre may move at most ``max_shift_m + max_shift_fraction * z~ +
    max_shift_sigmas * sigma_z`` metres from the network's centre; more is treated as a
    diverged solve and the input is kept.
    """

    formulation: Formulation = Formulation.VECTORISED
    max_iterations: int = 50
    # Ceres' own defaults: on bench.solver's 10-object / 15-pair scenes they stop 2 of 8 LM
    # iterations earlier than 1e-10 / 1e-12 / 1e-10 did, within 0.004 sigma_z of that optimum
    function_tolerance: float = 1e-6
    gradient_tolerance: float = 1e-10
    parameter_tolerance: float = 1e-8
    min_depth: float = 0.1  # m, lower bound on every vertex z
    max_shift_m: float = 5.0
    max_shift_fraction: float = 0.5
    max_shift_sigmas: float = 3.0
    # Robustness against a bad pair (None switches each off: the paper's plain least squares).
    # gate_chi2: leave out pairs whose residual at the network's own estimates is implausible
    # under the uncertainties (3 dof; 14.16 = 3 sigma). robust_scale: Cauchy loss per pair,
    # discounting it beyond about that many sigmas per axis.
    gate_chi2: float | None = 14.16
    robust_scale: float | None = 2.0
    # W of e^T W e: the paper's 1/sigma, or inverse variance (``Weighting``; a model records
    # the one ``monopair calibrate`` measured better)
    weighting: Weighting = Weighting.PAPER
    # The solve uses sigma^k times this, per axis (x, y, z) of k^v; one number is all three
    # (gating and the reported sigma^k do not): > 1 discounts a pair head whose errors are
    # correlated with the detections' own (a model records the factors ``monopair calibrate``
    # measured best; 1 is the paper's objective). Stored as a 3-tuple.
    pair_sigma_factor: float | Sequence[float] = 1.0

    def __post_init__(self) -> None:
        try:
            factor = np.asarray(self.pair_sigma_factor, dtype=float)
        except (TypeError, ValueError):
            factor = np.full(1, np.nan)
        if factor.shape not in ((), (3,)) or not np.all(np.isfinite(factor) & (factor > 0)):
            raise ValueError(
                f"pair_sigma_factor must be one or three positive numbers, got "
                f"{self.pair_sigma_factor!r}"
            )
        per_axis = tuple(float(f) for f in np.broadcast_to(factor, (3,)))
        object.__setattr__(self, "pair_sigma_factor", per_axis)
        if not self.min_depth > 0:
            raise ValueError(f"min_depth must be positive, got {self.min_depth}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")


@dataclass(frozen=True)
class RefineSummary:
    """What happened. ``attempted``: a problem with at least one pair was solved;
    ``usable``: its solution passed the checks and was applied (False when not attempted).
    Costs are the paper's objective e^T W e (W = diag(1/sigma)); times in seconds."""

    attempted: bool
    usable: bool
    converged: bool
    iterations: int
    initial_cost: float
    final_cost: float
    vertices: int
    pairs: int
    dropped_pairs: int
    gated_pairs: int  # valid pairs left out as implausible (RefineOptions.gate_chi2)
    solve_time_s: float  # Ceres only, wall clock
    solve_cpu_s: float  # Ceres only, this thread's CPU time
    total_time_s: float  # the whole refine call, wall clock
    message: str


def refine(
    detections: Detections,
    pairs: PairConstraints,
    calib: Calibration,
    options: RefineOptions = RefineOptions(),
) -> tuple[Detections, RefineSummary]:
    """Jointly optimise the paired detections' (u, v, z) under their pair constraints.

    Minimises e^T W e (paper section 3.6) over the vertices (u_i, v_i, z_i) of the objects
    joined by valid pairs; W = diag(1/sigma), i.e. every residual is scaled by sqrt(1/sigma)
    as the paper prescribes (``options.weighting``: or 1/sigma^2). Refined objects get new center_uv, depth, location, rotation_y
    (from the kept alpha and the new viewing ray), refined=True and sigma_location from the
    Laplace posterior (J^T diag(1/sigma^2) J)^-1 of the raw residuals: the statistically
    consistent covariance, deliberately not the paper's 1/sigma weighting. Unpaired objects
    are returned bit-identical.

    Never raises for bad data: pairs with non-finite values or sigma <= 0 are dropped (counted
    in ``dropped_pairs``); non-finite or non-positive vertex inputs, a failed solve or an
    implausible solution return the input unchanged with ``usable=False`` and a message.
    The caller's arrays are never written to.
    """
    start = time.perf_counter()
    missing = _missing_fields(detections)
    if missing:
        message = f"detections lack {', '.join(missing)}"
        return detections, _summary(None, start, message, dropped=len(pairs))
    try:
        graph = build_graph(detections, pairs, calib.P, options.gate_chi2)
    except ValueError as exc:  # pair arrays of different lengths
        return detections, _summary(None, start, str(exc), dropped=len(pairs))
    if graph.n_edges == 0:
        message = f"no usable pairs ({graph.dropped_pairs} dropped, {graph.gated_pairs} gated)"
        return detections, _summary(graph, start, message)
    bad = _invalid_vertices(graph, detections)
    if bad.size:
        message = f"non-finite or non-positive inputs for detections {bad.tolist()}"
        return detections, _summary(graph, start, message)
    if options.pair_sigma_factor != (1.0, 1.0, 1.0):
        graph = replace(graph, sigma_k=graph.sigma_k * np.asarray(options.pair_sigma_factor))

    problem = build_problem(
        graph, options.formulation, options.min_depth, options.robust_scale, options.weighting
    )
    ceres_options = solver_options(
        options.max_iterations,
        options.function_tolerance,
        options.gradient_tolerance,
        options.parameter_tolerance,
    )
    try:
        result = solve_problem(problem, ceres_options)
    except Exception as exc:  # a solver error must never take the caller down
        return detections, _summary(graph, start, f"solver error: {exc!r}", attempted=True)

    vertices, centre = result.vertices, np.zeros((0, 3))
    if not result.solution_usable:
        reason: str | None = f"solver failed: {result.message}"
    elif not np.all(np.isfinite(vertices)):
        reason = "solution is not finite"
    elif np.any(vertices[:, 2] <= 0):
        reason = "solution has z <= 0"
    else:
        centre = graph.camera.centres(vertices)  # eq. 2
        reason = _too_far(graph, centre, options)
    sigma_location = np.zeros((0, 3))
    if reason is None:
        try:
            at_optimum = problem.pair_cost.pair_jacobian_at(vertices) if problem.pair_cost else None
            _, cov_xyz = posterior_covariance(graph, vertices, at_optimum)
            sigma_location = np.sqrt(np.diagonal(cov_xyz, axis1=1, axis2=2))
            if not np.all(np.isfinite(sigma_location)):
                reason = "posterior covariance is not finite"
        except np.linalg.LinAlgError as exc:
            reason = f"posterior covariance failed: {exc}"
    if reason is not None:
        return detections, _summary(graph, start, reason, attempted=True, result=result)
    refined = _apply(detections, graph, vertices, centre, sigma_location)
    return refined, _summary(graph, start, result.message, True, result, usable=True)


def _summary(
    graph: PairGraph | None,
    start: float,
    message: str,
    attempted: bool = False,
    result: SolveResult | None = None,
    usable: bool = False,
    dropped: int = 0,
) -> RefineSummary:
    return RefineSummary(
        attempted=attempted,
        usable=usable,
        converged=result.converged if result else False,
        iterations=result.iterations if result else 0,
        initial_cost=result.initial_cost if result else float("nan"),
        final_cost=result.final_cost if result else float("nan"),
        vertices=graph.n_vertices if graph else 0,
        pairs=graph.n_edges if graph else 0,
        dropped_pairs=graph.dropped_pairs if graph else dropped,
        gated_pairs=graph.gated_pairs if graph else 0,
        solve_time_s=result.solve_time_s if result else 0.0,
        solve_cpu_s=result.solve_cpu_s if result else 0.0,
        total_time_s=time.perf_counter() - start,
        message=message,
    )


def _missing_fields(detections: Detections) -> list[str]:
    """Solver inputs whose length does not match the detections (not filled by a decoder)."""
    n = len(detections)
    fields = ("center_uv", "depth", "sigma_uv", "sigma_depth", "dims", "alpha")
    return [name for name in fields if np.shape(getattr(detections, name))[:1] != (n,)]


def _invalid_vertices(graph: PairGraph, detections: Detections) -> NDArray[np.int64]:
    """Detection indices of vertices whose inputs cannot enter the problem."""
    idx = graph.detection_index
    height = np.asarray(detections.dims, np.float64).reshape(-1, 3)[idx, 0]
    alpha = np.asarray(detections.alpha, np.float64).reshape(-1)[idx]
    finite = np.all(np.isfinite(graph.observed), axis=1) & np.isfinite(height)
    finite &= np.isfinite(alpha) & np.isfinite(graph.sigma_uv) & np.isfinite(graph.sigma_z)
    with np.errstate(invalid="ignore"):
        positive = (graph.observed[:, 2] > 0) & (graph.sigma_uv > 0) & (graph.sigma_z > 0)
    return idx[~(finite & positive)]


def _too_far(graph: PairGraph, centre: FloatArray, options: RefineOptions) -> str | None:
    """Why a solution whose vertices' 3D centres are ``centre`` moved implausibly, or None."""
    shift = np.linalg.norm(centre - graph.camera.centres(graph.observed), axis=1)
    limit = (
        options.max_shift_m
        + options.max_shift_fraction * graph.observed[:, 2]
        + options.max_shift_sigmas * graph.sigma_z
    )
    if np.any(shift > limit):
        k = int(np.argmax(shift - limit))
        return (
            f"solution jumps too far: detection {int(graph.detection_index[k])} moved "
            f"{shift[k]:.2f} m (limit {limit[k]:.2f} m)"
        )
    return None


def _apply(
    detections: Detections,
    graph: PairGraph,
    vertices: FloatArray,
    centre: FloatArray,
    sigma_location: FloatArray,
) -> Detections:
    """New Detections with the vertices (3D ``centre``) written in (fresh arrays; the input is
    untouched)."""
    idx = graph.detection_index
    height = detections.dims[idx, 0]
    center_uv = np.array(detections.center_uv, dtype=np.float64, copy=True)
    depth = np.array(detections.depth, dtype=np.float64, copy=True)
    location = np.array(detections.location, dtype=np.float64, copy=True)
    rotation_y = np.array(detections.rotation_y, dtype=np.float64, copy=True)
    sigma = np.array(detections.sigma_location, dtype=np.float64, copy=True).reshape(-1, 3)
    if sigma.shape[0] != len(detections):  # not filled by the decoder: NaN = unknown
        sigma = np.full((len(detections), 3), np.nan)
    refined = np.array(detections.refined, dtype=bool, copy=True).reshape(-1)
    if refined.shape[0] != len(detections):
        refined = np.zeros(len(detections), dtype=bool)
    center_uv[idx] = vertices[:, :2]
    depth[idx] = vertices[:, 2]
    location[idx] = center_to_bottom(centre, height)
    rotation_y[idx] = alpha_to_rotation_y(detections.alpha[idx], centre[:, 0], centre[:, 2])
    sigma[idx] = sigma_location
    refined[idx] = True
    return replace(
        detections,
        center_uv=center_uv,
        depth=depth,
        location=location,
        rotation_y=rotation_y,
        sigma_location=sigma,
        refined=refined,
    )
