"""Live runs: the one estimator fed as records arrive equals the batch run over what arrived."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from wsr_gtsam.config import Config, preset
from wsr_gtsam.core.estimate import Estimate
from wsr_gtsam.core.solvers import IncrementalSolver
from wsr_gtsam.errors import ConfigError
from wsr_gtsam.live import (
    DOTS_TOPIC,
    DOTS_TYPE,
    LIVE_STATS_FILE,
    PATH_TOPIC,
    PATH_TYPE,
    WINDOW_PATH_TOPIC,
    WINDOW_TOPIC,
    WINDOW_TYPE,
    LiveOptions,
    LiveRunner,
    RecordsSource,
    ReplaySource,
    run_live,
)
from wsr_gtsam.pipeline import optimize_log, run_records, solve_stages
from wsr_gtsam.records import Odometry, Record, Scan
from wsr_gtsam.sim.simulate import SimConfig, Simulation, simulate

RECORDINGS = Path(__file__).resolve().parents[2] / "recordings"
SMALL = ((0.0, 0.0), (0.6, 0.0), (0.6, 0.9), (0.0, 0.9))


def fast_config(name: str = "paper") -> Config:
    cfg = preset(name)
    # fewer Monte-Carlo draws and dots keep the (batch) window fits quick; both runs share them
    shape = dataclasses.replace(
        cfg.shape, kind="rectangle", monte_carlo_samples=3, max_fit_dots=2000
    )
    return dataclasses.replace(cfg, shape=shape)


@pytest.fixture(scope="module")
def sim() -> Simulation:
    # two laps of a small window at reduced rates: two loops, about 5000 records
    cfg = SimConfig(
        corners=SMALL,
        laps=2,
        scan_resolution_deg=1.0,
        odom_hz=20.0,
        imu_hz=20.0,
        truth_hz=10.0,
        scan_hz=5.0,
    )
    return simulate(cfg, seed=1)


@pytest.fixture(scope="module")
def cfg() -> Config:
    return fast_config()


def batch(records: list[Record], sim: Simulation, cfg: Config) -> Estimate:
    est, tracker, _ = run_records(records, cfg, sim.mount)
    return solve_stages(est, tracker, cfg)[0]


@pytest.fixture(scope="module")
def sim_batch(sim: Simulation, cfg: Config) -> Estimate:
    return batch(sim.records, sim, cfg)


def loops(e: Any) -> list[tuple[int, int]]:
    return [(lp.s, lp.e) for lp in (e.loops if hasattr(e, "loops") else e)]


class FakeSink:
    """Records what the runner draws."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...]]] = []

    def __getattr__(self, name: str) -> Any:
        def log(*args: Any, **kwargs: Any) -> None:
            self.calls.append((name, args))

        return log

    def count(self, name: str) -> int:
        return sum(1 for n, _ in self.calls if n == name)


# --------------------------------------------------------------------------- equivalence


def test_replay_of_a_bundled_recording_matches_the_batch_run() -> None:
    path = RECORDINGS / "facade_1200x2000_1lap.mcap"
    cfg = fast_config()
    res = LiveRunner(cfg, ReplaySource(path, None)).run()
    ref = optimize_log(path, cfg)
    assert loops(res.loops_live) == loops(ref.estimate) and len(res.loops_live) >= 1
    assert res.live_estimate is not None and res.live_estimate.solver == "isam2"
    # the iSAM2 estimate at the end of the input is the batch LM answer within 1 mm
    d = res.live_estimate.optimized - ref.estimate.optimized
    assert np.max(np.hypot(d[:, 0], d[:, 1])) < 1e-3
    np.testing.assert_allclose(res.run.estimate.optimized, ref.estimate.optimized, atol=1e-9)
    assert res.keyframe_latency.n + res.loop_latency.n == ref.estimate.n_keyframes  # incl. x0
    assert res.loop_latency.n == len(ref.estimate.loops)
    assert res.realtime_factor > 1.0 and res.stopped_by == "end of input"


def test_sink_and_recording_get_the_live_outputs(
    sim: Simulation, cfg: Config, sim_batch: Estimate, tmp_path: Path
) -> None:
    sink = FakeSink()
    rec = tmp_path / "live.mcap"
    # no wall-clock throttles: a max-rate replay finishes in well under a second
    opts = LiveOptions(min_refresh_wall_s=0.0, window_refresh_wall_s=0.0)
    src = RecordsSource(sim.records, None, mount=sim.mount, window_truth=sim.truth)
    res = LiveRunner(cfg, src, sink=sink, record_path=rec, options=opts).run()
    # one refresh per second of data, not per message
    assert int(res.data_span_s) - 1 <= res.refreshes <= int(res.data_span_s) + 1
    assert sink.count("log_trajectory") == res.refreshes
    assert sink.count("log_window") >= 1  # an outline appeared while driving
    assert sink.count("log_result") == 1
    # the recording: every record the estimator consumed plus the output topics
    with rec.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        types = {summary.schemas[c.schema_id].name for c in summary.channels.values()}
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
    assert topics[PATH_TOPIC] == PATH_TYPE and topics[DOTS_TOPIC] == DOTS_TYPE
    assert topics[WINDOW_TOPIC] == WINDOW_TYPE and "tf2_msgs/msg/TFMessage" in types
    by_topic = {summary.channels[c].topic: n for c, n in counts.items()}
    assert by_topic[PATH_TOPIC] == res.refreshes + 1  # plus the final answer
    again = optimize_log(rec, cfg)
    assert again.truth is not None
    np.testing.assert_allclose(again.estimate.optimized, res.run.estimate.optimized, atol=1e-9)
    np.testing.assert_allclose(res.run.estimate.optimized, sim_batch.optimized, atol=1e-9)


# --------------------------------------------------------------------------- reordering


def test_late_and_out_of_order_messages(
    sim: Simulation, cfg: Config, sim_batch: Estimate, caplog: pytest.LogCaptureFixture
) -> None:
    recs = list(sim.records)
    # swap neighbours here and there (a few ms apart: inside the window)
    for i in range(100, len(recs) - 1, 997):
        recs[i], recs[i + 1] = recs[i + 1], recs[i]
    # one odometry message arrives 0.5 s late: beyond the 0.2 s window
    odo = [i for i, r in enumerate(recs) if isinstance(r, Odometry)]
    k = odo[len(odo) // 2]
    late = recs.pop(k)
    j = next(i for i, r in enumerate(recs) if r.stamp_ns > late.stamp_ns + 500_000_000)
    recs.insert(j, late)
    with caplog.at_level(logging.WARNING, logger="wsr_gtsam.live"):
        res = LiveRunner(cfg, RecordsSource(recs, None, mount=sim.mount)).run()
    assert res.late_dropped == {"/odom": 1}
    assert "arrived" in caplog.text and "dropped" in caplog.text
    kept = [r for r in sim.records if r is not late]
    ref = batch(kept, sim, cfg)
    np.testing.assert_allclose(res.run.estimate.optimized, ref.optimized, atol=1e-9)
    assert loops(res.loops_live) == loops(ref) == loops(sim_batch)


# --------------------------------------------------------------------------- stalls, bursts


class ScheduledSource(RecordsSource):
    """Yields records on an explicit schedule: (seconds after start, record) pairs."""

    def __init__(self, schedule: list[tuple[float, Record]], sim: Simulation) -> None:
        super().__init__([r for _, r in schedule], None, name="scheduled", mount=sim.mount)
        self.schedule = schedule
        self._due: dict[int, float] = {}

    def due(self, record: Record) -> float | None:
        return self._due.get(id(record))

    def __iter__(self) -> Iterator[Record]:
        t0 = time.monotonic()
        for offset, rec in self.schedule:
            self._due[id(rec)] = t0 + offset
            wait = t0 + offset - time.monotonic()
            if wait > 0 and self._stop.wait(wait):
                return
            if self._stop.is_set():
                return
            yield rec


class StallingSource(RecordsSource):
    """Goes quiet for ``pause`` s after ``at`` records, once the runner has taken them all."""

    def __init__(self, sim: Simulation, at: int, pause: float) -> None:
        super().__init__(sim.records, None, name="stalling", mount=sim.mount)
        self.at, self.pause = at, pause
        self.runner: LiveRunner | None = None

    def __iter__(self) -> Iterator[Record]:
        for i, rec in enumerate(super().__iter__()):
            if i == self.at:
                assert self.runner is not None
                while not self.runner._queue.empty():  # the stall starts when it has all
                    time.sleep(0.005)
                if self._stop.wait(self.pause):
                    return
            yield rec


def test_a_stalled_source_warns_and_carries_on(
    sim: Simulation, cfg: Config, sim_batch: Estimate, caplog: pytest.LogCaptureFixture
) -> None:
    src = StallingSource(sim, len(sim.records) // 2, 0.8)
    runner = LiveRunner(cfg, src, options=LiveOptions(stall_s=0.25, poll_s=0.02))
    src.runner = runner
    with caplog.at_level(logging.WARNING, logger="wsr_gtsam.live"):
        res = runner.run()
    assert res.stalls == 1 and res.longest_stall_s >= 0.25
    assert "stalled" in caplog.text and "data again" in caplog.text
    assert res.n_records == len(sim.records)
    np.testing.assert_allclose(res.run.estimate.optimized, sim_batch.optimized, atol=1e-9)


def test_a_burst_falls_behind_within_a_bounded_queue_and_catches_up(
    sim: Simulation, cfg: Config, sim_batch: Estimate
) -> None:
    recs = sim.records
    t_b = recs[0].stamp_ns + 40 * 10**9  # the first 40 s arrive at once ...
    n_burst = sum(1 for r in recs if r.stamp_ns < t_b)
    # ... the rest in time at 40× real time, which the estimator keeps up with
    schedule = [(0.0, r) for r in recs[:n_burst]] + [
        (0.05 + (r.stamp_ns - t_b) * 1e-9 / 40, r) for r in recs[n_burst:]
    ]
    opts = LiveOptions(queue_size=64)
    res = LiveRunner(cfg, ScheduledSource(schedule, sim), options=opts).run()
    assert res.max_queue_depth <= 64  # memory bounded: the reader waited instead
    assert res.max_behind_s > 0.0 and res.behind_at_end_s < res.max_behind_s
    assert res.n_records == len(recs) and res.late_dropped == {}
    np.testing.assert_allclose(res.run.estimate.optimized, sim_batch.optimized, atol=1e-9)


# --------------------------------------------------------------------------- iSAM2 failure


class FailingSolver(IncrementalSolver):
    """iSAM2 that throws on the first update carrying a loop factor (as GTSAM does when the
    system is indeterminant)."""

    def __init__(self) -> None:
        super().__init__()
        self._loop_queued = False
        self.failed = False

    def add_loop(self, edge: Any) -> None:
        self._loop_queued = True
        super().add_loop(edge)

    def update(self, iterations: int = 1, force_relinearize: bool = False) -> None:
        if self._loop_queued and not self.failed:
            self.failed = True
            raise RuntimeError("Indeterminant linear system detected while working near variable")
        super().update(iterations, force_relinearize)


def test_an_isam2_failure_is_recovered_by_a_batch_re_solve(
    sim: Simulation, cfg: Config, sim_batch: Estimate, caplog: pytest.LogCaptureFixture
) -> None:
    made: list[IncrementalSolver] = []

    def factory() -> IncrementalSolver:
        s = FailingSolver() if not made else IncrementalSolver()
        made.append(s)
        return s

    src = RecordsSource(sim.records, None, mount=sim.mount)
    with caplog.at_level(logging.WARNING, logger="wsr_gtsam.live"):
        res = LiveRunner(cfg, src, solver_factory=factory).run()
    assert isinstance(made[0], FailingSolver) and made[0].failed
    assert res.recoveries == 1 and len(made) == 2
    assert "batch LM re-solve" in caplog.text and "rebuilt" in caplog.text
    assert loops(res.loops_live) == loops(sim_batch) and len(sim_batch.loops) == 2
    assert res.live_estimate is not None
    d = res.live_estimate.optimized - sim_batch.optimized
    assert np.max(np.hypot(d[:, 0], d[:, 1])) < 1e-3
    np.testing.assert_allclose(res.run.estimate.optimized, sim_batch.optimized, atol=1e-9)


# --------------------------------------------------------------------------- signals


class SignallingSource(RecordsSource):
    """Sends ``sig`` to this process after ``after`` records, then keeps trickling."""

    def __init__(self, sim: Simulation, sig: int, after: int) -> None:
        super().__init__(sim.records, None, name="signalling", mount=sim.mount)
        self.sig, self.after = sig, after

    def __iter__(self) -> Iterator[Record]:
        for i, rec in enumerate(super().__iter__()):
            if i == self.after:
                os.kill(os.getpid(), self.sig)
            if i >= self.after and self._stop.wait(0.002):
                return
            yield rec


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_ends_cleanly_with_the_batch_result_over_what_was_received(
    sim: Simulation, cfg: Config, tmp_path: Path, sig: signal.Signals
) -> None:
    assert threading.current_thread() is threading.main_thread()
    before = signal.getsignal(sig)
    rec, out = tmp_path / "live.mcap", tmp_path / "result"
    after = len(sim.records) * 2 // 3
    res = run_live(
        cfg, SignallingSource(sim, sig, after), record_path=rec, out_dir=out, report=False
    )
    assert signal.getsignal(sig) is before  # handlers restored
    assert res.stopped_by == sig.name
    assert after <= res.n_records < len(sim.records)
    ref = optimize_log(rec, cfg)  # the recording holds exactly what was received
    assert ref.log_summary.message_count == res.n_records
    np.testing.assert_allclose(res.run.estimate.optimized, ref.estimate.optimized, atol=1e-9)
    assert loops(res.run.estimate) == loops(ref.estimate)
    assert (out / "window.json").is_file() and (out / "optimized.tum").is_file()
    stats = json.loads((out / LIVE_STATS_FILE).read_text())
    assert stats["stopped_by"] == sig.name and stats["n_records"] == res.n_records
    assert stats["latency"]["keyframe"]["n"] == res.keyframe_latency.n > 0


# --------------------------------------------------------------------------- inputs


def test_invalid_messages_are_dropped_and_counted(sim: Simulation, cfg: Config) -> None:
    recs: list[Record] = list(sim.records[:3000])
    recs.insert(1500, Odometry(recs[1499].stamp_ns, float("nan"), 0.0, 0.0))
    res = LiveRunner(cfg, RecordsSource(recs, None, mount=sim.mount)).run()
    assert res.invalid_dropped == 1 and res.n_records == 3000


def test_options_and_rates_are_validated() -> None:
    with pytest.raises(ConfigError, match="rate"):
        RecordsSource([], 0.0)
    with pytest.raises(ConfigError, match="flush_s"):
        LiveOptions(flush_s=2.0)
    with pytest.raises(ConfigError, match="queue_size"):
        LiveOptions(queue_size=0)
    with pytest.raises(ConfigError, match="window_iterations"):
        LiveOptions(window_iterations=0)
    with pytest.raises(ConfigError, match="window_refresh_s"):
        LiveOptions(window_refresh_s=-1.0)


def test_replay_is_paced_by_the_rate(sim: Simulation) -> None:
    """At 20× real time, 1 s of data is due 50 ms after the first record."""
    scans = [r for r in sim.records if isinstance(r, Scan)][:11]
    src = RecordsSource(scans, 20.0)
    t0 = time.monotonic()
    got = list(src)
    assert got == scans
    span = (scans[-1].stamp_ns - scans[0].stamp_ns) * 1e-9
    due_last = src.due(scans[-1])
    assert due_last is not None and due_last - t0 == pytest.approx(span / 20.0, abs=0.02)
    assert time.monotonic() >= due_last


# --------------------------------------------------------------------------- frame-aware refreshes


def test_frame_aware_refreshes_while_driving_use_the_joint_estimator(tmp_path: Path) -> None:
    """Default preset, refresh every 5 s of data in the loop (deterministic): warm joint solves."""
    path = RECORDINGS / "facade_1200x2000_1lap.mcap"
    cfg = preset("default")
    sink = FakeSink()
    rec = tmp_path / "live.mcap"
    opts = LiveOptions(window_thread=False, window_refresh_s=5.0)
    runner = LiveRunner(cfg, ReplaySource(path, None), sink=sink, record_path=rec, options=opts)
    res = runner.run()
    # the refreshes see each dot's measured drop below the laser, as the batch solve does
    drop = runner._window_problem().dots.drop
    assert drop is not None and np.ptp(drop) > 1e-3
    # one request per 5 s of data; the first ones come before the frame is seen well enough
    asked = int(res.data_span_s // 5.0)
    assert asked - 1 <= res.window_refreshes + res.window_failures <= asked
    # the first window needs a closed outline from the first lap's dots: far rays at
    # the frame top's height are not taken as face (they may lie a frame width
    # outward), so on this 72 s lap it closes at 35 s
    assert res.window_refreshes >= 7 and res.window_seeds == 1
    assert res.window_latency.n == res.window_refreshes
    assert res.window_max_gap_s <= 5.0 + 0.1 and res.window_first_s <= 40.0
    last = res.live_window
    assert last is not None and last.mode == "warm" and last.iterations >= 1
    # the joint estimator, not a fit: the odometry calibration moved off identity
    assert np.max(np.abs(last.calibration - [1.0, 1.0, 0.0])) > 1e-4
    # the final result is the batch one; the last refresh lies within a mm of it
    ref = optimize_log(path, cfg)
    np.testing.assert_allclose(res.run.estimate.optimized, ref.estimate.optimized, atol=1e-9)
    final = ref.stages["optimized"].shape
    assert final is not None
    np.testing.assert_allclose(res.run.stages["optimized"].shape.corners, final.corners, atol=1e-9)
    assert np.max(np.linalg.norm(last.shape.corners - final.corners, axis=1)) < 1e-3
    d = last.poses[:, :2] - ref.estimate.optimized[: last.n_keyframes, :2]
    assert np.max(np.hypot(d[:, 0], d[:, 1])) < 2e-3
    # streamed: sink stage "window_graph" and the recorded topics
    windows = [a for n, a in sink.calls if n == "log_window" and a[0] == "window_graph"]
    paths = [a for n, a in sink.calls if n == "log_trajectory" and a[0] == "window_graph"]
    assert len(windows) == len(paths) == res.window_refreshes
    np.testing.assert_allclose(windows[-1][1], last.shape.corners)
    with rec.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    counts = summary.statistics.channel_message_counts
    by_topic = {summary.channels[c].topic: n for c, n in counts.items()}
    assert by_topic[WINDOW_TOPIC] == res.window_refreshes + 1  # plus the final answer
    assert by_topic[WINDOW_PATH_TOPIC] == res.window_refreshes
    stats = res.stats_dict()
    assert stats["window_graph"]["refreshes"] == res.window_refreshes
    assert stats["latency"]["window_refresh"]["n"] == res.window_refreshes
    json.dumps(stats)  # JSON-ready


def test_window_refresh_thread_gives_the_in_loop_answer() -> None:
    """Seed, then a warm refresh on a grown prefix, on the worker thread and inline: the same."""
    from wsr_gtsam.core.window import LiveWindowGraph, problem_from_estimator, solve_window_graph
    from wsr_gtsam.io.log import LogReader
    from wsr_gtsam.live.threads import WindowWorker
    from wsr_gtsam.pipeline import mount_from

    cfg = preset("default")
    with LogReader(RECORDINGS / "facade_1200x2000_1lap.mcap", cfg.topics) as reader:
        mount, _ = mount_from(cfg, reader.mount)
        est, tracker, _ = run_records([], cfg, mount)
        sensor = (float(mount.translation[0]), float(mount.translation[1]))
        problems = []
        t0 = None
        for r in reader.records():
            est.add(r)
            t0 = r.stamp_ns if t0 is None else t0
            if len(problems) < 2 and r.stamp_ns - t0 >= (40e9 if not problems else 50e9):
                problems.append(problem_from_estimator(est, tracker.faces, sensor))
            if len(problems) == 2:
                break
    inline = WindowWorker(LiveWindowGraph(cfg), threaded=False)
    threaded = WindowWorker(LiveWindowGraph(cfg), threaded=True)
    got: dict[str, list[Any]] = {"inline": [], "thread": []}
    try:
        for p in problems:
            for name, w in (("inline", inline), ("thread", threaded)):
                assert w.idle()
                w.submit(p, time.monotonic(), int(p.key_stamps_ns[-1]))
                deadline = time.monotonic() + 60.0
                while not w.ready and time.monotonic() < deadline:
                    time.sleep(0.01)
                (out,) = w.take()
                assert out[0] is not None, out[1]
                got[name].append(out[0])
    finally:
        threaded.close()
    for a, b in zip(got["inline"], got["thread"], strict=True):
        np.testing.assert_array_equal(a.poses, b.poses)
        np.testing.assert_array_equal(a.shape.corners, b.shape.corners)
    seed, warm = got["inline"]
    assert seed.mode == "seed" and warm.mode == "warm"
    assert warm.new_keyframes == len(problems[1].key_stamps_ns) - len(problems[0].key_stamps_ns) > 0
    # the warm refresh is the converged joint solve of the same prefix, within 2 mm: its
    # one association round gates the far dots (residuals to the edge, not to the edge
    # plus its far-face offset) differently from the batch's rounds, and which (edge,
    # class) groups reach the offsets' dot minimum follows that association
    ref = solve_window_graph(problems[1], cfg)
    assert np.max(np.linalg.norm(warm.shape.corners - ref.shape.corners, axis=1)) < 2e-3
    # a problem that does not extend the solution seeds afresh
    again = inline.graph.update(problems[0])
    assert again.mode == "seed" and inline.graph.n_seeds == 2


# --------------------------------------------------------------------------- hardware


def test_hardware_source_feeds_the_estimator_from_emulated_devices(tmp_path: Path) -> None:
    from drivers.emulators.dynamixel import DynamixelEmulator
    from drivers.emulators.rplidar import RPLidarEmulator
    from drivers.emulators.world import World
    from drivers.teleop import ScriptedController
    from wsr_gtsam.live import HardwareSource

    window = np.array([[0.0, 0.0], [0.8, 0.0], [0.8, 0.55], [0.0, 0.55]])
    world = World(window, (0.17, 0.15, 0.0), noise="paper")
    lidar = RPLidarEmulator(str(tmp_path / "ttyLIDAR"), world)
    base = DynamixelEmulator(str(tmp_path / "ttyBASE"), world)
    lidar.start()
    base.start()
    try:
        # forward 0.1 m/s for 1.5 s, then the script ends the run
        src = HardwareSource(
            str(lidar.link), str(base.link), controller=ScriptedController([(1.5, 0.1, 0.0)])
        )
        res = LiveRunner(fast_config(), src, record_path=tmp_path / "hw.mcap").run()
    finally:
        lidar.close()
        base.close()
    est = res.run.estimate
    assert res.n_records > 20 and est.n_keyframes >= 2
    assert 0.05 < est.optimized[-1, 0] < 0.3  # it drove about 0.15 m forward
    assert res.run.extraction.n_scans >= 3
    assert optimize_log(tmp_path / "hw.mcap", fast_config()).estimate.n_keyframes == est.n_keyframes
