"""Recorder: lidar + base → one MCAP log (plus /tf_static).

Schemas are the ROS 2 ones of docs/design.md, "Topics and log format".

One loop at ``rate_hz`` asks the controller (tele-op or a script) for a velocity,
sends it, reads the wheel odometry, collects the scans the lidar thread has
assembled and writes everything through :class:`~wsr_gtsam.io.log.LogWriter`.
Chunks are short (32 KiB) and ended by a flush at least every ``flush_interval_s``
(0.25 s by default, ≤ 1 s) so a power cut loses at most about that much; the
file it leaves has no footer, which ``wsr repair`` adds. A device that goes away mid-recording is
reconnected when it returns; the gap it left is logged as a warning (Python
logging and a ``rcl_interfaces/msg/Log`` on ``/rosout`` in the log) and listed
in the returned :class:`RecordingSummary`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from drivers.base import Base, BaseConfig
from drivers.clock import REAL_CLOCK, Clock
from drivers.lidar import Lidar, LidarConfig
from wsr_gtsam.config import TopicsConfig
from wsr_gtsam.errors import DeviceError, WsrError
from wsr_gtsam.io import ros_types as rt
from wsr_gtsam.io.log import LogWriter
from wsr_gtsam.records import Mount

log = logging.getLogger(__name__)

Controller = Callable[[float], "tuple[float, float] | None"]
"""Called each cycle with the seconds since the start: (v m/s, ω rad/s), or None to
send nothing (the base's watchdog then stops the motors). Raise :class:`StopRecording`
to end the recording. A controller with an ``observe(odometry)`` method is given
every wheel odometry record as it is read, to close its loop on it."""

ROSOUT = "/rosout"
LOG_MSG = "rcl_interfaces/msg/Log"
WARN = 30


class StopRecording(Exception):  # noqa: N818 - a control-flow signal, not an error
    """Raised by a controller to end the recording normally."""


@dataclass
class Gap:
    """A device's silence: from its last good data to its first again (ns, the drivers' clock)."""

    device: str
    start_ns: int
    end_ns: int | None  # None: still missing when the recording ended

    @property
    def duration_s(self) -> float | None:
        return None if self.end_ns is None else (self.end_ns - self.start_ns) * 1e-9


@dataclass
class RecordingSummary:
    """What a recording holds and what went wrong during it."""

    path: Path
    start_ns: int
    end_ns: int
    counts: dict[str, int] = field(default_factory=dict)  # cmd_vel / odom / scan → messages
    gaps: list[Gap] = field(default_factory=list)
    corrupt_packets: dict[str, int] = field(default_factory=dict)
    dropped_scans: int = 0
    watchdog_stops: int = 0
    flushes: int = 0
    warnings: list[str] = field(default_factory=list)
    stopped_by: str = "duration"  # duration / controller / interrupt / stop event

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9


def _rosout(stamp_ns: int, name: str, text: str) -> object:
    t = rt.typestore().types
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return t[LOG_MSG](
        stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
        level=WARN,
        name=name,
        msg=text,
        file=__file__.rsplit("/", 1)[-1],
        function="record",
        line=0,
    )


def record(
    lidar_port: str | None,
    base_port: str | None,
    out_path: str | Path,
    duration_s: float | None = None,
    *,
    controller: Controller | None = None,
    lidar_config: LidarConfig | None = None,
    base_config: BaseConfig | None = None,
    mount: Mount | None = None,
    topics: TopicsConfig | None = None,
    rate_hz: float = 30.0,
    flush_interval_s: float = 0.25,
    stop: threading.Event | None = None,
    clock: Clock | None = None,
) -> RecordingSummary:
    """Record until ``duration_s`` (s) passes, ``stop`` is set, the controller stops, or Ctrl-C.

    Either port may be None to record one device only. Raises
    :class:`DeviceError` when a device cannot be opened at the start; later
    losses are survived and reported. The motors are stopped on every exit.
    ``clock`` times the loop, the duration and the flushes and is given to both
    drivers (real time by default; :class:`~drivers.clock.LockstepClock` with
    emulated devices).
    """
    if lidar_port is None and base_port is None:
        raise DeviceError("record: give a lidar port, a base port, or both")
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise DeviceError(
            f"record: duration must be a positive number of seconds, got {duration_s}"
        )
    if not 0 < flush_interval_s <= 1.0:
        raise DeviceError(f"record: flush interval must be in (0, 1] s, got {flush_interval_s}")
    if controller is not None and base_port is None:
        raise DeviceError("record: a controller needs a base port to drive")
    out = Path(out_path)
    stop = stop or threading.Event()
    clock = clock or REAL_CLOCK
    lidar = Lidar(lidar_port, lidar_config, clock=clock) if lidar_port is not None else None
    base = Base(base_port, base_config, clock=clock) if base_port is not None else None
    counts = {"cmd_vel": 0, "odom": 0, "scan": 0}
    gaps: list[Gap] = []
    open_gaps: dict[str, Gap] = {}
    warnings: list[str] = []
    period = 1.0 / rate_hz
    with contextlib.ExitStack() as stack:
        stack.enter_context(clock.participant())  # this loop is one of the clock's threads
        if base is not None:
            stack.enter_context(base)
        if lidar is not None:
            stack.enter_context(lidar)
        # Short chunks, each ended by a flush: a crash loses at most the last one, and
        # `wsr repair` makes the footer-less file whole for any MCAP tool.
        writer = LogWriter(out, topics or TopicsConfig(), atomic=False, chunk_size=32 * 1024)
        stack.callback(writer.close)  # closed before the devices, which close later (LIFO)
        start_ns = clock.time_ns()
        start_mono = clock.monotonic()
        writer.write_mount(mount or Mount(), start_ns)
        writer.flush()
        flushes, last_flush = 1, clock.monotonic()
        stopped_by = "duration"

        def warn(stamp_ns: int, device: str, text: str) -> None:
            warnings.append(text)
            writer.write_message(
                ROSOUT, LOG_MSG, _rosout(stamp_ns, f"wsr.{device}", text), stamp_ns
            )

        def lost(stamp_ns: int, device: str, text: str, since_ns: int | None = None) -> None:
            if device not in open_gaps:
                g = Gap(device, since_ns or stamp_ns, None)
                open_gaps[device] = g
                gaps.append(g)
            warn(stamp_ns, device, text)

        def back(stamp_ns: int, device: str, text: str, since_ns: int | None = None) -> None:
            g = open_gaps.pop(device, None)
            if g is None:
                g = Gap(device, since_ns or stamp_ns, None)
                gaps.append(g)
            if since_ns is not None:
                g.start_ns = since_ns
            g.end_ns = stamp_ns
            warn(stamp_ns, device, text)

        observe = getattr(controller, "observe", None)
        try:
            next_tick = clock.monotonic()
            while not stop.is_set():
                elapsed = clock.monotonic() - start_mono
                if duration_s is not None and elapsed >= duration_s:
                    break
                if base is not None:
                    if controller is not None:
                        try:
                            u = controller(elapsed)
                        except StopRecording:
                            stopped_by = "controller"
                            break
                        if u is not None:
                            with contextlib.suppress(DeviceError):  # reported via the base's events
                                base.command(*u)
                    try:
                        odo = base.read_odometry()
                    except DeviceError:
                        odo = None
                    for cmd in base.poll_commands():
                        writer.write(cmd)
                        counts["cmd_vel"] += 1
                    if odo is not None:
                        writer.write(odo)
                        counts["odom"] += 1
                        if observe is not None:
                            observe(odo)
                    while not base.events.empty():
                        stamp, kind, text = base.events.get_nowait()
                        (lost if kind == "lost" else back)(stamp, "base", text)
                if lidar is not None:
                    for ev in lidar.events():
                        if ev.kind == "lost":
                            lost(ev.stamp_ns, "lidar", ev.message)
                        else:
                            back(ev.stamp_ns, "lidar", ev.message, ev.gap_start_ns)
                    for scan in lidar.poll():
                        writer.write(scan)
                        counts["scan"] += 1
                if clock.monotonic() - last_flush >= flush_interval_s:
                    writer.flush()
                    flushes += 1
                    last_flush = clock.monotonic()
                next_tick += period
                delay = next_tick - clock.monotonic()
                if delay > 0:
                    clock.sleep(delay)
                else:
                    next_tick = clock.monotonic()  # fell behind: do not try to catch up
            else:
                stopped_by = "stop event"
        except KeyboardInterrupt:
            stopped_by = "interrupt"
            log.warning("recording interrupted; stopping the motors and closing %s", out)
        finally:
            if base is not None:
                with contextlib.suppress(WsrError):
                    base.stop_motors()
                for cmd in base.poll_commands():
                    with contextlib.suppress(WsrError):
                        writer.write(cmd)
                        counts["cmd_vel"] += 1
            if lidar is not None:
                for scan in lidar.poll():
                    writer.write(scan)
                    counts["scan"] += 1
        end_ns = clock.time_ns()
        for g in open_gaps.values():
            text = f"{g.device}: still missing at the end, {(end_ns - g.start_ns) * 1e-9:.2f} s"
            warn(end_ns, g.device, text)
            log.warning(text)
    corrupt = {}
    if lidar is not None:
        corrupt["lidar"] = lidar.stats.corrupt_packets
    if base is not None:
        corrupt["base"] = base.stats.corrupt_packets
    summary = RecordingSummary(
        path=out,
        start_ns=start_ns,
        end_ns=end_ns,
        counts=counts,
        gaps=gaps,
        corrupt_packets=corrupt,
        dropped_scans=lidar.stats.dropped_scans if lidar is not None else 0,
        watchdog_stops=base.stats.watchdog_stops if base is not None else 0,
        flushes=flushes,
        warnings=warnings,
        stopped_by=stopped_by,
    )
    log.info(
        "recorded %s: %.1f s, %s, %d gap(s)", out, summary.duration_s, counts, len(summary.gaps)
    )
    return summary
