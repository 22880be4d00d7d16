"""The live runner: the one incremental estimator fed as messages arrive, drawn on a sink.

The library behind ``wsr live``. A ``Source`` (``live.sources``: a replayed
log, a list of records, or the hardware drivers) is read by a reader thread
into a bounded queue; the main thread releases records in stamp order through a bounded
reorder window and feeds them to the same :class:`~wsr_gtsam.core.estimator.Estimator`
that ``wsr optimize`` uses (each keyframe → one iSAM2 update, each loop → loop
factor + update, each scan → frame dots through the pipeline's
:class:`~wsr_gtsam.core.frames.FrameTracker`). About once per second of driving
the current trajectory, frame dots, loops and window go to the sink (Rerun) and,
when recording, to ``/wsr/path``, ``/wsr/frame_dots`` and ``/wsr/window`` in the
recorded log. With the window graph on (``config.window.enabled``, the
``default`` preset) the frame-aware estimate is kept current as well: every
``window_refresh_s`` of data a refresh of
:class:`~wsr_gtsam.core.window.live.LiveWindowGraph` (warm-started joint graph
of keyframes, window and calibration; the newest ``window_keyframes`` optimised,
the older ones summarised) is asked for and run on a background
thread as soon as the previous one is done; each result goes to the sink (stage
``window_graph``), to ``/wsr/window`` and ``/wsr/window_graph/path``, and its
latency into ``LiveResult`` / ``live_stats.json``. When the input ends (or
on SIGINT/SIGTERM) the batch stages of
:func:`wsr_gtsam.pipeline.solve_stages` run over exactly what was received, so
the result equals ``wsr optimize`` over the recording.

Robustness (each counted in ``LiveResult`` and logged):

* a stalled source: no data for ``stall_s`` → one warning; carries on when data returns;
* late or out-of-order messages: reordered by stamp within ``reorder_window_s``;
  older than what was already released → dropped, counted per topic, warned;
* a burst faster than processing: the queue is bounded (the reader blocks), so
  memory stays bounded; how far behind schedule it fell is reported;
* an iSAM2 update that throws (e.g. an indeterminant system after a loop):
  the graph is re-solved by batch LM and iSAM2 rebuilt from that solution.

``LiveRunner`` is one state machine over the estimator, the tracker, the
reorder buffer, the recorder and the refresh worker; it stays one class (and
this module over 600 lines) because its steps share that state at every
record. The thread hand-overs are in ``threads.py``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import signal
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from wsr_gtsam.config import Config
from wsr_gtsam.core.dots import FrameDots, anchor_dots, place
from wsr_gtsam.core.estimate import Loop
from wsr_gtsam.core.estimator import Estimator
from wsr_gtsam.core.frames import FrameTracker
from wsr_gtsam.core.shape import WindowShape, fit_window, refine_window
from wsr_gtsam.core.solvers import IncrementalSolver
from wsr_gtsam.core.window import (
    LiveWindowEstimate,
    LiveWindowGraph,
    WindowProblem,
)
from wsr_gtsam.errors import ConfigError, EstimationError, InputError, WsrError
from wsr_gtsam.io import ros_types as rt
from wsr_gtsam.io.log import LogWriter
from wsr_gtsam.live.reorder import ReorderBuffer
from wsr_gtsam.live.results import LatencyStats, LiveResult, write_live_result
from wsr_gtsam.live.snapshot import ProblemSnapshots
from wsr_gtsam.live.sources import Source
from wsr_gtsam.live.threads import END, Handoff, WindowWorker
from wsr_gtsam.pipeline import (
    ResultSink,
    assemble_result,
    log_run_result,
    mount_from,
    solve_stages,
)
from wsr_gtsam.records import (
    Odometry,
    Record,
    Scan,
)
from wsr_gtsam.types import FloatArray, IntArray

log = logging.getLogger(__name__)


PATH_TOPIC = "/wsr/path"
DOTS_TOPIC = "/wsr/frame_dots"
WINDOW_TOPIC = "/wsr/window"
WINDOW_PATH_TOPIC = "/wsr/window_graph/path"  # keyframes of the frame-aware refresh
PATH_TYPE = "nav_msgs/msg/Path"
DOTS_TYPE = "sensor_msgs/msg/PointCloud2"
WINDOW_TYPE = "geometry_msgs/msg/PolygonStamped"


# --------------------------------------------------------------------------- the runner


class LiveSink(ResultSink, Protocol):
    """What the runner draws with (``wsr_gtsam.viz.rerun_sink.RerunSink`` fits)."""

    def log_trajectory(
        self, stage: str, stamps_ns: npt.ArrayLike, poses: npt.ArrayLike
    ) -> None: ...
    def log_dots(self, stage: str, xy: npt.ArrayLike) -> None: ...
    def log_window(self, stage: str, corners: npt.ArrayLike, label: str | None = None) -> None: ...
    def log_loops(self, poses: npt.ArrayLike, loops: Iterable[Loop]) -> None: ...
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
        self._queue = Handoff(options.queue_size)
        self._stop = threading.Event()
        self._stop_reason = "end of input"
        self._reader_error: BaseException | None = None
        self._writer: LogWriter | None = None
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
        self._window: WindowWorker | None = None
        if config.window.enabled and options.window_refresh_s > 0:
            graph = LiveWindowGraph(
                config,
                max_iterations=options.window_iterations,
                window_keyframes=options.window_keyframes,
            )
            self._window = WindowWorker(graph, threaded=options.window_thread)
        self._snapshots = ProblemSnapshots(self.estimator, self.tracker)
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
            while not self._queue.put(END, timeout=0.1):
                pass

    def _inline_taker(self, chunk: int = 256) -> Callable[[float], list[Any]]:
        """``take_all`` for an inline source: the next ``chunk`` records, then the end marker."""
        due_of = getattr(self.source, "due", None)
        it = iter(self.source)

        def take(_timeout: float) -> list[Any]:
            items: list[Any] = []
            if self._stop.is_set():
                return [END]
            try:
                for rec in it:
                    due = due_of(rec) if due_of is not None else None
                    items.append((rec, time.monotonic() if due is None else due))
                    if len(items) >= chunk:
                        return items
            except BaseException as exc:  # raised by run() like a reader thread's error
                self._reader_error = exc
            items.append(END)
            return items

        return take

    # ----------------------------------------------------------------- the loop

    def run(self) -> LiveResult:
        """Consume the source until it ends or ``stop()``; then the batch stages. Blocking."""
        opts = self.options
        if self.record_path is not None:
            self._start_recording(self.record_path)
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
                ended = self._take(items)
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

    def _start_recording(self, path: str | Path) -> None:
        """Open the recorded log: the mount and any window truth first."""
        self._writer = LogWriter(path, self.config.topics, atomic=False)
        self._writer.write_mount(self.mount)
        if self.source.window_truth is not None:
            self._writer.write_window_truth(self.source.window_truth)
        self._writer.flush()

    def _take(self, items: list[Any]) -> bool:
        """Push taken records through the reorder buffer and process what it releases.

        Returns whether the source's end marker was among them.
        """
        for item in items:
            if item is END:
                return True
            rec, due = item
            try:
                released = self.reorder.push(rec, due)
            except InputError as exc:
                self._count_invalid(exc)
                continue
            self._process_all(released)
        return False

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
        est.rebuild_solver(self._solver_factory())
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
            self._anchored = [FrameDots.concatenate(self._anchored)]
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

    def _window_problem(self) -> WindowProblem:
        """The window graph's problem over everything received so far (append-only views).

        ``ProblemSnapshots`` anchors only the dots received since the last one:
        equal to ``problem_of_run`` at a cost that does not grow with the drive.
        """
        est = self.estimator
        if len(est.keyframes) < 2:
            raise EstimationError("live window graph: fewer than 2 keyframes")
        return self._snapshots.take()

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
            log_run_result(self.sink, run)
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
