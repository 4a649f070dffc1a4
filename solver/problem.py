"""Building and solving the pair-graph problem of paper section 3.6 with Ceres (pyceres).

``build_graph`` turns detections and pair constraints into a ``PairGraph`` (vertices are the
paired objects only), ``build_problem`` lays it out as a Ceres problem in one of two
formulations, ``solve_problem`` runs the solver, and ``posterior_covariance`` gives the
Laplace covariance of the vertices at the optimum.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import pyceres
from numpy.typing import NDArray

from models.types import Detections, PairConstraints, sigma_per_axis

from .camera import Backprojection, backprojection
from .costs import (
    PairDistanceCost,
    PairGeometry,
    location_prior,
    location_term,
    pair_geometry,
    pair_jacobian,
    pair_residuals,
    vertex_sigma,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class Weighting(StrEnum):
    """W of the objective e^T W e."""

    # the paper's W = diag(1/sigma) (section 3.6): mixes units (px, m), favours large sigmas
    PAPER = "paper"
    # W = diag(1/sigma^2): the Gaussian maximum-likelihood (Mahalanobis) weighting
    INVERSE_VARIANCE = "inverse_variance"

    @property
    def power(self) -> int:
        return 1 if self is Weighting.PAPER else 2


class Formulation(StrEnum):
    """How residuals and parameters are split into Ceres blocks."""

    # one stacked (3V,) parameter block, one Python cost over all pairs, one C++ prior
    VECTORISED = "vectorised"
    # one (3,) block per vertex, one Python cost per pair and one C++ prior per vertex
    PER_RESIDUAL = "per_residual"


@dataclass(frozen=True)
class PairGraph:
    """The graph: V vertices (paired detections) and M edges (valid pair constraints)."""

    camera: Backprojection  # the camera's eq. 2, as the solver evaluates it
    detection_index: IntArray  # (V,) which detection each vertex is
    observed: FloatArray  # (V, 3) network (u~, v~, z~)
    sigma_uv: FloatArray  # (V,) px
    sigma_z: FloatArray  # (V,) m
    edge_i: IntArray  # (M,) vertex index
    edge_j: IntArray  # (M,) vertex index
    distance: FloatArray  # (M, 3) predicted k~^v
    sigma_k: FloatArray  # (M, 3) m, per axis of k^v
    dropped_pairs: int  # constraints left out (non-finite, sigma <= 0, bad or equal indices)
    gated_pairs: int = 0  # valid constraints left out as implausible (``gate_pairs``)
    # the edges' geometry (and Jacobian) at the observations, where the gate evaluated them
    at_observed: PairGeometry | None = None

    @property
    def n_vertices(self) -> int:
        return int(self.detection_index.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.edge_i.shape[0])


def _pair_arrays(
    pairs: PairConstraints,
) -> tuple[IntArray, IntArray, FloatArray, FloatArray]:
    """(i, j, distance (M, 3), sigma^k (M, 3)) of ``pairs``; ValueError if lengths disagree."""
    i = np.asarray(pairs.i, np.int64).reshape(-1)
    j = np.asarray(pairs.j, np.int64).reshape(-1)
    distance = np.asarray(pairs.distance, np.float64).reshape(-1, 3)
    raw_sigma = np.asarray(pairs.sigma, np.float64)
    if not (i.shape[0] == j.shape[0] == distance.shape[0] == raw_sigma.shape[0]):
        raise ValueError(
            f"pair arrays disagree: i {i.shape}, j {j.shape}, distance {distance.shape}, "
            f"sigma {raw_sigma.shape}"
        )
    return i, j, distance, sigma_per_axis(raw_sigma, i.shape[0])


def valid_pair_mask(
    i: IntArray, j: IntArray, distance: FloatArray, sigma_k: FloatArray, n_detections: int
) -> NDArray[np.bool_]:
    """Pairs usable as edges: indices in range and distinct, finite distance, finite sigma > 0."""
    in_range = (i >= 0) & (i < n_detections) & (j >= 0) & (j < n_detections) & (i != j)
    with np.errstate(invalid="ignore"):
        good_sigma = np.all(np.isfinite(sigma_k) & (sigma_k > 0), axis=1)
        return in_range & np.all(np.isfinite(distance), axis=1) & good_sigma


def observations(detections: Detections) -> FloatArray:
    """Every detection's network (u~, v~, z~): (N, 3), a new array."""
    return np.concatenate(
        [
            np.asarray(detections.center_uv, np.float64).reshape(-1, 2),
            np.asarray(detections.depth, np.float64).reshape(-1, 1),
        ],
        axis=1,
    )


def gate_pairs(
    camera: Backprojection, observed: FloatArray, variance: FloatArray, i: IntArray, j: IntArray,
    distance: FloatArray, sigma_k: FloatArray, chi2: float,
) -> tuple[NDArray[np.bool_], PairGeometry]:  # fmt: skip
    """Which pairs (i, j) are plausible at the network's own s = (u, v, z) (``observed``,
    (N, 3), with ``variance`` (N, 3) = (sigma_uv^2, sigma_uv^2, sigma_z^2)):
    d^2 = r^T C^-1 r <= ``chi2`` with C = diag(sigma_k^2) + J_i S_i J_i^T + J_j S_j J_j^T,
    S = diag(variance) (r and J_i, J_j from ``pair_residuals``). 3 degrees of freedom: 14.16
    keeps 99.73% of consistent pairs (a 3-sigma gate). Pairs of non-finite or non-positive
    vertex inputs are kept: refine's own checks turn those down. Also returns the pairs'
    geometry there, with its Jacobian (``pair_residuals``): where the solve starts."""
    with np.errstate(all="ignore"):
        r, at_observed = pair_residuals(camera, observed[i], observed[j], distance)
        assert at_observed.jacobian is not None
        J_i, J_j = at_observed.jacobian
        C = (J_i * variance[i][:, None]) @ J_i.transpose(0, 2, 1)  # J S J^T
        C += (J_j * variance[j][:, None]) @ J_j.transpose(0, 2, 1)
        C.reshape(-1, 9)[:, ::4] += sigma_k**2
        try:
            d2 = np.einsum("ma,ma->m", r, np.linalg.solve(C, r[:, :, None])[:, :, 0])
        except np.linalg.LinAlgError:
            return np.ones(i.shape[0], dtype=bool), at_observed
        sane = np.all(np.isfinite(observed) & np.isfinite(variance), axis=1)
        sane &= (observed[:, 2] > 0) & np.all(variance > 0, axis=1)
    return ~(d2 > chi2) | ~(sane[i] & sane[j]), at_observed


def build_graph(
    detections: Detections, pairs: PairConstraints, P: FloatArray, gate_chi2: float | None = None
) -> PairGraph:
    """The pair graph: valid pairs become edges, the detections they join become vertices.

    With ``gate_chi2`` pairs implausible under the uncertainties are left out too
    (``gate_pairs``). Vertex observations are (center_uv, depth) with sigma_uv and
    sigma_depth; nothing is copied by reference, so the problem never writes into the
    caller's arrays. ValueError if the pair arrays' lengths disagree.
    """
    i, j, distance, sigma_k = _pair_arrays(pairs)
    valid = valid_pair_mask(i, j, distance, sigma_k, len(detections))
    observed = observations(detections)
    sigma_uv = np.asarray(detections.sigma_uv, np.float64).reshape(-1)
    sigma_z = np.asarray(detections.sigma_depth, np.float64).reshape(-1)
    camera = backprojection(P)
    keep, at_observed = valid, None
    if gate_chi2 is not None and valid.any():
        variance = vertex_sigma(sigma_uv, sigma_z) ** 2
        plausible, at_valid = gate_pairs(
            camera, observed, variance, i[valid], j[valid], distance[valid], sigma_k[valid],
            gate_chi2,
        )  # fmt: skip
        keep = valid.copy()
        keep[valid] = plausible
        at_observed = at_valid.subset(plausible)
    i, j = i[keep], j[keep]
    paired = np.zeros(len(detections), dtype=bool)
    paired[i] = paired[j] = True
    index = np.flatnonzero(paired)
    vertex_of = np.cumsum(paired) - 1  # detection -> vertex index
    return PairGraph(
        camera=camera,
        detection_index=index,
        observed=observed[index],
        sigma_uv=sigma_uv[index],
        sigma_z=sigma_z[index],
        edge_i=vertex_of[i],
        edge_j=vertex_of[j],
        distance=distance[keep],
        sigma_k=sigma_k[keep],
        dropped_pairs=int((~valid).sum()),
        gated_pairs=int((valid & ~keep).sum()),
        at_observed=at_observed,
    )


@dataclass
class GraphProblem:
    """A Ceres problem, the parameter blocks that hold the vertices (in vertex order) and its
    residual terms as (cost, indices of the blocks it reads), in the order they were added.

    Nothing reads ``terms`` since ``evaluate`` goes through ``Problem::Evaluate``; it stays as
    the Python references that keep every cost (Python subclasses of pyceres' trampoline
    among them) alive as long as the problem that points at them."""

    problem: pyceres.Problem
    blocks: list[FloatArray]
    formulation: Formulation
    terms: list[tuple[pyceres.CostFunction, list[int]]]
    pair_cost: PairDistanceCost | None = None  # the vectorised formulation's one pair cost

    def vertices(self) -> FloatArray:
        """The current (V, 3) vertex values (a copy)."""
        return np.concatenate(self.blocks).reshape(-1, 3)

    def evaluate(self, vertices: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Weighted residuals (R,) and dense Jacobian (R, 3V) of all terms at ``vertices``,
        in the order they were added, as Ceres evaluates them for the solver
        (``Problem::Evaluate``; the blocks are restored afterwards).

        Not through pyceres' ``CostFunction.evaluate``: called in a loop after the service
        tests it aborted the process in 3 of 4 runs (``corrupted size vs. prev_size``, once
        after returning wrong residuals). Its wrapper of a Python cost keeps views of the
        caller's buffers between calls and decides to rebuild them by comparing the
        parameter pointer array's address with the first block's data, a suspect, not a
        proven, cause."""
        x = np.asarray(vertices, dtype=np.float64).reshape(-1)
        saved = [block.copy() for block in self.blocks]
        start = np.cumsum([0, *(block.size for block in self.blocks)])
        try:
            for b, block in enumerate(self.blocks):
                block[:] = x[start[b] : start[b + 1]]
            # the Jacobian first: a Python cost's first call must come with Jacobians
            crs = self.problem.evaluate_jacobian()
            residuals = np.asarray(self.problem.evaluate_residuals(), dtype=np.float64)
        finally:
            for block, old in zip(self.blocks, saved, strict=True):
                block[:] = old
        rows, cols, values = (np.asarray(a) for a in (crs.rows, crs.cols, crs.values))
        jacobian = np.zeros((crs.num_rows, crs.num_cols))
        row_of = np.repeat(np.arange(crs.num_rows), np.diff(rows))
        jacobian[row_of, cols] = values
        return residuals, jacobian


def build_problem(
    graph: PairGraph,
    formulation: Formulation = Formulation.VECTORISED,
    min_depth: float = 0.1,
    robust_scale: float | None = None,
    weighting: Weighting = Weighting.PAPER,
) -> GraphProblem:
    """The Ceres problem of ``graph``, started at the observations, with z >= ``min_depth``;
    with ``robust_scale`` each pair's residuals get a Cauchy loss that starts to discount a
    pair once it is off by about that many sigmas on every axis. ``weighting`` picks W.

    An observed depth below ``min_depth`` starts at the bound (the prior still pulls
    towards the observation).
    """
    start = graph.observed.copy()
    start[:, 2] = np.maximum(start[:, 2], min_depth)
    formulation = Formulation(formulation)
    power = Weighting(weighting).power
    terms: list[tuple[pyceres.CostFunction, list[int]]] = []
    pair_cost = None
    if formulation is Formulation.VECTORISED:
        blocks = [start.reshape(-1).copy()]
        n = graph.n_vertices
        if graph.n_edges:
            location = location_term(graph.observed, graph.sigma_uv, graph.sigma_z, power)
            pair_cost = PairDistanceCost(
                graph.camera, graph.edge_i, graph.edge_j, graph.distance, graph.sigma_k, [n],
                robust_scale, power, location,
            )  # fmt: skip
            if graph.at_observed is not None and np.array_equal(start, graph.observed):
                pair_cost.seed(start, graph.at_observed)  # the gate's evaluation
            terms.append((pair_cost, [0]))
        else:
            prior = location_prior(graph.observed, graph.sigma_uv, graph.sigma_z, power)
            terms.append((prior, [0]))
    else:
        blocks = [row.copy() for row in start]
        for k in range(graph.n_vertices):
            prior = location_prior(graph.observed[k], graph.sigma_uv[k], graph.sigma_z[k], power)
            terms.append((prior, [k]))
        for e in range(graph.n_edges):
            a, b = int(graph.edge_i[e]), int(graph.edge_j[e])
            cost = PairDistanceCost(
                graph.camera, [0], [1], graph.distance[e], graph.sigma_k[e : e + 1], [1, 1],
                robust_scale, power,
            )  # fmt: skip
            terms.append((cost, [a, b]))
    problem = pyceres.Problem()
    for cost, block_ids in terms:
        problem.add_residual_block(cost, None, [blocks[b] for b in block_ids])
    for block in blocks:  # z is every third entry
        for k in range(2, block.size, 3):
            problem.set_parameter_lower_bound(block, k, min_depth)
    return GraphProblem(problem, blocks, formulation, terms, pair_cost)


@dataclass(frozen=True)
class SolveResult:
    """What ``solve_problem`` returns: the vertices at the end and Ceres' report."""

    vertices: FloatArray  # (V, 3)
    converged: bool
    solution_usable: bool  # Ceres' own verdict (not FAILURE)
    iterations: int
    initial_cost: float  # e^T W e at the start (2x Ceres' 1/2-scaled cost)
    final_cost: float
    solve_time_s: float  # wall clock
    solve_cpu_s: float  # this thread's CPU time (less inflated by a busy machine)
    message: str


def solver_options(
    max_iterations: int,
    function_tolerance: float,
    gradient_tolerance: float,
    parameter_tolerance: float,
    linear_solver: pyceres.LinearSolverType = pyceres.LinearSolverType.DENSE_NORMAL_CHOLESKY,
) -> pyceres.SolverOptions:
    """Levenberg-Marquardt, single-threaded and silent, stopping as given (``RefineOptions``
    holds the defaults).

    With bounds, Ceres follows each trust-region step with a projected line search that
    evaluates the Jacobian a second time per iteration; the z >= min_depth bound is almost
    never active here, so that search is switched off (same optimum, ~40% less time).
    """
    options = pyceres.SolverOptions()
    options.linear_solver_type = linear_solver
    options.max_num_iterations = max_iterations
    options.function_tolerance = function_tolerance
    options.gradient_tolerance = gradient_tolerance
    options.parameter_tolerance = parameter_tolerance
    options.max_num_line_search_step_size_iterations = 0
    options.num_threads = 1
    options.minimizer_progress_to_stdout = False
    options.logging_type = pyceres.LoggingType.SILENT
    return options


def solve_problem(problem: GraphProblem, options: pyceres.SolverOptions) -> SolveResult:
    """Run Ceres on ``problem`` (its blocks are updated in place)."""
    summary = pyceres.SolverSummary()
    start, cpu = time.perf_counter(), time.thread_time()
    pyceres.solve(options, problem.problem, summary)
    elapsed, cpu = time.perf_counter() - start, time.thread_time() - cpu
    return SolveResult(
        vertices=problem.vertices(),
        converged=summary.termination_type == pyceres.TerminationType.CONVERGENCE,
        solution_usable=bool(summary.IsSolutionUsable()),
        iterations=int(summary.num_successful_steps + summary.num_unsuccessful_steps),
        initial_cost=2.0 * float(summary.initial_cost),
        final_cost=2.0 * float(summary.final_cost),
        solve_time_s=elapsed,
        solve_cpu_s=cpu,
        message=str(summary.message),
    )


def posterior_covariance(
    graph: PairGraph, vertices: FloatArray, pair_jacobian_blocks: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """Laplace covariance at ``vertices``: (J^T diag(1/sigma^2) J)^-1 of the raw residuals.

    Returns the per-vertex marginals (V, 3, 3) of (u, v, z) and of the 3D centre (x, y, z)
    (eq. 2 propagated to first order). ``pair_jacobian_blocks``: ``pair_jacobian`` (2, M, 3,
    3) at ``vertices`` if already at hand (``PairDistanceCost.pair_jacobian_at``). The
    location residuals' Jacobian is -I, so their part of the information is
    diag(1/sigma^2): the priors keep the matrix positive definite, so the inverse exists for
    any finite positive sigmas.
    """
    V, M = graph.n_vertices, graph.n_edges
    if pair_jacobian_blocks is None:
        ends = vertices[np.stack([graph.edge_i, graph.edge_j])]
        pair_jacobian_blocks = pair_jacobian(graph.camera, pair_geometry(graph.camera, ends))
    by_vertex = np.zeros((M, 3, V, 3))
    rows = np.arange(M)
    by_vertex[rows, :, graph.edge_i] = pair_jacobian_blocks[0]  # edges join distinct vertices
    by_vertex[rows, :, graph.edge_j] = pair_jacobian_blocks[1]
    J = by_vertex.reshape(3 * M, 3 * V)
    information = J.T @ (J / graph.sigma_k.reshape(-1, 1) ** 2)
    prior_variance = vertex_sigma(graph.sigma_uv, graph.sigma_z) ** 2
    information.reshape(-1)[:: 3 * V + 1] += 1.0 / prior_variance.reshape(-1)  # the diagonal
    full = np.linalg.inv(information)
    blocks = full.reshape(V, 3, V, 3)[np.arange(V), :, np.arange(V)]  # (V, 3, 3)
    marginal = 0.5 * (blocks + np.swapaxes(blocks, 1, 2))
    B = graph.camera.jacobian(vertices)  # eq. 2's d(x, y, z) / d(u, v, z)
    return marginal, B @ marginal @ np.swapaxes(B, 1, 2)
