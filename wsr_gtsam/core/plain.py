"""The paper's plain solver: cost J of eq. 16 with its own g functions (eq. 17–18),
minimised by dense Gauss–Newton in numpy. No sparsity, no GTSAM: the reference
the benchmarks compare against. Correct, not fast (O((3N)³) per iteration).

Residuals (headings wrapped):
* prior: ``x0 − x̂0`` with covariance K,
* between ``a → b``: ``g(x_a, x_b) − d`` (eq. 17, vector difference) with Σ,
* loop ``(s, e)``: ``g(x_s, x_e) − r`` (eq. 18, world-frame difference) with S.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wsr_gtsam.core.geometry import rot, wrap, wrap_angle
from wsr_gtsam.core.graph import PoseGraph, loop_error
from wsr_gtsam.core.model import relative_pose_jacobians
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.types import FloatArray


@dataclass(frozen=True)
class PlainResult:
    """Minimiser of J: poses (N, 3), covariances (N, 3, 3) from the GN Hessian, J, iterations."""

    poses: FloatArray
    covariances: FloatArray
    cost: float
    iterations: int
    converged: bool


def _between_residual(xa: FloatArray, xb: FloatArray, d: FloatArray) -> FloatArray:
    c, s = np.cos(xa[2]), np.sin(xa[2])
    dx, dy = xb[0] - xa[0], xb[1] - xa[1]
    return np.array([c * dx + s * dy - d[0], -s * dx + c * dy - d[1], wrap(xb[2] - xa[2] - d[2])])


def paper_cost(graph: PoseGraph, poses: FloatArray) -> float:
    """J of eq. 16 at ``poses`` (N, 3)."""
    x = np.asarray(poses, dtype=float).reshape(-1, 3)
    r0 = x[0] - graph.prior_mean
    r0[2] = wrap(float(r0[2]))
    J = float(r0 @ np.linalg.solve(graph.prior_cov, r0))
    for e in graph.between:
        r = _between_residual(x[e.a], x[e.b], e.d)
        J += float(r @ np.linalg.solve(e.sigma, r))
    for lp in graph.loops:
        r = loop_error(x[lp.s], x[lp.e], lp.r)
        J += float(r @ np.linalg.solve(lp.S, r))
    return J


def solve_plain(
    graph: PoseGraph,
    initial: FloatArray | None = None,
    *,
    max_iterations: int = 50,
    tol: float = 1e-12,
) -> PlainResult:
    """Dense Gauss–Newton on J (eq. 16) from ``initial`` (default: the EKF estimates)."""
    n = graph.n
    if n == 0:
        raise EstimationError("pose graph is empty: no keyframes")
    x = (graph.initial_array() if initial is None else np.array(initial, float)).reshape(-1, 3)
    infos_b = [np.asarray(np.linalg.inv(e.sigma), dtype=np.float64) for e in graph.between]
    infos_l = [np.asarray(np.linalg.inv(lp.S), dtype=np.float64) for lp in graph.loops]
    K_inv = np.linalg.inv(graph.prior_cov)
    H = np.zeros((3 * n, 3 * n))
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):  # noqa: B007 - `it` reported after the loop
        H[:] = 0.0
        b = np.zeros(3 * n)
        r0 = x[0] - graph.prior_mean
        r0[2] = wrap(float(r0[2]))
        H[0:3, 0:3] += K_inv
        b[0:3] += K_inv @ r0
        for e, Wt in zip(graph.between, infos_b, strict=True):
            r = _between_residual(x[e.a], x[e.b], e.d)
            Ga, Gb = relative_pose_jacobians(x[e.a], x[e.b])
            _accumulate(H, b, e.a, e.b, Ga, Gb, Wt, r)
        for lp, Wt in zip(graph.loops, infos_l, strict=True):
            r = loop_error(x[lp.s], x[lp.e], lp.r)
            _accumulate(H, b, lp.s, lp.e, -np.eye(3), np.eye(3), Wt, r)
        dx = np.linalg.solve(H, -b)
        x = x + dx.reshape(-1, 3)
        x[:, 2] = wrap_angle(x[:, 2])
        if np.max(np.abs(dx)) < tol:
            converged = True
            break
    cov_full = np.linalg.inv(H)
    # report in GTSAM's Pose2-tangent convention (x, y in the pose's body frame), like LM/iSAM2
    covs = np.zeros((n, 3, 3))
    for k in range(n):
        M = np.eye(3)
        M[:2, :2] = rot(float(x[k, 2])).T
        covs[k] = M @ cov_full[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] @ M.T
    return PlainResult(x, covs, paper_cost(graph, x), it, converged)


def _accumulate(
    H: FloatArray,
    b: FloatArray,
    i: int,
    j: int,
    Ji: FloatArray,
    Jj: FloatArray,
    W: FloatArray,
    r: FloatArray,
) -> None:
    """Add one two-pose term's JᵀWJ and JᵀWr into the dense normal equations."""
    si, sj = slice(3 * i, 3 * i + 3), slice(3 * j, 3 * j + 3)
    H[si, si] += Ji.T @ W @ Ji
    H[sj, sj] += Jj.T @ W @ Jj
    H[si, sj] += Ji.T @ W @ Jj
    H[sj, si] += Jj.T @ W @ Ji
    b[si] += Ji.T @ W @ r
    b[sj] += Jj.T @ W @ r
