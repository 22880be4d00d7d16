"""RPLIDAR A2M8 driver on ``rplidar-roboticia``: revolutions → ROS-style :class:`Scan` records.

The library handles the request/descriptor exchanges (info, health, scan start,
stop, motor PWM). Its measurement iterator is not used: it blocks forever on a
silent device, restarts the scan when its buffer fills and drops no-return
measures. Instead a reader thread reads the stream with a serial timeout,
decodes packets with the library's decoder, resynchronises after a corrupt
packet, detects silence or unplugging within ``silence_timeout_s`` and
reconnects when the device answers again.

Conventions: the RPLIDAR measures clockwise degrees (seen from above the
scanner) and millimetres with 0 for "no return"; a :class:`Scan` has
counter-clockwise radians and metres with inf for no return. The laser frame's
+x is the scanner's 0° direction. Ray ``i`` of a scan is the ``i``-th measure in
time order, so ``angle_increment`` is negative (the head turns clockwise) and
ray ``i`` was measured at ``stamp_ns + i·time_increment``.

Stamps are the times the measures were taken, not when a busy host got round
to reading them: the device samples at a fixed rate (GET_SAMPLERATE), so a
chunk's last measure is about as old as the chunk and the ones before it are
one sample duration older each; :class:`MeasureClock` keeps the earliest such
bound (a late read only ever makes arrival times later) and follows slow drift.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import struct
import termios
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import serial
from rplidar import RPLidar, RPLidarException, _process_scan

from drivers.clock import REAL_CLOCK, Clock
from wsr_gtsam.errors import DeviceError
from wsr_gtsam.records import Scan

log = logging.getLogger(__name__)

PACKET_LEN = 5
# What a vanished serial port raises: pyserial's error, the OS's, or termios.error
# (tcflush/tcsetattr on a hung-up tty), which is neither.
PORT_ERRORS = (serial.SerialException, OSError, termios.error)
CMD_GET_SAMPLERATE = b"\x59"
SAMPLERATE_TYPE = 0x15


class MeasureClock:
    """Host time (ns) of each measure of a fixed-rate stream, from late-biased arrival bounds.

    ``update(bound_ns)`` takes an upper bound on the measure's time (its arrival
    less the sample durations of the measures queued behind it) and returns the
    estimate: the bound if it is earlier than the previous estimate plus one
    sample duration, else that prediction nudged by ``gain`` toward the bound
    (clock drift); a bound later by more than ``restart_s`` means the stream
    paused, and it restarts from the bound.
    """

    def __init__(self, sample_ns: float, gain: float = 0.01, restart_s: float = 0.1) -> None:
        self.sample_ns = float(sample_ns)
        self.gain = gain
        self.restart_ns = restart_s * 1e9
        self._last: float | None = None

    def reset(self) -> None:
        """Forget the stream (after a reconnect)."""
        self._last = None

    def skip(self, n: int) -> None:
        """``n`` measures were lost (corrupt): the next one is that much later."""
        if self._last is not None:
            self._last += n * self.sample_ns

    def update(self, bound_ns: float) -> int:
        if self._last is None:
            est = bound_ns
        else:
            pred = self._last + self.sample_ns
            late = bound_ns - pred
            # Earlier than predicted: the bound is the better estimate; much later: a pause.
            restart = late <= 0 or late > self.restart_ns
            est = bound_ns if restart else pred + self.gain * late
        self._last = est
        return int(est)


@dataclass(frozen=True)
class LidarConfig:
    """Scanner settings (A2M8 defaults)."""

    baudrate: int = 115200
    motor_pwm: int = 660  # A2 motor PWM (0–1023); 660 ≈ 10 Hz
    range_min_m: float = 0.15  # A2M8 datasheet
    range_max_m: float = 12.0
    min_measures: int = 20  # shorter revolutions (motor spinning up) are dropped
    silence_timeout_s: float = 0.5  # no byte for this long = device lost
    reconnect_interval_s: float = 0.3
    read_timeout_s: float = 0.05  # serial read timeout of the reader thread
    queue_size: int = 100  # scans kept for a slow consumer before the oldest is dropped
    sample_duration_us: float = 500.0  # standard scan, used if GET_SAMPLERATE is not answered


@dataclass(frozen=True)
class DeviceEvent:
    """A device came or went: ``kind`` is ``"lost"`` or ``"back"``; stamps in ns (its clock)."""

    stamp_ns: int
    device: str
    kind: str
    message: str
    gap_start_ns: int | None = None  # for "back": when the last good data arrived


@dataclass
class LidarStats:
    """Counters of the reader thread."""

    revolutions: int = 0
    measures: int = 0
    corrupt_packets: int = 0  # resynchronisations after a packet failing its check bits
    skipped_bytes: int = 0
    dropped_scans: int = 0  # discarded because the consumer fell behind
    disconnects: int = 0
    reconnects: int = 0
    gaps: list[tuple[int, int]] = field(default_factory=list)  # (last data, data again), ns


def measures_to_scan(
    angles_cw_deg: np.ndarray,
    distances_mm: np.ndarray,
    qualities: np.ndarray,
    stamps_ns: np.ndarray,
    next_start_ns: int,
    range_min_m: float,
    range_max_m: float,
) -> Scan:
    """One revolution of RPLIDAR measures (in time order) → a :class:`Scan`.

    ``next_start_ns`` is the first measure of the next revolution: the scan's
    ``scan_time`` runs from the first measure to it. Angles: ROS = −clockwise.
    A scan's angles are a line (``angle_min`` + i·``angle_increment``) while the
    measured ones scatter about it (encoder teeth, motor ripple), so the line is
    the least-squares fit to all of them, not the one through the first and last:
    the first measure of a revolution is the first past 0°, always on the same
    side of its slot, and anchoring the scan there turned every ray of it by that
    measure's jitter (in the drivers' lap test −2.2 mrad on average, up to −9 mrad:
    a roll of the scan plane that changed from scan to scan; 0.01 mrad with the
    fit). The increment's sign is negative, see the module docstring.
    """
    n = len(angles_cw_deg)
    if n < 2:
        raise DeviceError(f"lidar: a revolution needs at least 2 measures, got {n}")
    a = np.radians(np.asarray(angles_cw_deg, dtype=float))
    # unwrapped clockwise sweep (the head turns one way), then the best line through it
    sweep = np.concatenate([[0.0], np.cumsum(np.mod(np.diff(a), 2.0 * math.pi))])
    slope, intercept = np.polyfit(np.arange(n, dtype=float), sweep, 1)
    step = float(slope)
    first = float(a[0] + intercept)
    t0 = int(stamps_ns[0])
    scan_time = max(0.0, (next_start_ns - t0) * 1e-9)
    ranges = np.asarray(distances_mm, dtype=np.float32) / np.float32(1000.0)
    ranges[ranges <= 0] = np.inf  # 0 mm = no return
    return Scan(
        stamp_ns=t0,
        angle_min=float(-first),
        angle_increment=-step,
        time_increment=scan_time / n,
        scan_time=scan_time,
        range_min=range_min_m,
        range_max=range_max_m,
        ranges=ranges,
        intensities=np.asarray(qualities, dtype=np.float32),
    )


class _RPLidar(RPLidar):  # type: ignore[misc]
    """The library's device with two fixes: DTR on a pty, and no endless response wait."""

    def start_motor(self) -> None:
        try:
            self._serial.setDTR(False)  # A1 motor enable line; a pty has no modem lines
        except (OSError, serial.SerialException) as exc:
            self.logger.debug("setDTR failed (%s): not a real UART, ignored", exc)
        self._set_pwm(self._motor_speed)
        self.motor_running = True

    def stop_motor(self) -> None:
        self._set_pwm(0)
        time.sleep(0.001)
        try:
            self._serial.setDTR(True)
        except (OSError, serial.SerialException) as exc:
            self.logger.debug("setDTR failed (%s): not a real UART, ignored", exc)
        self.motor_running = False

    def _read_response(self, dsize: int) -> bytes:
        # The library polls in_waiting forever; a silent device must not hang us.
        deadline = time.monotonic() + max(1.0, 2 * float(self.timeout or 0))
        data = b""
        while len(data) < dsize:
            data += self._serial.read(dsize - len(data))
            if len(data) < dsize and time.monotonic() > deadline:
                raise RPLidarException(f"response timeout ({len(data)}/{dsize} bytes)")
        return data


class Lidar:
    """An RPLIDAR on ``port``; scans arrive in a queue filled by a reader thread.

    Use as a context manager, or ``start()`` / ``close()``. ``start()`` raises
    :class:`DeviceError` when the device cannot be opened at all; once running,
    losses and returns are reported as :class:`DeviceEvent` (see ``events()``)
    and logged, and the thread keeps trying to reconnect. Stamps and timeouts
    are read from ``clock`` (real time by default, see :mod:`drivers.clock`).
    """

    device = "lidar"

    def __init__(
        self, port: str, config: LidarConfig | None = None, *, clock: Clock | None = None
    ) -> None:
        self.port = str(port)
        self.config = config or LidarConfig()
        self.clock = clock or REAL_CLOCK
        self.stats = LidarStats()
        self.info: dict[str, Any] | None = None
        self.health: tuple[str, int] | None = None
        self._dev: _RPLidar | None = None
        self._scans: queue.Queue[Scan] = queue.Queue(maxsize=self.config.queue_size)
        self._events: queue.Queue[DeviceEvent] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.connected = False
        self._last_rx_ns = 0
        self._gap_start_ns: int | None = None
        self.sample_duration_us = self.config.sample_duration_us

    # ------------------------------------------------------------------ public
    def start(self) -> Lidar:
        """Connect, read info and health, spin the motor up, start scanning, start the thread."""
        try:
            self._connect()
        except (RPLidarException, *PORT_ERRORS) as exc:
            self._disconnect()
            raise DeviceError(f"{self.port}: RPLIDAR not answering ({exc})") from None
        self._thread = threading.Thread(target=self._run, name="lidar-reader", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread, the scan and the motor; release the port."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._dev is not None and self.connected:
            with contextlib.suppress(Exception):
                self._dev.stop()
                self._dev.stop_motor()
        self._disconnect()

    def __enter__(self) -> Lidar:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def get(self, timeout: float | None = None) -> Scan | None:
        """The next scan, waiting up to ``timeout`` s (None if none came)."""
        try:
            return self._scans.get(timeout=timeout)
        except queue.Empty:
            return None

    def poll(self) -> list[Scan]:
        """All scans received since the last call (does not wait)."""
        out: list[Scan] = []
        with contextlib.suppress(queue.Empty):
            while True:
                out.append(self._scans.get_nowait())
        return out

    def events(self) -> list[DeviceEvent]:
        """Connection events since the last call."""
        out: list[DeviceEvent] = []
        with contextlib.suppress(queue.Empty):
            while True:
                out.append(self._events.get_nowait())
        return out

    # ------------------------------------------------------------------ connection
    def _connect(self) -> None:
        cfg = self.config
        dev = _RPLidar(
            self.port,
            baudrate=cfg.baudrate,
            timeout=max(0.2, cfg.read_timeout_s),
            logger=log.getChild("rplidar"),
        )
        self._dev = dev
        dev.motor_speed = cfg.motor_pwm
        dev.stop()  # a scanner left streaming by a previous run would garble the replies
        dev.clean_input()
        self.info = dev.get_info()
        if not isinstance(self.info, dict):
            raise RPLidarException(f"get_info: {self.info}")
        self.health = dev.get_health()
        status, code = self.health
        if status != "Good":
            log.warning("%s: RPLIDAR health %s (error code %d)", self.port, status, code)
        self.sample_duration_us = self._sample_rate(dev)
        dev.start_motor()
        dev.start("normal")  # checks health, resets on error, reads the descriptor
        dev._serial.timeout = cfg.read_timeout_s
        self.connected = True
        self._last_rx_ns = self.clock.time_ns()

    def _sample_rate(self, dev: _RPLidar) -> float:
        """Standard-scan sample duration (µs): GET_SAMPLERATE's, or the configured one."""
        try:
            dev._send_cmd(CMD_GET_SAMPLERATE)
            dsize, single, dtype = dev._read_descriptor()
            if dsize != 4 or not single or dtype != SAMPLERATE_TYPE:
                raise RPLidarException(f"unexpected descriptor ({dsize}, {single}, {dtype:#x})")
            t_std, _t_express = struct.unpack("<HH", dev._read_response(4))
            if t_std <= 0:
                raise RPLidarException("zero sample duration")
            return float(t_std)
        except RPLidarException as exc:
            log.info(
                "%s: GET_SAMPLERATE not answered (%s); assuming %g µs",
                self.port,
                exc,
                self.config.sample_duration_us,
            )
            dev.clean_input()
            return float(self.config.sample_duration_us)

    def _disconnect(self) -> None:
        if self._dev is not None:
            with contextlib.suppress(Exception):
                self._dev.disconnect()
        self.connected = False

    def _lost(self, why: str) -> None:
        now = self.clock.time_ns()
        self._disconnect()
        self.stats.disconnects += 1
        self._gap_start_ns = self._last_rx_ns
        msg = f"{self.port}: RPLIDAR lost ({why}); reconnecting"
        log.warning(msg)
        self._events.put(DeviceEvent(now, self.device, "lost", msg))

    # ------------------------------------------------------------------ reader
    def _run(self) -> None:
        with self.clock.participant():
            self._read_loop()

    def _read_loop(self) -> None:
        cfg, host = self.config, self.clock
        buf = bytearray()
        rev: list[tuple[float, float, int, int]] = []  # angle°, mm, quality, stamp ns
        have_start = False  # the partial revolution after (re)connecting has no start
        in_resync = False
        byte_ns = 10 * 1e9 / cfg.baudrate  # 8N1: 10 bit times per byte
        # A measure cannot come faster than the device samples or the line carries it.
        measure_ns = max(self.sample_duration_us * 1e3, PACKET_LEN * byte_ns)
        clock = MeasureClock(measure_ns)
        next_try = 0.0
        while not self._stop.is_set():
            if not self.connected:
                if host.monotonic() < next_try:
                    host.wait(self._stop, 0.02)  # close() must not wait on the clock
                    continue
                next_try = host.monotonic() + cfg.reconnect_interval_s
                try:
                    self._connect()
                except (RPLidarException, ValueError, *PORT_ERRORS) as exc:
                    log.debug("%s: reconnect failed: %s", self.port, exc)
                    self._disconnect()
                    continue
                self.stats.reconnects += 1
                buf.clear()
                rev.clear()
                have_start = False
                measure_ns = max(self.sample_duration_us * 1e3, PACKET_LEN * byte_ns)
                clock = MeasureClock(measure_ns)
                continue
            assert self._dev is not None
            ser = self._dev._serial
            try:
                host.expect(cfg.read_timeout_s)
                chunk = ser.read(max(PACKET_LEN, ser.in_waiting))
            except (TypeError, *PORT_ERRORS) as exc:
                self._lost(f"read failed: {exc}")
                continue
            now = host.time_ns()
            if not chunk:
                if now - self._last_rx_ns > cfg.silence_timeout_s * 1e9:
                    self._lost(f"silent for {cfg.silence_timeout_s:g} s")
                continue
            buf.extend(chunk)
            while len(buf) >= PACKET_LEN:
                raw = bytes(buf[:PACKET_LEN])
                try:
                    new_scan, quality, angle, dist = _process_scan(raw)
                except RPLidarException:
                    # Slide one byte until the check bits line up again; count the event once.
                    if not in_resync:
                        self.stats.corrupt_packets += 1
                        log.debug("%s: corrupt packet %s skipped", self.port, raw.hex())
                    in_resync = True
                    self.stats.skipped_bytes += 1
                    del buf[0]
                    if self.stats.skipped_bytes % PACKET_LEN == 0:
                        clock.skip(1)
                    continue
                in_resync = False
                del buf[:PACKET_LEN]
                # The measures queued behind this one were taken after it, one sample each.
                t = clock.update(now - (len(buf) / PACKET_LEN) * measure_ns)
                self._last_rx_ns = now
                if self._gap_start_ns is not None:
                    self._report_back(now)
                self.stats.measures += 1
                if new_scan:
                    if have_start and len(rev) >= cfg.min_measures:
                        self._emit(rev, t)
                    rev = []
                    have_start = True
                if have_start:
                    rev.append((angle, dist, quality, t))

    def _report_back(self, now: int) -> None:
        assert self._gap_start_ns is not None
        gap = (self._gap_start_ns, now)
        self.stats.gaps.append(gap)
        msg = f"{self.port}: RPLIDAR back after a {(now - gap[0]) * 1e-9:.2f} s gap"
        log.warning(msg)
        self._events.put(DeviceEvent(now, self.device, "back", msg, gap_start_ns=gap[0]))
        self._gap_start_ns = None

    def _emit(self, rev: list[tuple[float, float, int, int]], next_start_ns: int) -> None:
        arr = np.array(rev, dtype=float)
        scan = measures_to_scan(
            arr[:, 0],
            arr[:, 1],
            arr[:, 2],
            np.array([r[3] for r in rev], dtype=np.int64),
            next_start_ns,
            self.config.range_min_m,
            self.config.range_max_m,
        )
        self.stats.revolutions += 1
        try:
            self._scans.put_nowait(scan)
        except queue.Full:
            with contextlib.suppress(queue.Empty):
                self._scans.get_nowait()
            self.stats.dropped_scans += 1
            self._scans.put_nowait(scan)
