"""Pose graph description: eq. 19 Σ (vs. Monte Carlo), flooring, GTSAM factors."""

from __future__ import annotations

import gtsam
import numpy as np

from wsr_gtsam.config import AdjustConfig
from wsr_gtsam.core.ekf import ekf_predict
from wsr_gtsam.core.graph import (
    BetweenEdge,
    LoopEdge,
    PoseGraph,
    X,
    between_factor,
    eq19_covariance,
    floor_covariance,
    loop_error,
    loop_factor,
    odometry_model_covariance,
    to_gtsam,
)
from wsr_gtsam.core.model import relative_pose, wrap
from wsr_gtsam.core.plain import paper_cost


def test_eq19_matches_monte_carlo_relative_pose_covariance() -> None:
    """Between two keyframes with only predictions (no odometry update), eq. 19 is the
    covariance of the relative pose; check it against sampling the input noise."""
    Q = np.diag([1e-3, 2e-3])
    dt, steps = 0.05, 30
    u = np.array([0.2, 0.6])  # an arc
    xa = np.array([0.3, -0.2, 0.7])
    Pa = np.diag([2e-4, 1e-4, 5e-4])
    x, P = xa.copy(), Pa.copy()
    for _ in range(steps):
        x, P = ekf_predict(x, P, u, dt, Q)
    d, sigma, floored = eq19_covariance(xa, x, Pa, P, 1e-12)
    assert not floored
    rng = np.random.default_rng(0)
    n = 40_000
    s = rng.multivariate_normal(xa, Pa, n)
    start = s.copy()
    for _ in range(steps):
        nv = rng.multivariate_normal(np.zeros(2), Q, n)
        v, w = u[0] + nv[:, 0], u[1] + nv[:, 1]
        s = np.column_stack(
            [
                s[:, 0] + v * dt * np.cos(s[:, 2]),
                s[:, 1] + v * dt * np.sin(s[:, 2]),
                s[:, 2] + w * dt,
            ]
        )
    c, sn = np.cos(start[:, 2]), np.sin(start[:, 2])
    dx, dy = s[:, 0] - start[:, 0], s[:, 1] - start[:, 1]
    dd = np.column_stack([c * dx + sn * dy, -sn * dx + c * dy, s[:, 2] - start[:, 2]])
    mc = np.cov(dd.T)
    assert np.allclose(dd.mean(axis=0), d, atol=3e-3)
    assert np.linalg.norm(sigma - mc) / np.linalg.norm(mc) < 0.05
    assert np.allclose(np.diag(sigma), np.diag(mc), rtol=0.05)


def test_floor_covariance_symmetrises_and_counts() -> None:
    S = np.array([[1e-4, 2e-4, 0], [0, -1e-5, 0], [0, 0, 1e-4]])
    F, floored = floor_covariance(S, 1e-9)
    assert floored
    assert np.allclose(F, F.T)
    assert np.min(np.linalg.eigvalsh(F)) >= 1e-9 * (1 - 1e-9)
    G, floored2 = floor_covariance(np.eye(3) * 1e-3, 1e-9)
    assert not floored2 and np.allclose(G, np.eye(3) * 1e-3)


def test_odometry_model_grows_with_distance_and_turn() -> None:
    cfg = AdjustConfig()
    a = odometry_model_covariance(np.array([0.05, 0.0, 0.0]), cfg)
    b = odometry_model_covariance(np.array([0.10, 0.0, 0.0]), cfg)
    c = odometry_model_covariance(np.array([0.0, 0.0, 0.1]), cfg)
    assert np.isclose(b[0, 0] - cfg.odometry_floor, 2 * (a[0, 0] - cfg.odometry_floor))
    assert c[2, 2] > a[2, 2] > 0
    assert np.all(np.linalg.eigvalsh(c) > 0)


def test_between_factor_cost_equals_paper_term_to_first_order() -> None:
    """GTSAM's error is Log(d⁻¹·g) with Σ mapped by M = diag(R(d_θ)ᵀ, 1); the paper's is the
    vector g − d. For small residuals the two quadratic forms agree to second order."""
    xa, xb = np.array([0.1, 0.2, 0.3]), np.array([0.4, 0.1, 1.2])
    d = relative_pose(xa, xb) + np.array([1e-3, -2e-3, 1.5e-3])
    sigma = np.array([[4e-4, 1e-4, 0], [1e-4, 2e-4, 3e-5], [0, 3e-5, 1e-4]])
    f = between_factor(BetweenEdge(0, 1, d, sigma))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2(*xa))
    v.insert(X(1), gtsam.Pose2(*xb))
    r = relative_pose(xa, xb) - d
    paper = float(r @ np.linalg.solve(sigma, r))
    assert np.isclose(2 * f.error(v), paper, rtol=5e-3)


def _retract(p: np.ndarray, xi: np.ndarray) -> np.ndarray:
    q = gtsam.Pose2(*p).retract(xi)
    return np.array([q.x(), q.y(), q.theta()])


def test_loop_factor_error_and_jacobians_against_finite_differences() -> None:
    r = np.array([0.01, -0.02, 0.262])
    S = np.diag([0.01, 0.02, 0.03])
    f = loop_factor(LoopEdge(0, 1, r, S))
    xs, xe = np.array([0.2, 0.1, 3.0]), np.array([0.25, 0.05, -2.9])  # across the seam
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2(*xs))
    v.insert(X(1), gtsam.Pose2(*xe))
    e = loop_error(xs, xe, r)
    assert np.allclose(e, [0.05 - 0.01, -0.05 + 0.02, wrap(-2.9 - 3.0 - 0.262)])
    assert np.isclose(2 * f.error(v), e @ np.linalg.solve(S, e))
    lin = f.linearize(v)
    A, b = lin.jacobian()
    assert np.allclose(b, -_whitener(S) @ e, atol=1e-12)  # b = −W·e, WᵀW = S⁻¹
    eps = 1e-6
    num = np.zeros((3, 6))
    for j, p in enumerate((xs, xe)):
        for i in range(3):
            xi = np.zeros(3)
            xi[i] = eps
            pp, pm = _retract(p, xi), _retract(p, -xi)
            ep = loop_error(pp, xe, r) if j == 0 else loop_error(xs, pp, r)
            em = loop_error(pm, xe, r) if j == 0 else loop_error(xs, pm, r)
            num[:, 3 * j + i] = (ep - em) / (2 * eps)
    # compare unwhitened: A = W·H with W the whitening of S (any square root)
    H = np.linalg.solve(_whitener(S), A)
    assert np.allclose(H, num, atol=1e-6)


def _whitener(S: np.ndarray) -> np.ndarray:
    noise = gtsam.noiseModel.Gaussian.Covariance(S)
    return np.asarray(noise.R())


def test_to_gtsam_total_error_is_half_paper_cost_near_minimum() -> None:
    g = PoseGraph(prior_mean=np.zeros(3), prior_cov=np.eye(3) * 1e-6)
    poses = np.array([[0, 0, 0], [0.5, 0.0, 0.1], [1.0, 0.05, 0.2]])
    g.initial = list(poses)
    sig = np.diag([1e-4, 1e-4, 1e-4])
    for a in range(2):
        d = relative_pose(poses[a], poses[a + 1]) + 1e-3
        g.between.append(BetweenEdge(a, a + 1, d, sig))
    g.loops.append(LoopEdge(0, 2, np.zeros(3), np.eye(3) * 10.0))
    fg, vals = to_gtsam(g)
    assert fg.size() == 5  # prior, two between factors, the loop term's built-in pair
    assert np.isclose(2 * fg.error(vals), paper_cost(g, poses), rtol=1e-2)
