"""A synthetic window-graph run: a rectangle lap, drifting odometry, gyro, exact frame hits."""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from wsr_gtsam.core.geometry import wrap_angle
from wsr_gtsam.core.window import model as wm
from wsr_gtsam.core.window import problem as wp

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
    dots: wp.AnchoredDots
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
    true_poses[:, 2] = wrap_angle(true_poses[:, 2])
    odom_poses = np.array(odo_p)
    odom_poses[:, 2] = wrap_angle(odom_poses[:, 2])
    imu_rate = (
        np.array(rates) * (1 + gyro_scale)
        + gyro_bias
        + 1.75e-4 / np.sqrt(dt) * rng.standard_normal(len(rates))
    )
    # keyframes on the odometry (distance or heading)
    keys = [0]
    for i in range(1, len(odom_poses)):
        p, q = odom_poses[keys[-1]], odom_poses[i]
        if np.hypot(*(q[:2] - p[:2])) >= keyframe_m or abs(wrap_angle(q[2] - p[2])) >= 0.1:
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
    dots = wp.anchor_ray_dots(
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


def problem_of(s: Synth, *, imu: bool = True) -> wp.WindowProblem:
    return wp.WindowProblem(
        key_stamps_ns=s.key_stamps,
        key_poses=s.key_poses,
        odom_stamps_ns=s.odom_stamps,
        odom_poses=s.odom_poses,
        dots=s.dots,
        imu_stamps_ns=s.imu_stamps if imu else None,
        imu_yaw_rate=s.imu_rate if imu else None,
    )


def one_pose_rectangle(
    a: float, b: float, start_offset_m: float = 0.0
) -> tuple[wm.RectangleModel, np.ndarray, gtsam.Values, gtsam.NonlinearFactorGraph]:
    """An ``a`` × ``b`` m rectangle centred on one pose X(0) at the origin, with weak
    (1 m / 1 rad) priors on the pose, the window pose and the size: the model, the true
    corners (CCW), the initial values (the truth shifted by ``start_offset_m``) and the graph."""
    model = wm.RectangleModel()
    truth = np.array([[-a / 2, -b / 2], [a / 2, -b / 2], [a / 2, b / 2], [-a / 2, b / 2]])
    values = gtsam.Values()
    model.insert(values, truth + start_offset_m)
    values.insert(wm.X(0), gtsam.Pose2())
    weak3 = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(wm.X(0), gtsam.Pose2(), weak3))
    graph.add(gtsam.PriorFactorPose2(wm.KEY_W, gtsam.Pose2(), weak3))
    graph.add(
        gtsam.PriorFactorVector(
            wm.KEY_S, np.array([a, b]), gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
        )
    )
    return model, truth, values, graph
