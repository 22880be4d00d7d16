"""Unicycle model (eq. 1–3), Jacobians A, B (eq. 8–9), the Jacobians of g (eq. 17–19)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from wsr_gtsam.core.geometry import compose, relative_pose, wrap
from wsr_gtsam.core.model import (
    compose_jacobians,
    jacobian_A,
    jacobian_B,
    relative_pose_jacobians,
    unicycle_step,
    world_difference,
)

angles = st.floats(-50.0, 50.0, allow_nan=False)
coords = st.floats(-5.0, 5.0, allow_nan=False)
poses = st.tuples(coords, coords, angles).map(np.array)


def _num_jac(f, x0: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for i in range(len(x0)):
        dx = np.zeros(len(x0))
        dx[i] = eps
        d = f(x0 + dx) - f(x0 - dx)
        if len(d) == 3:
            d[2] = wrap(d[2])
        cols.append(d / (2 * eps))
    return np.array(cols).T


def test_unicycle_step_hand_values() -> None:
    x = np.array([1.0, 2.0, np.pi / 2])
    out = unicycle_step(x, np.array([0.5, 0.2]), 2.0)
    assert np.allclose(out, [1.0, 3.0, np.pi / 2 + 0.4])


@settings(max_examples=50)
@given(poses, st.floats(-1, 1), st.floats(-2, 2), st.floats(0.001, 0.5))
def test_jacobians_a_b_match_finite_differences(x, v, w, dt) -> None:
    u = np.array([v, w])
    A = _num_jac(lambda z: unicycle_step(z, u, dt), x)
    B = _num_jac(lambda q: unicycle_step(x, q, dt), u)
    assert np.allclose(jacobian_A(x, u, dt), A, atol=1e-6)
    assert np.allclose(jacobian_B(x, u, dt), B, atol=1e-6)


@settings(max_examples=50)
@given(poses, poses)
def test_relative_pose_jacobians(a, b) -> None:
    Ga, Gb = relative_pose_jacobians(a, b)
    assert np.allclose(Ga, _num_jac(lambda z: relative_pose(z, b), a), atol=1e-5)
    assert np.allclose(Gb, _num_jac(lambda z: relative_pose(a, z), b), atol=1e-5)


@settings(max_examples=50)
@given(poses, poses)
def test_compose_jacobians_of_eq19(a, d) -> None:
    Jx, Jd = compose_jacobians(a, d)
    assert np.allclose(Jx, _num_jac(lambda z: compose(z, d), a), atol=1e-5)
    assert np.allclose(Jd, _num_jac(lambda z: compose(a, z), d), atol=1e-5)


def test_world_difference_wraps_heading() -> None:
    d = world_difference(np.array([0, 0, np.pi - 0.1]), np.array([1, 2, -np.pi + 0.1]))
    assert np.allclose(d, [1, 2, 0.2])
