"""Motion like the paper's Figure 2: laps along the frame at a set distance.

``lap_path`` lays out the waypoints (window frame): from the start (anywhere
inside the window) to the nearest point of the path that runs
``follow_distance_m`` inside the frame's inner outline, then ``laps`` laps
clockwise or counter-clockwise, then a short overrun past the loop's start so
that the last loop can close. ``TeleopDriver`` drives it like an operator at
the keyboard who watches the robot: stop, turn on the spot, drive straight,
steering gently back towards the line — and misjudging the robot's pose by a
slowly drifting few millimetres and tenths of a degree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from wsr_gtsam.core.model import wrap
from wsr_gtsam.errors import ConfigError
from wsr_gtsam.sim.scene import offset_polygon, points_in_polygon, validate_polygon
from wsr_gtsam.types import FloatArray

Direction = Literal["ccw", "cw"]


@dataclass(frozen=True)
class LapPath:
    """Waypoints of the drive (window frame, m) and the start pose (x, y, θ)."""

    waypoints: FloatArray  # (K, 2); the robot starts at waypoints[0]
    start: tuple[float, float, float]
    loop_start_index: int  # waypoint where the first lap begins
    lap_length_m: float


def lap_path(
    corners: FloatArray,
    follow_distance_m: float,
    direction: Direction,
    laps: int,
    start: tuple[float, float, float] | None = None,
    overrun_m: float = 0.15,
) -> LapPath:
    """Waypoints for ``laps`` laps at ``follow_distance_m`` inside the polygon ``corners``.

    Without ``start`` the robot starts on the path, in the middle of the path
    edge along window edge 0, heading along the lap direction.
    """
    if laps < 1:
        raise ConfigError(f"laps: need at least 1, got {laps}")
    if direction not in ("ccw", "cw"):
        raise ConfigError(f"direction: expected 'ccw' or 'cw', got {direction!r}")
    poly = validate_polygon(corners)
    inset = offset_polygon(poly, -follow_distance_m, "window (follow distance)")
    m = len(inset)
    # travel order: for cw go backwards, first edge = inset edge 0 reversed
    order = list(range(m)) if direction == "ccw" else [(1 - i) % m for i in range(m)]
    ring = inset[order]
    edges = np.roll(ring, -1, axis=0) - ring
    lap_length = float(np.sum(np.hypot(edges[:, 0], edges[:, 1])))
    if start is None:
        entry = 0.5 * (ring[0] + ring[1])
        k = 0
        e = edges[0]
        start = (float(entry[0]), float(entry[1]), math.atan2(e[1], e[0]))
        pts = [entry]
    else:
        sx, sy, _ = start
        clearance = offset_polygon(poly, -0.1, "window (start clearance)")
        if not points_in_polygon(np.array([[sx, sy]]), clearance)[0]:
            raise ConfigError(
                f"start: ({sx:.3f}, {sy:.3f}) is not inside the window with 0.1 m clearance"
            )
        # nearest point of the path
        p = np.array([sx, sy])
        best = (np.inf, 0, ring[0])
        for i in range(m):
            a, d = ring[i], edges[i]
            u = float(np.clip(np.dot(p - a, d) / np.dot(d, d), 0.02, 0.98))
            q = a + u * d
            dist = float(np.hypot(*(p - q)))
            if dist < best[0]:
                best = (dist, i, q)
        _, k, entry = best
        pts = [p, entry] if best[0] > 0.01 else [entry]
    loop_start = len(pts) - 1
    for _ in range(laps):
        pts += [ring[(k + 1 + j) % m] for j in range(m)]
        pts.append(entry)
    # overrun along the entry edge, short of its end
    nxt = ring[(k + 1) % m]
    room = float(np.hypot(*(nxt - entry))) - 0.03
    run = min(overrun_m, max(room, 0.0))
    if run > 0:
        u = (nxt - entry) / np.hypot(*(nxt - entry))
        pts.append(entry + run * u)
    return LapPath(np.array(pts), start, loop_start, lap_length)


@dataclass(frozen=True)
class DriverParams:
    """The operator's driving (m/s, rad/s, m/s², rad/s², s)."""

    speed_mps: float = 0.10
    turn_rate_radps: float = 0.5
    accel_mps2: float = 0.15
    ang_accel_radps2: float = 1.0
    lookahead_m: float = 0.15  # steer back to the line over this distance
    heading_gain: float = 2.0
    turn_tolerance_rad: float = 0.004
    hold_start_s: float = 1.0  # the log starts with the robot at rest
    hold_end_s: float = 1.0
    pause_s: float = 0.3  # the operator's pause between driving and turning


class TeleopDriver:
    """An operator who watches the robot (true pose + slowly drifting misjudgement)."""

    def __init__(
        self,
        path: LapPath,
        params: DriverParams,
        rng: np.random.Generator,
        command_hz: float,
        position_noise_m: float = 0.0,
        heading_noise_rad: float = 0.0,
        noise_tau_s: float = 3.0,
    ) -> None:
        self.wp = path.waypoints
        self.p = params
        self.rng = rng
        self.dt = 1.0 / command_hz
        self.seg = 0  # driving waypoints[seg] → waypoints[seg + 1]
        self.phase = "hold"
        self.phase_t0 = 0.0
        self.v = 0.0
        self.w = 0.0
        self.done = False
        self.sig = np.array([position_noise_m, position_noise_m, heading_noise_rad])
        self.a = math.exp(-self.dt / noise_tau_s) if noise_tau_s > 0 else 0.0
        self.err = self.sig * rng.standard_normal(3)

    def is_done(self) -> bool:
        """True once the drive has ended and the robot rested ``hold_end_s``."""
        return self.done

    def _ramp(self, cur: float, target: float, rate: float) -> float:
        step = rate * self.dt
        return cur + max(-step, min(step, target - cur))

    def __call__(self, t: float, pose: tuple[float, float, float]) -> tuple[float, float]:
        """The command (v, ω) at time t (s) for the true pose (window frame)."""
        self.err = self.a * self.err + math.sqrt(
            1 - self.a**2
        ) * self.sig * self.rng.standard_normal(3)
        x, y, th = pose[0] + self.err[0], pose[1] + self.err[1], pose[2] + self.err[2]
        p = self.p
        if self.phase == "hold":
            if t - self.phase_t0 >= p.hold_start_s:
                self.phase, self.phase_t0 = "turn", t
            return 0.0, 0.0
        if self.phase == "end":
            if t - self.phase_t0 >= p.hold_end_s:
                self.done = True
            return 0.0, 0.0
        a, b = self.wp[self.seg], self.wp[self.seg + 1]
        d = b - a
        length = float(np.hypot(*d))
        heading = math.atan2(d[1], d[0])
        if self.phase == "pause":
            self.v = self._ramp(self.v, 0.0, p.accel_mps2)
            self.w = self._ramp(self.w, 0.0, p.ang_accel_radps2)
            if t - self.phase_t0 >= p.pause_s:
                self.phase, self.phase_t0 = "turn", t
            return self.v, self.w
        if self.phase == "turn":
            e = wrap(heading - th)
            w_tgt = math.copysign(
                min(p.turn_rate_radps, math.sqrt(2 * p.ang_accel_radps2 * abs(e)) * 0.9), e
            )
            self.w = self._ramp(self.w, w_tgt, p.ang_accel_radps2)
            self.v = 0.0
            if abs(e) < p.turn_tolerance_rad:
                self.w = 0.0
                self.phase, self.phase_t0 = "drive", t
            return self.v, self.w
        # drive along the segment
        u = d / length
        rel = np.array([x, y]) - a
        along = float(rel @ u)
        cross = float(u[0] * rel[1] - u[1] * rel[0])  # > 0: left of the line
        remaining = length - along
        if remaining <= 0.002:
            self.v = 0.0
            self.w = 0.0
            self.seg += 1
            if self.seg + 1 >= len(self.wp):
                self.phase, self.phase_t0 = "end", t
            else:
                self.phase, self.phase_t0 = "pause", t
            return 0.0, 0.0
        v_tgt = min(p.speed_mps, math.sqrt(2 * p.accel_mps2 * remaining) * 0.8)
        v_tgt = max(v_tgt, 0.01)
        self.v = self._ramp(self.v, v_tgt, p.accel_mps2)
        e = wrap(heading - th) - math.atan2(cross, p.lookahead_m)
        w_lim = 0.5 * p.turn_rate_radps
        self.w = max(-w_lim, min(w_lim, p.heading_gain * e))
        return self.v, self.w
