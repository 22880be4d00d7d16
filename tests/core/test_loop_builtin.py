"""The built-in loop pair against the eq. 18 ``CustomFactor`` it replaces (core/graph.py)."""

from __future__ import annotations

import gtsam
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from wsr_gtsam.core.graph import LoopEdge, X, builtin_loop_exact, loop_factor, loop_factors

coord = st.floats(-50.0, 50.0, allow_nan=False)
angle = st.floats(-3.5, 3.5, allow_nan=False)
var = st.floats(1e-6, 10.0, allow_nan=False)


def _values(xs: tuple[float, float, float], xe: tuple[float, float, float]) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(X(1), gtsam.Pose2(*xs))
    v.insert(X(2), gtsam.Pose2(*xe))
    return v


def _information(factors: list[gtsam.NonlinearFactor], v: gtsam.Values) -> np.ndarray:
    """Augmented information [AᵀA Aᵀb; bᵀA bᵀb] of the linearised factors (6×6 + 1)."""
    ordering = gtsam.Ordering()
    ordering.push_back(X(1))
    ordering.push_back(X(2))
    gfg = gtsam.GaussianFactorGraph()
    for f in factors:
        gfg.push_back(f.linearize(v))
    return np.asarray(gfg.augmentedHessian(ordering))


@settings(max_examples=150, deadline=None)
@given(
    xs=st.tuples(coord, coord, angle),
    xe=st.tuples(coord, coord, angle),
    r_theta=angle,
    s=st.tuples(var, var, var),
)
def test_builtin_pair_is_the_custom_loop_term(
    xs: tuple[float, float, float],
    xe: tuple[float, float, float],
    r_theta: float,
    s: tuple[float, float, float],
) -> None:
    """Same cost and same linearisation (gradient and Gauss–Newton Hessian) at any poses."""
    edge = LoopEdge(1, 2, np.array([0.0, 0.0, r_theta]), np.diag(s))
    assert builtin_loop_exact(edge)
    pair = loop_factors(edge)
    custom = loop_factor(edge)
    assert [type(f) for f in pair] == [gtsam.FrobeniusBetweenFactorPose2, gtsam.BetweenFactorPose2]
    v = _values(xs, xe)
    e_custom = custom.error(v)
    e_pair = sum(f.error(v) for f in pair)
    assert abs(e_pair - e_custom) <= 1e-9 * max(1.0, e_custom)
    h_custom = _information([custom], v)
    h_pair = _information(pair, v)
    assert np.allclose(h_pair, h_custom, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(h_custom).max()))


def test_custom_form_and_inexact_terms_keep_the_custom_factor() -> None:
    """``form="custom"`` (the paper preset), a translation offset or a correlated S."""
    S = np.diag([1e-3, 1e-3, 1e-2])
    assert len(loop_factors(LoopEdge(0, 1, np.zeros(3), S, "custom"))) == 1
    assert not builtin_loop_exact(LoopEdge(0, 1, np.array([0.1, 0.0, 0.0]), S))
    S2 = S.copy()
    S2[0, 2] = S2[2, 0] = 1e-4
    assert not builtin_loop_exact(LoopEdge(0, 1, np.zeros(3), S2))
    assert isinstance(loop_factors(LoopEdge(0, 1, np.zeros(3), S2))[0], gtsam.CustomFactor)
