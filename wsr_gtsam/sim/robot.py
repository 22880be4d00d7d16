"""Differential-drive base, its wheel odometry and its IMU.

The physics runs in the *window* frame at a fixed step; the driver's command
goes through the firmware (nominal wheel radius and separation), a first-order
motor lag, actuator noise and wheel slip to the true wheel speeds on the
glass, which move the robot by the *true* radii and separation. Encoders see
the wheel rotation before slip. ``wheel_odometry`` then integrates the
quantised encoder angles with the nominal geometry, as the TurtleBot3 firmware
does, and ``imu_samples`` makes gyro and accelerometer readings from the true
motion.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from wsr_gtsam.errors import ConfigError
from wsr_gtsam.sim.presets import NoiseParams
from wsr_gtsam.types import FloatArray

GRAVITY = 9.80665  # m/s²

Box = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class RobotGeometry:
    """Nominal geometry of the base (m) and the boxes of its body in base_link (for occlusion).

    The paper's robot measures 189.7 × 138.7 × 191.9 mm: 189.7 mm across the
    wheels (base_link y), 138.7 mm long (x). The drive is TurtleBot3's.
    """

    wheel_radius_m: float = 0.033
    wheel_separation_m: float = 0.160
    length_m: float = 0.1387
    width_m: float = 0.1897
    body_boxes: tuple[Box, ...] = (
        ((-0.0694, -0.0949, 0.0), (0.0694, 0.0949, 0.066)),  # chassis across the wheels
        ((-0.0694, -0.0700, 0.066), (0.0694, 0.0700, 0.105)),  # board stack under the scanner
    )
    motor_tau_s: float = 0.05  # XM430 velocity-loop lag
    max_wheel_speed_radps: float = 6.6  # XM430-W210 no-load ≈ 77 rpm at 12 V

    def __post_init__(self) -> None:
        if not (self.wheel_radius_m > 0 and self.wheel_separation_m > 0):
            raise ConfigError("robot: wheel radius and separation must be positive")


@dataclass
class Trajectory:
    """The true motion at the physics rate, window frame; wheel angles before slip (rad)."""

    t: FloatArray  # s since the start
    x: FloatArray
    y: FloatArray
    theta: FloatArray  # unwrapped
    v: FloatArray  # true body speed (m/s)
    omega: FloatArray  # true yaw rate (rad/s)
    wheel_left: FloatArray  # encoder-side wheel angle (rad)
    wheel_right: FloatArray
    commands: list[tuple[float, float, float]] = field(default_factory=list)  # (t, v, ω)


class _OU:
    """Unit-variance Ornstein–Uhlenbeck process with correlation time tau (s)."""

    def __init__(self, rng: np.random.Generator, tau: float, dt: float, n: int = 1) -> None:
        self.rng = rng
        self.a = math.exp(-dt / tau) if tau > 0 else 0.0
        self.b = math.sqrt(1.0 - self.a * self.a)
        self.x = rng.standard_normal(n)

    def step(self) -> FloatArray:
        self.x = self.a * self.x + self.b * self.rng.standard_normal(len(self.x))
        return self.x


Driver = Callable[[float, tuple[float, float, float]], tuple[float, float]]
"""(t, true pose (x, y, θ) in the window frame) → command (v, ω); called at the command rate."""


def drive(
    start: tuple[float, float, float],
    driver: Driver,
    is_done: Callable[[], bool],
    geometry: RobotGeometry,
    noise: NoiseParams,
    rng: np.random.Generator,
    *,
    physics_hz: float = 200.0,
    command_hz: float = 20.0,
    max_duration_s: float = 3600.0,
) -> Trajectory:
    """Run the closed loop driver → firmware → motors → glass until ``is_done()``."""
    dt = 1.0 / physics_hz
    steps_per_cmd = max(1, round(physics_hz / command_hz))
    r_nom, b_nom = geometry.wheel_radius_m, geometry.wheel_separation_m
    r_l = r_nom * (1.0 + noise.wheel_radius_error[0])
    r_r = r_nom * (1.0 + noise.wheel_radius_error[1])
    b_true = b_nom * (1.0 + noise.wheel_separation_error)
    act = _OU(rng, noise.actuator_noise_tau_s, dt, 2)
    slip = _OU(rng, noise.slip_tau_s, dt, 2)
    alpha = dt / (geometry.motor_tau_s + dt)
    wmax = geometry.max_wheel_speed_radps

    x, y, th = start
    wl_act = wr_act = 0.0
    phi_l = phi_r = 0.0
    event_left = 0.0  # remaining duration of a traction-loss event (s), per wheel
    event_right = 0.0
    cmd_v = cmd_w = 0.0
    ts, xs, ys, ths, vs, ws, pl, pr = [0.0], [x], [y], [th], [0.0], [0.0], [0.0], [0.0]
    commands: list[tuple[float, float, float]] = []
    n_max = int(max_duration_s * physics_hz)
    k = 0
    while k < n_max:
        t = k * dt
        if k % steps_per_cmd == 0:
            if is_done():
                break
            cmd_v, cmd_w = driver(t, (x, y, th))
            commands.append((t, cmd_v, cmd_w))
        # firmware: inverse kinematics with the nominal geometry
        wl_tgt = max(-wmax, min(wmax, (cmd_v - 0.5 * cmd_w * b_nom) / r_nom))
        wr_tgt = max(-wmax, min(wmax, (cmd_v + 0.5 * cmd_w * b_nom) / r_nom))
        wl_act += alpha * (wl_tgt - wl_act)
        wr_act += alpha * (wr_tgt - wr_act)
        n_act = act.step()
        n_slip = slip.step()
        moving_l = abs(wl_tgt) > 1e-9 or abs(wl_act) > 1e-3
        moving_r = abs(wr_tgt) > 1e-9 or abs(wr_act) > 1e-3
        # a stopped Dynamixel holds position: no noise without motion
        wl = (
            wl_act
            + (noise.actuator_noise_frac * abs(wl_act) + noise.actuator_noise_abs_radps)
            * n_act[0]
            * moving_l
        )
        wr = (
            wr_act
            + (noise.actuator_noise_frac * abs(wr_act) + noise.actuator_noise_abs_radps)
            * n_act[1]
            * moving_r
        )
        if noise.slip_event_rate_hz > 0 and rng.random() < noise.slip_event_rate_hz * dt:
            if rng.random() < 0.5:
                event_left = noise.slip_event_duration_s
            else:
                event_right = noise.slip_event_duration_s
        s_l = noise.slip_std * abs(n_slip[0]) + (
            noise.slip_event_fraction if event_left > 0 else 0.0
        )
        s_r = noise.slip_std * abs(n_slip[1]) + (
            noise.slip_event_fraction if event_right > 0 else 0.0
        )
        event_left = max(0.0, event_left - dt)
        event_right = max(0.0, event_right - dt)
        phi_l += wl * dt
        phi_r += wr * dt
        vl = wl * r_l * (1.0 - min(s_l, 0.9))
        vr = wr * r_r * (1.0 - min(s_r, 0.9))
        v = 0.5 * (vl + vr)
        w = (vr - vl) / b_true
        # exact integration of a constant-twist step (arc)
        dth = w * dt
        if abs(dth) > 1e-9:
            rad = v / w
            x += rad * (math.sin(th + dth) - math.sin(th))
            y -= rad * (math.cos(th + dth) - math.cos(th))
        else:
            x += v * dt * math.cos(th + 0.5 * dth)
            y += v * dt * math.sin(th + 0.5 * dth)
        th += dth
        k += 1
        ts.append(k * dt)
        xs.append(x)
        ys.append(y)
        ths.append(th)
        vs.append(v)
        ws.append(w)
        pl.append(phi_l)
        pr.append(phi_r)
    else:
        raise ConfigError(f"simulation: the drive did not finish within {max_duration_s:.0f} s")
    return Trajectory(
        t=np.array(ts),
        x=np.array(xs),
        y=np.array(ys),
        theta=np.array(ths),
        v=np.array(vs),
        omega=np.array(ws),
        wheel_left=np.array(pl),
        wheel_right=np.array(pr),
        commands=commands,
    )


def wheel_odometry(
    t_odom: FloatArray,
    traj: Trajectory,
    geometry: RobotGeometry,
    ticks_per_rev: int,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Odometry (x, y, θ, v, ω) at times ``t_odom`` from quantised encoders, nominal geometry.

    Starts at (0, 0, 0): odom's origin is the first pose. Heading integrates
    (Δφ_R·r − Δφ_L·r)/b per step and position moves along the mid-step heading.
    """
    phl = np.interp(t_odom, traj.t, traj.wheel_left)
    phr = np.interp(t_odom, traj.t, traj.wheel_right)
    if ticks_per_rev > 0:
        q = 2.0 * np.pi / ticks_per_rev
        phl = np.floor(phl / q) * q
        phr = np.floor(phr / q) * q
    r, b = geometry.wheel_radius_m, geometry.wheel_separation_m
    dl = np.diff(phl, prepend=phl[0]) * r
    dr = np.diff(phr, prepend=phr[0]) * r
    ds = 0.5 * (dl + dr)
    dth = (dr - dl) / b
    th = np.cumsum(dth)
    mid = th - 0.5 * dth
    x = np.cumsum(ds * np.cos(mid))
    y = np.cumsum(ds * np.sin(mid))
    dt = np.diff(t_odom, prepend=t_odom[0] - (t_odom[1] - t_odom[0] if len(t_odom) > 1 else 1.0))
    return x, y, th, ds / dt, dth / dt


def imu_samples(
    t_imu: FloatArray,
    traj: Trajectory,
    noise: NoiseParams,
    rng: np.random.Generator,
    gravity_window: tuple[float, float, float],
) -> tuple[FloatArray, FloatArray]:
    """Gyro (N, 3) rad/s and accelerometer (N, 3) m/s² (specific force) in base_link.

    ``gravity_window`` is g in the window frame: (0, 0, −g) for a pane lying
    on the floor, (0, −g, 0) for a vertical façade with window +y up.
    """
    n = len(t_imu)
    rate = 1.0 / np.median(np.diff(t_imu)) if n > 1 else 100.0
    th = np.interp(t_imu, traj.t, traj.theta)
    w = np.interp(t_imu, traj.t, traj.omega)
    v = np.interp(t_imu, traj.t, traj.v)
    a_fwd = np.gradient(v, t_imu) if n > 1 else np.zeros(n)
    bias = np.array(noise.gyro_bias_radps)[None, :] + noise.gyro_bias_walk * np.sqrt(
        1.0 / rate
    ) * np.cumsum(rng.standard_normal((n, 3)), axis=0)
    gyro = bias + noise.gyro_noise_density * np.sqrt(rate) * rng.standard_normal((n, 3))
    gyro[:, 2] += w * (1.0 + noise.gyro_scale_error)
    gx, gy, gz = gravity_window
    c, s = np.cos(th), np.sin(th)
    g_body = np.column_stack([c * gx + s * gy, -s * gx + c * gy, np.full(n, gz)])
    accel = np.column_stack([a_fwd, v * w, np.zeros(n)]) - g_body
    accel += noise.accel_noise_density * np.sqrt(rate) * rng.standard_normal((n, 3))
    return gyro, accel
