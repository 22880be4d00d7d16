"""Live: the one incremental estimator fed as messages arrive, streamed to a sink.

The library behind ``wsr live``. A :class:`Source` (a replayed log, a list of
records, or the hardware drivers) is read by a reader thread into a bounded
queue; the main thread releases records in stamp order through a bounded
reorder window and feeds them to the same :class:`~wsr_gtsam.core.estimator.Estimator`
that ``wsr optimize`` uses (each keyframe → one iSAM2 update, each loop → loop
factor + update, each scan → frame dots through the pipeline's
:class:`~wsr_gtsam.core.frames.FrameTracker`). About once per second of driving
the current trajectory, frame dots, loops and window go to the sink (Rerun) and,
when recording, to ``/wsr/path``, ``/wsr/frame_dots`` and ``/wsr/window`` in the
recorded log. With the window graph on (``config.window.enabled``, the
``default`` preset) the frame-aware estimate is kept current as well: every
``window_refresh_s`` of data a refresh of
:class:`~wsr_gtsam.core.window_live.LiveWindowGraph` (warm-started joint graph
of keyframes, window and calibration; the newest ``window_keyframes`` optimised,
the older ones summarised) is asked for and run on a background
thread as soon as the previous one is done; each result goes to the sink (stage
``window_graph``), to ``/wsr/window`` and ``/wsr/window_graph/path``, and its
latency into :class:`LiveResult` / ``live_stats.json``. When the input ends (or
on SIGINT/SIGTERM) the batch stages of
:func:`wsr_gtsam.pipeline.solve_stages` run over exactly what was received, so
the result equals ``wsr optimize`` over the recording.

Robustness (each counted in :class:`LiveResult` and logged):

* a stalled source: no data for ``stall_s`` → one warning; carries on when data returns;
* late or out-of-order messages: reordered by stamp within ``reorder_window_s``;
  older than what was already released → dropped, counted per topic, warned;
* a burst faster than processing: the queue is bounded (the reader blocks), so
  memory stays bounded; how far behind schedule it fell is reported;
* an iSAM2 update that throws (e.g. an indeterminant system after a loop):
  the graph is re-solved by batch LM and iSAM2 rebuilt from that solution.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import heapq
import json
import logging
import math
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from wsr_gtsam.config import Config, TopicsConfig
from wsr_gtsam.core.dots import FrameDots, anchor_dots, place
from wsr_gtsam.core.estimate import Estimate, Loop
from wsr_gtsam.core.estimator import Estimator
from wsr_gtsam.core.frames import FrameTracker
from wsr_gtsam.core.graph import pose_values, to_gtsam
from wsr_gtsam.core.metrics import WindowShapeLike
from wsr_gtsam.core.shape import WindowShape, fit_window, refine_window
from wsr_gtsam.core.solvers import IncrementalSolver, solve_lm
from wsr_gtsam.core.window_live import LiveWindowEstimate, LiveWindowGraph
from wsr_gtsam.errors import ConfigError, EstimationError, InputError, WsrError
from wsr_gtsam.records import (
    Command,
    Imu,
    Mount,
    Odometry,
    Record,
    Scan,
    TruePose,
    WindowTruth,
)

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

PATH_TOPIC = "/wsr/path"
DOTS_TOPIC = "/wsr/frame_dots"
WINDOW_TOPIC = "/wsr/window"
WINDOW_PATH_TOPIC = "/wsr/window_graph/path"  # keyframes of the frame-aware refresh
PATH_TYPE = "nav_msgs/msg/Path"
DOTS_TYPE = "sensor_msgs/msg/PointCloud2"
WINDOW_TYPE = "geometry_msgs/msg/PolygonStamped"
LIVE_STATS_FILE = "live_stats.json"

# Tie order of equal stamps: the log reader's (and simulator's) order, so a live
# run releases exactly the sequence a batch run reads.
_RANK: dict[type, int] = {Command: 0, Odometry: 1, Imu: 2, Scan: 3, TruePose: 4}


def _topic_of(record: object, topics: TopicsConfig) -> str:
    names = {
        Command: topics.cmd_vel,
        Odometry: topics.odom,
        Imu: topics.imu,
        Scan: topics.scan,
        TruePose: topics.ground_truth,
    }
    return names.get(type(record), type(record).__name__)


# --------------------------------------------------------------------------- sources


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
        from wsr_gtsam.io.log import LogReader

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
        lidar_config: Any = None,
        base_config: Any = None,
        mount: Mount | None = None,
        rate_hz: float = 30.0,
    ) -> None:
        from wsr_gtsam.errors import DeviceError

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
        from drivers.base import Base
        from drivers.lidar import Lidar
        from drivers.recorder import StopRecording
        from wsr_gtsam.errors import DeviceError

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


# --------------------------------------------------------------------------- reordering


class ReorderBuffer:
    """Releases records in stamp order once they are ``window_ns`` older than the newest.

    A record whose stamp lies before the last released one arrived too late to
    be put in order: it is dropped and counted per topic (``dropped``).
    """

    def __init__(self, window_ns: int, topics: TopicsConfig = TopicsConfig()) -> None:  # noqa: B008
        if window_ns < 0:
            raise ConfigError(f"live reorder window must be ≥ 0, got {window_ns} ns")
        self.window_ns = int(window_ns)
        self.topics = topics
        self.dropped: dict[str, int] = {}
        self._heap: list[tuple[int, int, int, Record, float]] = []
        self._seq = 0
        self._newest: int | None = None
        self._released: int | None = None

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, record: Record, due: float) -> list[tuple[Record, float]]:
        """Add one record (``due``: its schedule time, carried along); returns what is released."""
        stamp = record.stamp_ns
        if isinstance(stamp, bool) or not isinstance(stamp, int | np.integer):
            raise InputError(
                f"{_topic_of(record, self.topics)} message: stamp {stamp!r} "
                "is not integer nanoseconds"
            )
        stamp = int(stamp)
        if self._released is not None and stamp < self._released:
            topic = _topic_of(record, self.topics)
            n = self.dropped.get(topic, 0) + 1
            self.dropped[topic] = n
            if n <= 5 or n % 100 == 0:
                log.warning(
                    "%s message at stamp %d ns arrived %.3f s after newer data was processed "
                    "(reorder window %.3f s): dropped (%d so far)",
                    topic,
                    stamp,
                    (self._released - stamp) * 1e-9,
                    self.window_ns * 1e-9,
                    n,
                )
            return []
        heapq.heappush(self._heap, (stamp, _RANK.get(type(record), 9), self._seq, record, due))
        self._seq += 1
        if self._newest is None or stamp > self._newest:
            self._newest = stamp
        upto = self._newest - self.window_ns
        if self._heap[0][0] > upto:  # the common case: nothing old enough yet
            return []
        return self._release(upto)

    def flush(self) -> list[tuple[Record, float]]:
        """Release everything held (end of input, or the source went quiet)."""
        if not self._heap:
            return []
        return self._release(max(h[0] for h in self._heap))

    def _release(self, upto: int) -> list[tuple[Record, float]]:
        out: list[tuple[Record, float]] = []
        while self._heap and self._heap[0][0] <= upto:
            stamp, _, _, rec, due = heapq.heappop(self._heap)
            self._released = stamp
            out.append((rec, due))
        return out


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class LatencyStats:
    """Processing time of one kind of update (ms): count, median, p99, max."""

    n: int
    median_ms: float
    p99_ms: float
    max_ms: float

    @classmethod
    def of(cls, seconds: Iterable[float]) -> LatencyStats:
        a = np.asarray(list(seconds), dtype=float) * 1e3
        if a.size == 0:
            return cls(0, math.nan, math.nan, math.nan)
        return cls(
            int(a.size),
            float(np.median(a)),
            float(np.percentile(a, 99)),
            float(a.max()),
        )

    def as_dict(self) -> dict[str, float | int | None]:
        def num(v: float) -> float | None:
            return None if math.isnan(v) else v

        return {
            "n": self.n,
            "median_ms": num(self.median_ms),
            "p99_ms": num(self.p99_ms),
            "max_ms": num(self.max_ms),
        }


@dataclass
class LiveResult:
    """What a live run produced: the batch-equivalent result plus how the live part went.

    ``run`` is the :class:`~wsr_gtsam.pipeline.RunResult` of the batch stages
    over what was received (``run.estimate`` is the final LM estimate);
    ``live_estimate`` is the iSAM2 estimate at the end of the input.
    """

    run: Any  # wsr_gtsam.pipeline.RunResult
    live_estimate: Estimate | None
    keyframe_latency: LatencyStats
    loop_latency: LatencyStats
    scan_latency: LatencyStats
    wall_s: float  # first record to end of input (the final batch pass excluded)
    data_span_s: float  # stamp span of the processed records
    n_records: int
    late_dropped: dict[str, int] = field(default_factory=dict)
    invalid_dropped: int = 0
    stalls: int = 0
    longest_stall_s: float = 0.0
    max_behind_s: float = 0.0  # furthest behind the source's schedule (or its arrival)
    behind_at_end_s: float = 0.0
    max_queue_depth: int = 0
    queue_size: int = 0
    recoveries: int = 0  # iSAM2 failures recovered by a batch LM re-solve
    refreshes: int = 0
    finish_s: float = 0.0  # the final batch pass
    stopped_by: str = "end of input"
    record_path: Path | None = None
    loops_live: list[Loop] = field(default_factory=list)  # the loops iSAM2 took
    # frame-aware (window graph) refreshes while driving (``config.window.enabled``)
    window_refreshes: int = 0
    window_seeds: int = 0  # refreshes that were a batch solve of the prefix
    window_failures: int = 0  # requests that gave no window (too little data, or a failure)
    window_latency: LatencyStats = field(default_factory=lambda: LatencyStats.of(()))
    window_max_gap_s: float = math.nan  # longest stamp time between two refreshes' data
    window_first_s: float = math.nan  # stamp time of the first refresh's data since the start
    live_window: LiveWindowEstimate | None = None  # the last refresh

    @property
    def window_refresh_rate(self) -> float:
        """Frame-aware refreshes per second of data."""
        return self.window_refreshes / self.data_span_s if self.data_span_s > 0 else 0.0

    @property
    def realtime_factor(self) -> float:
        """Seconds of data processed per second of wall time."""
        return self.data_span_s / self.wall_s if self.wall_s > 0 else math.inf

    def stats_dict(self) -> dict[str, Any]:
        """Everything above as JSON-ready values (``live_stats.json``)."""
        rtf = self.realtime_factor
        return {
            "stopped_by": self.stopped_by,
            "n_records": self.n_records,
            "wall_s": self.wall_s,
            "data_span_s": self.data_span_s,
            "realtime_factor": None if math.isinf(rtf) else rtf,
            "finish_s": self.finish_s,
            "latency": {
                "keyframe": self.keyframe_latency.as_dict(),
                "loop": self.loop_latency.as_dict(),
                "scan": self.scan_latency.as_dict(),
                "window_refresh": self.window_latency.as_dict(),
            },
            "late_dropped": dict(self.late_dropped),
            "invalid_dropped": self.invalid_dropped,
            "stalls": self.stalls,
            "longest_stall_s": self.longest_stall_s,
            "max_behind_s": self.max_behind_s,
            "behind_at_end_s": self.behind_at_end_s,
            "max_queue_depth": self.max_queue_depth,
            "queue_size": self.queue_size,
            "isam2_recoveries": self.recoveries,
            "refreshes": self.refreshes,
            "window_graph": {
                "refreshes": self.window_refreshes,
                "per_s_of_data": self.window_refresh_rate,
                "seeds": self.window_seeds,
                "failures": self.window_failures,
                "latency": self.window_latency.as_dict(),
                "max_gap_s": None if math.isnan(self.window_max_gap_s) else self.window_max_gap_s,
                "first_s": None if math.isnan(self.window_first_s) else self.window_first_s,
            },
            "loops_live": [[lp.s, lp.e] for lp in self.loops_live],
            "record_path": None if self.record_path is None else str(self.record_path),
        }

    def summary_lines(self) -> list[str]:
        """A few lines for the CLI to print at the end."""

        def lat(name: str, s: LatencyStats) -> str:
            if s.n == 0:
                return f"{name}: none"
            return (
                f"{name}: {s.n} updates, median {s.median_ms:.3f} ms, "
                f"p99 {s.p99_ms:.3f} ms, max {s.max_ms:.3f} ms"
            )

        dropped = sum(self.late_dropped.values())
        return [
            f"live: {self.n_records} records, {self.data_span_s:.1f} s of data in "
            f"{self.wall_s:.2f} s ({self.realtime_factor:.1f}× real time), "
            f"stopped by {self.stopped_by}",
            lat("keyframe update", self.keyframe_latency),
            lat("loop update", self.loop_latency),
            lat("window graph refresh", self.window_latency)
            + (
                f"; {self.window_refresh_rate:.2f} per s of data, longest gap "
                f"{self.window_max_gap_s:.2f} s"
                if self.window_refreshes
                else ""
            ),
            f"behind schedule: max {self.max_behind_s:.3f} s, at the end "
            f"{self.behind_at_end_s:.3f} s; queue max {self.max_queue_depth}/{self.queue_size}",
            f"late drops {dropped}, invalid drops {self.invalid_dropped}, stalls {self.stalls}, "
            f"iSAM2 recoveries {self.recoveries}",
        ]


# --------------------------------------------------------------------------- the runner


class LiveSink(Protocol):
    """What the runner draws with (``wsr_gtsam.viz.rerun_sink.RerunSink`` fits)."""

    def log_trajectory(
        self, stage: str, stamps_ns: npt.ArrayLike, poses: npt.ArrayLike
    ) -> None: ...
    def log_dots(self, stage: str, xy: npt.ArrayLike) -> None: ...
    def log_window(self, stage: str, corners: npt.ArrayLike, label: str | None = None) -> None: ...
    def log_loops(self, poses: npt.ArrayLike, loops: Iterable[Loop]) -> None: ...
    def log_result(
        self,
        estimate: Estimate,
        *,
        dots_by_stage: Mapping[str, npt.ArrayLike] | None = None,
        shapes_by_stage: Mapping[str, WindowShapeLike | str | None] | None = None,
        truth_corners: npt.ArrayLike | None = None,
        truth_poses: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
    ) -> None: ...
    def flush(self) -> None: ...


@dataclass(frozen=True)
class LiveOptions:
    """How the live loop behaves (s are seconds; "stamp time" is the data's own time)."""

    reorder_window_s: float = 0.2  # stamp time a record may arrive late and still be ordered
    stall_s: float = 2.0  # wall time without data before the source counts as stalled
    queue_size: int = 1024  # records buffered between the reader and the estimator
    refresh_s: float = 1.0  # stamp time between refreshes of the sink / output topics
    min_refresh_wall_s: float = 0.25  # ... but not more often than this in wall time
    window_refresh_wall_s: float = 1.0  # least wall time between two live window fits
    live_fit_dots: int = 3000  # live window fits thin the dots to this many (final: config)
    flush_s: float = 1.0  # wall time between flushes of the recorded log (≤ 1 s)
    poll_s: float = 0.05  # how often an idle loop checks for stalls and stop requests
    solver: str | None = None  # final batch solver (None: config.adjust.solver)
    # Frame-aware refreshes (window graph, when ``config.window.enabled``): a new
    # one is asked for every ``window_refresh_s`` of stamp time (0: none) and
    # started as soon as the previous one is done, over the newest data.
    window_refresh_s: float = 0.5
    window_thread: bool = True  # on a background thread (False: in the loop; deterministic)
    window_iterations: int = 3  # LM iterations per warm refresh
    # keyframes a warm refresh optimises; older ones are marginalised into one
    # linear factor (``LiveWindowGraph``, bounded cost); 0: all of them
    window_keyframes: int = 150

    def __post_init__(self) -> None:
        for name in ("reorder_window_s", "stall_s", "refresh_s", "poll_s", "window_refresh_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"live {name}: expected a number ≥ 0, got {v}")
        if not 0 < self.flush_s <= 1.0:
            raise ConfigError(f"live flush_s: expected (0, 1] s, got {self.flush_s}")
        if self.queue_size < 1:
            raise ConfigError(f"live queue_size: expected ≥ 1, got {self.queue_size}")
        if self.window_iterations < 1:
            raise ConfigError(f"live window_iterations: expected ≥ 1, got {self.window_iterations}")
        if self.window_keyframes != 0 and self.window_keyframes < 10:
            raise ConfigError(
                f"live window_keyframes: expected 0 or ≥ 10, got {self.window_keyframes}"
            )


_END = object()


class _Handoff:
    """Bounded hand-over from the reader thread to the main loop, taken in bulk.

    A ``queue.Queue`` wakes the blocked reader on every ``get``: at hundreds of
    records per millisecond that passes the GIL back and forth per record, and
    each numpy call that releases the GIL in the estimator then waits out the
    reader's time slice. Here the main loop takes everything buffered at once
    and the reader is woken only when it waits for room (once per take), or the
    main loop only when it waits for data. Nothing waits in the reader that the
    main loop could already take, so there is no added latency.
    """

    def __init__(self, maxsize: int) -> None:
        self.maxsize = maxsize
        self._buf: collections.deque[Any] = collections.deque()
        self._cond = threading.Condition(threading.Lock())
        self._reader_waits = False
        self._taker_waits = False

    def put(self, item: Any, timeout: float) -> bool:
        """Append ``item``; waits up to ``timeout`` s for room, False if there was none."""
        with self._cond:
            if len(self._buf) >= self.maxsize:
                self._reader_waits = True
                self._cond.wait(timeout)
                self._reader_waits = False
                if len(self._buf) >= self.maxsize:
                    return False
            self._buf.append(item)
            if self._taker_waits:
                self._cond.notify_all()
            return True

    def take_all(self, timeout: float) -> list[Any]:
        """Everything buffered (oldest first); waits up to ``timeout`` s when empty."""
        with self._cond:
            if not self._buf:
                self._taker_waits = True
                self._cond.wait(timeout)
                self._taker_waits = False
            items = list(self._buf)
            self._buf.clear()
            if items and self._reader_waits:
                self._cond.notify_all()
            return items

    def empty(self) -> bool:
        return not self._buf

    def qsize(self) -> int:
        return len(self._buf)


class _WindowWorker:
    """Runs :class:`LiveWindowGraph` refreshes, on its own thread or inline (``threaded=False``).

    One refresh at a time: ``submit`` only when ``idle``; results (estimate or
    the reason there is none, with the request's wall time and data stamp) are
    taken by the main loop with ``take``, which publishes them. GTSAM's sparse
    algebra releases the GIL; the CustomFactor callbacks do not, so the main
    loop and the refresh share one core's worth of Python.
    """

    def __init__(self, graph: LiveWindowGraph, *, threaded: bool) -> None:
        self.graph = graph
        self._cond = threading.Condition(threading.Lock())
        self._job: tuple[Any, float, int] | None = None
        self._busy = False
        self._closed = False
        self.ready = False  # results wait in ``take`` (read without the lock: a hint)
        self._results: list[tuple[LiveWindowEstimate | None, str | None, float, int]] = []
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._loop, name="wsr-live-window", daemon=True)
            self._thread.start()

    def idle(self) -> bool:
        return not self._busy and self._job is None and not self._closed

    def submit(self, problem: Any, t_request: float, stamp: int) -> None:
        """Refresh over ``problem`` (a ``WindowProblem``); ``t_request``: monotonic s."""
        if self._thread is None:
            self._run((problem, t_request, stamp))
            return
        with self._cond:
            self._job = (problem, t_request, stamp)
            self._cond.notify_all()

    def take(self) -> list[tuple[LiveWindowEstimate | None, str | None, float, int]]:
        """Finished refreshes: (estimate or None, why none, latency s, data stamp ns)."""
        with self._cond:
            out, self._results = self._results, []
            self.ready = False
        return out

    def close(self) -> None:
        """Finish the refresh in progress (if any) and end the thread."""
        with self._cond:
            self._closed = True
            self._job = None
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def _loop(self) -> None:
        while True:
            with self._cond:
                while self._job is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                job, self._job = self._job, None
                self._busy = True
            assert job is not None
            self._run(job)

    def _run(self, job: tuple[Any, float, int]) -> None:
        problem, t_request, stamp = job
        est: LiveWindowEstimate | None = None
        why: str | None = None
        try:
            est = self.graph.update(problem)
        except WsrError as exc:
            why = str(exc)
        except Exception as exc:  # GTSAM raised: counted, the next request seeds afresh
            why = f"{type(exc).__name__}: {exc}"
            self.graph.reset()
        latency = time.monotonic() - t_request
        with self._cond:
            self._results.append((est, why, latency, stamp))
            self._busy = False
            self.ready = True


class LiveRunner:
    """Feeds one :class:`Estimator` from a :class:`Source` as records arrive (module docstring).

    ``sink`` (e.g. a ``RerunSink``) receives the current estimate about once per
    ``options.refresh_s`` of data; ``record_path`` records every record the
    estimator consumed plus the ``/wsr/*`` output topics to one MCAP.
    ``solver_factory`` makes the iSAM2 wrapper (tests inject failing doubles).
    """

    def __init__(
        self,
        config: Config,
        source: Source,
        *,
        sink: LiveSink | None = None,
        record_path: str | Path | None = None,
        options: LiveOptions = LiveOptions(),
        solver_factory: Callable[[], IncrementalSolver] | None = None,
    ) -> None:
        from wsr_gtsam.pipeline import mount_from

        self.config = config
        self.source = source
        self.sink = sink
        self.options = options
        self.record_path = None if record_path is None else Path(record_path)
        self.mount, self.mount_source = mount_from(config, source.mount)
        self._solver_factory = solver_factory or IncrementalSolver
        self.estimator = Estimator(config, self.mount)
        self.estimator.solver = self._solver_factory()
        self.tracker = FrameTracker(self.mount, config.scan)
        self.estimator.set_scan_handler(self._on_scan)
        self.reorder = ReorderBuffer(round(options.reorder_window_s * 1e9), config.topics)
        self._queue = _Handoff(options.queue_size)
        self._stop = threading.Event()
        self._stop_reason = "end of input"
        self._reader_error: BaseException | None = None
        self._writer: Any = None
        # live bookkeeping
        self._kf_lat: list[float] = []
        self._loop_lat: list[float] = []
        self._scan_lat: list[float] = []
        self._scan_time = 0.0
        self._n_records = 0
        self._invalid = 0
        self._recoveries = 0
        self._first_stamp: int | None = None
        self._last_stamp: int | None = None
        self._max_behind = 0.0
        self._behind = 0.0
        self._max_depth = 0
        self._refreshes = 0
        self._last_refresh_stamp: int | None = None
        self._last_refresh_wall = -math.inf
        self._last_window_wall = -math.inf
        self._shape: WindowShape | None = None
        self._n_anchored = 0
        self._anchored: list[FrameDots] = []
        self._last_flush = time.monotonic()
        # frame-aware refreshes
        self._window: _WindowWorker | None = None
        if config.window.enabled and options.window_refresh_s > 0:
            graph = LiveWindowGraph(
                config,
                max_iterations=options.window_iterations,
                window_keyframes=options.window_keyframes,
            )
            self._window = _WindowWorker(graph, threaded=options.window_thread)
        self._window_next: int | None = None  # stamp at which the next refresh is due
        self._window_pending = False
        self._window_lat: list[float] = []
        self._window_stamps: list[int] = []
        self._window_failures = 0
        self._live_window: LiveWindowEstimate | None = None

    # ----------------------------------------------------------------- control

    def stop(self, reason: str = "stop request") -> None:
        """End the run soon (thread- and signal-safe); what was received is still used."""
        if not self._stop.is_set():
            self._stop_reason = reason
            self._stop.set()

    def _read(self) -> None:
        due_of = getattr(self.source, "due", None)
        try:
            for rec in self.source:
                due = due_of(rec) if due_of is not None else None
                item = (rec, time.monotonic() if due is None else due)
                while not self._stop.is_set():
                    if self._queue.put(item, timeout=0.1):
                        break
                if self._stop.is_set():
                    break
        except BaseException as exc:  # handed to the main thread, which raises it
            self._reader_error = exc
        finally:
            # the main thread drains until it sees the end marker
            while not self._queue.put(_END, timeout=0.1):
                pass

    def _inline_taker(self, chunk: int = 256) -> Callable[[float], list[Any]]:
        """``take_all`` for an inline source: the next ``chunk`` records, then the end marker."""
        due_of = getattr(self.source, "due", None)
        it = iter(self.source)

        def take(_timeout: float) -> list[Any]:
            items: list[Any] = []
            if self._stop.is_set():
                return [_END]
            try:
                for rec in it:
                    due = due_of(rec) if due_of is not None else None
                    items.append((rec, time.monotonic() if due is None else due))
                    if len(items) >= chunk:
                        return items
            except BaseException as exc:  # raised by run() like a reader thread's error
                self._reader_error = exc
            items.append(_END)
            return items

        return take

    # ----------------------------------------------------------------- the loop

    def run(self) -> LiveResult:
        """Consume the source until it ends or ``stop()``; then the batch stages. Blocking."""
        opts = self.options
        if self.record_path is not None:
            from wsr_gtsam.io.log import LogWriter

            self._writer = LogWriter(self.record_path, self.config.topics, atomic=False)
            self._writer.write_mount(self.mount)
            if self.source.window_truth is not None:
                self._writer.write_window_truth(self.source.window_truth)
            self._writer.flush()
        # A source that never waits (``inline``: a log replayed at max rate from memory)
        # is pulled by this thread itself: a reader thread would only add GIL hand-overs.
        inline = bool(getattr(self.source, "inline", False))
        reader = threading.Thread(target=self._read, name="wsr-live-reader", daemon=True)
        take = self._inline_taker() if inline else self._queue.take_all
        t_start: float | None = None
        t_end = time.monotonic()
        stalls, longest_stall = 0, 0.0
        stalled = False
        try:
            if not inline:
                reader.start()
            last_data = time.monotonic()
            closed = False
            while True:
                if self._stop.is_set() and not closed:
                    self.source.close()
                    closed = True
                items = take(opts.poll_s)
                if not items:
                    now = time.monotonic()
                    idle = now - last_data
                    if idle >= opts.reorder_window_s and len(self.reorder):
                        # nothing newer is coming for now: process what is held
                        self._process_all(self.reorder.flush())
                    if self._window is not None and self._window.ready:
                        self._collect_window()
                    if not stalled and idle >= opts.stall_s and t_start is not None:
                        stalled = True
                        stalls += 1
                        log.warning("%s: no data for %.1f s (stalled)", self.source.name, idle)
                    self._maybe_flush(now)
                    continue
                now = time.monotonic()
                if t_start is None:
                    t_start = now
                if stalled:
                    longest_stall = max(longest_stall, now - last_data)
                    log.warning(
                        "%s: data again after %.1f s without", self.source.name, now - last_data
                    )
                    stalled = False
                self._max_depth = max(self._max_depth, len(items))
                ended = False
                for item in items:
                    if item is _END:
                        ended = True
                        break
                    rec, due = item
                    try:
                        released = self.reorder.push(rec, due)
                    except InputError as exc:
                        self._count_invalid(exc)
                        continue
                    self._process_all(released)
                # idle time counts from when the last record taken was handled
                last_data = time.monotonic()
                if ended:
                    break
            self._process_all(self.reorder.flush())
            t_end = time.monotonic()
            if not inline:
                reader.join(timeout=5.0)
            if self._reader_error is not None:
                err = self._reader_error
                if isinstance(err, WsrError):
                    raise err
                raise EstimationError(
                    f"{self.source.name}: the source failed: {type(err).__name__}: {err}"
                ) from err
            return self._finish((t_end - t_start) if t_start is not None else 0.0, stalls,
                                longest_stall)  # fmt: skip
        finally:
            self.source.close()
            if self._window is not None:
                self._window.close()
            if self._writer is not None:
                self._writer.close()

    def _process_all(self, items: list[tuple[Record, float]]) -> None:
        for rec, due in items:
            self._process(rec, due)

    def _count_invalid(self, exc: WsrError) -> None:
        self._invalid += 1
        if self._invalid <= 5 or self._invalid % 100 == 0:
            log.warning("%s: dropped (%d invalid so far)", exc, self._invalid)

    def _process(self, rec: Record, due: float) -> None:
        # only odometry can add a keyframe: the other records skip the latency timing
        if type(rec) is Odometry:
            if not self._add_timed(rec):
                return
        else:
            try:
                self.estimator.add(rec)
            except InputError as exc:
                self._count_invalid(exc)
                return
        if self._writer is not None:
            self._writer.write(rec)
        self._n_records += 1
        stamp = int(rec.stamp_ns)
        if self._first_stamp is None:
            self._first_stamp = stamp
        if self._last_stamp is None or stamp > self._last_stamp:
            self._last_stamp = stamp
        now = time.monotonic()
        behind = now - due
        self._behind = behind if behind > 0.0 else 0.0
        if self._behind > self._max_behind:
            self._max_behind = self._behind
        self._maybe_refresh(stamp)
        if self._window is not None:
            self._maybe_window(stamp)
        self._maybe_flush(now)

    def _add_timed(self, rec: Odometry) -> bool:
        """Feed one odometry record, timing a keyframe/loop update; False if it was invalid."""
        est = self.estimator
        n_kf, n_loops = len(est.keyframes), len(est.graph.loops)
        self._scan_time = 0.0
        t0 = time.perf_counter()
        try:
            est.add(rec)
        except InputError as exc:
            self._count_invalid(exc)
            return False
        except WsrError:
            raise
        except Exception as exc:  # GTSAM raised inside an iSAM2 update
            if len(est.keyframes) == n_kf:
                raise
            self._recover(exc)
        dt = time.perf_counter() - t0 - self._scan_time
        if len(est.keyframes) > n_kf:
            (self._loop_lat if len(est.graph.loops) > n_loops else self._kf_lat).append(dt)
        return True

    def _on_scan(self, scan: Scan) -> None:
        t0 = time.perf_counter()
        self.tracker(scan)
        dt = time.perf_counter() - t0
        self._scan_time += dt
        self._scan_lat.append(dt)

    def _recover(self, exc: Exception) -> None:
        """iSAM2 threw: batch LM over the whole graph, then a fresh iSAM2 from its solution."""
        est = self.estimator
        k = len(est.keyframes) - 1
        log.warning(
            "iSAM2 update failed at keyframe %d (%s: %s); recovering with a batch LM re-solve",
            k,
            type(exc).__name__,
            exc,
        )
        t0 = time.perf_counter()
        sol = solve_lm(est.graph, covariances=False)
        solver = self._solver_factory()
        g, _ = to_gtsam(est.graph)
        solver.add_factors(g, pose_values(sol.poses))
        solver.n = est.graph.n
        try:
            solver.update()
        except Exception as again:
            raise EstimationError(
                f"iSAM2 could not be rebuilt after a failure at keyframe {k}: {again}"
            ) from None
        est.solver = solver
        self._recoveries += 1
        log.warning(
            "iSAM2 rebuilt from the LM solution (%d keyframes, %d loops) in %.1f ms",
            est.graph.n,
            len(est.graph.loops),
            (time.perf_counter() - t0) * 1e3,
        )

    def _maybe_flush(self, now: float) -> None:
        if self._writer is not None and now - self._last_flush >= self.options.flush_s:
            self._writer.flush()
            self._last_flush = now

    # ----------------------------------------------------------------- live output

    def _maybe_refresh(self, stamp: int) -> None:
        if self.sink is None and self._writer is None:
            return
        if self._last_refresh_stamp is None:
            self._last_refresh_stamp = stamp
            return
        if stamp - self._last_refresh_stamp < self.options.refresh_s * 1e9:
            return
        now = time.monotonic()
        if now - self._last_refresh_wall < self.options.min_refresh_wall_s:
            return
        self._last_refresh_stamp = stamp
        self._last_refresh_wall = now
        self._refresh(stamp)

    def _live_dots(self) -> FrameDots | None:
        """Frame dots so far, anchored once each like the batch EKF stage (new scans only)."""
        est = self.estimator
        new = self.tracker.faces[self._n_anchored :]
        if new:
            ekf = est.ekf_states()
            kst = np.array([kf.stamp_ns for kf in est.keyframes], dtype=np.int64)
            kps = np.array([kf.ekf for kf in est.keyframes], dtype=float).reshape(-1, 3)
            with contextlib.suppress(EstimationError):
                self._anchored.append(anchor_dots(new, ekf.stamps_ns, ekf.poses, kst, kps))
            self._n_anchored = len(self.tracker.faces)
        if not self._anchored:
            return None
        if len(self._anchored) > 1:
            a = self._anchored
            self._anchored = [
                FrameDots(
                    keyframe=np.concatenate([d.keyframe for d in a]),
                    offset=np.concatenate([d.offset for d in a]),
                    side=np.concatenate([d.side for d in a]),
                    stamps_ns=np.concatenate([d.stamps_ns for d in a]),
                    ray_index=np.concatenate([d.ray_index for d in a]),
                    lateral_m=np.concatenate([d.lateral_m for d in a]),
                )
            ]
        return self._anchored[0]

    def _refresh(self, stamp: int) -> None:
        """Current iSAM2 trajectory, dots, loops and window to the sink and output topics."""
        est = self.estimator
        if not est.keyframes:
            return
        poses = est.solver.poses()
        kst = np.array([kf.stamp_ns for kf in est.keyframes], dtype=np.int64)
        dots = self._live_dots()
        xy = place(dots, poses) if dots is not None else np.zeros((0, 2))
        now = time.monotonic()
        # the quick fit is for display until the window graph has a window
        if (
            len(xy)
            and self._live_window is None
            and now - self._last_window_wall >= self.options.window_refresh_wall_s
        ):
            self._last_window_wall = now
            assert dots is not None
            self._shape = self._live_window_fit(xy, dots.stamps_ns)
        shape = self._shape if self._live_window is None else None
        self._publish(stamp, kst, poses, xy, shape, list(est.detector.loops), quick=True)
        self._refreshes += 1

    # ----------------------------------------------------------------- frame-aware refreshes

    def _maybe_window(self, stamp: int) -> None:
        """Ask for a window-graph refresh every ``window_refresh_s`` of data; start it when idle."""
        w = self._window
        assert w is not None
        if w.ready:
            self._collect_window()
        period = round(self.options.window_refresh_s * 1e9)
        if self._window_next is None:
            self._window_next = stamp + period
            return
        if stamp >= self._window_next:
            self._window_pending = True
            self._window_next = stamp + period
        if not self._window_pending or not w.idle():
            return
        self._window_pending = False
        t0 = time.monotonic()
        try:
            problem = self._window_problem()
        except WsrError as exc:
            self._window_failures += 1
            log.debug("no live window graph yet: %s", exc)
            return
        w.submit(problem, t0, stamp)
        if w.ready:
            self._collect_window()

    def _window_problem(self) -> Any:
        """The window graph's problem over everything received so far (copies: the worker's)."""
        from wsr_gtsam.core.window_graph import problem_from_estimator

        est = self.estimator
        if len(est.keyframes) < 2:
            raise EstimationError("live window graph: fewer than 2 keyframes")
        mount = self.tracker.mount
        sensor = (float(mount.translation[0]), float(mount.translation[1]))
        # as the batch solve (``solve_for_estimator``): each dot's drop below the laser
        return problem_from_estimator(
            est, self.tracker.face_arrays(), sensor, sensor_height_m=float(mount.translation[2])
        )

    def _collect_window(self) -> None:
        """Publish finished frame-aware refreshes (sink stage "window_graph", /wsr/window)."""
        assert self._window is not None
        for est, why, latency, stamp in self._window.take():
            if est is None:
                self._window_failures += 1
                log.debug("live window graph refresh gave no window: %s", why)
                continue
            self._window_lat.append(latency)
            self._window_stamps.append(stamp)
            self._live_window = est
            corners = np.asarray(est.shape.corners, dtype=float)
            kind = getattr(est.shape, "kind", "window")
            if self.sink is not None:
                self.sink.log_trajectory("window_graph", est.stamps_ns, est.poses)
                self.sink.log_dots("window_graph", est.dots_xy[est.dot_edge >= 0])
                self.sink.log_window("window_graph", corners, label=f"window graph ({kind})")
            if self._writer is not None:
                from wsr_gtsam.io import ros_types as rt

                # log time: the newest record written, so the log stays in order;
                # the header stamp says which data the estimate is of
                at = max(stamp, self._last_stamp or stamp)
                self._writer.write_message(
                    WINDOW_TOPIC, WINDOW_TYPE, rt.polygon_msg(stamp, corners), at
                )
                path = rt.path_msg(stamp, est.poses, stamps_ns=est.stamps_ns.tolist())
                self._writer.write_message(WINDOW_PATH_TOPIC, PATH_TYPE, path, at)

    def _live_window_fit(self, xy: FloatArray, order: IntArray) -> WindowShape | None:
        """A quick window for display: thinned dots, refined from the last one when possible."""
        shape_cfg = self.config.shape
        if shape_cfg.max_fit_dots > self.options.live_fit_dots:
            shape_cfg = dataclasses.replace(shape_cfg, max_fit_dots=self.options.live_fit_dots)
        if self._shape is not None:
            try:
                return refine_window(xy, self._shape, shape_cfg)
            except EstimationError as exc:
                log.debug("live window refit failed (%s); fitting afresh", exc)
        try:
            return fit_window(xy, shape_cfg, order=order)
        except EstimationError as exc:
            log.debug("no live window yet: %s", exc)
            return self._shape

    def _publish(
        self,
        stamp: int,
        kst: IntArray,
        poses: FloatArray,
        xy: FloatArray,
        shape: WindowShape | None,
        loops: list[Loop],
        *,
        to_sink: bool = True,
        quick: bool = False,
    ) -> None:
        """Path, dots and window to the sink and topics (``quick``: a live display refresh)."""
        if self.sink is not None and to_sink:
            self.sink.log_trajectory("optimized", kst, poses)
            self.sink.log_dots("optimized", xy)
            self.sink.log_loops(poses, loops)
            if shape is not None:
                self.sink.log_window("optimized", shape.corners, label=f"window ({shape.kind})")
        if self._writer is not None:
            from wsr_gtsam.io import ros_types as rt

            w = self._writer
            w.write_message(
                PATH_TOPIC, PATH_TYPE, rt.path_msg(stamp, poses, stamps_ns=kst.tolist()), stamp
            )
            xyz = np.column_stack([xy, np.zeros(len(xy))])
            w.write_message(DOTS_TOPIC, DOTS_TYPE, rt.pointcloud_msg(stamp, xyz), stamp)
            # with the window graph on, /wsr/window carries its windows only
            if shape is not None and not (quick and self._window is not None):
                w.write_message(
                    WINDOW_TOPIC, WINDOW_TYPE, rt.polygon_msg(stamp, shape.corners), stamp
                )

    # ----------------------------------------------------------------- the end

    def _finish(self, wall_s: float, stalls: int, longest_stall: float) -> LiveResult:
        from wsr_gtsam.pipeline import assemble_result, solve_stages

        est = self.estimator
        if self._window is not None:
            self._window.close()  # lets the refresh in progress finish
            self._collect_window()
        live = est.estimate(covariances=False) if est.keyframes else None
        t0 = time.perf_counter()
        estimate, stages, window_graph, timings = solve_stages(
            est, self.tracker, self.config, solver=self.options.solver
        )
        finish_s = time.perf_counter() - t0
        run = assemble_result(
            self.source.name,
            self.config,
            estimate,
            stages,
            mount=self.mount,
            mount_source=self.mount_source,
            window_truth=self.source.window_truth,
            truth=est.truth,
            tracker=self.tracker,
            window_graph=window_graph,
            timings=timings,
        )
        # the final answer on the output topics and in the sink
        if self._writer is not None and self._last_stamp is not None:
            opt = stages.get("optimized")
            xy = opt.dots.xy if opt is not None and opt.dots is not None else np.zeros((0, 2))
            shape = opt.shape if opt is not None else None
            self._publish(
                self._last_stamp,
                estimate.stamps_ns,
                estimate.optimized,
                xy,
                shape,
                estimate.loops,
                to_sink=False,  # the sink gets the whole result below
            )
        if self.sink is not None:
            truth_corners = None if run.truth is None else np.array(run.truth.corners)
            self.sink.log_result(
                estimate,
                dots_by_stage=run.dots_xy(),
                shapes_by_stage=run.shapes(),
                truth_corners=truth_corners,
                truth_poses=run.truth_poses,
            )
            self.sink.flush()
        span = (
            0.0
            if self._first_stamp is None or self._last_stamp is None
            else (self._last_stamp - self._first_stamp) * 1e-9
        )
        return LiveResult(
            run=run,
            live_estimate=live,
            keyframe_latency=LatencyStats.of(self._kf_lat),
            loop_latency=LatencyStats.of(self._loop_lat),
            scan_latency=LatencyStats.of(self._scan_lat),
            wall_s=wall_s,
            data_span_s=span,
            n_records=self._n_records,
            late_dropped=dict(self.reorder.dropped),
            invalid_dropped=self._invalid,
            stalls=stalls,
            longest_stall_s=longest_stall,
            max_behind_s=self._max_behind,
            behind_at_end_s=self._behind,
            max_queue_depth=self._max_depth,
            queue_size=self.options.queue_size,
            recoveries=self._recoveries,
            refreshes=self._refreshes,
            finish_s=finish_s,
            stopped_by=self._stop_reason,
            record_path=self.record_path,
            loops_live=list(est.detector.loops),
            **self._window_summary(),
        )

    def _window_summary(self) -> dict[str, Any]:
        """The ``window_*`` fields of :class:`LiveResult`."""
        st = self._window_stamps
        gap, first = math.nan, math.nan
        if st and self._first_stamp is not None and self._last_stamp is not None:
            ends = np.array([*st, self._last_stamp], dtype=np.int64)
            gap = float(np.diff(ends).max()) * 1e-9 if len(ends) > 1 else 0.0
            first = (st[0] - self._first_stamp) * 1e-9
        return {
            "window_refreshes": len(st),
            "window_seeds": self._window.graph.n_seeds if self._window is not None else 0,
            "window_failures": self._window_failures,
            "window_latency": LatencyStats.of(self._window_lat),
            "window_max_gap_s": gap,
            "window_first_s": first,
            "live_window": self._live_window,
        }


# --------------------------------------------------------------------------- the CLI's call


def write_live_result(result: LiveResult, out_dir: str | Path, *, report: bool = True) -> Path:
    """The result folder of ``wsr optimize`` for the run, plus ``live_stats.json`` beside it."""
    from wsr_gtsam.errors import ResultError
    from wsr_gtsam.pipeline import write_outputs

    write_outputs(result.run, out_dir, report=report)
    path = Path(out_dir) / LIVE_STATS_FILE
    tmp = path.with_name(f".{path.name}.part")
    try:
        tmp.write_text(json.dumps(result.stats_dict(), indent=2) + "\n", encoding="utf-8")
        tmp.replace(path)
    except OSError as exc:
        raise ResultError(f"{path}: cannot write ({exc.strerror})") from None
    return path


def run_live(
    config: Config,
    source: Source,
    *,
    sink: LiveSink | None = None,
    record_path: str | Path | None = None,
    out_dir: str | Path | None = None,
    report: bool = True,
    options: LiveOptions = LiveOptions(),
) -> LiveResult:
    """``wsr live``: run until the source ends or SIGINT/SIGTERM, then write ``out_dir``.

    SIGINT/SIGTERM handlers are installed for the run only (when called from the
    main thread) and the previous ones restored afterwards; the first signal
    ends the run cleanly, a second one interrupts at once. The sink is the
    caller's to close.
    """
    runner = LiveRunner(config, source, sink=sink, record_path=record_path, options=options)
    previous: dict[signal.Signals, Any] = {}

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if runner._stop.is_set():
            raise KeyboardInterrupt
        name = signal.Signals(signum).name
        log.warning("%s: finishing with what was received (again to abort)", name)
        runner.stop(name)

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    try:
        result = runner.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if out_dir is not None:
        write_live_result(result, out_dir, report=report)
    return result
