"""The emulators' world: the simulator's scene and robot, stepped on the device clock.

The emulated devices do not model geometry of their own. The window, its 3D
frame and the lab or façade around it are a :class:`wsr_gtsam.sim.scene.Scene`
(its ray caster answers every laser ray); the robot has the simulator's
:class:`~wsr_gtsam.sim.robot.RobotGeometry` (nominal wheel radius and
separation, body boxes that block the steepest rays, XM430 lag and speed
limit) and suffers the systematic and random errors of a
:class:`~wsr_gtsam.sim.presets.NoiseParams` preset (true wheel radii and
separation, actuator noise, slip, laser noise, bracket error).

What differs from :func:`wsr_gtsam.sim.robot.drive` is only *who steps the
physics*: there the simulator's own driver in a batch loop, here the devices,
on demand, with whatever wheel rates the real driver has commanded. The
physics runs on the *device clock* (the emulators' :class:`~drivers.clock.Clock`,
seconds at which the emulated hardware does something; real time by default):
:meth:`World.advance_to` integrates in fixed sub-steps on a fixed time grid,
goal rates take effect at the first grid point after they were written, and
the pose and wheel angles at any recent instant are interpolated from the
grid. The motors read their encoders at the instant they answer the bus, the
lidar casts each ray at the instant its own revolution schedule says it was
measured; so a host too busy to run the emulators' threads on time produces
late bytes, never a world that moved differently from what the bytes say (and
with a :class:`~drivers.clock.LockstepClock` shared with the drivers, not even
late ones). Poses are kept in the window frame (as in the simulator); ``odom``
is the robot's first pose, as the simulator places it.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from wsr_gtsam.errors import ConfigError
from wsr_gtsam.records import Mount, WindowTruth
from wsr_gtsam.sim.motion import lap_path
from wsr_gtsam.sim.presets import NoiseParams, noise_preset
from wsr_gtsam.sim.robot import RobotGeometry
from wsr_gtsam.sim.scanner import ray_boxes, rpy_matrix
from wsr_gtsam.sim.scene import Scene, SceneKind, points_in_polygon
from wsr_gtsam.sim.simulate import SimConfig
from wsr_gtsam.types import FloatArray


@dataclass
class RobotState:
    """True pose in the window frame (m, rad wrapped) and encoder-side wheel angles (rad)."""

    x: float
    y: float
    theta: float
    phi_left: float = 0.0
    phi_right: float = 0.0


class World:
    """The robot on its window; thread-safe, stepped by the motor emulator, cast into by the lidar.

    ``corners`` is the frame's inner outline in the window frame (m, any simple
    polygon), ``start`` the robot's true first pose there (x, y, θ). ``noise``
    is a simulator preset name or :class:`NoiseParams`; the laser noise can be
    switched off per call (:meth:`cast_laser`) to compare with exact geometry.
    """

    def __init__(
        self,
        corners: npt.ArrayLike,
        start: tuple[float, float, float],
        *,
        kind: SceneKind = "lab",
        frame_height_m: float = 0.03,
        frame_width_m: float = 0.05,
        mount: Mount | None = None,
        robot: RobotGeometry | None = None,
        noise: str | NoiseParams = "ideal",
        range_min_m: float = 0.15,
        range_max_m: float = 12.0,
        seed: int = 0,
    ) -> None:
        self.scene = Scene(
            corners_window=np.asarray(corners, dtype=float),
            window_from_odom=tuple(float(v) for v in start),  # type: ignore[arg-type]
            kind=kind,
            frame_height_m=frame_height_m,
            frame_width_m=frame_width_m,
        )
        if not points_in_polygon(np.array([start[:2]], dtype=float), self.scene.corners_window)[0]:
            raise ConfigError(f"world: start {start[:2]} is not inside the window")
        self.mount = mount if mount is not None else Mount()
        self.robot = robot if robot is not None else RobotGeometry()
        self.noise = noise_preset(noise) if isinstance(noise, str) else noise
        self.range_min_m = range_min_m
        self.range_max_m = range_max_m
        self.start = start
        n = self.noise
        r = self.robot.wheel_radius_m
        # The robot's true geometry: the driver (like the firmware) uses the nominal one.
        self.true_radius_m = (r * (1 + n.wheel_radius_error[0]), r * (1 + n.wheel_radius_error[1]))
        self.true_separation_m = self.robot.wheel_separation_m * (1 + n.wheel_separation_error)
        self._mount_rot = rpy_matrix(*n.mount_error_rpy_rad) @ self.mount.matrix()
        self._rng_base = np.random.default_rng([seed, 1])
        self._rng_laser = np.random.default_rng([seed, 2])
        self._act = self._rng_base.standard_normal(2)  # unit OU states, as in sim.robot
        self._slip = self._rng_base.standard_normal(2)
        self._slip_event = [0.0, 0.0]  # remaining traction-loss time per wheel (s)
        self._wheel = [0.0, 0.0]  # lagged wheel rates (rad/s) before actuator noise
        self._state = RobotState(*start)
        self._lock = threading.Lock()
        # Device-clock physics (advance_to): grid time of _state, the goal rates in force,
        # and the grid's recent states (t, x, y, θ, φl, φr) for reads at past instants.
        self.substep_s = 0.005
        self._phys = threading.RLock()
        self._t: float | None = None
        self._goals = (0.0, 0.0)
        self._rates = (0.0, 0.0)
        self._history: deque[tuple[float, float, float, float, float, float]] = deque(maxlen=2000)

    @classmethod
    def from_sim(
        cls,
        config: SimConfig,
        start: tuple[float, float, float] | None = None,
        seed: int = 0,
    ) -> World:
        """The world of a simulator configuration; without ``start``, its lap's start pose."""
        if start is None:
            corners = np.array(config.corners, dtype=float)
            start = lap_path(
                corners, config.follow_distance_m, config.direction, 1, config.start
            ).start
        return cls(
            config.corners,
            start,
            kind=config.scene,
            frame_height_m=config.frame_height_m,
            frame_width_m=config.frame_width_m,
            mount=config.mount,
            robot=config.robot,
            noise=config.noise_model,
            range_min_m=config.range_min_m,
            range_max_m=config.range_max_m,
            seed=seed,
        )

    # ------------------------------------------------------------------ truth

    def truth(self) -> WindowTruth:
        """The emulated window in odom (the robot's first pose), as a simulated log has it."""
        return WindowTruth(
            corners=tuple((float(x), float(y)) for x, y in self.scene.corners_odom),
            frame_height_m=self.scene.frame_height_m,
            extra={"source": "drivers.emulators", "scene": self.scene.kind},
        )

    def state(self) -> RobotState:
        """A copy of the current true state (window frame)."""
        with self._lock:
            return dataclasses.replace(self._state)

    def pose_odom(self) -> tuple[float, float, float]:
        """True pose in odom (m, rad)."""
        s = self.state()
        xy = self.scene.window_to_odom_xy(np.array([[s.x, s.y]]))[0]
        th = s.theta - self.start[2]
        return float(xy[0]), float(xy[1]), math.atan2(math.sin(th), math.cos(th))

    # ------------------------------------------------------------------ base

    def step(self, dt: float, target_left: float, target_right: float) -> tuple[float, float]:
        """Advance ``dt`` s with the motors' goal wheel rates (rad/s, forward positive).

        One step of :func:`wsr_gtsam.sim.robot.drive`'s physics: first-order
        motor lag, speed limit, actuator noise, slip, true geometry, exact arc.
        Returns the wheel rates the encoders see (rad/s): what turned, before slip.
        """
        if not (dt > 0 and math.isfinite(dt)):
            return 0.0, 0.0
        g, n = self.robot, self.noise
        wmax = g.max_wheel_speed_radps
        targets = (max(-wmax, min(wmax, target_left)), max(-wmax, min(wmax, target_right)))
        alpha = dt / (g.motor_tau_s + dt)
        rng = self._rng_base
        a_act = math.exp(-dt / n.actuator_noise_tau_s) if n.actuator_noise_tau_s > 0 else 0.0
        a_slip = math.exp(-dt / n.slip_tau_s) if n.slip_tau_s > 0 else 0.0
        self._act = a_act * self._act + math.sqrt(1 - a_act**2) * rng.standard_normal(2)
        self._slip = a_slip * self._slip + math.sqrt(1 - a_slip**2) * rng.standard_normal(2)
        if n.slip_event_rate_hz > 0 and rng.random() < n.slip_event_rate_hz * dt:
            self._slip_event[int(rng.random() < 0.5)] = n.slip_event_duration_s
        rates, ground = [0.0, 0.0], [0.0, 0.0]
        for i in range(2):
            self._wheel[i] += alpha * (targets[i] - self._wheel[i])
            w = self._wheel[i]
            if abs(targets[i]) > 1e-9 or abs(w) > 1e-3:  # a stopped XM430 holds position
                w += (n.actuator_noise_frac * abs(w) + n.actuator_noise_abs_radps) * self._act[i]
            slip = n.slip_std * abs(self._slip[i])
            if self._slip_event[i] > 0:
                slip += n.slip_event_fraction
            self._slip_event[i] = max(0.0, self._slip_event[i] - dt)
            rates[i] = w
            ground[i] = w * self.true_radius_m[i] * (1.0 - min(slip, 0.9))
        v = 0.5 * (ground[0] + ground[1])
        omega = (ground[1] - ground[0]) / self.true_separation_m
        with self._lock:
            s = self._state
            dth = omega * dt
            if abs(dth) > 1e-9:
                rad = v / omega
                s.x += rad * (math.sin(s.theta + dth) - math.sin(s.theta))
                s.y -= rad * (math.cos(s.theta + dth) - math.cos(s.theta))
            else:
                s.x += v * dt * math.cos(s.theta)
                s.y += v * dt * math.sin(s.theta)
            s.theta = math.atan2(math.sin(s.theta + dth), math.cos(s.theta + dth))
            s.phi_left += rates[0] * dt
            s.phi_right += rates[1] * dt
        return rates[0], rates[1]

    # ------------------------------------------------------------------ device clock

    def _record(self) -> None:
        s = self._state
        assert self._t is not None
        self._history.append((self._t, s.x, s.y, s.theta, s.phi_left, s.phi_right))

    def advance_to(self, t: float) -> None:
        """Integrate up to the first grid point at or after device time ``t`` (s, monotonic).

        The first call only starts the clock. Whoever calls (bus, lidar, a tick)
        and however irregularly, the physics takes the same ``substep_s`` steps.
        """
        with self._phys:
            if self._t is None:
                self._t = t
                self._record()
                return
            while self._t < t:
                self._rates = self.step(self.substep_s, *self._goals)
                self._t += self.substep_s
                self._record()

    def set_goals(self, t: float, left: float, right: float) -> None:
        """Goal rates (rad/s) written at device time ``t``, in force from the next grid point."""
        with self._phys:
            self.advance_to(t)
            self._goals = (float(left), float(right))

    @property
    def wheel_rates(self) -> tuple[float, float]:
        """Rates (rad/s) the wheels turned at over the last sub-step (what the encoders see)."""
        return self._rates

    def _states_at(self, t: npt.ArrayLike) -> FloatArray:
        """Rows (x, y, θ, φl, φr) in the window frame at device times ``t`` (interpolated)."""
        tt = np.atleast_1d(np.asarray(t, dtype=float))
        with self._phys:
            if len(tt):
                self.advance_to(float(np.max(tt)))
            if not self._history:
                s = self._state
                row = [s.x, s.y, s.theta, s.phi_left, s.phi_right]
                return np.tile(np.array(row, dtype=float), (len(tt), 1))
            h = np.array(self._history, dtype=float)
        th = np.unwrap(h[:, 3])
        cols = [np.interp(tt, h[:, 0], h[:, k]) for k in (1, 2)]
        theta = np.interp(tt, h[:, 0], th)
        cols.append(np.arctan2(np.sin(theta), np.cos(theta)))
        cols += [np.interp(tt, h[:, 0], h[:, k]) for k in (4, 5)]
        return np.column_stack(cols)

    def wheel_angles_at(self, t: float) -> tuple[float, float]:
        """Encoder-side wheel angles (rad) at device time ``t``."""
        row = self._states_at(t)[0]
        return float(row[3]), float(row[4])

    def pose_odom_at(self, t: npt.ArrayLike) -> FloatArray:
        """True poses (x, y, θ) in odom at device times ``t`` (rows; m, rad)."""
        rows = self._states_at(t)
        xy = self.scene.window_to_odom_xy(rows[:, :2])
        th = rows[:, 2] - self.start[2]
        return np.column_stack([xy, np.arctan2(np.sin(th), np.cos(th))])

    # ------------------------------------------------------------------ laser

    def cast_laser(
        self,
        angles_ros_rad: FloatArray,
        *,
        noise: bool = True,
        at_s: npt.ArrayLike | None = None,
    ) -> FloatArray:
        """Ranges (m, inf = no return) of laser rays at the true pose.

        ``angles_ros_rad`` are counter-clockwise angles in the laser's x–y plane;
        ``at_s`` the device time of each ray (s, monotonic; one value or one per
        ray), None for the current state.
        With ``noise`` the rays carry the preset's angle jitter, bracket error,
        range noise, dropouts and glass returns, as ``sim.scanner`` makes them.
        """
        a = np.asarray(angles_ros_rad, dtype=float)
        nz = self.noise
        rng = self._rng_laser
        if noise and nz.angle_jitter_rad > 0:
            a = a + nz.angle_jitter_rad * rng.standard_normal(len(a))
        rot = self._mount_rot if noise else self.mount.matrix()
        d_base = np.column_stack([np.cos(a), np.sin(a), np.zeros_like(a)]) @ rot.T
        t_mount = np.array(self.mount.translation)
        t_body = ray_boxes(np.broadcast_to(t_mount, d_base.shape), d_base, self.robot.body_boxes)
        if at_s is None:
            pose = np.array([self.pose_odom()], dtype=float)
        else:
            pose = self.pose_odom_at(np.broadcast_to(np.asarray(at_s, dtype=float), a.shape))
        x, y, th = pose[:, 0], pose[:, 1], pose[:, 2]
        c, s = np.cos(th), np.sin(th)
        origin = np.column_stack(
            [x + c * t_mount[0] - s * t_mount[1], y + s * t_mount[0] + c * t_mount[1]]
        )
        o = np.column_stack([np.broadcast_to(origin, (len(a), 2)), np.full(len(a), t_mount[2])])
        d = np.column_stack(
            [c * d_base[:, 0] - s * d_base[:, 1], s * d_base[:, 0] + c * d_base[:, 1], d_base[:, 2]]
        )
        r = self.scene.cast(o, d)
        occluded = t_body < r
        if noise and nz.glass_return_prob > 0:
            cand = rng.random(len(r)) < nz.glass_return_prob
            if np.any(cand):
                tg = np.full(len(r), np.inf)
                tg[cand] = self.scene.glass_distance(o[cand], d[cand])
                r = np.where(cand & (tg < r) & ~occluded, tg, r)
        if noise:
            sigma = nz.range_noise_m + nz.range_noise_frac * np.where(np.isfinite(r), r, 0.0)
            if np.any(sigma > 0):
                r = r + sigma * rng.standard_normal(len(r))
        bad = occluded | ~np.isfinite(r) | (r < self.range_min_m) | (r > self.range_max_m)
        if noise and nz.dropout_prob > 0:
            bad |= rng.random(len(r)) < nz.dropout_prob
        return np.where(bad, np.inf, r)
