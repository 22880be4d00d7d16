"""Joint window graph on synthetic data: a rectangle lap, drifting odometry, exact frame hits."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wsr_gtsam.config import default_config, paper_config
from wsr_gtsam.core.geometry import compose_points
from wsr_gtsam.core.metrics import corner_errors
from wsr_gtsam.core.window import batch as wg
from wsr_gtsam.errors import EstimationError, InputError

NS = 1_000_000_000


@dataclass
class Synth:
    """A synthetic run: truth, raw sensors, the drifting stand-in for the EKF."""

    corners: np.ndarray  # true inner outline, odom, CCW
    true_stamps: np.ndarray
    true_poses: np.ndarray
    odom_stamps: np.ndarray
    odom_poses: np.ndarray
    imu_stamps: np.ndarray
    imu_rate: np.ndarray
    key_stamps: np.ndarray
    key_poses: np.ndarray  # odometry at the keyframes (the initial values)
    dots: wg.AnchoredDots
    true_calib: np.ndarray


def _ray_exit(origin: np.ndarray, direction: np.ndarray, corners: np.ndarray) -> float:
    """Distance along ``direction`` from an inside ``origin`` to the polygon outline."""
    best = np.inf
    for j in range(len(corners)):
        a, b = corners[j], corners[(j + 1) % len(corners)]
        e = b - a
        M = np.array([direction, -e]).T
        if abs(np.linalg.det(M)) < 1e-12:
            continue
        t, u = np.linalg.solve(M, a - origin)
        if t > 1e-9 and -1e-9 <= u <= 1 + 1e-9:
            best = min(best, t)
    return best


def synth(
    *,
    size: tuple[float, float] = (1.8, 0.9),
    laps: int = 1,
    inset: float = 0.12,
    seed: int = 0,
    turn_error: float = 0.014,
    curvature: float = 0.024,
    dist_error: float = 0.003,
    gyro_bias: float = 0.0017,
    gyro_scale: float = 0.003,
    range_sigma: tuple[float, float] = (0.001, 0.005),
    clutter: float = 0.03,
    mount_x: float = 0.0,
    mount_y_error: float = 0.0,
    mount_yaw_error: float = 0.0,
    direction: str = "ccw",
    keyframe_m: float = 0.05,
) -> Synth:
    """Robot starts at the odom origin, drives ``laps`` laps along the inside of the frame."""
    rng = np.random.default_rng(seed)
    W, H = size
    # window placed so that the start pose (origin, heading 0) is inset from its bottom edge
    x0, y0 = -0.3, -inset
    corners = np.array([[x0, y0], [x0 + W, y0], [x0 + W, y0 + H], [x0, y0 + H]])
    Wi, Hi = W - 2 * inset, H - 2 * inset
    first, last = x0 + W - inset, -(x0 + inset)  # start at x = 0 on the bottom leg
    seq = [first, Hi, Wi, Hi] + [Wi, Hi, Wi, Hi] * (laps - 1) + [last]
    turn = np.pi / 2 if direction == "ccw" else -np.pi / 2
    if direction == "cw":
        # mirror the scene in y: the frame's bottom edge is now on the robot's left
        corners = corners[::-1] * np.array([1.0, -1.0])
    dt, v, w = 0.02, 0.1, 0.5
    plan: list[tuple[str, float]] = [("wait", 2.0)]
    for i, leg in enumerate(seq):
        plan.append(("drive", leg))
        if i < len(seq) - 1:
            plan.append(("turn", turn))
    plan.append(("wait", 1.0))
    # integrate the true motion and the odometry
    pose = np.zeros(3)
    odo = np.zeros(3)
    t = 0.0
    true_t, true_p, odo_p, rates = [0.0], [pose.copy()], [odo.copy()], [0.0]
    for kind, amount in plan:
        if kind == "wait":
            n = round(amount / dt)
            steps = [(0.0, 0.0)] * n
        elif kind == "drive":
            n = max(1, round(abs(amount) / (v * dt)))
            steps = [(amount / n, 0.0)] * n
        else:
            n = max(1, round(abs(amount) / (w * dt)))
            steps = [(0.0, amount / n)] * n
        for ds, dth in steps:
            ds_t = ds * (1 + 0.002 * rng.standard_normal()) if ds else 0.0
            dth_t = dth + (0.0005 * ds_t * rng.standard_normal() if ds else 0.0)
            mid = pose[2] + 0.5 * dth_t
            pose = pose + np.array([ds_t * np.cos(mid), ds_t * np.sin(mid), dth_t])
            ds_o = ds_t * (1 + dist_error)
            dth_o = dth_t * (1 + turn_error) + curvature * ds_t
            mid_o = odo[2] + 0.5 * dth_o
            odo = odo + np.array([ds_o * np.cos(mid_o), ds_o * np.sin(mid_o), dth_o])
            t += dt
            true_t.append(t)
            true_p.append(pose.copy())
            odo_p.append(odo.copy())
            rates.append(dth_t / dt)
    true_stamps = (np.array(true_t) * NS).astype(np.int64)
    true_poses = np.array(true_p)
    true_poses[:, 2] = wg.wrap_angle(true_poses[:, 2])
    odom_poses = np.array(odo_p)
    odom_poses[:, 2] = wg.wrap_angle(odom_poses[:, 2])
    imu_rate = (
        np.array(rates) * (1 + gyro_scale)
        + gyro_bias
        + 1.75e-4 / np.sqrt(dt) * rng.standard_normal(len(rates))
    )
    # keyframes on the odometry (distance or heading)
    keys = [0]
    for i in range(1, len(odom_poses)):
        p, q = odom_poses[keys[-1]], odom_poses[i]
        if np.hypot(*(q[:2] - p[:2])) >= keyframe_m or abs(wg.wrap_angle(q[2] - p[2])) >= 0.1:
            keys.append(i)
    key_stamps = true_stamps[keys]
    key_poses = odom_poses[keys]
    # scans at 10 Hz: 3 dots per side, noise growing with range, some clutter
    st_, xy, sides = [], [], []
    for i in range(0, len(true_poses), 5):
        p = true_poses[i]
        R = np.array([[np.cos(p[2]), -np.sin(p[2])], [np.sin(p[2]), np.cos(p[2])]])
        # the laser really sits mount_y_error to the left of where the dots say
        origin = p[:2] + R @ np.array([mount_x, mount_y_error])
        for side in (1, -1):
            # a yawed bracket: the ray really leaves mount_yaw_error off base_link ±y
            a = mount_yaw_error
            d = R @ np.array([-np.sin(a) * side, np.cos(a) * side])
            rng_m = _ray_exit(origin, d, corners)
            if not np.isfinite(rng_m):
                continue
            for _ in range(3):
                r = rng_m + rng.normal(0.0, np.hypot(range_sigma[0], range_sigma[1] * rng_m))
                if rng.random() < clutter:
                    r += rng.uniform(0.05, 0.3)
                st_.append(true_stamps[i])
                xy.append([mount_x, side * r])
                sides.append(side)
    dots = wg.anchor_dots(
        np.array(st_), np.array(xy), np.array(sides), (mount_x, 0.0), true_stamps, odom_poses,
        key_stamps,
    )  # fmt: skip
    true_calib = np.array(
        [1 / (1 + dist_error), 1 / (1 + turn_error), -curvature / (1 + turn_error)]
    )
    return Synth(
        corners, true_stamps, true_poses, true_stamps, odom_poses, true_stamps, imu_rate,
        key_stamps, key_poses, dots, true_calib,
    )  # fmt: skip


def problem_of(s: Synth, *, imu: bool = True) -> wg.WindowProblem:
    return wg.WindowProblem(
        key_stamps_ns=s.key_stamps,
        key_poses=s.key_poses,
        odom_stamps_ns=s.odom_stamps,
        odom_poses=s.odom_poses,
        dots=s.dots,
        imu_stamps_ns=s.imu_stamps if imu else None,
        imu_yaw_rate=s.imu_rate if imu else None,
    )


def _rot_corners(c: np.ndarray, dtheta: float, shift: tuple[float, float]) -> np.ndarray:
    ctr = c.mean(axis=0)
    R = np.array([[np.cos(dtheta), -np.sin(dtheta)], [np.sin(dtheta), np.cos(dtheta)]])
    return (c - ctr) @ R.T + ctr + np.asarray(shift)


@pytest.fixture(scope="module")
def lap() -> Synth:
    return synth(laps=1, seed=1)


@pytest.fixture(scope="module")
def solved(lap: Synth) -> wg.WindowGraphResult:
    init = _rot_corners(lap.corners, 0.03, (0.02, -0.01))
    return wg.solve_window_graph(
        problem_of(lap), default_config(), initial_kind="rectangle", initial_corners=init
    )


def test_measured_stage_is_visibly_wrong(lap: Synth) -> None:
    # the synthetic odometry must actually drift, or the tests below prove nothing
    end_err = np.hypot(*(lap.odom_poses[-1, :2] - lap.true_poses[-1, :2]))
    assert end_err > 0.05


def test_rectangle_sides_and_corners_within_bound(lap: Synth, solved: wg.WindowGraphResult) -> None:
    sides, rms = corner_errors(solved.shape, lap.corners)
    assert solved.shape.kind == "rectangle"
    assert max(abs(s) for s in sides) < 0.003
    assert rms < 0.005


def test_trajectory_follows_truth(lap: Synth, solved: wg.WindowGraphResult) -> None:
    ref = wg.interpolate_poses(lap.true_stamps, lap.true_poses, lap.key_stamps)
    err = np.hypot(*(solved.poses[:, :2] - ref[:, :2]).T)
    meas = np.hypot(*(lap.key_poses[:, :2] - ref[:, :2]).T)
    assert np.sqrt(np.mean(err**2)) < 0.005
    assert np.sqrt(np.mean(err**2)) < 0.2 * np.sqrt(np.mean(meas**2))


def test_calibration_recovered(lap: Synth, solved: wg.WindowGraphResult) -> None:
    assert abs(solved.calibration[1] - lap.true_calib[1]) < 0.004  # turn scale
    assert abs(solved.calibration[2] - lap.true_calib[2]) < 0.01  # curvature (1/m)
    assert np.all(solved.calibration_std > 0)


def test_gyro_bias_from_stationary_period(lap: Synth, solved: wg.WindowGraphResult) -> None:
    assert solved.gyro_bias.shape[0] >= 1
    assert abs(solved.gyro_bias[0] - 0.0017) < 3e-4


def test_clutter_rejected_and_far_side_used(solved: wg.WindowGraphResult) -> None:
    a = solved.association
    assert a.n_gated + (a.n_assigned - a.n_inliers) > 0.01 * a.n_dots  # the 3 % clutter
    assert a.n_far_side > 0.2 * a.n_assigned
    assert all(n > 0 for n in a.per_edge)


def _longer_side_heading(corners: np.ndarray) -> float:
    e = [corners[(i + 1) % len(corners)] - corners[i] for i in range(len(corners))]
    j = int(np.argmax([np.hypot(*v) for v in e]))
    return float(np.arctan2(e[j][1], e[j][0]))


def test_uncertainty_is_reported(lap: Synth, solved: wg.WindowGraphResult) -> None:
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


@pytest.mark.parametrize("summary", ["stacked", "per_dot"])
def test_summary_forms_agree(lap: Synth, solved: wg.WindowGraphResult, summary: str) -> None:
    import dataclasses

    cfg = default_config()
    cfg = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, summary=summary))
    init = _rot_corners(lap.corners, 0.03, (0.02, -0.01))
    other = wg.solve_window_graph(
        problem_of(lap), cfg, initial_kind="rectangle", initial_corners=init
    )
    # same cost (stacked) or same robust loss (per-dot): the windows agree to well under 1 mm
    assert np.max(np.abs(other.shape.corners - solved.shape.corners)) < 1e-3


def test_polygon_model_on_the_same_data(lap: Synth) -> None:
    init = _rot_corners(lap.corners, 0.02, (0.01, 0.01))
    res = wg.solve_window_graph(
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
    res = wg.solve_window_graph(problem_of(s), cfg, initial_kind="rectangle", initial_corners=init)
    assert abs(res.mount_lateral_m - 0.01) < 3 * res.mount_lateral_std_m + 1e-3
    sides, rms = corner_errors(res.shape, s.corners)
    assert max(abs(x) for x in sides) < 0.003 and rms < 0.005


def test_mount_rotation_is_estimated() -> None:
    """A bracket yawed 10 mrad and rolled 10 mrad (drop 0.155 m): estimated, window kept."""
    roll, yaw = 0.01, 0.01
    s = synth(laps=1, seed=4, mount_yaw_error=yaw, mount_y_error=roll * wg._DEFAULT_DROP_M)
    init = _rot_corners(s.corners, 0.02, (0.01, 0.0))
    cfg = default_config()
    results = {}
    for on in (False, True):
        wc = dataclasses.replace(cfg.window, calibrate_mount_rotation=on)
        results[on] = wg.solve_window_graph(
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


def test_mount_columns_move_dots_as_a_rotated_ray() -> None:
    """ω × q to first order: a yaw turns a dot about the laser, roll/pitch shift it by the drop."""
    d = wg.AnchoredDots(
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


def test_paper_switches_off_calibration_and_gyro(lap: Synth) -> None:
    import dataclasses

    cfg = paper_config()
    cfg = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, enabled=True))
    init = _rot_corners(lap.corners, 0.03, (0.02, -0.01))
    res = wg.solve_window_graph(
        problem_of(lap), cfg, initial_kind="rectangle", initial_corners=init
    )
    np.testing.assert_allclose(res.calibration, [1.0, 1.0, 0.0], atol=1e-6)
    assert res.gyro_bias.shape == (0,)


# --------------------------------------------------------------------------- pieces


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
    e = wg.OdometryEdge(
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
    v.insert(wg.X(0), gtsam.Pose2(*pose))
    v.insert(wg.KEY_W, gtsam.Pose2(*wpose))
    v.insert(wg.KEY_S, np.array([1.8, 0.9]))
    rows = wg._summary_rows(
        np.array([[0.0, 0.3], [0.05, 0.31], [0.02, -0.8], [0.1, 0.2]]), np.ones(4), "quadratic"
    )
    f = wg._dot_summary_factor(wg.RectangleModel(), wg.X(0), j, rows)
    for a, n in zip(_analytic_jacobians(f, v), _numeric_jacobians(f, v), strict=True):
        np.testing.assert_allclose(a, n, atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(
    pose=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-3.1, 3.1)),
    line=st.tuples(st.floats(-3.1, 3.1), st.floats(-2, 2)),
)
def test_polygon_dot_factor_jacobians(pose: tuple, line: tuple) -> None:
    v = gtsam.Values()
    v.insert(wg.X(0), gtsam.Pose2(*pose))
    v.insert(wg.L(0), np.array(line))
    rows = wg._summary_rows(np.array([[0.0, 0.3], [0.05, 0.31]]), np.ones(2), "quadratic")
    f = wg._dot_summary_factor(wg.PolygonModel(3), wg.X(0), 0, rows)
    for a, n in zip(_analytic_jacobians(f, v), _numeric_jacobians(f, v), strict=True):
        np.testing.assert_allclose(a, n, atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(
    pa=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-3.1, 3.1)),
    rel=st.tuples(st.floats(-0.05, 0.05), st.floats(-0.01, 0.01), st.floats(-0.2, 0.2)),
    calib=st.tuples(st.floats(0.95, 1.05), st.floats(0.95, 1.05), st.floats(-0.05, 0.05)),
)
def test_odometry_factor_jacobians(pa: tuple, rel: tuple, calib: tuple) -> None:
    e = wg.OdometryEdge(
        np.array([0.01, 0.02]),
        np.array([0.01, 0.05]),
        np.array([0.005, 0.02]),
        0.07,
        0.03,
        0.03,
        0.07,
    )
    f = wg._odometry_factor(e, 0, np.array([0.01, 0.01, 0.01, 0.01]), (0.08, 0.5, 0))
    v = gtsam.Values()
    a = gtsam.Pose2(*pa)
    v.insert(wg.X(0), a)
    v.insert(wg.X(1), a.compose(gtsam.Pose2(*rel)))
    v.insert(wg.KEY_C, np.array(calib))
    v.insert(wg.B(0), np.array([0.002]))
    v.insert(wg.KEY_G, np.array([1.01]))
    for an, nu in zip(_analytic_jacobians(f, v), _numeric_jacobians(f, v), strict=True):
        np.testing.assert_allclose(an * 0.01, nu, atol=1e-5)  # whitened by σ = 0.01


def test_quadratic_summary_equals_sum_of_squares() -> None:
    rng = np.random.default_rng(3)
    o = rng.normal(size=(7, 2))
    info = rng.uniform(0.5, 2.0, 7)
    rows = wg._summary_rows(o, info, "quadratic")
    assert rows.shape == (3, 3)
    for _ in range(5):
        z = rng.normal(size=3)
        direct = np.sum(info * (z[0] + o @ z[1:]) ** 2)
        assert abs(np.sum((rows @ z) ** 2) - direct) < 1e-9 * max(1.0, direct)


def test_associate_respects_facing_and_gate() -> None:
    c = np.array([[0, 0], [2, 0], [2, 1], [0, 1]], dtype=float)
    dots = np.array([[1.0, 0.001], [1.0, 0.999], [1.0, 0.5], [1.0, -0.002]])
    origins = np.array([[1.0, 0.1], [1.0, 0.1], [1.0, 0.4], [1.0, 0.9]])
    edge, r = wg.associate(dots, origins, c, gate_m=0.03)
    # bottom seen from above; top seen across the window (far side); a dot in the
    # middle matches nothing; the last dot is near the bottom but its ray runs downward
    # from y = 0.9, i.e. it crossed the bottom edge from inside: still the bottom
    assert list(edge) == [0, 2, -1, 0]
    assert abs(r[0] + 0.001) < 1e-12 and abs(r[3] - 0.002) < 1e-12
    # a ray travelling inward (from outside) never matches
    e2, _ = wg.associate(np.array([[1.0, 0.001]]), np.array([[1.0, -0.2]]), c, gate_m=0.03)
    assert e2[0] == -1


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
    d = wg.anchor_dots(dstamp, dxy, np.ones(30), (0.0, 0.0), ts, poses, keys)
    at = wg.interpolate_poses(ts, poses, dstamp)
    expect = compose_points(at[np.arange(30)], dxy)
    got = d.world(wg.interpolate_poses(ts, poses, keys))
    np.testing.assert_allclose(got, expect, atol=1e-12)
    assert np.all(keys[d.key] <= dstamp)


def test_bad_inputs_raise_named_errors(lap: Synth) -> None:
    with pytest.raises(InputError, match="anchor_dots"):
        wg.anchor_dots(
            [0], [[np.nan, 0.0]], [1], (0, 0), lap.true_stamps, lap.true_poses, lap.key_stamps
        )
    empty = lap.dots.select(np.zeros(len(lap.dots), dtype=bool))
    p = problem_of(lap)
    with pytest.raises(EstimationError, match="no frame dots"):
        wg.solve_window_graph(
            wg.WindowProblem(p.key_stamps_ns, p.key_poses, p.odom_stamps_ns, p.odom_poses, empty),
            default_config(), initial_corners=lap.corners,
        )  # fmt: skip
    with pytest.raises(InputError, match="keyframe"):
        wg.WindowProblem(p.key_stamps_ns, p.key_poses[:-1], p.odom_stamps_ns, p.odom_poses, p.dots)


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
        wg.OdometryEdge(
            np.array([0.01, 0.02]), np.array([0.01, 0.05]), np.array([0.005, 0.02]),
            0.07, 0.03, 0.03, 0.07,
        ),
        wg.OdometryEdge(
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
        return [
            (j, wg._summary_rows(off + 0.01 * j, np.full(4, 1e4), "quadratic", lat)) for j in js
        ]

    items = [
        (0, (edges[0], sig, gys[0]), dot_terms((0, 2))),
        (1, (edges[1], sig, gys[1]), []),
        (2, None, dot_terms((1,))),
    ]
    v = gtsam.Values()
    x = gtsam.Pose2(*pa)
    for k in range(3):
        v.insert(wg.X(k), x)
        x = x.compose(gtsam.Pose2(*rel))
    v.insert(wg.KEY_C, np.array([1.01, 0.98, 0.01]))
    if gyro:
        v.insert(wg.B(0), np.array([0.002]))
        v.insert(wg.B(1), np.array([-0.001]))
        v.insert(wg.KEY_G, np.array([1.01]))
    model: wg.WindowModel
    if polygon:
        model = wg.PolygonModel(3)
        for j in range(3):
            v.insert(wg.L(j), np.array([wpose[2] + 2.1 * j, 0.5 + 0.2 * j]))
    else:
        model = wg.RectangleModel()
        v.insert(wg.KEY_W, gtsam.Pose2(*wpose))
        v.insert(wg.KEY_S, np.array([1.8, 0.9]))
    if mount:
        v.insert(wg.KEY_M, np.array([0.002]))
    if rotation:
        v.insert(wg.KEY_R, np.array([0.01, -0.008, 0.012]))
    f = wg._block_factor(model, items, mount, rotation)
    sep = [
        wg._odometry_factor(e, k, sig, gy) for k, (e, gy) in enumerate(zip(edges, gys, strict=True))
    ]
    sep += [
        wg._dot_summary_factor(model, wg.X(k), j, rows, None, mount, rotation)
        for k, _, terms in items
        for j, rows in terms
    ]
    assert f.error(v) == pytest.approx(sum(g.error(v) for g in sep), rel=1e-12)
    for an, nu in zip(_analytic_jacobians(f, v), _numeric_jacobians(f, v), strict=True):
        np.testing.assert_allclose(an, nu, atol=1e-4)


def test_grouped_and_separate_factors_solve_alike(lap: Synth, solved: wg.WindowGraphResult) -> None:
    """Same problem with and without keyframe grouping: the same window to 0.05 mm."""
    cfg = default_config()
    init = _rot_corners(lap.corners, 0.03, (0.02, -0.01))
    b = wg.solve_window_graph(
        problem_of(lap),
        dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, group_by_keyframe=False)),
        initial_kind="rectangle",
        initial_corners=init,
    )
    a = solved
    assert a.stats["factors"] < b.stats["factors"]
    np.testing.assert_allclose(a.shape.corners, b.shape.corners, atol=5e-5)
