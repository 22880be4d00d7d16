"""The batch window graph on synthetic data: a rectangle lap, drifting odometry, frame hits."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from tests.core.window.window_synth import Synth, problem_of, synth
from wsr_gtsam.config import default_config, paper_config
from wsr_gtsam.core.dots import interpolate_poses
from wsr_gtsam.core.metrics import corner_errors
from wsr_gtsam.core.window import batch as wb
from wsr_gtsam.core.window import problem as wp
from wsr_gtsam.core.window.model import X
from wsr_gtsam.errors import EstimationError


@pytest.fixture(scope="module")
def lap() -> Synth:
    return synth(laps=1, seed=1)


@pytest.fixture(scope="module")
def solved(lap: Synth) -> wb.WindowGraphResult:
    init = _rot_corners(lap.corners, 0.03, (0.02, -0.01))
    return wb.solve_window_graph(
        problem_of(lap), default_config(), initial_kind="rectangle", initial_corners=init
    )


def _rot_corners(c: np.ndarray, dtheta: float, shift: tuple[float, float]) -> np.ndarray:
    ctr = c.mean(axis=0)
    R = np.array([[np.cos(dtheta), -np.sin(dtheta)], [np.sin(dtheta), np.cos(dtheta)]])
    return (c - ctr) @ R.T + ctr + np.asarray(shift)


def test_measured_stage_is_visibly_wrong(lap: Synth) -> None:
    # the synthetic odometry must actually drift, or the tests below prove nothing
    end_err = np.hypot(*(lap.odom_poses[-1, :2] - lap.true_poses[-1, :2]))
    assert end_err > 0.05


def test_rectangle_sides_and_corners_within_bound(lap: Synth, solved: wb.WindowGraphResult) -> None:
    sides, rms = corner_errors(solved.shape, lap.corners)
    assert solved.shape.kind == "rectangle"
    assert max(abs(s) for s in sides) < 0.003
    assert rms < 0.005


def test_trajectory_follows_truth(lap: Synth, solved: wb.WindowGraphResult) -> None:
    ref = interpolate_poses(lap.true_stamps, lap.true_poses, lap.key_stamps)
    err = np.hypot(*(solved.poses[:, :2] - ref[:, :2]).T)
    meas = np.hypot(*(lap.key_poses[:, :2] - ref[:, :2]).T)
    assert np.sqrt(np.mean(err**2)) < 0.005
    assert np.sqrt(np.mean(err**2)) < 0.2 * np.sqrt(np.mean(meas**2))


def test_calibration_recovered(lap: Synth, solved: wb.WindowGraphResult) -> None:
    assert abs(solved.calibration[1] - lap.true_calib[1]) < 0.004  # turn scale
    assert abs(solved.calibration[2] - lap.true_calib[2]) < 0.01  # curvature (1/m)
    assert np.all(solved.calibration_std > 0)


def test_gyro_bias_from_stationary_period(lap: Synth, solved: wb.WindowGraphResult) -> None:
    assert solved.gyro_bias.shape[0] >= 1
    assert abs(solved.gyro_bias[0] - 0.0017) < 3e-4


def test_clutter_rejected_and_far_side_used(solved: wb.WindowGraphResult) -> None:
    a = solved.association
    assert a.n_gated + (a.n_assigned - a.n_inliers) > 0.01 * a.n_dots  # the 3 % clutter
    assert a.n_far_side > 0.2 * a.n_assigned
    assert all(n > 0 for n in a.per_edge)


def _longer_side_heading(corners: np.ndarray) -> float:
    e = [corners[(i + 1) % len(corners)] - corners[i] for i in range(len(corners))]
    j = int(np.argmax([np.hypot(*v) for v in e]))
    return float(np.arctan2(e[j][1], e[j][0]))


def test_uncertainty_is_reported(lap: Synth, solved: wb.WindowGraphResult) -> None:
    sh = solved.shape
    assert sh.sides_std_m.shape == (2,) and np.all(sh.sides_std_m > 0)
    assert sh.corners_std_m.shape == (4, 2) and np.all(sh.corners_std_m > 0)
    # the heading's σ (W θ's marginal), and the error it should cover
    assert 0 < sh.heading_std_rad < 0.01
    true_heading = _longer_side_heading(lap.corners)
    err = (sh.heading_rad - true_heading + np.pi / 2) % np.pi - np.pi / 2
    assert abs(err) < 4 * sh.heading_std_rad + 1e-4
    assert solved.covariances.shape == (len(solved.poses), 3, 3)
    assert np.all(np.linalg.eigvalsh(solved.covariances) > 0)


def test_polygon_model_on_the_same_data(lap: Synth) -> None:
    init = _rot_corners(lap.corners, 0.02, (0.01, 0.01))
    res = wb.solve_window_graph(
        problem_of(lap), default_config(), initial_kind="polygon", initial_corners=init
    )
    assert res.shape.kind == "polygon" and res.shape.sides_m.shape == (4,)
    _, rms = corner_errors(res.shape, lap.corners)
    assert rms < 0.005
    assert np.all(res.shape.sides_std_m > 0)
    assert 0 < res.shape.heading_std_rad < 0.01  # the longest edge's α_j marginal


def test_lateral_mount_offset_is_estimated() -> None:
    import dataclasses

    s = synth(laps=1, seed=4, mount_y_error=0.01)
    cfg = default_config()
    cfg = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, calibrate_mount=True))
    init = _rot_corners(s.corners, 0.02, (0.01, 0.0))
    res = wb.solve_window_graph(problem_of(s), cfg, initial_kind="rectangle", initial_corners=init)
    assert abs(res.mount_lateral_m - 0.01) < 3 * res.mount_lateral_std_m + 1e-3
    sides, rms = corner_errors(res.shape, s.corners)
    assert max(abs(x) for x in sides) < 0.003 and rms < 0.005


def test_mount_rotation_is_estimated() -> None:
    """A bracket yawed 10 mrad and rolled 10 mrad (drop 0.155 m): estimated, window kept."""
    roll, yaw = 0.01, 0.01
    s = synth(laps=1, seed=4, mount_yaw_error=yaw, mount_y_error=roll * wp.DEFAULT_DROP_M)
    init = _rot_corners(s.corners, 0.02, (0.01, 0.0))
    cfg = default_config()
    results = {}
    for on in (False, True):
        wc = dataclasses.replace(cfg.window, calibrate_mount_rotation=on)
        results[on] = wb.solve_window_graph(
            problem_of(s), dataclasses.replace(cfg, window=wc),
            initial_kind="rectangle", initial_corners=init,
        )  # fmt: skip
    res = results[True]
    est, sd = res.mount_rotation_rad, res.mount_rotation_std_rad
    assert np.all(sd > 0)
    assert abs(est[2] - yaw) < 0.5 * yaw  # seen in the turns: 13.9 ± 1.1 mrad here
    assert abs(est[0] - roll) < 3 * sd[0]  # weak on this synthetic lap (σ 8 mrad)
    assert np.all(results[False].mount_rotation_rad == 0)
    _, rms_off = corner_errors(results[False].shape, s.corners)
    sides, rms = corner_errors(res.shape, s.corners)
    assert max(abs(x) for x in sides) < 0.003 and rms < 0.005
    assert rms < rms_off  # the rotation variable must be what fixes the window


def test_paper_switches_off_calibration_and_gyro(lap: Synth) -> None:
    import dataclasses

    cfg = paper_config()
    cfg = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, enabled=True))
    init = _rot_corners(lap.corners, 0.03, (0.02, -0.01))
    res = wb.solve_window_graph(
        problem_of(lap), cfg, initial_kind="rectangle", initial_corners=init
    )
    np.testing.assert_allclose(res.calibration, [1.0, 1.0, 0.0], atol=1e-6)
    assert res.gyro_bias.shape == (0,)


def test_grouped_and_separate_factors_solve_alike(lap: Synth) -> None:
    """Same problem with and without keyframe grouping: the same window to 0.05 mm.

    Both with the stages re-solved from scratch, so that only the grouping
    differs: the fixed-lag stages start the last stage elsewhere, and from there
    round-off in a differently grouped graph can flip a dot at its gate (≈ 0.07 mm
    here; tests/core/window/test_window_stages.py compares the stagings).
    """
    cfg = default_config()
    cfg = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, stage_window_keyframes=0))
    init = _rot_corners(lap.corners, 0.03, (0.02, -0.01))
    b = wb.solve_window_graph(
        problem_of(lap),
        dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, group_by_keyframe=False)),
        initial_kind="rectangle",
        initial_corners=init,
    )
    a = wb.solve_window_graph(problem_of(lap), cfg, initial_kind="rectangle", initial_corners=init)
    assert a.stats["factors"] < b.stats["factors"]
    np.testing.assert_allclose(a.shape.corners, b.shape.corners, atol=5e-5)


def test_a_window_whose_edge_ran_beyond_the_first_gate_is_refused() -> None:
    """An edge ending more than ``initial_gate_m`` from its initial length is an error."""
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    grown = square.copy()
    grown[1:3, 0] += 0.15  # edges 0 and 2 grow by 0.15 m: a wall taken for the frame
    initial, final = wb._edge_lengths(square), wb._edge_lengths(grown)
    wb._check_drift(initial, wb._edge_lengths(square + 0.05), 0.10)  # a shift is no drift
    with pytest.raises(EstimationError, match=r"edge 0 went from 1\.000 m to 1\.150 m"):
        wb._check_drift(initial, final, 0.10)


def test_pose_covariances_in_chunks_are_the_single_marginals() -> None:
    """``pose_covariances``: joint marginals of neighbours give each keyframe's own block."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    rng = np.random.default_rng(4)
    n = 37
    graph.add(
        gtsam.PriorFactorPose2(X(0), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 0.01))
    )
    for k in range(n):
        values.insert(X(k), gtsam.Pose2(0.1 * k, 0.0, 0.02 * k))
    for k in range(n - 1):
        step = gtsam.Pose2(0.1, 0.0, 0.02)
        sig = rng.uniform(0.005, 0.02, 3)
        graph.add(
            gtsam.BetweenFactorPose2(X(k), X(k + 1), step, gtsam.noiseModel.Diagonal.Sigmas(sig))
        )
    graph.add(
        gtsam.BetweenFactorPose2(
            X(0),
            X(n - 1),
            values.atPose2(X(0)).between(values.atPose2(X(n - 1))),
            gtsam.noiseModel.Isotropic.Sigma(3, 0.01),
        )
    )
    marginals = gtsam.Marginals(graph, values)
    want = np.array([marginals.marginalCovariance(X(k)) for k in range(n)])
    for chunk in (1, 5, 16, 64):
        np.testing.assert_allclose(
            wb.pose_covariances(marginals, n, chunk), want, rtol=1e-9, atol=1e-15
        )
