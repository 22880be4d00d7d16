"""Tele-operation from the keyboard (like the paper's keyop node) and scripted driving.

Keys (as turtlebot3_teleop / kobuki keyop): ``w``/``x`` or ↑/↓ raise/lower the
speed by ``v_step``, ``a``/``d`` or ←/→ turn left/right by ``omega_step``,
``s`` or space stop, ``q`` or Esc quits. Speeds are clipped to the base's
limits (:class:`~drivers.base.BaseConfig` ``max_v`` / ``max_omega``).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import sys
import termios
import threading
import tty
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from drivers.base import Base, BaseConfig
from drivers.clock import REAL_CLOCK, Clock
from drivers.recorder import RecordingSummary, StopRecording, record
from wsr_gtsam.core.geometry import wrap
from wsr_gtsam.errors import DeviceError
from wsr_gtsam.records import Odometry

log = logging.getLogger(__name__)

KEYS_HELP = "w/x or ↑/↓: faster/slower   a/d or ←/→: turn   s/space: stop   q: quit"
_ARROWS = {b"\x1b[A": "w", b"\x1b[B": "x", b"\x1b[D": "a", b"\x1b[C": "d"}


@dataclass
class KeyState:
    """The target velocity of the keyboard: v (m/s), ω (rad/s) with their steps and limits."""

    max_v: float
    max_omega: float
    v_step: float = 0.01
    omega_step: float = 0.1
    v: float = 0.0
    omega: float = 0.0

    def press(self, key: str) -> bool:
        """Apply one key; returns False for quit."""
        if key in ("q", "\x1b", "\x03"):
            return False
        if key == "w":
            self.v += self.v_step
        elif key == "x":
            self.v -= self.v_step
        elif key == "a":
            self.omega += self.omega_step
        elif key == "d":
            self.omega -= self.omega_step
        elif key in ("s", " "):
            self.v = self.omega = 0.0
        self.v = round(max(-self.max_v, min(self.max_v, self.v)), 6)
        self.omega = round(max(-self.max_omega, min(self.max_omega, self.omega)), 6)
        return True


def parse_keys(data: bytes) -> Iterator[str]:
    """Bytes typed on a terminal → key names (arrow escape sequences → w/x/a/d)."""
    i = 0
    while i < len(data):
        seq = data[i : i + 3]
        if seq in _ARROWS:
            yield _ARROWS[seq]
            i += 3
            continue
        yield chr(data[i]).lower()
        i += 1


class KeyboardController:
    """A recorder controller reading keys from a terminal (or any readable fd) without blocking.

    Sends the current target every cycle, so the base watchdog only stops the
    robot when this program stalls or quits.
    """

    def __init__(self, state: KeyState, fd: int | None = None, *, echo: bool = True) -> None:
        self.state = state
        self.fd = sys.stdin.fileno() if fd is None else fd
        self.echo = echo
        self._saved: list | None = None  # type: ignore[type-arg]

    def __enter__(self) -> KeyboardController:
        if os.isatty(self.fd):
            self._saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)  # keys arrive one by one, unechoed
        if self.echo:
            sys.stderr.write(KEYS_HELP + "\n")
        return self

    def __exit__(self, *exc: object) -> None:
        if self._saved is not None:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            self._saved = None

    def __call__(self, elapsed_s: float) -> tuple[float, float]:
        ready, _, _ = select.select([self.fd], [], [], 0)
        if ready:
            data = os.read(self.fd, 64)
            if not data:
                raise StopRecording  # end of input
            for key in parse_keys(data):
                if not self.state.press(key):
                    raise StopRecording
            if self.echo:
                sys.stderr.write(
                    f"\rv = {self.state.v:+.2f} m/s   ω = {self.state.omega:+.2f} rad/s   "
                )
                sys.stderr.flush()
        return self.state.v, self.state.omega


class ScriptedController:
    """Drive a fixed plan: segments of (duration s, v m/s, ω rad/s); stops when it ends."""

    def __init__(self, segments: Sequence[tuple[float, float, float]], *, then_stop: bool = True):
        for i, (d, v, w) in enumerate(segments):
            if not (d > 0 and math.isfinite(v) and math.isfinite(w)):
                raise DeviceError(f"script segment {i}: need duration > 0 and finite speeds")
        self.segments = list(segments)
        self.then_stop = then_stop
        self.total_s = sum(d for d, _, _ in self.segments)

    def __call__(self, elapsed_s: float) -> tuple[float, float]:
        t = 0.0
        for d, v, w in self.segments:
            t += d
            if elapsed_s < t:
                return v, w
        if self.then_stop:
            raise StopRecording
        return 0.0, 0.0


def lap_script(
    length_m: float, width_m: float, v: float = 0.2, omega: float = 2.0, laps: int = 1
) -> ScriptedController:
    """A counter-clockwise rectangular lap: straight, turn 90° in place, four times per lap."""
    turn = (math.pi / 2) / omega
    one = [(length_m / v, v, 0.0), (turn, 0.0, omega), (width_m / v, v, 0.0), (turn, 0.0, omega)]
    return ScriptedController(one * 2 * laps)


class OdometryLapController:
    """Counter-clockwise rectangular laps closed on wheel odometry (the recorder's ``observe``).

    The plan is :func:`lap_script`'s (straight ``length_m``, turn 90° in place,
    straight ``width_m``, turn, …; poses in ``odom``, m and rad), but a segment
    ends when odometry says it is done rather than after a time, so a host that
    runs the loop late, or a watchdog stop, delays the lap without bending it.
    Turns aim at the planned cumulative heading, so errors do not pile up; a
    straight found more than ``realign_rad`` off its heading (a turn overrun by
    a stalled loop) turns back in place first. ``k_heading`` (1/s) and ``k_cross``
    (rad/s per m) add steering onto the planned edge; off by default, since the
    window graph fits the plain straight-and-turn path better (the wiggles cost
    about 5 mm on the sides in the drivers' lap test). Each segment ends ``lag_s``
    early, the distance the motors' lag coasts on. ``nominal_s`` is the lap's
    time at full speed.
    """

    def __init__(
        self,
        length_m: float,
        width_m: float,
        v: float = 0.2,
        omega: float = 2.0,
        laps: int = 1,
        *,
        lag_s: float = 0.05,
        k_heading: float = 0.0,
        k_cross: float = 0.0,
        realign_rad: float = 0.2,
    ) -> None:
        if not (length_m > 0 and width_m > 0 and v > 0 and omega > 0 and laps >= 1):
            raise DeviceError("odometry lap: need positive sides, speeds and at least one lap")
        self.v, self.omega = v, omega
        self.lag_s, self.k_heading, self.k_cross = lag_s, k_heading, k_cross
        self.realign_rad = realign_rad
        corners = [(0.0, 0.0), (length_m, 0.0), (length_m, width_m), (0.0, width_m)]
        # ("straight", start corner, end corner, heading) / ("turn", None, None, heading)
        self.plan: list[tuple[str, tuple[float, float], tuple[float, float], float]] = []
        for lap in range(laps):
            for i in range(4):
                h = lap * 2.0 * math.pi + i * math.pi / 2.0
                self.plan.append(("straight", corners[i], corners[(i + 1) % 4], h))
                self.plan.append(
                    ("turn", corners[(i + 1) % 4], corners[(i + 1) % 4], h + math.pi / 2)
                )
        self.nominal_s = laps * (2.0 * (length_m + width_m) / v + 2.0 * math.pi / omega)
        self.segment = 0
        self._pose: tuple[float, float, float] | None = None  # x, y, unwrapped θ
        self._theta_wrapped = 0.0

    def observe(self, odo: Odometry) -> None:
        """Take the latest wheel odometry (heading unwrapped across ±π)."""
        if self._pose is None:
            theta = odo.theta
        else:
            theta = self._pose[2] + wrap(odo.theta - self._theta_wrapped)
        self._theta_wrapped = odo.theta
        self._pose = (odo.x, odo.y, theta)

    def __call__(self, elapsed_s: float) -> tuple[float, float]:
        if self._pose is None:
            return 0.0, 0.0  # no odometry yet: stand still
        x, y, theta = self._pose
        while self.segment < len(self.plan):
            kind, a, b, h = self.plan[self.segment]
            err = h - theta
            if kind == "turn":
                if err <= self.omega * self.lag_s:
                    self.segment += 1
                    continue
                return 0.0, self.omega
            ux, uy = math.cos(h), math.sin(h)
            dx, dy = x - a[0], y - a[1]
            remaining = math.hypot(b[0] - a[0], b[1] - a[1]) - (dx * ux + dy * uy)
            if remaining <= self.v * self.lag_s:
                self.segment += 1
                continue
            if abs(err) > self.realign_rad:  # well off the edge's heading: turn back in place first
                return 0.0, math.copysign(self.omega, err)
            w = self.k_heading * err
            cross = ux * dy - uy * dx  # m left of the planned edge
            return self.v, max(-self.omega, min(self.omega, w - self.k_cross * cross))
        raise StopRecording


def teleop(
    base_port: str,
    *,
    lidar_port: str | None = None,
    out_path: str | Path | None = None,
    base_config: BaseConfig | None = None,
    duration_s: float | None = None,
    v_step: float = 0.01,
    omega_step: float = 0.1,
    fd: int | None = None,
    rate_hz: float = 30.0,
    clock: Clock | None = None,
) -> RecordingSummary | None:
    """Drive from the keyboard; with ``out_path``, record everything meanwhile (see ``record``).

    ``clock`` times the loop and the duration (real time by default, see :mod:`drivers.clock`).
    """
    clock = clock or REAL_CLOCK
    cfg = base_config or BaseConfig()
    state = KeyState(cfg.max_v, cfg.max_omega, v_step, omega_step)
    with KeyboardController(state, fd) as keys:
        if out_path is not None:
            return record(
                lidar_port,
                base_port,
                out_path,
                duration_s,
                controller=keys,
                base_config=cfg,
                rate_hz=rate_hz,
                clock=clock,
            )
        stop = threading.Event()
        with clock.participant(), Base(base_port, cfg, clock=clock) as base:
            start = clock.monotonic()
            try:
                while not stop.is_set():
                    elapsed = clock.monotonic() - start
                    if duration_s is not None and elapsed >= duration_s:
                        break
                    try:
                        base.command(*keys(elapsed))
                    except StopRecording:
                        break
                    except DeviceError as exc:
                        log.warning("%s", exc)
                    with contextlib.suppress(DeviceError):
                        base.read_odometry()
                    clock.sleep(1.0 / rate_hz)
            except KeyboardInterrupt:
                log.info("tele-op interrupted; motors stopped")
    return None
