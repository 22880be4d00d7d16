"""The window graph's CustomFactors: Jacobians against finite differences, exact summaries."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wsr_gtsam.core.window import factors as wf
from wsr_gtsam.core.window import model as wm
from wsr_gtsam.core.window import problem as wp


def _numeric_jacobians(f: gtsam.CustomFactor, v: gtsam.Values) -> list[np.ndarray]:
    out = []
    for key in f.keys():  # noqa: SIM118 (gtsam method, not a dict)
        base = f.unwhitenedError(v)
        cols = []
        dim = v.dim() if False else None
        del dim
        try:
            p = v.atPose2(key)
            d = 3
            for q in range(d):
                h = np.zeros(d)
                h[q] = 1e-6
                v2 = gtsam.Values(v)
                v2.update(key, p.retract(h))
                v3 = gtsam.Values(v)
                v3.update(key, p.retract(-h))
                cols.append((f.unwhitenedError(v2) - f.unwhitenedError(v3)) / 2e-6)
        except RuntimeError:
            x = v.atVector(key)
            for q in range(len(x)):
                h = np.zeros(len(x))
                h[q] = 1e-6
                v2 = gtsam.Values(v)
                v2.update(key, x + h)
                v3 = gtsam.Values(v)
                v3.update(key, x - h)
                cols.append((f.unwhitenedError(v2) - f.unwhitenedError(v3)) / 2e-6)
        del base
        out.append(np.array(cols).T)
    return out


def _analytic_jacobians(f: gtsam.CustomFactor, v: gtsam.Values) -> list[np.ndarray]:
    lin = f.linearize(v)
    A = lin.jacobian()[0]
    # undo whitening (unit noise for the dot factor) and split by key dimension
    out, col = [], 0
    for key in f.keys():  # noqa: SIM118 (gtsam method, not a dict)
        try:
            v.atPose2(key)
            d = 3
        except RuntimeError:
            d = len(v.atVector(key))
        out.append(A[:, col : col + d])
        col += d
    return out


@settings(max_examples=25, deadline=None)
@given(
    pose=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-3.1, 3.1)),
    wpose=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-3.1, 3.1)),
    j=st.integers(0, 3),
)
def test_rectangle_dot_factor_jacobians(pose: tuple, wpose: tuple, j: int) -> None:
    v = gtsam.Values()
    v.insert(wm.X(0), gtsam.Pose2(*pose))
    v.insert(wm.KEY_W, gtsam.Pose2(*wpose))
    v.insert(wm.KEY_S, np.array([1.8, 0.9]))
    rows = wf.summary_rows(
        np.array([[0.0, 0.3], [0.05, 0.31], [0.02, -0.8], [0.1, 0.2]]), np.ones(4)
    )
    f = wf.dot_summary_factor(wm.RectangleModel(), wm.X(0), j, rows)
    for a, n in zip(_analytic_jacobians(f, v), _numeric_jacobians(f, v), strict=True):
        np.testing.assert_allclose(a, n, atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(
    pose=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-3.1, 3.1)),
    line=st.tuples(st.floats(-3.1, 3.1), st.floats(-2, 2)),
)
def test_polygon_dot_factor_jacobians(pose: tuple, line: tuple) -> None:
    v = gtsam.Values()
    v.insert(wm.X(0), gtsam.Pose2(*pose))
    v.insert(wm.L(0), np.array(line))
    rows = wf.summary_rows(np.array([[0.0, 0.3], [0.05, 0.31]]), np.ones(2))
    f = wf.dot_summary_factor(wm.PolygonModel(3), wm.X(0), 0, rows)
    for a, n in zip(_analytic_jacobians(f, v), _numeric_jacobians(f, v), strict=True):
        np.testing.assert_allclose(a, n, atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(
    pa=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-3.1, 3.1)),
    rel=st.tuples(st.floats(-0.05, 0.05), st.floats(-0.01, 0.01), st.floats(-0.2, 0.2)),
    calib=st.tuples(st.floats(0.95, 1.05), st.floats(0.95, 1.05), st.floats(-0.05, 0.05)),
)
def test_odometry_factor_jacobians(pa: tuple, rel: tuple, calib: tuple) -> None:
    e = wp.OdometryEdge(
        np.array([0.01, 0.02]),
        np.array([0.01, 0.05]),
        np.array([0.005, 0.02]),
        0.07,
        0.03,
        0.03,
        0.07,
    )
    f = wf.odometry_factor(e, 0, np.array([0.01, 0.01, 0.01, 0.01]), (0.08, 0.5, 0))
    v = gtsam.Values()
    a = gtsam.Pose2(*pa)
    v.insert(wm.X(0), a)
    v.insert(wm.X(1), a.compose(gtsam.Pose2(*rel)))
    v.insert(wm.KEY_C, np.array(calib))
    v.insert(wm.B(0), np.array([0.002]))
    v.insert(wm.KEY_G, np.array([1.01]))
    for an, nu in zip(_analytic_jacobians(f, v), _numeric_jacobians(f, v), strict=True):
        np.testing.assert_allclose(an * 0.01, nu, atol=1e-5)  # whitened by σ = 0.01


def test_quadratic_summary_equals_sum_of_squares() -> None:
    rng = np.random.default_rng(3)
    o = rng.normal(size=(7, 2))
    info = rng.uniform(0.5, 2.0, 7)
    rows = wf.summary_rows(o, info)
    assert rows.shape == (3, 3)
    for _ in range(5):
        z = rng.normal(size=3)
        direct = np.sum(info * (z[0] + o @ z[1:]) ** 2)
        assert abs(np.sum((rows @ z) ** 2) - direct) < 1e-9 * max(1.0, direct)


@settings(max_examples=20, deadline=None)
@given(
    pa=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-3.1, 3.1)),
    rel=st.tuples(st.floats(-0.05, 0.05), st.floats(-0.01, 0.01), st.floats(-0.2, 0.2)),
    wpose=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-3.1, 3.1)),
    mount=st.booleans(),
    rotation=st.booleans(),
    polygon=st.booleans(),
    gyro=st.booleans(),
)
def test_block_factor_is_odometry_plus_dot_factors(
    pa: tuple, rel: tuple, wpose: tuple, mount: bool, rotation: bool, polygon: bool, gyro: bool
) -> None:
    """A block of keyframes in one factor has exactly the cost of the separate factors.

    Three keyframes (the middle one without dots, the last without an odometry
    edge), two gyro bias segments, and right Jacobians on every key.
    """
    edges = [
        wp.OdometryEdge(
            np.array([0.01, 0.02]), np.array([0.01, 0.05]), np.array([0.005, 0.02]),
            0.07, 0.03, 0.03, 0.07,
        ),
        wp.OdometryEdge(
            np.array([0.03]), np.array([-0.02]), np.array([0.015]), -0.04, 0.03, 0.03, 0.04
        ),
    ]  # fmt: skip
    sig = np.array([0.01, 0.02, 0.005, 0.003]) if gyro else np.array([0.01, 0.02, 0.005])
    gys = [(0.08, 0.5, 0), (-0.03, 0.4, 1)] if gyro else [None, None]
    off = np.array([[0.0, 0.3], [0.05, 0.31], [0.02, -0.8], [0.1, 0.2]])
    cols = ([np.tile([0.0, 1.0], (4, 1))] if mount else []) + (
        [np.array([[0.0, 0.15, -0.15, 0.0, -0.3, 0.0]] * 4) + 0.01 * off[:, :1]] if rotation else []
    )
    lat = np.hstack(cols) if cols else None

    def dot_terms(js: tuple[int, ...]) -> list[tuple[int, np.ndarray]]:
        return [(j, wf.summary_rows(off + 0.01 * j, np.full(4, 1e4), lat)) for j in js]

    items = [
        (0, (edges[0], sig, gys[0]), dot_terms((0, 2))),
        (1, (edges[1], sig, gys[1]), []),
        (2, None, dot_terms((1,))),
    ]
    v = gtsam.Values()
    x = gtsam.Pose2(*pa)
    for k in range(3):
        v.insert(wm.X(k), x)
        x = x.compose(gtsam.Pose2(*rel))
    v.insert(wm.KEY_C, np.array([1.01, 0.98, 0.01]))
    if gyro:
        v.insert(wm.B(0), np.array([0.002]))
        v.insert(wm.B(1), np.array([-0.001]))
        v.insert(wm.KEY_G, np.array([1.01]))
    model: wm.WindowModel
    if polygon:
        model = wm.PolygonModel(3)
        for j in range(3):
            v.insert(wm.L(j), np.array([wpose[2] + 2.1 * j, 0.5 + 0.2 * j]))
    else:
        model = wm.RectangleModel()
        v.insert(wm.KEY_W, gtsam.Pose2(*wpose))
        v.insert(wm.KEY_S, np.array([1.8, 0.9]))
    if mount:
        v.insert(wm.KEY_M, np.array([0.002]))
    if rotation:
        v.insert(wm.KEY_R, np.array([0.01, -0.008, 0.012]))
    f = wf.block_factor(model, items, mount, rotation)
    sep = [
        wf.odometry_factor(e, k, sig, gy) for k, (e, gy) in enumerate(zip(edges, gys, strict=True))
    ]
    sep += [
        wf.dot_summary_factor(model, wm.X(k), j, rows, None, mount, rotation)
        for k, _, terms in items
        for j, rows in terms
    ]
    assert f.error(v) == pytest.approx(sum(g.error(v) for g in sep), rel=1e-12)
    for an, nu in zip(_analytic_jacobians(f, v), _numeric_jacobians(f, v), strict=True):
        np.testing.assert_allclose(an, nu, atol=1e-4)
