"""The pair-graph refinement (paper section 3.6): Jacobians, optimum, covariance, bad input."""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest
from scipy.optimize import least_squares

from models.geometry import (
    alpha_to_rotation_y,
    backproject,
    center_to_bottom,
    pair_distance,
    project,
    rotation_y_to_alpha,
)
from models.pairs import match_pairs
from models.types import Calibration, Detections, PairConstraints, sigma_per_axis
from solver import (
    Formulation,
    RefineOptions,
    Weighting,
    backproject_jacobian,
    location_sigma,
    refine,
)
from solver.camera import backprojection
from solver.costs import PairDistanceCost, pair_residuals
from solver.problem import build_graph, build_problem

# KITTI 000000's P2, with a made-up skew so P[0, 1] is exercised too.
P2 = np.array(
    [
        [721.5377, 2.5, 609.5593, 44.85728],
        [0.0, 721.5377, 172.854, 0.2163791],
        [0.0, 0.0, 1.0, 0.002745884],
    ]
)
CALIB = Calibration(P2)
PLAIN = RefineOptions(gate_chi2=None, robust_scale=None)  # the paper's plain least squares
# run to the optimum: the defaults stop where further steps no longer matter (see below)
TIGHT = {"function_tolerance": 1e-12, "gradient_tolerance": 1e-14, "parameter_tolerance": 1e-12}


def _numeric_jacobian(f, x, h=1e-6):
    """Central differences of f: (n,) -> (m,) at x, as an (m, n) matrix."""
    x = np.asarray(x, dtype=np.float64)
    cols = []
    for k in range(x.size):
        e = np.zeros_like(x)
        e.flat[k] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def _detections(uvz, sigma_uv, sigma_z, height=1.5, rotation_y=None, rng=None):
    """Detections whose centres are eq. 2 of ``uvz`` (N, 3)."""
    uvz = np.asarray(uvz, dtype=np.float64).reshape(-1, 3)
    n = uvz.shape[0]
    rng = rng or np.random.default_rng(0)
    centre = backproject(P2, uvz[:, 0], uvz[:, 1], uvz[:, 2])
    h = np.full(n, height)
    ry = rng.uniform(-np.pi, np.pi, n) if rotation_y is None else np.asarray(rotation_y)
    s_uv, s_z = np.broadcast_to(sigma_uv, (n,)).copy(), np.broadcast_to(sigma_z, (n,)).copy()
    return Detections(
        cls=np.zeros(n, np.int64),
        score=np.linspace(0.9, 0.5, n),
        bbox=np.tile([100.0, 120.0, 180.0, 190.0], (n, 1)),
        dims=np.stack([h, np.full(n, 1.6), np.full(n, 3.9)], axis=1),
        location=center_to_bottom(centre, h),
        rotation_y=ry,
        alpha=rotation_y_to_alpha(ry, centre[:, 0], centre[:, 2]),
        center_uv=uvz[:, :2].copy(),
        depth=uvz[:, 2].copy(),
        sigma_depth=s_z,
        sigma_uv=s_uv,
        sigma_location=location_sigma(P2, uvz[:, 0], uvz[:, 1], uvz[:, 2], s_uv, s_z),
        refined=np.zeros(n, dtype=bool),
    )


def _scene(seed, n=8, pair_sigma=0.3, noise=True):
    """Cars 8-45 m ahead, paired by the circle rule; returns truth centres, detections, pairs."""
    rng = np.random.default_rng(seed)
    truth = np.stack(
        [rng.uniform(-12, 12, n), rng.uniform(0.7, 1.0, n), rng.uniform(8, 45, n)], axis=1
    )
    uv, z = project(P2, truth)[0], truth[:, 2]  # (project returns the depth P sees, not z)
    sigma_uv = rng.uniform(1.0, 3.0, n)
    sigma_z = 0.06 * z * rng.uniform(0.5, 1.5, n)
    sigma_z[: n // 3] *= 4.0  # badly observed (occluded-like) objects
    obs = np.concatenate([uv, z[:, None]], axis=1)
    if noise:
        obs += rng.normal(size=(n, 3)) * np.stack([sigma_uv, sigma_uv, sigma_z], axis=1)
    det = _detections(obs, sigma_uv, sigma_z, rng=rng)
    ij = match_pairs(uv, np.zeros(n))
    sigma_k = np.full(len(ij), pair_sigma)
    k = pair_distance(truth[ij[:, 0]], truth[ij[:, 1]])
    if noise:
        k = np.abs(k + rng.normal(size=k.shape) * sigma_k[:, None])
    return truth, det, PairConstraints(ij[:, 0], ij[:, 1], k, sigma_k)


def _objective(det, pairs, x, power=1):
    """e^T W e of paper section 3.6 with W = 1/sigma^power (1: the paper's), written
    independently of the solver's code."""
    s = x.reshape(-1, 3)
    c = backproject(P2, s[:, 0], s[:, 1], s[:, 2])
    k = pair_distance(c[pairs.i], c[pairs.j])
    e_pair = (pairs.distance - k) ** 2 / pairs.sigma[:, None] ** power
    obs = np.concatenate([det.center_uv, det.depth[:, None]], axis=1)
    sig = np.stack([det.sigma_uv, det.sigma_uv, det.sigma_depth], axis=1)
    return float(e_pair.sum() + ((obs - s) ** 2 / sig**power).sum())


def _same_bits(a, b):
    return np.asarray(a).tobytes() == np.asarray(b).tobytes()


def _assert_rows_identical(before, after, rows):
    for f in fields(Detections):
        x, y = getattr(before, f.name), getattr(after, f.name)
        assert _same_bits(np.asarray(x)[rows], np.asarray(y)[rows]), f.name


# --- Jacobians ----------------------------------------------------------------------------


def test_backproject_jacobian_matches_finite_differences():
    rng = np.random.default_rng(1)
    s = np.stack([rng.uniform(0, 1240, 6), rng.uniform(0, 375, 6), rng.uniform(2, 80, 6)], 1)
    J = backproject_jacobian(P2, s[:, 0], s[:, 1], s[:, 2])
    for n in range(6):
        num = _numeric_jacobian(lambda x: backproject(P2, x[0], x[1], x[2]), s[n])
        np.testing.assert_allclose(J[n], num, atol=1e-7)


def test_backprojection_forms_agree_with_eq_2_for_a_general_camera():
    """The solver's precomputed eq. 2 (skew, P22 != 1, P23 != 0, as P's of other cameras may
    be) gives backproject's centres and Jacobian, R(gamma) B for its rotation argument, and
    a second camera its own values although the last cameras are cached."""
    P = np.array([[700.0, 1.5, 600.0, 40.0], [0.0, 690.0, 180.0, -3.0], [0.0, 0.0, 1.02, 0.3]])
    rng = np.random.default_rng(5)
    s = np.stack([rng.uniform(0, 1240, 6), rng.uniform(0, 375, 6), rng.uniform(2, 80, 6)], 1)
    camera = backprojection(P)
    np.testing.assert_allclose(camera.centres(s), backproject(P, *s.T), rtol=1e-12)
    B = camera.jacobian(s)
    np.testing.assert_allclose(B, backproject_jacobian(P, *s.T), rtol=1e-12)
    for n in range(6):
        num = _numeric_jacobian(lambda x: backproject(P, x[0], x[1], x[2]), s[n])
        np.testing.assert_allclose(B[n], num, atol=1e-7)
    gamma = rng.uniform(-1.0, 1.0, 6)
    R = np.zeros((6, 3, 3))
    R[:, 0, 0] = R[:, 2, 2] = np.cos(gamma)
    R[:, 0, 2], R[:, 2, 0], R[:, 1, 1] = -np.sin(gamma), np.sin(gamma), 1.0
    rotation = np.stack([np.sin(gamma), np.ones(6), np.cos(gamma)], axis=1)
    np.testing.assert_allclose(camera.rotated_jacobian(s[None], rotation)[0], R @ B, atol=1e-12)
    assert backprojection(P.copy()) is camera
    assert not camera.jacobian_slope.flags.writeable
    other = backprojection(P2)
    np.testing.assert_allclose(other.centres(s), backproject(P2, *s.T), rtol=1e-12)


def test_location_sigma_is_the_closed_form_for_a_plain_pinhole():
    f, cx, cy = 700.0, 600.0, 180.0
    P = np.array([[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0.0]])
    u, v, z, su, sz = 900.0, 250.0, 20.0, 2.0, 1.5
    got = location_sigma(P, u, v, z, su, sz)[0]
    want_x = np.hypot(z * su / f, (u - cx) / f * sz)
    want_y = np.hypot(z * su / f, (v - cy) / f * sz)
    np.testing.assert_allclose(got, [want_x, want_y, sz], rtol=1e-12)


def test_pair_residuals_are_eq_3_minus_the_prediction():
    truth, det, pairs = _scene(2)
    s = np.concatenate([det.center_uv, det.depth[:, None]], axis=1)
    r, _ = pair_residuals(P2, s[pairs.i], s[pairs.j], pairs.distance, jacobian=False)
    c = det.center
    np.testing.assert_allclose(r, pairs.distance - pair_distance(c[pairs.i], c[pairs.j]))


def test_pair_jacobian_matches_finite_differences_including_gamma():
    rng = np.random.default_rng(3)
    m = 8
    si = np.stack([rng.uniform(50, 1200, m), rng.uniform(150, 260, m), rng.uniform(5, 60, m)], 1)
    sj = np.stack([rng.uniform(50, 1200, m), rng.uniform(150, 260, m), rng.uniform(5, 60, m)], 1)
    k = rng.uniform(0.5, 6.0, (m, 3))
    _, at = pair_residuals(P2, si, sj, k)
    assert at.jacobian is not None
    J_i, J_j = at.jacobian
    worst_without_gamma = 0.0
    for n in range(m):

        def res_i(x, n=n):
            return pair_residuals(P2, x[None], sj[n : n + 1], k[n : n + 1], False)[0][0]

        def res_j(x, n=n):
            return pair_residuals(P2, si[n : n + 1], x[None], k[n : n + 1], False)[0][0]

        num_i, num_j = _numeric_jacobian(res_i, si[n]), _numeric_jacobian(res_j, sj[n])
        np.testing.assert_allclose(J_i[n], num_i, atol=1e-7)
        np.testing.assert_allclose(J_j[n], num_j, atol=1e-7)
        # The same derivative with gamma held fixed: must differ, or the test proves nothing.
        ci = backproject(P2, *si[n])
        cj = backproject(P2, *sj[n])
        mid = 0.5 * (ci + cj)
        g = np.arctan(mid[0] / mid[2])
        R = np.array([[np.cos(g), 0, -np.sin(g)], [0, 1, 0], [np.sin(g), 0, np.cos(g)]])
        B = backproject_jacobian(P2, *si[n])[0]
        fixed_gamma = -np.sign(R @ (ci - cj))[:, None] * (R @ B)
        worst_without_gamma = max(worst_without_gamma, np.abs(fixed_gamma - num_i).max())
    assert worst_without_gamma > 1e-3


@pytest.mark.parametrize("formulation", list(Formulation))
def test_ceres_cost_jacobians_match_finite_differences(formulation):
    """Each Ceres term (Python pair cost and C++ prior, in either block layout) evaluated by
    Ceres: its Jacobian agrees with differences of its residuals, and the residuals square
    to the paper's objective."""
    _, det, pairs = _scene(4, n=6)
    gp = build_problem(build_graph(det, pairs, P2), formulation)
    x0 = gp.vertices().reshape(-1)
    r0, J = gp.evaluate(x0)
    num = _numeric_jacobian(lambda x: gp.evaluate(x)[0], x0, h=1e-5)
    np.testing.assert_allclose(J, num, atol=2e-6)
    assert np.abs(J).max() > 0.1
    assert np.sum(r0**2) == pytest.approx(_objective(det, pairs, x0), rel=1e-12)


@pytest.mark.parametrize("robust_scale", [None, 2.0])
def test_pair_cost_reuses_its_evaluation_only_at_the_same_point(robust_scale):
    """Ceres asks for the residuals at a trial step, then the Jacobian there: the cost keeps
    that point's geometry (and Cauchy factors) between the two calls, and a call at any other
    point recomputes them."""
    _, det, pairs = _scene(4, n=6)
    graph = build_graph(det, pairs, P2)

    def cost():
        return PairDistanceCost(
            P2, graph.edge_i, graph.edge_j, graph.distance, graph.sigma_k, [graph.n_vertices],
            robust_scale,
        )  # fmt: skip

    x1 = graph.observed.copy()
    x2 = x1 + np.random.default_rng(0).normal(size=x1.shape) * [2.0, 2.0, 0.5]
    kept = cost()
    for x, jacobian in ((x1, False), (x1, True), (x2, True), (x1, False), (x2, False)):
        r, J = kept.weighted(x, jacobian)
        r_new, J_new = cost().weighted(x, jacobian)
        np.testing.assert_array_equal(r, r_new)
        assert (J is None) == (J_new is None) == (not jacobian)
        if jacobian:
            np.testing.assert_array_equal(J, J_new)
    assert not np.allclose(kept.weighted(x1, False)[0], kept.weighted(x2, False)[0])


def test_the_gates_evaluation_seeds_the_solve_exactly():
    """The solve starts from the gate's geometry and Jacobian at the observations: the
    seeded cost's residuals and Jacobian there are bit-identical to a fresh evaluation, also
    when the gate leaves a pair out."""
    _, det, pairs = _scene(22, n=8)
    distance = pairs.distance.copy()
    distance[0, 0] += 8.0
    corrupted = PairConstraints(pairs.i, pairs.j, distance, pairs.sigma)
    graph = build_graph(det, corrupted, P2, gate_chi2=14.16)
    assert graph.gated_pairs == 1
    assert graph.at_observed is not None and graph.at_observed.jacobian is not None

    def cost():
        return PairDistanceCost(
            graph.camera, graph.edge_i, graph.edge_j, graph.distance, graph.sigma_k,
            [graph.n_vertices], 2.0,
        )  # fmt: skip

    seeded, fresh = cost(), cost()
    seeded.seed(graph.observed, graph.at_observed)
    for jacobian in (False, True):
        r, J = seeded.weighted(graph.observed, jacobian)
        r_new, J_new = fresh.weighted(graph.observed, jacobian)
        assert _same_bits(r, r_new) and _same_bits(J, J_new)
    problem = build_problem(graph, robust_scale=2.0)
    assert problem.pair_cost is not None and problem.pair_cost._point is not None


# --- The optimum ----------------------------------------------------------------------------


def test_refinement_moves_noisy_vertices_towards_the_truth():
    before, after, worst_before, worst_after = [], [], [], []
    for seed in range(12):
        truth, det, pairs = _scene(seed)
        out, summary = refine(det, pairs, CALIB)
        assert summary.usable and summary.converged, summary.message
        paired = np.unique(np.concatenate([pairs.i, pairs.j]))
        before.append(np.linalg.norm(det.center - truth, axis=1)[paired])
        after.append(np.linalg.norm(out.center - truth, axis=1)[paired])
        bad = paired[paired < len(det) // 3]  # the large-sigma_z ones
        worst_before.append(np.linalg.norm(det.center - truth, axis=1)[bad])
        worst_after.append(np.linalg.norm(out.center - truth, axis=1)[bad])
        assert summary.final_cost < summary.initial_cost
    assert np.mean(np.concatenate(after)) < 0.6 * np.mean(np.concatenate(before))
    assert np.mean(np.concatenate(worst_after)) < 0.5 * np.mean(np.concatenate(worst_before))


def test_exact_observations_stay_put():
    truth, det, pairs = _scene(5, noise=False)
    out, summary = refine(det, pairs, CALIB)
    assert summary.usable
    assert summary.final_cost < 1e-12
    np.testing.assert_allclose(out.center, truth, atol=1e-6)


@pytest.mark.parametrize(
    ("seed", "weighting"),
    [(6, Weighting.PAPER), (7, Weighting.PAPER), (8, Weighting.INVERSE_VARIANCE)],
)
def test_scipy_least_squares_reaches_the_same_optimum(seed, weighting):
    _, det, pairs = _scene(seed, n=10)
    out, summary = refine(det, pairs, CALIB, replace(PLAIN, weighting=weighting, **TIGHT))
    power = weighting.power
    paired = np.unique(np.concatenate([pairs.i, pairs.j]))
    assert paired.size == len(det)  # every car is in a pair here: x is all of them
    obs = np.concatenate([det.center_uv, det.depth[:, None]], axis=1).reshape(-1)

    def weighted(x):
        s = x.reshape(-1, 3)
        c = backproject(P2, s[:, 0], s[:, 1], s[:, 2])
        k = pair_distance(c[pairs.i], c[pairs.j])
        sig = np.stack([det.sigma_uv, det.sigma_uv, det.sigma_depth], axis=1).reshape(-1)
        e_pair = ((pairs.distance - k) / pairs.sigma[:, None] ** (power / 2)).reshape(-1)
        return np.concatenate([e_pair, (obs - x) / sig ** (power / 2)])

    lower = np.tile([-np.inf, -np.inf, 0.1], len(det))
    ref = least_squares(
        weighted, obs, bounds=(lower, np.inf), method="trf", x_scale="jac",
        ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=2000,
    )  # fmt: skip
    scipy_cost = float(np.sum(ref.fun**2))
    assert summary.usable, summary.message
    assert summary.final_cost == pytest.approx(scipy_cost, rel=1e-6)
    final = _objective(det, pairs, _vertices(out), power)
    assert summary.final_cost == pytest.approx(final, rel=1e-9)
    np.testing.assert_allclose(_vertices(out), ref.x, rtol=1e-5, atol=1e-4)


def _vertices(d):
    return np.concatenate([d.center_uv, d.depth[:, None]], axis=1).reshape(-1)


@pytest.mark.parametrize("options", [RefineOptions(), PLAIN], ids=["default", "plain"])
def test_default_tolerances_stop_at_a_negligible_fraction_of_sigma(options):
    """Ceres' default tolerances stop early, but where the rest of the way is far below what
    the network's own sigmas can tell apart."""
    for seed in range(30, 36):
        _, det, pairs = _scene(seed, n=10)
        out, summary = refine(det, pairs, CALIB, options)
        exact, _ = refine(det, pairs, CALIB, replace(options, **TIGHT))
        assert summary.usable
        assert np.all(np.abs(out.depth - exact.depth) < 0.01 * det.sigma_depth)
        assert np.all(np.abs(out.center_uv - exact.center_uv) < 0.01 * det.sigma_uv[:, None])


def test_formulations_agree():
    _, det, pairs = _scene(9, n=9)
    a, sa = refine(det, pairs, CALIB, RefineOptions(formulation=Formulation.VECTORISED))
    b, sb = refine(det, pairs, CALIB, RefineOptions(formulation="per_residual"))
    assert sa.usable and sb.usable
    np.testing.assert_allclose(a.location, b.location, atol=1e-8)
    np.testing.assert_allclose(a.sigma_location, b.sigma_location, rtol=1e-8)
    assert sa.final_cost == pytest.approx(sb.final_cost, rel=1e-10)


# --- What refine writes ---------------------------------------------------------------------


def test_refined_fields_are_consistent_and_inputs_untouched():
    truth, det, pairs = _scene(10, n=9)
    # one extra, far-away object of another class that pairs with nothing
    extra = _detections([[100.0, 200.0, 30.0]], 2.0, 3.0, rotation_y=[0.3])
    det = Detections(
        **{
            f.name: np.concatenate([getattr(det, f.name), getattr(extra, f.name)])
            for f in fields(Detections)
        }
    )
    det = replace(det, cls=np.r_[det.cls[:-1], 1])
    snapshot = {f.name: np.array(getattr(det, f.name), copy=True) for f in fields(Detections)}

    out, summary = refine(det, pairs, CALIB)
    assert summary.usable and summary.vertices == len(det) - 1 and summary.pairs == len(pairs)
    for name, arr in snapshot.items():  # the caller's arrays were not written to
        assert _same_bits(arr, getattr(det, name)), name
    _assert_rows_identical(det, out, [len(det) - 1])

    v = np.arange(len(det) - 1)
    assert out.refined[v].all() and not out.refined[-1]
    centre = backproject(P2, out.center_uv[v, 0], out.center_uv[v, 1], out.depth[v])
    np.testing.assert_allclose(out.location[v], center_to_bottom(centre, det.dims[v, 0]))
    np.testing.assert_allclose(out.center[v], centre)
    assert _same_bits(out.alpha, det.alpha)  # the local angle is what the network saw
    np.testing.assert_allclose(
        out.rotation_y[v], alpha_to_rotation_y(det.alpha[v], centre[:, 0], centre[:, 2])
    )
    for name in ("cls", "score", "bbox", "dims", "sigma_uv", "sigma_depth"):
        assert _same_bits(getattr(out, name), getattr(det, name)), name


def test_sigma_location_is_the_laplace_posterior():
    """sigma_location = sqrt diag(B (J^T diag(1/sigma^2) J)^-1 B^T), J from differences of an
    independent residual function."""
    _, det, pairs = _scene(11, n=7)
    out, summary = refine(det, pairs, CALIB)
    assert summary.usable
    x = _vertices(out)
    obs = _vertices(det)

    def raw(xv):
        s = xv.reshape(-1, 3)
        c = backproject(P2, s[:, 0], s[:, 1], s[:, 2])
        k = pair_distance(c[pairs.i], c[pairs.j])
        return np.concatenate([(pairs.distance - k).reshape(-1), obs - xv])

    J = _numeric_jacobian(raw, x)
    sig = np.concatenate(
        [
            np.repeat(pairs.sigma, 3),
            np.stack([det.sigma_uv, det.sigma_uv, det.sigma_depth], axis=1).reshape(-1),
        ]
    )
    cov = np.linalg.inv(J.T @ (J / sig[:, None] ** 2))
    for n in range(len(det)):
        B = _numeric_jacobian(lambda s: backproject(P2, *s), x[3 * n : 3 * n + 3])
        want = np.sqrt(np.diag(B @ cov[3 * n : 3 * n + 3, 3 * n : 3 * n + 3] @ B.T))
        np.testing.assert_allclose(out.sigma_location[n], want, rtol=1e-5)


def test_a_good_neighbour_tightens_a_badly_observed_depth():
    truth = np.array([[-2.0, 0.8, 20.0], [2.0, 0.8, 22.0]])
    uv, z = project(P2, truth)[0], truth[:, 2]
    obs = np.concatenate([uv, z[:, None]], axis=1)
    obs[1, 2] += 4.0  # the occluded one is 4 m off and says so
    det = _detections(obs, [1.0, 1.0], [0.3, 6.0])
    k = pair_distance(truth[:1], truth[1:])
    out, summary = refine(det, PairConstraints(np.r_[0], np.r_[1], k, np.r_[0.1]), CALIB)
    assert summary.usable
    assert abs(out.depth[1] - 22.0) < 1.0  # pulled most of the way back
    assert out.sigma_location[1, 2] < 0.2 * det.sigma_location[1, 2]
    # an uninformative pair leaves the posterior at the prior
    vague = PairConstraints(np.r_[0], np.r_[1], k, np.r_[1e8])
    out2, _ = refine(det, vague, CALIB)
    np.testing.assert_allclose(out2.sigma_location, det.sigma_location, rtol=1e-4)
    np.testing.assert_allclose(out2.depth, det.depth, atol=1e-3)


# --- Degenerate input -----------------------------------------------------------------------


def test_no_detections():
    out, summary = refine(Detections.empty(), PairConstraints.empty(), CALIB)
    assert out is not None and len(out) == 0
    assert not summary.attempted and not summary.usable and summary.vertices == 0


def test_one_detection_and_all_unpaired():
    _, det, _ = _scene(12, n=5)
    for d in (det.select(np.r_[0]), det):
        out, summary = refine(d, PairConstraints.empty(), CALIB)
        assert out is d and not summary.attempted and "no usable pairs" in summary.message
        _assert_rows_identical(d, out, np.arange(len(d)))


def test_duplicate_centres():
    det = _detections([[600.0, 200.0, 20.0]] * 2 + [[800.0, 200.0, 25.0]], 2.0, 1.0)
    k = np.array([[1.0, 0.2, 1.5], [3.0, 0.1, 5.0]])
    out, summary = refine(det, PairConstraints(np.r_[0, 0], np.r_[1, 2], k, np.r_[0.5, 0.5]), CALIB)
    assert summary.attempted
    assert np.all(np.isfinite(out.location)) and np.all(out.depth > 0)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_vertex_input_returns_the_input(bad):
    _, det, pairs = _scene(13, n=6)
    for name in ("depth", "sigma_depth", "sigma_uv"):
        arr = np.array(getattr(det, name), copy=True)
        arr[pairs.i[0]] = bad
        d = replace(det, **{name: arr})
        out, summary = refine(d, pairs, CALIB)
        assert out is d and summary.attempted is False and not summary.usable
        assert str(int(pairs.i[0])) in summary.message
    uv = det.center_uv.copy()
    uv[pairs.j[0], 1] = bad
    out, summary = refine(replace(det, center_uv=uv), pairs, CALIB)
    assert not summary.usable


def test_non_positive_depth_or_sigma_returns_the_input():
    _, det, pairs = _scene(14, n=6)
    for name, value in (("depth", 0.0), ("depth", -3.0), ("sigma_depth", 0.0), ("sigma_uv", -1)):
        arr = np.array(getattr(det, name), copy=True)
        arr[pairs.i[0]] = value
        d = replace(det, **{name: arr})
        out, summary = refine(d, pairs, CALIB)
        assert out is d and not summary.usable


def test_invalid_pairs_are_dropped_and_counted():
    _, det, pairs = _scene(15, n=7)
    m = len(pairs)
    bad_i = np.r_[0, 1, 2, 3, 3, 99, -1]
    bad_j = np.r_[1, 2, 3, 4, 3, 0, 2]
    bad_d = np.array(
        [[np.nan, 1, 1], [1, np.inf, 1], [1, 1, 1], [1, 1, 1], [1, 1, 1]] + [[1] * 3] * 2
    )
    bad_s = np.r_[0.5, 0.5, np.nan, 0.0, 0.5, 0.5, 0.5]  # rows 2, 3: sigma; 4: i == j; 5, 6: range
    polluted = PairConstraints(
        np.r_[pairs.i, bad_i], np.r_[pairs.j, bad_j], np.r_[pairs.distance, bad_d],
        np.r_[pairs.sigma, bad_s],
    )  # fmt: skip
    out, summary = refine(det, polluted, CALIB)
    clean, clean_summary = refine(det, pairs, CALIB)
    assert summary.usable and summary.pairs == m and summary.dropped_pairs == 7
    np.testing.assert_array_equal(out.location, clean.location)
    only_bad, s2 = refine(det, PairConstraints(bad_i, bad_j, bad_d, bad_s), CALIB)
    assert only_bad is det and s2.dropped_pairs == 7 and not s2.attempted


def test_mismatched_pair_arrays_do_not_raise():
    _, det, pairs = _scene(16, n=5)
    broken = PairConstraints(pairs.i, pairs.j[:-1], pairs.distance, pairs.sigma)
    out, summary = refine(det, broken, CALIB)
    assert out is det and not summary.usable and "disagree" in summary.message


def test_depth_near_zero_stays_positive():
    det = _detections([[600.0, 200.0, 1e-6], [650.0, 210.0, 4.0], [900.0, 200.0, 8.0]], 2.0, 0.5)
    pairs = PairConstraints(
        np.r_[0, 1], np.r_[1, 2], np.array([[0.5, 0.1, 3.0]] * 2), np.r_[1, 1.0]
    )
    options = RefineOptions(min_depth=0.1)
    out, summary = refine(det, pairs, CALIB, options)
    assert summary.usable, summary.message
    assert np.all(out.depth >= 0.1 - 1e-12) and np.all(np.isfinite(out.sigma_location))


def test_an_absurd_jump_is_refused():
    det = _detections([[600.0, 200.0, 20.0], [700.0, 200.0, 21.0]], 1.0, 0.5)
    absurd = PairConstraints(np.r_[0], np.r_[1], np.array([[0.5, 0.1, 300.0]]), np.r_[1e-6])
    out, summary = refine(det, absurd, CALIB, PLAIN)
    assert summary.attempted and not summary.usable and "jumps" in summary.message
    assert out is det


def test_cauchy_folding_matches_the_loss_and_its_gradient():
    """The per-edge Cauchy residuals square to rho(s); their Jacobian (Ceres' corrector form)
    gives the exact gradient of the robust cost and rho' J^T J across each edge's residual."""
    _, det, pairs = _scene(21, n=6)
    graph = build_graph(det, pairs, P2)
    robust = PairDistanceCost(
        P2, graph.edge_i, graph.edge_j, graph.distance, graph.sigma_k, [graph.n_vertices], 2.0
    )
    plain = PairDistanceCost(
        P2, graph.edge_i, graph.edge_j, graph.distance, graph.sigma_k, [graph.n_vertices]
    )
    x = graph.observed + np.random.default_rng(0).normal(0, [3.0, 3.0, 2.0], graph.observed.shape)
    r_plain, J_plain = plain.weighted(x, True)
    r_rob, J = robust.weighted(x, True)
    s = (r_plain.reshape(-1, 3) ** 2).sum(axis=1)
    c2 = 4.0 * graph.sigma_k.sum(axis=1)
    np.testing.assert_allclose((r_rob.reshape(-1, 3) ** 2).sum(axis=1), c2 * np.log1p(s / c2))
    assert np.any(s / c2 > 1.0)  # some edges are well inside the robust regime

    def cost(flat):
        return 0.5 * np.sum(robust.weighted(flat.reshape(-1, 3), False)[0] ** 2)

    eps, flat = 1e-6, x.reshape(-1)
    numeric = np.array(
        [(cost(flat + eps * e) - cost(flat - eps * e)) / (2 * eps) for e in np.eye(flat.size)]
    )
    np.testing.assert_allclose(J.T @ r_rob, numeric, rtol=1e-5, atol=1e-6)
    # across an edge's residual the curvature is rho'(s) times the plain one
    e = int(np.argmax(s / c2))
    rows = slice(3 * e, 3 * e + 3)
    r_e = r_plain[rows]
    across = np.cross(r_e, [0.0, 0.0, 1.0])
    rho1 = 1.0 / (1.0 + s[e] / c2[e])
    np.testing.assert_allclose(across @ J[rows], np.sqrt(rho1) * (across @ J_plain[rows]))
    # inverse-variance weights: the same 2-sigma-per-axis scale, s = 4 * 3 per edge
    robust_iv = PairDistanceCost(
        P2, graph.edge_i, graph.edge_j, graph.distance, graph.sigma_k, [graph.n_vertices], 2.0, 2
    )
    np.testing.assert_allclose(robust_iv.cauchy_c2, 12.0)


def test_one_corrupted_pair_leaves_the_other_objects_in_place():
    """A pair whose k~ is 8 m off sideways must not drag the objects: with gating (and the
    robust loss) the result is the graph without that pair; plain least squares is dragged,
    and the robust loss alone limits the damage."""
    _, det, pairs = _scene(22, n=8)
    rest = np.arange(1, len(pairs))
    without = PairConstraints(pairs.i[rest], pairs.j[rest], pairs.distance[rest], pairs.sigma[rest])
    reference, _ = refine(det, without, CALIB)
    distance = pairs.distance.copy()
    distance[0, 0] += 8.0
    corrupted = PairConstraints(pairs.i, pairs.j, distance, pairs.sigma)
    out, summary = refine(det, corrupted, CALIB)
    assert summary.usable and summary.gated_pairs == 1
    np.testing.assert_allclose(out.location, reference.location, atol=1e-9)
    dragged, _ = refine(det, corrupted, CALIB, PLAIN)
    robust_only, _ = refine(det, corrupted, CALIB, replace(PLAIN, robust_scale=2.0))
    plain_ref, _ = refine(det, without, CALIB, PLAIN)
    dragged_shift = np.linalg.norm(dragged.location - plain_ref.location, axis=1).max()
    robust_shift = np.linalg.norm(robust_only.location - plain_ref.location, axis=1).max()
    assert dragged_shift > 1.0
    assert robust_shift < 0.5 * dragged_shift


def test_sigma_per_axis_weights_each_axis():
    """A pair that disagrees with the depths along its z axis moves them when its sigma^k is
    one scalar, and leaves them when its z sigma says k_z is vague."""
    det = _detections([[500.0, 200.0, 20.0], [700.0, 200.0, 20.0]], 1.0, 1.0)
    k = pair_distance(
        backproject(P2, det.center_uv[:1, 0], det.center_uv[:1, 1], det.depth[:1]),
        backproject(P2, det.center_uv[1:, 0], det.center_uv[1:, 1], det.depth[1:]),
    ) + np.array([[0.0, 0.0, 4.0]])
    per_axis = PairConstraints(np.r_[0], np.r_[1], k, np.array([[0.05, 0.05, 1e3]]))
    scalar = PairConstraints(np.r_[0], np.r_[1], k, np.r_[0.05])
    out, summary = refine(det, per_axis, CALIB, PLAIN)
    both, _ = refine(det, scalar, CALIB, PLAIN)
    assert summary.usable
    np.testing.assert_allclose(out.depth, det.depth, atol=0.05)
    assert abs(np.diff(both.depth)[0]) > 1.0


def test_pair_sigma_factor_discounts_the_pairs_as_wider_sigma_k_would():
    _, det, pairs = _scene(11, n=10)
    wider = replace(pairs, sigma=pairs.sigma * 3.0)
    discounted, _ = refine(det, pairs, CALIB, replace(PLAIN, pair_sigma_factor=3.0))
    reference, _ = refine(det, wider, CALIB, PLAIN)
    np.testing.assert_allclose(_vertices(discounted), _vertices(reference), rtol=1e-9, atol=1e-9)
    full, _ = refine(det, pairs, CALIB, PLAIN)
    moved = [np.abs(out.depth - det.depth).sum() for out in (full, discounted)]
    assert moved[1] < moved[0]  # a discounted pair head pulls the depths less
    for bad in (0.0, -1.0, float("nan"), float("inf"), (1.0, 2.0), (1.0, 0.0, 1.0), "x", None):
        with pytest.raises(ValueError, match="pair_sigma_factor"):
            RefineOptions(pair_sigma_factor=bad)  # type: ignore[arg-type]


def test_pair_sigma_factor_per_axis_widens_only_its_axis():
    _, det, pairs = _scene(12, n=10)
    per_axis = np.array([1.0, 5.0, 2.0])
    wider = replace(pairs, sigma=sigma_per_axis(pairs.sigma, len(pairs)) * per_axis)
    discounted, _ = refine(det, pairs, CALIB, replace(PLAIN, pair_sigma_factor=(1.0, 5.0, 2.0)))
    reference, _ = refine(det, wider, CALIB, PLAIN)
    np.testing.assert_allclose(_vertices(discounted), _vertices(reference), rtol=1e-9, atol=1e-9)
    assert RefineOptions(pair_sigma_factor=3.0).pair_sigma_factor == (3.0, 3.0, 3.0)
