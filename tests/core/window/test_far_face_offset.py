"""The far-face offsets F_jc: Jacobians, the block factor, and what the variable absorbs."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from tests.core.window.window_synth import one_pose_rectangle
from wsr_gtsam.core.window import factors as wf
from wsr_gtsam.core.window import model as wm
from wsr_gtsam.core.window import problem as wp


def _numeric_jacobians(f: gtsam.CustomFactor, v: gtsam.Values) -> list[np.ndarray]:
    """Central differences of the unwhitened error on each key's tangent (Pose2 or vector)."""
    out = []
    for key in f.keys():  # noqa: SIM118 (gtsam method, not a dict)
        pose = chr(gtsam.Symbol(key).chr()) in "xw"
        x = v.atPose2(key) if pose else v.atVector(key)
        cols = []
        for q in range(wm.key_dim(key)):
            h = np.zeros(wm.key_dim(key))
            h[q] = 1e-6
            vp, vm = gtsam.Values(v), gtsam.Values(v)
            vp.update(key, x.retract(h) if pose else x + h)
            vm.update(key, x.retract(-h) if pose else x - h)
            cols.append((f.unwhitenedError(vp) - f.unwhitenedError(vm)) / 2e-6)
        out.append(np.array(cols).T)
    return out


def _analytic_jacobians(f: gtsam.CustomFactor, v: gtsam.Values) -> list[np.ndarray]:
    """The factor's own Jacobian (unit noise: whitened = unwhitened), split by key."""
    A = f.linearize(v).jacobian()[0]
    out, col = [], 0
    for key in f.keys():  # noqa: SIM118 (gtsam method, not a dict)
        d = wm.key_dim(key)
        out.append(A[:, col : col + d])
        col += d
    return out


CLS = 7  # a far class (1.4–1.6 m)


def _values(model: wm.WindowModel) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(wm.X(0), gtsam.Pose2(0.1, -0.05, 0.3))
    v.insert(wm.X(1), gtsam.Pose2(0.15, -0.02, 0.35))
    v.insert(wm.KEY_C, np.array([1.01, 0.98, 0.01]))
    if isinstance(model, wm.RectangleModel):
        v.insert(wm.KEY_W, gtsam.Pose2(0.02, 0.01, 0.05))
        v.insert(wm.KEY_S, np.array([1.8, 0.9]))
    else:
        for j in range(model.n_edges):
            v.insert(wm.L(j), np.array([0.1 + 2.1 * j, 0.5 + 0.2 * j]))
    wm.insert_far_offsets(v, model.n_edges)
    v.update(wm.far_key(1, CLS), np.array([0.012]))
    return v


@pytest.mark.parametrize("polygon", [False, True])
def test_far_dot_factor_jacobians_and_its_keys(polygon: bool) -> None:
    """A far summary depends on F_jc with ∂/∂F = −rows[:, 0]; its Jacobians match finite
    differences; F shifts the residual exactly like moving the edge outward by F."""
    model: wm.WindowModel = wm.PolygonModel(3) if polygon else wm.RectangleModel()
    v = _values(model)
    rows = wf.summary_rows(
        np.array([[0.0, 0.8], [0.1, 0.82], [0.2, 0.79], [0.3, 0.8]]), np.full(4, 1e4)
    )
    f = wf.dot_summary_factor(model, wm.X(0), 1, rows, far=CLS)
    assert wm.far_key(1, CLS) in list(f.keys())
    for an, nu in zip(_analytic_jacobians(f, v), _numeric_jacobians(f, v), strict=True):
        np.testing.assert_allclose(an, nu, atol=1e-5)
    near = wf.dot_summary_factor(model, wm.X(0), 1, rows)
    z, _ = model.z_and_jacobian(v, wm.X(0), 1, False)
    np.testing.assert_allclose(f.unwhitenedError(v), rows @ (z - np.array([0.012, 0.0, 0.0])))
    np.testing.assert_allclose(near.unwhitenedError(v), rows @ z)


def test_a_block_with_far_terms_costs_what_the_separate_factors_do() -> None:
    model = wm.RectangleModel()
    v = _values(model)
    edge = wp.OdometryEdge(
        np.array([0.01, 0.02]), np.array([0.01, 0.05]), np.array([0.005, 0.02]),
        0.07, 0.03, 0.03, 0.07,
    )  # fmt: skip
    sig = np.array([0.01, 0.02, 0.005])
    off = np.array([[0.0, 0.3], [0.05, 0.31], [0.02, -0.8], [0.1, 0.2]])
    rows = wf.summary_rows(off, np.full(4, 1e4))
    items = [(0, (edge, sig, None), [(1, rows), (1, rows + 0.01, CLS)]), (1, None, [(3, rows)])]
    f = wf.block_factor(model, items)
    sep = [
        wf.odometry_factor(edge, 0, sig, None),
        wf.dot_summary_factor(model, wm.X(0), 1, rows),
        wf.dot_summary_factor(model, wm.X(0), 1, rows + 0.01, far=CLS),
        wf.dot_summary_factor(model, wm.X(1), 3, rows),
    ]
    assert f.error(v) == pytest.approx(sum(g.error(v) for g in sep), rel=1e-12)
    for an, nu in zip(_analytic_jacobians(f, v), _numeric_jacobians(f, v), strict=True):
        np.testing.assert_allclose(an, nu, atol=1e-4)


def _solve(far_class: int) -> tuple[gtsam.Values, gtsam.Marginals]:
    """A 2 × 1 m rectangle seen from one pose: near dots on every edge (2 mm σ) and far dots
    of edge 1 (5 mm σ) 20 mm outside it; the pose and window free but for weak priors."""
    a, b = 2.0, 1.0
    model, _, v, g = one_pose_rectangle(a, b, 0.01)
    for j in range(4):
        for c in range(wm.FAR_CLASSES):
            g.add(
                gtsam.PriorFactorVector(
                    wm.far_key(j, c), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, 0.035)
                )
            )
    t = np.linspace(-0.3, 0.3, 20)
    near = {
        0: np.column_stack([t, np.full(20, -b / 2)]),
        1: np.column_stack([np.full(20, a / 2), t]),
        2: np.column_stack([t, np.full(20, b / 2)]),
        3: np.column_stack([np.full(20, -a / 2), t]),
    }
    for j, pts in near.items():
        g.add(
            wf.dot_summary_factor(model, wm.X(0), j, wf.summary_rows(pts, np.full(20, 0.002**-2)))
        )
    far = np.column_stack([np.full(40, a / 2 + 0.020), np.linspace(-0.4, 0.4, 40)])
    g.add(
        wf.dot_summary_factor(
            model, wm.X(0), 1, wf.summary_rows(far, np.full(40, 0.005**-2)), far=far_class
        )
    )
    out = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
    return out, gtsam.Marginals(g, out)


def test_the_far_face_offset_absorbs_a_far_bias_that_the_near_dots_contradict() -> None:
    """With F: the side stays where the near dots put it and F takes the 20 mm; without it,
    the far dots drag the side outward."""
    with_f, marg = _solve(CLS)
    assert with_f.atVector(wm.KEY_S)[0] == pytest.approx(2.0, abs=5e-4)
    assert with_f.atVector(wm.far_key(1, CLS))[0] == pytest.approx(0.020, abs=1e-3)
    assert np.sqrt(marg.marginalCovariance(wm.far_key(1, CLS))[0, 0]) < 0.002
    without, _ = _solve(-1)
    assert without.atVector(wm.KEY_S)[0] - 2.0 > 0.004
