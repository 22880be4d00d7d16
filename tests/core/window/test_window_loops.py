"""Loops measured by aligning frame dots: ICP accuracy, rejection, the big-lap finder."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from tests.core.window.window_synth import problem_of, synth
from wsr_gtsam.config import default_config
from wsr_gtsam.core.dots import interpolate_poses
from wsr_gtsam.core.geometry import relative_pose, wrap_angle
from wsr_gtsam.core.window import WindowProblem, solve_window_graph
from wsr_gtsam.core.window import loops as fl
from wsr_gtsam.errors import EstimationError


def _corner_cloud(rng: np.random.Generator, n: int = 200, noise: float = 0.001) -> np.ndarray:
    """Dots on two perpendicular walls (an L, as seen near a window corner)."""
    a = np.stack([rng.uniform(-0.4, 0.4, n), np.full(n, -0.2)], axis=1)
    b = np.stack([np.full(n, 0.5), rng.uniform(-0.2, 0.6, n)], axis=1)
    return np.vstack([a, b]) + rng.normal(0, noise, (2 * n, 2))


@settings(max_examples=30, deadline=None)
@given(
    dx=st.floats(-0.05, 0.05),
    dy=st.floats(-0.05, 0.05),
    dth=st.floats(-0.05, 0.05),
    seed=st.integers(0, 10_000),
)
@example(dx=0.03125, dy=0.0, dth=0.0, seed=4372)  # pairs flip in a 2-cycle of µm (found by CI)
def test_align_recovers_a_known_offset(dx: float, dy: float, dth: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    ref = _corner_cloud(rng)
    T = np.array([dx, dy, dth])
    # mov is the same scene seen from T: ref = T ⊕ mov
    c, s = np.cos(dth), np.sin(dth)
    scene = _corner_cloud(rng)
    d = scene - T[:2]
    mov = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
    a = fl.align(ref, mov, np.zeros(3), sigma_m=0.001, prior_cov=np.diag([0.1, 0.1, 0.1]) ** 2)
    assert a.converged
    np.testing.assert_allclose(a.pose, T, atol=2e-3)
    assert a.rms_m < 0.003
    assert np.all(np.linalg.eigvalsh(a.covariance) > 0)


def test_align_along_a_straight_wall_keeps_the_prior() -> None:
    rng = np.random.default_rng(1)
    wall = np.stack([rng.uniform(-0.5, 0.5, 300), np.full(300, -0.2)], axis=1)
    mov = wall + np.array([0.0, 0.01])  # seen from 1 cm lower... and shifted along it
    prior = np.diag([0.05, 0.05, 0.05]) ** 2
    a = fl.align(wall, mov + np.array([0.02, 0.0]), np.zeros(3), sigma_m=0.001, prior_cov=prior)
    # lateral offset measured, along-wall offset unobservable: σ stays that of the prior
    assert abs(a.pose[1] + 0.01) < 1e-3
    assert np.sqrt(a.covariance[0, 0]) > 0.5 * 0.05
    assert np.sqrt(a.covariance[1, 1]) < 1e-3


def test_align_refuses_disjoint_clouds() -> None:
    rng = np.random.default_rng(2)
    ref = _corner_cloud(rng)
    with pytest.raises(EstimationError, match="overlap"):
        fl.align(ref, ref + 5.0, np.zeros(3), sigma_m=0.001, prior_cov=np.eye(3) * 0.01)
    with pytest.raises(EstimationError, match="too few"):
        fl.align(ref[:3], ref, np.zeros(3), sigma_m=0.001, prior_cov=np.eye(3))


@pytest.fixture(scope="module")
def three_laps() -> tuple[WindowProblem, np.ndarray, object]:
    s = synth(laps=3, seed=2)
    ref = interpolate_poses(s.true_stamps, s.true_poses, s.key_stamps)
    return problem_of(s), ref, s


def test_finder_closes_every_lap(three_laps: tuple) -> None:
    p, _, _ = three_laps
    c = fl.find_loop_candidates(p, default_config())
    assert len(c) == 3
    assert all(e > s for s, e in c)


def test_measured_loops_match_the_truth_and_beat_the_ekf(three_laps: tuple) -> None:
    p, ref, _ = three_laps
    cfg = default_config()
    loops = fl.measure_loops(p, [], cfg)
    assert len(loops) >= 2
    for m in loops:
        true_rel = relative_pose(ref[m.s], ref[m.e])
        ekf_rel = relative_pose(p.key_poses[m.s], p.key_poses[m.e])
        err = np.hypot(*(np.array(m.relative[:2]) - true_rel[:2]))
        assert err < 0.005
        assert err < 0.2 * np.hypot(*(ekf_rel[:2] - true_rel[:2]))
        assert abs(wrap_angle(m.relative[2] - true_rel[2])) < 0.02


def test_a_wrong_candidate_is_rejected(three_laps: tuple) -> None:
    p, _, _ = three_laps
    # the start against the opposite side of the window: the dots cannot align
    far = int(np.argmax(np.hypot(*(p.key_poses[:100, :2] - p.key_poses[0, :2]).T)))
    assert fl.measure_loop(p, 0, far, default_config()) is None


def test_loops_feed_the_window_graph(three_laps: tuple) -> None:
    p, _, s = three_laps
    import dataclasses

    from wsr_gtsam.core.metrics import corner_errors

    loops = fl.measure_loops(p, [], default_config())
    res = solve_window_graph(
        dataclasses.replace(p, loops=tuple(loops)), default_config(),
        initial_kind="rectangle", initial_corners=s.corners + 0.01,
    )  # fmt: skip
    sides, rms = corner_errors(res.shape, s.corners)
    assert max(abs(x) for x in sides) < 0.003 and rms < 0.005


def _normals_one_by_one(points: np.ndarray, radius_m: float = 0.03, k_min: int = 4) -> np.ndarray:
    """The per-point PCA ``normals`` computes all at once (its definition)."""
    from scipy.spatial import cKDTree

    out = np.full_like(points, np.nan)
    for i, nb in enumerate(cKDTree(points).query_ball_point(points, radius_m)):
        if len(nb) < k_min:
            continue
        q = points[nb] - points[nb].mean(axis=0)
        lam, vec = np.linalg.eigh(q.T @ q)
        if lam[1] > 0 and lam[0] <= 0.1 * lam[1]:
            out[i] = vec[:, 0]
    return out


def test_normals_are_the_per_point_pca() -> None:
    """Lines, a corner and lone points: the same normals (up to sign) and the same NaNs."""
    rng = np.random.default_rng(7)
    pts = np.vstack([_corner_cloud(rng, 150), rng.uniform(2.0, 3.0, (5, 2))])
    got, want = fl.normals(pts), _normals_one_by_one(pts)
    assert np.array_equal(np.isnan(got), np.isnan(want))
    ok = ~np.isnan(want[:, 0])
    assert ok.sum() > 200 and (~ok).sum() >= 5
    np.testing.assert_allclose(np.abs(np.sum(got[ok] * want[ok], axis=1)), 1.0, atol=1e-9)
    assert fl.normals(np.zeros((0, 2))).shape == (0, 2)
