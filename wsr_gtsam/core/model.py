"""Unicycle motion model of the window scanning robot (eq. 1–3) and its Jacobians (eq. 8–9).

State ``x = (x, y, θ)`` in ``odom`` (m, m, rad), input ``u = (v, ω)`` (m/s, rad/s),
``Δt`` in seconds. Angles are wrapped to (−π, π]. Also the Jacobians of the
relative-pose function ``g`` of eq. 17/19 (itself in ``core.geometry``), shared by
the graph and the plain solver.
"""

from __future__ import annotations

import numpy as np

from wsr_gtsam.core.geometry import compose, relative_pose, rot, wrap, wrap_angle
from wsr_gtsam.types import FloatArray

# the geometry the motion model is written in, importable from here as before
__all__ = [
    "compose",
    "compose_jacobians",
    "jacobian_A",
    "jacobian_B",
    "relative_pose",
    "relative_pose_jacobians",
    "rot",
    "unicycle_step",
    "world_difference",
    "wrap",
    "wrap_angle",
]


def unicycle_step(x: FloatArray, u: FloatArray, dt: float) -> FloatArray:
    """``f(x, u)`` of eq. 3: one Euler step of the unicycle (eq. 1) over ``dt`` s."""
    v, w = float(u[0]), float(u[1])
    th = float(x[2])
    return np.array([x[0] + v * dt * np.cos(th), x[1] + v * dt * np.sin(th), wrap(th + w * dt)])


def jacobian_A(x: FloatArray, u: FloatArray, dt: float) -> FloatArray:  # noqa: N802 - paper symbol
    """``A = ∂f/∂x`` of eq. 8 at (x, u)."""
    v, th = float(u[0]), float(x[2])
    return np.array(
        [[1.0, 0.0, -v * dt * np.sin(th)], [0.0, 1.0, v * dt * np.cos(th)], [0.0, 0.0, 1.0]]
    )


def jacobian_B(x: FloatArray, u: FloatArray, dt: float) -> FloatArray:  # noqa: N802 - paper symbol
    """``B = ∂f/∂u`` of eq. 9 at (x, u)."""
    th = float(x[2])
    return np.array([[dt * np.cos(th), 0.0], [dt * np.sin(th), 0.0], [0.0, dt]])


def compose_jacobians(xa: FloatArray, d: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``J_x = ∂(x_a ⊕ d)/∂x_a`` and ``J_d = ∂(x_a ⊕ d)/∂d`` (the J_x, J_d of eq. 19).

    Eq. 19 follows from ``x_b = x_a ⊕ d``: ``P_b = J_x P_a J_xᵀ + J_d Σ J_dᵀ``.
    """
    th = float(xa[2])
    c, s = np.cos(th), np.sin(th)
    dx, dy = float(d[0]), float(d[1])
    Jx = np.array([[1.0, 0.0, -dx * s - dy * c], [0.0, 1.0, dx * c - dy * s], [0.0, 0.0, 1.0]])
    Jd = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Jx, Jd


def relative_pose_jacobians(xa: FloatArray, xb: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``∂g/∂x_a`` and ``∂g/∂x_b`` of eq. 17 (additive perturbations of (x, y, θ))."""
    th = float(xa[2])
    c, s = np.cos(th), np.sin(th)
    ddx, ddy = float(xb[0] - xa[0]), float(xb[1] - xa[1])
    Ga = np.array(
        [[-c, -s, -s * ddx + c * ddy], [s, -c, -c * ddx - s * ddy], [0.0, 0.0, -1.0]],
    )
    Gb = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return Ga, Gb


def world_difference(xs: FloatArray, xe: FloatArray) -> FloatArray:
    """``g(x_s, x_e)`` of eq. 18: world-frame difference ``x_e − x_s``, θ wrapped."""
    return np.array([xe[0] - xs[0], xe[1] - xs[1], wrap(float(xe[2]) - float(xs[2]))])
