"""Where live records come from: any iterable, a replayed log, or the robot's drivers."""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from wsr_gtsam.config import TopicsConfig
from wsr_gtsam.errors import ConfigError, DeviceError, WsrError
from wsr_gtsam.io.log import LogReader
from wsr_gtsam.records import Mount, Record, WindowTruth

if TYPE_CHECKING:  # types only: drivers/ imports wsr_gtsam, see HardwareSource.__iter__
    from drivers.base import BaseConfig
    from drivers.lidar import LidarConfig

log = logging.getLogger(__name__)


class Source(Protocol):
    """Where live records come from. Iterating blocks until the next record is there
    and ends when the source does; ``close()`` (from another thread) makes it end soon."""

    name: str
    mount: Mount | None  # base_link → laser, None: take it from the configuration
    window_truth: WindowTruth | None

    def __iter__(self) -> Iterator[Record]: ...

    def close(self) -> None: ...


class RecordsSource:
    """Records from any iterable, paced by their stamps at ``rate``× real time (None: no pacing).

    ``due(record)`` is the monotonic time (s) a record is scheduled for, so the
    runner can say how far behind schedule it is. Records whose stamp lies
    before one already sent (out of order) are sent at once.
    """

    def __init__(
        self,
        records: Iterable[Record],
        rate: float | None = None,
        *,
        name: str = "records",
        mount: Mount | None = None,
        window_truth: WindowTruth | None = None,
    ) -> None:
        if rate is not None and not (math.isfinite(rate) and rate > 0):
            raise ConfigError(f"live rate: expected a positive number or max, got {rate}")
        self.name = name
        self.mount = mount
        self.window_truth = window_truth
        self.rate = rate
        self._records = records
        self._stop = threading.Event()
        self._t0: float | None = None
        self._s0 = 0

    def due(self, record: Record) -> float | None:
        """Monotonic time (s) the record is due; None when not paced."""
        if self.rate is None or self._t0 is None:
            return None
        return self._t0 + (record.stamp_ns - self._s0) * 1e-9 / self.rate

    def __iter__(self) -> Iterator[Record]:
        for rec in self._records:
            if self._stop.is_set():
                return
            if self._t0 is None:
                self._t0, self._s0 = time.monotonic(), rec.stamp_ns
            due = self.due(rec)
            if due is not None:
                wait = due - time.monotonic()
                if wait > 0 and self._stop.wait(wait):
                    return
            yield rec

    def close(self) -> None:
        self._stop.set()


class ReplaySource(RecordsSource):
    """A log (``.mcap`` or rosbag2 directory) replayed in stamp order at ``rate``× (None: max)."""

    def __init__(
        self,
        path: str | Path,
        rate: float | None = 1.0,
        *,
        topics: TopicsConfig = TopicsConfig(),  # noqa: B008 - frozen, so sharing is safe
    ) -> None:
        self.reader = LogReader(path, topics)
        self.summary = self.reader.summary()
        super().__init__(
            self.reader.records(),
            rate,
            name=str(path),
            mount=self.reader.mount,
            window_truth=self.reader.window_truth,
        )

    @property
    def inline(self) -> bool:
        """Unpaced, from memory: iterating never waits, so the runner needs no reader thread."""
        return self.rate is None

    def __iter__(self) -> Iterator[Record]:
        try:
            yield from super().__iter__()
        finally:
            self.reader.close()


class HardwareSource:
    """The robot: wheel base (commands, odometry) and RPLIDAR (scans) via ``drivers/``.

    One loop at ``rate_hz`` asks the optional controller (tele-op or a script, as
    for ``wsr record``) for a velocity, sends it, reads odometry and collects the
    lidar's scans; device losses and returns are logged as warnings and the loop
    carries on. The motors are stopped when the iteration ends. Stamps are the
    drivers' wall-clock stamps.
    """

    def __init__(
        self,
        lidar_port: str | None,
        base_port: str | None,
        *,
        controller: Callable[[float], tuple[float, float] | None] | None = None,
        lidar_config: LidarConfig | None = None,
        base_config: BaseConfig | None = None,
        mount: Mount | None = None,
        rate_hz: float = 30.0,
    ) -> None:
        if lidar_port is None and base_port is None:
            raise DeviceError("live: give a lidar port, a base port, or both")
        if controller is not None and base_port is None:
            raise DeviceError("live: a controller needs a base port to drive")
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise DeviceError(f"live: rate_hz must be positive, got {rate_hz}")
        self.name = f"hardware(lidar={lidar_port}, base={base_port})"
        self.mount = mount
        self.window_truth: WindowTruth | None = None
        self.lidar_port, self.base_port = lidar_port, base_port
        self.controller = controller
        self.lidar_config, self.base_config = lidar_config, base_config
        self.rate_hz = rate_hz
        self._stop = threading.Event()

    def __iter__(self) -> Iterator[Record]:
        # Lazy: drivers/ sits above wsr_gtsam (it imports its records, errors and
        # config) and pulls in the serial and device SDKs, which only a hardware
        # run needs; a module-level import would make the two packages a circle.
        from drivers.base import Base
        from drivers.lidar import Lidar
        from drivers.recorder import StopRecording

        period = 1.0 / self.rate_hz
        with contextlib.ExitStack() as stack:
            base = lidar = None
            if self.base_port is not None:
                base = stack.enter_context(Base(self.base_port, self.base_config))
            if self.lidar_port is not None:
                lidar = stack.enter_context(Lidar(self.lidar_port, self.lidar_config))
            start = time.monotonic()
            next_tick = start
            try:
                while not self._stop.is_set():
                    if base is not None:
                        if self.controller is not None:
                            try:
                                u = self.controller(time.monotonic() - start)
                            except StopRecording:
                                return
                            if u is not None:
                                with contextlib.suppress(DeviceError):  # reported as events
                                    base.command(*u)
                        try:
                            odo = base.read_odometry()
                        except DeviceError:
                            odo = None
                        yield from base.poll_commands()
                        if odo is not None:
                            yield odo
                        while not base.events.empty():
                            _, _, text = base.events.get_nowait()
                            log.warning("base: %s", text)
                    if lidar is not None:
                        for ev in lidar.events():
                            log.warning("lidar: %s", ev.message)
                        yield from lidar.poll()
                    next_tick += period
                    delay = next_tick - time.monotonic()
                    if delay > 0:
                        self._stop.wait(delay)
                    else:
                        next_tick = time.monotonic()  # fell behind: do not try to catch up
            finally:
                if base is not None:
                    with contextlib.suppress(WsrError):
                        base.stop_motors()

    def close(self) -> None:
        self._stop.set()
