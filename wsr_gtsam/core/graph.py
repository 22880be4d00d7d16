"""The one shared pose-graph description (eq. 16–19) and its GTSAM factors.

A ``PoseGraph`` holds plain numbers: the prior on x0 (covariance K), between
edges ``a → b`` with ``d = g(x̂_a, x̂_b)`` (eq. 17, = ``Pose2.between``) and their
covariance Σ, and loop edges ``(s, e)`` with offset r and covariance S. Every
solver (iSAM2, LM, the plain numpy one) reads this same description.

Σ is stored as the paper defines it: the covariance of the *vector* d. GTSAM's
``BetweenFactorPose2`` measures its error in the tangent space at d
(``Log(d⁻¹ · g)``), whose first-order relation to a vector perturbation of d is
``M = diag(R(d_θ)ᵀ, 1)``; the GTSAM noise model therefore gets ``M Σ Mᵀ``.
To first order the two costs agree; they differ only at second order in the
residuals (SE(2) logarithm vs. vector difference).

The loop factor's error is exactly ``g(x_s, x_e) − r`` of eq. 16/18: the
world-frame difference, with the heading part taken as
``wrap(θ_e − θ_s − r_θ)`` (equal to ``wrap(θ_e − θ_s) − r_θ`` wherever that
lies in (−π, π], and continuous where it would not). In its general form (any S,
any r) it is a Python ``CustomFactor``, which costs a Python callback per
linearisation. Where S is diagonal and r has no translation part (the ``default``
preset: r = 0, S = diag(σ_x², σ_y², σ_θ²)) the same cost is an exact sum of two
built-in factors (``loop_factors``):

* ``FrobeniusBetweenFactorPose2(x_s, x_e, I)``: its error is the 9-vector
  ``vec(T_e − T_s)`` of the 3×3 homogeneous matrices, whose entries 6, 7 are
  ``t_e − t_s``, the world-frame translation difference. A diagonal noise model
  with precisions ``1/σ_x², 1/σ_y²`` there and 0 on the other seven entries keeps
  exactly ``½ (Δx²/σ_x² + Δy²/σ_y²)``.
* ``BetweenFactorPose2(x_s, x_e, Pose2(0, 0, r_θ))`` with precisions
  ``(0, 0, 1/σ_θ²)``: the heading entry of ``Log(Pose2(0, 0, r_θ)⁻¹ · x_s⁻¹ x_e)``
  is ``wrap(θ_e − θ_s − r_θ)``, so it keeps ``½ wrap(θ_e − θ_s − r_θ)²/σ_θ²``.

Summed, the cost is ``½ eᵀ S⁻¹ e`` with ``e = g(x_s, x_e) − r`` — equal, not just to
first order. Their Jacobians with respect to the Pose2 retraction on the kept rows
are ``∓diag(R(θ), 1)`` as the ``CustomFactor``'s, so the linearised systems (and
the LM/iSAM2 steps) are the same too; the zero-precision rows add nothing. The
``paper`` preset keeps the ``CustomFactor`` (``adjust.loop_factor = "custom"``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np

from wsr_gtsam.config.schema import AdjustConfig
from wsr_gtsam.core.model import compose_jacobians, relative_pose, rot, world_difference, wrap
from wsr_gtsam.types import FloatArray


def X(k: int) -> int:  # noqa: N802 - GTSAM convention
    """GTSAM key of keyframe ``k`` (symbol ``x``)."""
    return int(gtsam.symbol("x", k))


# --------------------------------------------------------------------------- covariances


def floor_covariance(S: FloatArray, floor: float) -> tuple[FloatArray, bool]:
    """Symmetrise ``S`` and raise eigenvalues below ``floor``; True if it had to."""
    Ss = 0.5 * (S + S.T)
    w, V = np.linalg.eigh(Ss)
    if np.all(w >= floor):
        return Ss, False
    w = np.maximum(w, floor)
    return (V * w) @ V.T, True


def eq19_covariance(
    xa: FloatArray, xb: FloatArray, Pa: FloatArray, Pb: FloatArray, floor: float
) -> tuple[FloatArray, FloatArray, bool]:
    """``d = g(x̂_a, x̂_b)`` and ``Σ = J_d⁻¹ (P_b − J_x P_a J_xᵀ) J_d⁻ᵀ`` (eq. 19).

    Returns (d, Σ, floored): Σ symmetrised and eigenvalue-floored when it is not
    positive definite (``floored`` says so, for the statistics).
    """
    d = relative_pose(xa, xb)
    Jx, Jd = compose_jacobians(xa, d)
    Jd_inv = Jd.T  # J_d is a rotation
    S = Jd_inv @ (Pb - Jx @ Pa @ Jx.T) @ Jd_inv.T
    S, floored = floor_covariance(S, floor)
    return d, S, floored


def odometry_model_covariance(d: FloatArray, config: AdjustConfig) -> FloatArray:
    """Σ of a relative pose d from the odometry error model (``default``; see config).

    σ_x² = σ_y² = a²·Δs + e²·|Δφ|, σ_θ² = b²·Δs + c²·|Δφ| with Δs = |d_xy| (m),
    Δφ = d_θ (rad), plus ``odometry_floor`` on each variance.
    """
    ds = float(np.hypot(d[0], d[1]))
    dphi = abs(float(d[2]))
    f = config.odometry_floor
    vxy = config.sigma_xy_per_sqrt_m**2 * ds + config.sigma_xy_per_sqrt_rad**2 * dphi
    vth = config.sigma_theta_per_sqrt_m**2 * ds + config.sigma_theta_per_sqrt_rad**2 * dphi
    return np.diag([vxy + f, vxy + f, vth + f])


def tangent_covariance(d: FloatArray, sigma: FloatArray) -> FloatArray:
    """Σ of the vector d → covariance of GTSAM's Pose2 tangent error at d: ``M Σ Mᵀ``."""
    M = np.eye(3)
    M[:2, :2] = rot(float(d[2])).T
    S = M @ sigma @ M.T
    return 0.5 * (S + S.T)


# --------------------------------------------------------------------------- description


@dataclass(frozen=True, slots=True)
class BetweenEdge:
    """Relative pose ``d`` of keyframe ``b`` seen from ``a`` with covariance Σ (eq. 17/19)."""

    a: int
    b: int
    d: FloatArray  # (3,)
    sigma: FloatArray  # (3, 3), covariance of the vector d
    floored: bool = False  # Σ came out of eq. 19 indefinite and was floored


@dataclass(frozen=True, slots=True)
class LoopEdge:
    """Loop term ``g(x_s, x_e) − r`` with covariance S (eq. 16/18)."""

    s: int
    e: int
    r: FloatArray  # (3,)
    S: FloatArray  # (3, 3)
    # "auto": the built-in pair where it is exact (see the module doc), else custom
    form: Literal["auto", "custom"] = "auto"


@dataclass
class PoseGraph:
    """The shared graph description: prior, between chain, loops, initial poses (EKF)."""

    prior_mean: FloatArray = field(default_factory=lambda: np.zeros(3))
    prior_cov: FloatArray = field(default_factory=lambda: np.eye(3) * 1e-6)
    initial: list[FloatArray] = field(default_factory=list)
    between: list[BetweenEdge] = field(default_factory=list)
    loops: list[LoopEdge] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.initial)

    @property
    def n_floored(self) -> int:
        return sum(1 for e in self.between if e.floored)

    def initial_array(self) -> FloatArray:
        """(N, 3) initial poses (the EKF estimates)."""
        return np.array(self.initial, dtype=float).reshape(-1, 3)


# --------------------------------------------------------------------------- GTSAM


def prior_factor(graph: PoseGraph) -> gtsam.PriorFactorPose2:
    """``PriorFactorPose2`` on x0 with covariance K (first term of eq. 16)."""
    m = graph.prior_mean
    return gtsam.PriorFactorPose2(
        X(0), gtsam.Pose2(m[0], m[1], m[2]), gtsam.noiseModel.Gaussian.Covariance(graph.prior_cov)
    )


def between_factor(edge: BetweenEdge) -> gtsam.BetweenFactorPose2:
    """Built-in ``BetweenFactorPose2`` with the full Gaussian noise model of Σ."""
    d = edge.d
    noise = gtsam.noiseModel.Gaussian.Covariance(tangent_covariance(d, edge.sigma))
    return gtsam.BetweenFactorPose2(X(edge.a), X(edge.b), gtsam.Pose2(d[0], d[1], d[2]), noise)


def loop_error(xs: FloatArray, xe: FloatArray, r: FloatArray) -> FloatArray:
    """``g(x_s, x_e) − r`` (eq. 18), heading wrapped as described in the module doc."""
    g = world_difference(xs, xe)
    return np.array([g[0] - r[0], g[1] - r[1], wrap(float(xe[2]) - float(xs[2]) - float(r[2]))])


def _pose_jac(th: float) -> FloatArray:
    """∂(x, y, θ)/∂ξ of ``Pose2.retract(ξ)`` at ξ = 0: translation moves by R(θ)·ξ_xy."""
    J = np.eye(3)
    J[:2, :2] = rot(th)
    return J


def loop_factor(edge: LoopEdge) -> gtsam.CustomFactor:
    """The prior-offset loop factor on (x_s, x_e), Jacobians w.r.t. Pose2 retraction."""
    r = np.asarray(edge.r, dtype=float)

    def err(
        this: gtsam.CustomFactor, values: gtsam.Values, H: list[FloatArray] | None
    ) -> FloatArray:
        ks, ke = this.keys()
        ps, pe = values.atPose2(ks), values.atPose2(ke)
        xs = np.array([ps.x(), ps.y(), ps.theta()])
        xe = np.array([pe.x(), pe.y(), pe.theta()])
        if H is not None:
            H[0] = -_pose_jac(xs[2])
            H[1] = _pose_jac(xe[2])
        return loop_error(xs, xe, r)

    noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(edge.S, dtype=float))
    return gtsam.CustomFactor(noise, [X(edge.s), X(edge.e)], err)


def builtin_loop_exact(edge: LoopEdge) -> bool:
    """True where the built-in pair of ``loop_factors`` is exactly the eq. 18 term:
    S diagonal and positive, r without a translation part."""
    S = np.asarray(edge.S, dtype=float)
    r = np.asarray(edge.r, dtype=float)
    diagonal = bool(np.all(np.diag(np.diag(S)) == S)) and bool(np.all(np.diag(S) > 0))
    return diagonal and r[0] == 0.0 and r[1] == 0.0


def loop_factors(edge: LoopEdge) -> list[gtsam.NonlinearFactor]:
    """The loop term of ``edge`` as GTSAM factors: the built-in pair where it is exact
    and ``edge.form`` allows it (module doc), else the one ``CustomFactor``."""
    if edge.form == "custom" or not builtin_loop_exact(edge):
        return [loop_factor(edge)]
    var = np.diag(np.asarray(edge.S, dtype=float))
    trans = np.zeros(9)
    trans[6], trans[7] = 1.0 / var[0], 1.0 / var[1]
    ks, ke = X(edge.s), X(edge.e)
    return [
        gtsam.FrobeniusBetweenFactorPose2(
            ks, ke, gtsam.Pose2(), gtsam.noiseModel.Diagonal.Precisions(trans)
        ),
        gtsam.BetweenFactorPose2(
            ks,
            ke,
            gtsam.Pose2(0.0, 0.0, float(edge.r[2])),
            gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, 0.0, 1.0 / var[2]])),
        ),
    ]


def pose_values(poses: FloatArray, start: int = 0) -> gtsam.Values:
    """``Values`` holding ``Pose2`` rows of ``poses`` at keys X(start + i)."""
    v = gtsam.Values()
    for i, p in enumerate(np.asarray(poses, dtype=float).reshape(-1, 3)):
        v.insert(X(start + i), gtsam.Pose2(p[0], p[1], p[2]))
    return v


def values_to_poses(values: gtsam.Values, n: int) -> FloatArray:
    """(n, 3) poses of keys X(0..n−1) from ``values``."""
    out = np.zeros((n, 3))
    for k in range(n):
        p = values.atPose2(X(k))
        out[k] = (p.x(), p.y(), p.theta())
    return out


def to_gtsam(graph: PoseGraph) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The whole description as a GTSAM factor graph plus the initial values (EKF)."""
    g = gtsam.NonlinearFactorGraph()
    if graph.n:
        g.add(prior_factor(graph))
    for e in graph.between:
        g.add(between_factor(e))
    for lp in graph.loops:
        for f in loop_factors(lp):
            g.add(f)
    return g, pose_values(graph.initial_array())
