"""Batch re-optimisation of a log: the library behind ``wsr optimize``.

One pass of the one incremental :class:`~wsr_gtsam.core.estimator.Estimator`
over the log's records (scans handled by its frame tracker), then the final
batch solve and the window fit of every stage, then the result folder. The CLI
only formats the :class:`RunResult` this returns; nothing here prints.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from wsr_gtsam.config import Config, TopicsConfig
from wsr_gtsam.core.estimate import Calibration, Estimate, Loop
from wsr_gtsam.core.estimator import Estimator
from wsr_gtsam.core.frames import STAGES, FrameTracker, StageDots, stage_dots
from wsr_gtsam.core.metrics import StageError, WindowShapeLike, truth_error
from wsr_gtsam.core.scan import ExtractionStats
from wsr_gtsam.core.shape import WindowShape, fit_window, fit_window_mc
from wsr_gtsam.core.window import LoopMeasurement, WindowGraphResult, solve_for_estimator
from wsr_gtsam.errors import ConfigError, EstimationError, WsrError
from wsr_gtsam.io.log import LogReader, LogSummary, paused_collector
from wsr_gtsam.io.results import (
    PlacedDots,
    PreparedFiles,
    ResultPaths,
    prepare_files,
    window_validator,
    write_result_folder,
)
from wsr_gtsam.records import Mount, Record, TruePose, WindowTruth
from wsr_gtsam.types import FloatArray, IntArray
from wsr_gtsam.viz.background import ReportProcess

log = logging.getLogger(__name__)

Progress = Callable[[float], None]
"""Called with the fraction (0–1) of the log's time span consumed so far."""
Stage = Callable[[str], None]
"""Called with the name of each step as it starts (``window graph``, ``writing``, ...)."""
DotsReady = Callable[[Estimate, dict[str, StageDots], WindowGraphResult | None], None]
"""Called with the final estimate, every stage's frame dots and the window graph (whose
window is the optimised stage's; None without one) once they exist (before the fits)."""


@dataclass
class StageResult:
    """One stage of Figure 11: its frame dots and the window fitted to them."""

    name: str
    dots: StageDots | None
    shape: WindowShape | None
    problem: str | None = None  # why there is no shape (or no dots), for the user


@dataclass
class RunResult:
    """Everything a batch run produced (the CLI formats it; viz and files read it)."""

    source: str
    config: Config
    estimate: Estimate
    stages: dict[str, StageResult]
    mount: Mount
    mount_source: str  # "tf_static" or "config"
    truth: WindowTruth | None = None
    truth_poses: tuple[IntArray, FloatArray] | None = None
    truth_error: dict[str, StageError] | None = None
    timings_s: dict[str, float] = field(default_factory=dict)
    log_summary: LogSummary | None = None  # when read from a file
    extraction: ExtractionStats | None = None
    window_graph: WindowGraphResult | None = None  # the default preset's frame-aware solve
    paths: ResultPaths | None = None  # once written
    warnings: list[str] = field(default_factory=list)

    def shapes(self) -> dict[str, WindowShape | str | None]:
        """Stage → fitted window, or the reason there is none."""
        return {n: s.shape if s.shape is not None else s.problem for n, s in self.stages.items()}

    def calibration(self) -> Calibration | None:
        """Odometry / gyro / mount calibration from the window graph (None without one)."""
        return calibration_of(self.window_graph, self.config)

    def dots_xy(self) -> dict[str, FloatArray]:
        """Stage → placed frame dots (P, 2)."""
        return {n: s.dots.xy for n, s in self.stages.items() if s.dots is not None}


def calibration_of(window_graph: WindowGraphResult | None, config: Config) -> Calibration | None:
    """The calibration a window-graph solve estimated, or None (paper preset, or no solve)."""
    if window_graph is None:
        return None
    c, cs = window_graph.calibration, window_graph.calibration_std
    has_gyro = len(window_graph.gyro_bias) > 0
    mount = config.window.calibrate_mount
    rotation = config.window.calibrate_mount_rotation
    return Calibration(
        distance_scale=float(c[0]),
        distance_scale_std=float(cs[0]),
        turn_scale=float(c[1]),
        turn_scale_std=float(cs[1]),
        curvature_per_m=float(c[2]),
        curvature_std_per_m=float(cs[2]),
        gyro_scale=float(window_graph.gyro_scale) if has_gyro else None,
        gyro_bias_radps=tuple(float(b) for b in window_graph.gyro_bias),
        gyro_bias_std_radps=tuple(float(b) for b in window_graph.gyro_bias_std),
        gyro_bias_segment_s=config.window.bias_segment_s if has_gyro else None,
        mount_lateral_m=float(window_graph.mount_lateral_m) if mount else None,
        mount_lateral_std_m=float(window_graph.mount_lateral_std_m) if mount else None,
        mount_rotation_rad=_triple(window_graph.mount_rotation_rad) if rotation else None,
        mount_rotation_std_rad=_triple(window_graph.mount_rotation_std_rad) if rotation else None,
    )


def _triple(v: Any) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float)
    return float(a[0]), float(a[1]), float(a[2])


def mount_from(config: Config, logged: Mount | None) -> tuple[Mount, str]:
    """The laser mount: the log's ``/tf_static`` when present, else the configuration."""
    if logged is not None:
        return logged, "tf_static"
    return Mount(config.scan.mount_xyz, config.scan.mount_quat_xyzw), "config"


def remap_topics(topics: TopicsConfig, remaps: Iterable[str]) -> TopicsConfig:
    """Apply ``NAME=TOPIC`` remaps (NAME a ``TopicsConfig`` field: ``odom=/wheel/odom``)."""
    changes: dict[str, str] = {}
    names = {f.name for f in dataclasses.fields(TopicsConfig)}
    for item in remaps:
        name, sep, topic = item.partition("=")
        if not sep or not topic:
            raise ConfigError(f"--topic {item!r}: expected NAME=TOPIC, e.g. odom=/wheel/odom")
        if name not in names:
            raise ConfigError(f"--topic {item!r}: unknown name {name!r}; known: {sorted(names)}")
        changes[name] = topic if topic.startswith("/") else "/" + topic
    return dataclasses.replace(topics, **changes)


@contextlib.contextmanager
def solver_stage(stage: str) -> Iterator[None]:
    """Turn a GTSAM failure (``RuntimeError``, e.g. an indeterminate linear system from
    degenerate input) into an ``EstimationError`` naming the stage, never a traceback."""
    try:
        yield
    except RuntimeError as e:
        text = " ".join(str(e).split())
        text = text if len(text) <= 200 else text[:197] + "..."
        raise EstimationError(f"{stage}: the solver failed: {text}") from None


def run_records(
    records: Iterable[Record],
    config: Config,
    mount: Mount,
    *,
    span_ns: tuple[int, int] | None = None,
    progress: Progress | None = None,
) -> tuple[Estimator, FrameTracker, float]:
    """Feed time-ordered records to a new estimator; returns it, its frame tracker, seconds."""
    est = Estimator(config, mount)
    tracker = FrameTracker(mount, config.scan)
    est.set_scan_handler(tracker)
    t0 = time.perf_counter()
    last_report = t0
    with solver_stage("incremental estimation"):
        for i, rec in enumerate(records):
            est.add(rec)
            if progress is not None and span_ns is not None and i % 512 == 0:
                now = time.perf_counter()
                if now - last_report > 0.1:
                    last_report = now
                    lo, hi = span_ns
                    progress(min(1.0, max(0.0, (rec.stamp_ns - lo) / max(hi - lo, 1))))
    if progress is not None:
        progress(1.0)
    return est, tracker, time.perf_counter() - t0


def solve_stages(
    est: Estimator,
    tracker: FrameTracker,
    config: Config,
    *,
    solver: str | None = None,
    stage: Stage | None = None,
    dots_ready: DotsReady | None = None,
) -> tuple[Estimate, dict[str, StageResult], WindowGraphResult | None, dict[str, float]]:
    """Final batch solve, frame dots of each stage, window fits (and the window graph);
    ``dots_ready`` is told the estimate and the dots before the fits."""
    step = stage or (lambda name: None)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    step("pose adjustment")
    with solver_stage(f"pose adjustment ({solver or config.adjust.solver})"):
        estimate = est.finish(solver)
    timings["solve"] = time.perf_counter() - t
    window_graph = None
    if config.window.enabled:
        t = time.perf_counter()
        step("window graph")
        with solver_stage("window graph"):
            window_graph = solve_for_estimator(est, tracker, estimate, config)
        estimate = dataclasses.replace(
            estimate,
            optimized=window_graph.poses,
            covariances=window_graph.covariances,
            loops=mark_verified(estimate.loops, window_graph.loops),
        )
        estimate.stats.update({f"window_{k}": v for k, v in window_graph.stats.items()})
        timings["window_graph"] = time.perf_counter() - t

    t = time.perf_counter()
    step("window fits")
    stages: dict[str, StageResult] = {}
    try:
        odo, ekf = est.odometry(), est.ekf_states()
        dots = stage_dots(
            tracker,
            odometry_stamps_ns=odo.stamps_ns,
            odometry_poses=odo.poses,
            ekf_stamps_ns=ekf.stamps_ns,
            ekf_poses=ekf.poses,
            keyframe_stamps_ns=estimate.stamps_ns,
            measured=estimate.measured,
            ekf=estimate.ekf,
            optimized=estimate.optimized,
        )
    except EstimationError as exc:
        problem = str(exc)
        log.info("%s", problem)  # the result carries it: the caller shows it once
        stages = {s: StageResult(s, None, None, problem) for s in STAGES}
        timings["shape"] = time.perf_counter() - t
        return estimate, stages, window_graph, timings
    if dots_ready is not None:
        dots_ready(estimate, dots, window_graph)

    def fit(name: str) -> StageResult:
        sd = dots[name]
        try:
            if name == "optimized" and window_graph is not None:
                shape = window_graph.shape
            elif name == "optimized" and np.all(np.isfinite(estimate.covariances)):
                shape = fit_window_mc(
                    sd.dots, estimate.optimized, estimate.covariances, config.shape
                )
            else:
                shape = fit_window(sd.xy, config.shape, order=sd.dots.stamps_ns)
            return StageResult(name, sd, shape)
        except EstimationError as exc:
            log.info("%s stage: no window: %s", name, exc)  # shown once, by the caller
            return StageResult(name, sd, None, str(exc))

    # one after another: the result files' thread and the report's process use the other
    # core meanwhile (fits in threads of their own gained no time; benchmarks/results)
    stages = {name: fit(name) for name in STAGES}
    same_start(stages)
    timings["shape"] = time.perf_counter() - t
    return estimate, stages, window_graph, timings


def mark_verified(loops: Iterable[Loop], measured: Iterable[LoopMeasurement]) -> list[Loop]:
    """The detector's loops, ``verified`` where the frame dots at their ends aligned.

    ``measured`` are the window graph's loop measurements (objects with ``s`` and
    ``e``): a loop whose two ends' dots did not align stays unverified.
    """
    ok = {(int(m.s), int(m.e)) for m in measured}
    return [dataclasses.replace(lp, verified=(lp.s, lp.e) in ok) for lp in loops]


def same_start(stages: dict[str, StageResult]) -> None:
    """Start every stage's polygon at the corner nearest the optimised one's first corner.

    A polygon fit may start its corner list at any edge; rolling the others to one
    start makes their sides comparable column by column (the outline is unchanged).
    """
    ref_stage = stages.get("optimized")
    ref = ref_stage.shape if ref_stage is not None else None
    if ref is None or ref.kind != "polygon":
        ref = next(
            (s.shape for s in stages.values() if s.shape and s.shape.kind == "polygon"), None
        )
    if ref is None:
        return
    c0 = np.asarray(ref.corners, dtype=float)[0]
    for st in stages.values():
        sh = st.shape
        if sh is None or sh.kind != "polygon" or sh is ref:
            continue
        k = int(np.argmin(np.linalg.norm(np.asarray(sh.corners, dtype=float) - c0, axis=1)))
        if k == 0:
            continue

        def roll(a: FloatArray, k: int = k) -> FloatArray:
            return np.roll(np.asarray(a), -k, axis=0)

        st.shape = dataclasses.replace(
            sh,
            corners=roll(sh.corners),
            sides_m=roll(sh.sides_m),
            edge_rms_m=roll(sh.edge_rms_m),
            sides_std_m=roll(sh.sides_std_m),
            corners_std_m=roll(sh.corners_std_m),
        )


def optimize_log(
    path: str | Path,
    config: Config,
    *,
    solver: str | None = None,
    out_dir: str | Path | None = None,
    rrd: str | Path | None = None,
    report: bool = True,
    progress: Progress | None = None,
    stage: Stage | None = None,
) -> RunResult:
    """Re-optimise one log (``.mcap`` file or rosbag2 directory); write the result folder.

    ``solver`` overrides ``config.adjust.solver`` for the pose adjustment
    (``isam2``, ``lm`` or ``plain``); with ``config.window.enabled`` that
    adjustment only starts the window graph, which is solved by LM. ``stage``
    is told the name of each step as it starts. Raises ``WsrError``
    subclasses only, each naming the log (content errors are prefixed with its path).
    """
    # report.png is drawn by a process started now (matplotlib loads while the log is
    # read), in parallel with the other result files
    renderer = ReportProcess() if out_dir is not None and report else None
    try:
        return _optimize_log(
            path, config, solver=solver, out_dir=out_dir, rrd=rrd, report=report,
            progress=progress, stage=stage, renderer=renderer,
        )  # fmt: skip
    except WsrError as e:
        raise with_source(e, path) from None
    finally:
        if renderer is not None:
            renderer.close()


def with_source(e: WsrError, path: str | Path) -> WsrError:
    """``e`` with its message prefixed by the log's path, unless it names the log already."""
    text = str(e)
    p = str(path)
    if p in text or (Path(p).name and text.startswith(Path(p).name)):
        return e
    return type(e)(f"{p}: {text}")


def impossible_motion_warnings(est: Estimator, config: Config) -> list[str]:
    """One line per topic whose physically impossible messages the estimator dropped."""
    lim = config.input
    topics = {
        "odom": config.topics.odom, "cmd_vel": config.topics.cmd_vel, "imu": config.topics.imu,
    }  # fmt: skip
    out = []
    for key, n in est.stats().items():
        if key.startswith("rejected_") and isinstance(n, int) and n:
            topic = topics.get(key.removeprefix("rejected_"), key)
            out.append(
                f"{topic}: {n} messages dropped: physically impossible motion (beyond"
                f" input.max_speed_mps = {lim.max_speed_mps:g} m/s or input.max_yaw_rate_radps"
                f" = {lim.max_yaw_rate_radps:g} rad/s)"
            )
    return out


def _optimize_log(
    path: str | Path,
    config: Config,
    *,
    solver: str | None,
    out_dir: str | Path | None,
    rrd: str | Path | None,
    report: bool,
    progress: Progress | None,
    stage: Stage | None,
    renderer: ReportProcess | None = None,
) -> RunResult:
    step = stage or (lambda name: None)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    # the frame-aware estimator cannot run without scans: say so with the file and topic
    require = ("odom", "scan") if config.window.enabled else ("odom",)
    step("reading")
    # reading and estimation keep every message, state and face point: no cycles among
    # them for the cyclic collector to find (paused_collector says why)
    with (
        paused_collector(),
        LogReader(path, config.topics, require=require, limits=config.input) as reader,
    ):
        summary = reader.summary()
        timings["index"] = time.perf_counter() - t
        mount, mount_source = mount_from(config, reader.mount)
        span = (summary.start_ns or 0, summary.end_ns or 0)
        est, tracker, t_run = run_records(
            reader.records(), config, mount, span_ns=span, progress=progress
        )
        window_truth = reader.window_truth
    timings["read_and_estimate"] = t_run
    # the result files' text is made, and the report begun, while the windows are fitted
    truth_poses = truth_arrays(est.truth)
    files = FilesAhead(truth_poses) if out_dir is not None else None

    def dots_ready(
        estimate: Estimate, dots: dict[str, StageDots], graph: WindowGraphResult | None
    ) -> None:
        if files is not None:
            files.start(estimate, dots)
        if renderer is not None and report:
            renderer.begin(
                estimate,
                dots_by_stage={n: dots[n].xy for n in STAGES if n in dots},
                truth_corners=None if window_truth is None else np.array(window_truth.corners),
                truth_poses=truth_poses,
                title=_report_title(str(path), config),
                # the window graph's window is the optimised stage's (see the fits)
                optimized_shape=None if graph is None else graph.shape,
                optimized_known=graph is not None,
            )

    estimate, stages, window_graph, t_solve = solve_stages(
        est, tracker, config, solver=solver, stage=step, dots_ready=dots_ready
    )
    timings.update(t_solve)
    result = assemble_result(
        str(path),
        config,
        estimate,
        stages,
        mount=mount,
        mount_source=mount_source,
        window_truth=window_truth,
        truth=est.truth,
        tracker=tracker,
        window_graph=window_graph,
        timings=timings,
    )
    result.log_summary = summary
    result.warnings = list(summary.warnings) + impossible_motion_warnings(est, config)
    if out_dir is not None:
        t = time.perf_counter()
        step("writing")
        prepared = None if files is None else files.result()
        write_outputs(result, out_dir, rrd=rrd, report=report, renderer=renderer, prepared=prepared)
        timings["write"] = time.perf_counter() - t
    elif rrd is not None:
        write_rrd(result, rrd)
    return result


def assemble_result(
    source: str,
    config: Config,
    estimate: Estimate,
    stages: dict[str, StageResult],
    *,
    mount: Mount,
    mount_source: str,
    window_truth: WindowTruth | None,
    truth: list[TruePose],
    tracker: FrameTracker,
    window_graph: WindowGraphResult | None,
    timings: dict[str, float],
) -> RunResult:
    """The RunResult of a finished run (batch or live), with its errors against any truth."""
    result = RunResult(
        source=source,
        config=config,
        estimate=estimate,
        stages=stages,
        mount=mount,
        mount_source=mount_source,
        truth=window_truth,
        extraction=tracker.stats(),
        window_graph=window_graph,
        timings_s=timings,
    )
    result.truth_poses = truth_arrays(truth)
    if window_truth is not None or result.truth_poses is not None:
        result.truth_error = truth_errors(result)
    return result


def truth_arrays(truth: list[TruePose]) -> tuple[IntArray, FloatArray] | None:
    """The true poses as (stamps ns, (N, 3) x y θ) arrays; None without any."""
    if not truth:
        return None
    return (
        np.array([p.stamp_ns for p in truth], dtype=np.int64),
        np.array([(p.x, p.y, p.theta) for p in truth], dtype=float),
    )


def placed_dots(dots: Mapping[str, StageDots | None]) -> dict[str, PlacedDots]:
    """The stages' frame dots as ``frame_dots.csv`` holds them (stages without dots left out)."""
    return {n: PlacedDots.from_anchored(d.dots, d.xy) for n, d in dots.items() if d is not None}


class FilesAhead:
    """The large result files' bytes (``io.results.prepare_files``), made by a thread
    from the moment the dots exist while the caller fits the windows (Arrow formats
    without holding the GIL). A failure there is not reported: ``result`` is then None
    and the files are made, and their errors raised, by the write itself."""

    def __init__(self, truth_poses: tuple[IntArray, FloatArray] | None) -> None:
        self._truth = truth_poses
        self._thread: threading.Thread | None = None
        self._files: PreparedFiles | None = None

    def start(self, estimate: Estimate, dots: dict[str, StageDots]) -> None:
        """Begin making the files of this final estimate and these dots."""
        placed = placed_dots({n: dots.get(n) for n in STAGES})
        self._thread = threading.Thread(
            target=self._make, args=(estimate, placed), name="wsr-files", daemon=True
        )
        self._thread.start()

    def _make(self, estimate: Estimate, placed: dict[str, PlacedDots]) -> None:
        try:
            self._files = prepare_files(estimate, placed, self._truth)
        except WsrError as exc:
            log.debug("result files made ahead: %s (made when written)", exc)
        try:
            window_validator()  # window.json is validated at the write: its validator now
        except ImportError as exc:
            log.debug("window.json validator: %s (reported when written)", exc)

    def result(self) -> PreparedFiles | None:
        """Wait for the files (None if they were not started or failed)."""
        if self._thread is None:
            return None
        self._thread.join()
        return self._files


def truth_errors(result: RunResult) -> dict[str, StageError]:
    """Errors of every stage against the log's true window and poses."""
    est = result.estimate
    corners = None if result.truth is None else np.array(result.truth.corners, dtype=float)
    ts, tp = result.truth_poses if result.truth_poses is not None else (None, None)
    shapes = {n: s.shape for n, s in result.stages.items()}
    return truth_error(
        shapes,
        corners,
        est.stamps_ns,
        {"measured": est.measured, "ekf": est.ekf, "optimized": est.optimized},
        ts,
        tp,
    )


def write_rrd(result: RunResult, rrd: str | Path) -> Path:
    """Save the run as a Rerun recording (``.rrd``)."""
    # lazy: importing rerun-sdk takes about a second, which only runs writing a .rrd pay
    from wsr_gtsam.viz.rerun_sink import RerunSink

    with RerunSink("wsr", save_path=rrd) as sink:
        log_run_result(sink, result)
    return Path(rrd)


class ResultSink(Protocol):
    """A sink that draws a whole result (``wsr_gtsam.viz.rerun_sink.RerunSink`` fits)."""

    def log_result(
        self,
        estimate: Estimate,
        *,
        dots_by_stage: Mapping[str, npt.ArrayLike] | None = None,
        shapes_by_stage: Mapping[str, WindowShapeLike | str | None] | None = None,
        truth_corners: npt.ArrayLike | None = None,
        truth_poses: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
    ) -> None: ...


def log_run_result(sink: ResultSink, result: RunResult) -> None:
    """Draw a run's result on ``sink``: its stages, their dots and windows, loops, truth."""
    truth_corners = None if result.truth is None else np.array(result.truth.corners)
    sink.log_result(
        result.estimate,
        dots_by_stage=result.dots_xy(),
        shapes_by_stage=result.shapes(),
        truth_corners=truth_corners,
        truth_poses=result.truth_poses,
    )


def _report_args(result: RunResult) -> dict[str, Any]:
    """The keyword arguments of ``viz.report.render_report`` for a run."""
    return {
        "dots_by_stage": result.dots_xy(),
        "shapes_by_stage": result.shapes(),
        "truth_corners": None if result.truth is None else np.array(result.truth.corners),
        "truth_poses": result.truth_poses,
        "title": _report_title(result.source, result.config),
    }


def _report_title(source: str, config: Config) -> str:
    return f"{Path(source).name} — preset {config.preset}"


def write_report(result: RunResult, path: str | Path) -> Path:
    """Render ``report.png`` (the paper's Figures 11–14) for a run."""
    # lazy: matplotlib takes about half a second to import, only for the report
    from wsr_gtsam.viz.report import render_report

    return render_report(path, result.estimate, **_report_args(result))


def write_outputs(
    result: RunResult,
    out_dir: str | Path,
    *,
    rrd: str | Path | None = None,
    report: bool = True,
    renderer: ReportProcess | None = None,
    prepared: PreparedFiles | None = None,
) -> ResultPaths:
    """Write the result folder (docs/design.md, Outputs), and the ``.rrd`` when asked.

    With a ``renderer``, ``report.png`` is drawn by its process while the other files
    are written; without one, here after them. ``prepared``: the files' bytes made
    ahead of time from this result (``FilesAhead``)."""
    extra: dict[str, Callable[[Path], object]] = {}
    pending = None
    if report and renderer is not None:
        pending = renderer.start(result.estimate, **_report_args(result))
        extra["report.png"] = pending.finish
    elif report:
        extra["report.png"] = lambda p: write_report(result, p)
    try:
        paths = _write_folder(result, out_dir, extra, prepared)
    except BaseException:
        if pending is not None:
            pending.discard()
        raise
    result.paths = paths
    if rrd is not None:
        write_rrd(result, rrd)
    return paths


def _write_folder(
    result: RunResult,
    out_dir: str | Path,
    extra: Mapping[str, Callable[[Path], object]],
    prepared: PreparedFiles | None = None,
) -> ResultPaths:
    dots = placed_dots({name: s.dots for name, s in result.stages.items()})
    return write_result_folder(
        out_dir,
        estimate=result.estimate,
        dots_by_stage=dots,
        shapes_by_stage=result.shapes(),
        config=result.config,
        truth=result.truth,
        truth_error=result.truth_error,
        truth_poses=result.truth_poses,
        source=result.source,
        calibration=result.calibration(),
        extra=extra,
        prepared=prepared,
    )
