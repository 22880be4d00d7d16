"""Window-graph inputs: odometry edges, dot anchoring, mount columns, input errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.core.window.window_synth import NS, Synth, problem_of, synth
from wsr_gtsam.config import default_config
from wsr_gtsam.core.dots import interpolate_poses
from wsr_gtsam.core.geometry import compose_points
from wsr_gtsam.core.window import batch as wb
from wsr_gtsam.core.window import problem as wp
from wsr_gtsam.errors import EstimationError, InputError


@pytest.fixture(scope="module")
def lap() -> Synth:
    return synth(laps=1, seed=1)


@settings(max_examples=40, deadline=None)
@given(
    sd=st.floats(0.9, 1.1),
    sth=st.floats(0.9, 1.1),
    c=st.floats(-0.1, 0.1),
    seed=st.integers(0, 1000),
)
def test_odometry_edge_jacobian_matches_finite_differences(
    sd: float, sth: float, c: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    n = 8
    ds = rng.uniform(-0.01, 0.02, n)
    dth = rng.uniform(-0.05, 0.05, n)
    cum_th = np.concatenate([[0], np.cumsum(dth)])
    cum_s = np.concatenate([[0], np.cumsum(ds)])
    e = wp.OdometryEdge(
        ds, cum_th[:-1] + dth / 2, cum_s[:-1] + ds / 2, float(cum_th[-1]), float(cum_s[-1]),
        float(np.abs(ds).sum()), float(np.abs(dth).sum()),
    )  # fmt: skip
    x = np.array([sd, sth, c])
    _, _, J = e.predict(x)
    for q in range(3):
        h = np.zeros(3)
        h[q] = 1e-6
        p1, t1, _ = e.predict(x + h)
        p0, t0, _ = e.predict(x - h)
        np.testing.assert_allclose(J[:2, q], (p1 - p0) / 2e-6, atol=1e-7)
        assert abs(J[2, q] - (t1 - t0) / 2e-6) < 1e-7


def test_mount_columns_move_dots_as_a_rotated_ray() -> None:
    """ω × q to first order: a yaw turns a dot about the laser, roll/pitch shift it by the drop."""
    d = wp.AnchoredDots(
        key=np.zeros(2, dtype=np.int64),
        offset=np.array([[0.1, 1.6], [0.1, -0.2]]),
        origin=np.array([[0.1, 0.0], [0.1, 0.0]]),
        side=np.array([1, -1], dtype=np.int8),
        stamps_ns=np.zeros(2, dtype=np.int64),
        drop=np.array([0.15, 0.14]),
    )
    g = d.mount_columns(False, True).reshape(2, 3, 2)
    np.testing.assert_allclose(g[:, 0], [[0.0, 0.15], [0.0, 0.14]])  # roll: sideways by drop
    np.testing.assert_allclose(g[:, 1], [[-0.15, 0.0], [-0.14, 0.0]])  # pitch: back by drop
    np.testing.assert_allclose(g[:, 2], [[-1.6, 0.0], [0.2, 0.0]])  # yaw: J·(dot − laser)
    xy = d.world(np.zeros((1, 3)), rotation=np.array([0.0, 0.0, 0.01]))
    np.testing.assert_allclose(xy[0], [0.1 - 0.016, 1.6], atol=1e-12)


def test_anchor_dots_places_back_exactly() -> None:
    rng = np.random.default_rng(0)
    ts = np.arange(0, 50) * NS // 10
    poses = np.stack(
        [np.linspace(0, 1, 50), 0.1 * np.sin(np.linspace(0, 2, 50)), np.linspace(0, 1.0, 50)],
        axis=1,
    )
    keys = ts[::7]
    dstamp = np.sort(rng.integers(ts[0], ts[-1], 30))
    dxy = rng.normal(size=(30, 2))
    d = wp.anchor_ray_dots(dstamp, dxy, np.ones(30), (0.0, 0.0), ts, poses, keys)
    at = interpolate_poses(ts, poses, dstamp)
    expect = compose_points(at[np.arange(30)], dxy)
    got = d.world(interpolate_poses(ts, poses, keys))
    np.testing.assert_allclose(got, expect, atol=1e-12)
    assert np.all(keys[d.key] <= dstamp)


def test_bad_inputs_raise_named_errors(lap: Synth) -> None:
    with pytest.raises(InputError, match="anchor_ray_dots"):
        wp.anchor_ray_dots(
            [0], [[np.nan, 0.0]], [1], (0, 0), lap.true_stamps, lap.true_poses, lap.key_stamps
        )
    empty = lap.dots.select(np.zeros(len(lap.dots), dtype=bool))
    p = problem_of(lap)
    with pytest.raises(EstimationError, match="no frame dots"):
        wb.solve_window_graph(
            wp.WindowProblem(p.key_stamps_ns, p.key_poses, p.odom_stamps_ns, p.odom_poses, empty),
            default_config(), initial_corners=lap.corners,
        )  # fmt: skip
    with pytest.raises(InputError, match="keyframe"):
        wp.WindowProblem(p.key_stamps_ns, p.key_poses[:-1], p.odom_stamps_ns, p.odom_poses, p.dots)
