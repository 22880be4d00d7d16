"""The recorder end to end: real drivers, emulated devices, a readable MCAP log.

Drivers and emulators share a :class:`LockstepClock`: durations, fault times and
rates are on that clock, so a loaded host records the same log, only slower.
"""

from __future__ import annotations

import contextlib
import json
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from drivers.clock import Clock, LockstepClock
from drivers.emulators.dynamixel import DynamixelEmulator
from drivers.emulators.rplidar import RPLidarEmulator
from drivers.emulators.world import World
from drivers.recorder import ROSOUT, RecordingSummary, record
from drivers.teleop import OdometryLapController
from wsr_gtsam.config import ScanConfig, paper_config
from wsr_gtsam.core.estimator import Estimator
from wsr_gtsam.errors import DeviceError
from wsr_gtsam.io.log import LogReader
from wsr_gtsam.pipeline import optimize_log
from wsr_gtsam.records import Command, Odometry, Scan


def _read(path: Path) -> tuple[LogReader, list]:  # type: ignore[type-arg]
    reader = LogReader(path)
    return reader, list(reader.records())


@contextlib.contextmanager
def _at(clock: Clock, *plan: tuple[float, Callable[[], None]]) -> Iterator[None]:
    """Run each ``(t, action)`` of ``plan`` ``t`` s of clock time after entering, in a thread."""
    t0 = clock.monotonic()
    done = threading.Event()

    def run() -> None:
        for t, action in plan:
            if clock.wait(done, t0 + t - clock.monotonic()):
                return
            action()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        yield
    finally:
        done.set()
        th.join()


# A window small enough for two laps in twelve seconds of clock time: the robot
# keeps 0.15 m from the frame's inner face (its body is 0.19 m wide). Two laps,
# not one: the loop closes past d_thr = 1 m, and the last leg's odometry drift
# (the paper preset turns 1.4 % too far) is outvoted by the first lap's dots.
LAP_WINDOW = np.array([[0.0, 0.0], [0.5, 0.0], [0.5, 0.45], [0.0, 0.45]])
LAP_MARGIN = 0.15
LAP_V, LAP_OMEGA, LAPS = 0.2, 2.5, 2


@dataclass
class LapRecording:
    path: Path
    summary: RecordingSummary
    world: World


@pytest.fixture(scope="module")
def lap(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LapRecording]:
    """Counter-clockwise laps driven on odometry, recorded by the real drivers (~12 s, shared).

    The lap ends when odometry has gone round, not after a time, so a loaded host
    that runs the loop late (or trips the watchdog) gives a longer but equivalent
    recording; the cap is only against a hang.
    """
    d = tmp_path_factory.mktemp("lap")
    clock = LockstepClock()
    world = World(LAP_WINDOW, (LAP_MARGIN, LAP_MARGIN, 0.0), noise="paper", seed=1)
    sides = (LAP_WINDOW[1, 0] - 2 * LAP_MARGIN, LAP_WINDOW[2, 1] - 2 * LAP_MARGIN)
    controller = OdometryLapController(*sides, LAP_V, LAP_OMEGA, LAPS)
    assert 11.0 < controller.nominal_s < 12.5
    with (
        RPLidarEmulator(str(d / "ttyLIDAR"), world, clock=clock) as lidar,
        DynamixelEmulator(str(d / "ttyBASE"), world, clock=clock) as base,
    ):
        summary = record(
            str(lidar.link),
            str(base.link),
            d / "lap.mcap",
            3 * controller.nominal_s,
            controller=controller,
            clock=clock,
        )
    yield LapRecording(d / "lap.mcap", summary, world)


def test_laps_give_a_log_with_every_stream(lap: LapRecording) -> None:
    summary = lap.summary
    assert summary.stopped_by == "controller" and summary.gaps == []
    assert summary.flushes >= 12  # at least one flush a second
    reader, recs = _read(lap.path)
    with reader:
        assert reader.mount is not None and reader.mount.translation == (0.0, 0.0, 0.17)
        counts = reader.summary().counts()
    scans = [r for r in recs if isinstance(r, Scan)]
    odom = [r for r in recs if isinstance(r, Odometry)]
    cmds = [r for r in recs if isinstance(r, Command)]
    # Every revolution (10 Hz) arrives; the loop's rate (30 Hz) sags on a busy host.
    assert len(scans) >= 9 * summary.duration_s
    assert len(odom) >= 10 * summary.duration_s and len(cmds) >= len(odom)
    assert "/imu" not in counts  # OpenCR's Dynamixel bridge gives no IMU
    assert counts["/scan"] == summary.counts["scan"] == len(scans)
    assert max(c.v for c in cmds) == pytest.approx(LAP_V, abs=0.01)
    # Closed laps: odometry ends near its start, having travelled the rectangle.
    path = np.array([(o.x, o.y) for o in odom])
    assert np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)) == pytest.approx(1.4, abs=0.12)
    assert np.linalg.norm(path[-1]) < 0.1
    # ... and the world's robot is where that odometry says, up to the paper preset's errors.
    x, y, _ = lap.world.pose_odom()
    assert np.hypot(x - path[-1, 0], y - path[-1, 1]) < 0.03
    # The scans see the frame as core.scan expects it: most revolutions give face points.
    from wsr_gtsam.core.scan import extract_faces

    _faces, stats = extract_faces(scans, reader.mount, ScanConfig())
    assert stats.n_scans_with_face > 0.8 * len(scans)
    assert stats.n_left > 0 and stats.n_right > 0
    est = Estimator(paper_config(), reader.mount)
    for r in recs:
        est.add(r)
    assert est.finish().n_keyframes > 10


def _corner_errors(corners: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Distance (m) from each true corner to the nearest fitted one."""
    return np.min(np.linalg.norm(truth[:, None, :] - corners[None, :, :], axis=2), axis=1)


def _side_lengths(kind: str, sides_m: object) -> np.ndarray:
    """The two side lengths, sorted: a rectangle's, or a quadrilateral's opposite-edge means.

    Heading drift twists raw odometry's outline so that opposite edges differ by
    a few cm from run to run (the emulator's thread interleaving varies); their
    mean is what that stage measures of the window's side.
    """
    s = np.asarray(sides_m, dtype=float)
    if kind == "rectangle":
        return np.sort(s)
    assert len(s) == 4
    return np.sort([(s[0] + s[2]) / 2, (s[1] + s[3]) / 2])


def test_wsr_optimize_turns_the_recording_into_the_emulated_window(
    lap: LapRecording, tmp_path: Path
) -> None:
    from typer.testing import CliRunner

    from wsr_gtsam.cli import app

    truth = np.array(lap.world.truth().corners)
    true_sides = np.sort(np.ptp(LAP_WINDOW, axis=0))
    out = tmp_path / "result"
    res = CliRunner().invoke(app, ["optimize", str(lap.path), "--out", str(out), "--no-report"])
    assert res.exit_code == 0, res.output
    stages = json.loads((out / "window.json").read_text())["stages"]
    # The default (frame-aware) preset runs without /imu: the window graph skips the gyro.
    # Raw odometry ("measured") drifts in heading (the paper noise preset), so only its
    # sides are held. Measured over eight recordings of this lap (the threads'
    # interleaving is the host's, so each one differs): optimised sides −1.7 to +2.5 mm,
    # corners within 4.2 mm; measured-stage sides −1.1 to +4.5 mm; the paper preset's
    # −0.1 to +5.8 mm. The bounds leave about twice that for a loaded host. (They were
    # 1.0–1.5 cm long while core.scan took the frame's top for the near face, which the
    # body hides on the straights here: 0.15 m from the frame, 1.8° rays.)
    opt = stages["optimized"]
    assert opt["kind"] == "rectangle" and len(opt["corners"]) == 4
    assert np.max(_corner_errors(np.array(opt["corners"]), truth)) < 0.01
    assert np.sort(opt["sides_m"]) == pytest.approx(true_sides, abs=0.005)
    # The drifted measured outline may be reported as a twisted quadrilateral (the fit picks
    # by residual): then the means of its opposite edges are held to the true sides.
    measured = stages["measured"]
    assert len(measured["corners"]) == 4
    assert _side_lengths(measured["kind"], measured["sides_m"]) == pytest.approx(
        true_sides, abs=0.01
    )
    # The library call behind it, with the paper's method as published (it measures
    # the sides well; its placement drifts with the heading, docs/design.md).
    result = optimize_log(lap.path, paper_config())
    shape = result.stages["optimized"].shape
    assert shape is not None and len(shape.corners) == 4
    assert _side_lengths(shape.kind, shape.sides_m) == pytest.approx(true_sides, abs=0.012)
    assert result.window_graph is None  # the paper preset has no window graph


def test_unplugged_lidar_leaves_a_readable_log_and_a_reported_gap(
    tmp_path: Path, lidar_emu: RPLidarEmulator, base_emu: DynamixelEmulator, clock: LockstepClock
) -> None:
    out = tmp_path / "gap.mcap"
    with _at(clock, (1.2, lidar_emu.unplug), (2.2, lidar_emu.plug)):
        summary = record(str(lidar_emu.link), str(base_emu.link), out, 4.0, clock=clock)
    assert [g.device for g in summary.gaps] == ["lidar"]
    gap = summary.gaps[0]
    assert gap.duration_s is not None and 0.8 < gap.duration_s < 2.5
    assert len(summary.warnings) == 2  # lost, back
    reader, recs = _read(out)
    with reader:
        topics = reader.summary().topics
    assert topics[ROSOUT].count == 2
    stamps = np.array([r.stamp_ns for r in recs if isinstance(r, Scan)])
    assert np.sum(stamps > gap.end_ns) >= 5 and np.sum(stamps < gap.start_ns) >= 5
    assert np.max(np.diff(stamps)) * 1e-9 > 0.8  # the hole is in the log too
    assert sum(isinstance(r, Odometry) for r in recs) > 40  # the base went on meanwhile


def test_corrupt_packets_are_counted_and_skipped_while_recording(
    tmp_path: Path, lidar_emu: RPLidarEmulator, base_emu: DynamixelEmulator, clock: LockstepClock
) -> None:
    def spoil() -> None:
        lidar_emu.inject_corrupt(2)
        base_emu.inject_corrupt(2)

    with _at(clock, (0.8, spoil)):
        summary = record(
            str(lidar_emu.link), str(base_emu.link), tmp_path / "c.mcap", 2.5, clock=clock
        )
    assert summary.corrupt_packets["lidar"] >= 1
    assert summary.corrupt_packets["base"] >= 1  # a sync read fails once for its two replies
    assert summary.gaps == []
    assert summary.counts["scan"] >= 15 and summary.counts["odom"] >= 50


def test_recorder_refuses_an_absent_device(
    tmp_path: Path, base_emu: DynamixelEmulator, clock: LockstepClock
) -> None:
    t = clock.monotonic()
    with pytest.raises(DeviceError, match="ttyGONE"):
        record(str(tmp_path / "ttyGONE"), str(base_emu.link), tmp_path / "x.mcap", 1.0, clock=clock)
    assert clock.monotonic() - t < 3.0  # at once, not after a timeout
    assert base_emu.wheel_velocity_units == (0, 0)


def test_cli_record_writes_a_log(
    tmp_path: Path, lidar_emu: RPLidarEmulator, base_emu: DynamixelEmulator
) -> None:
    from typer.testing import CliRunner

    from wsr_gtsam.cli import app

    out = tmp_path / "cli.mcap"
    args = ["record", str(out), "--lidar", str(lidar_emu.link), "--base", str(base_emu.link)]
    # The command line records on real time (real hardware's clock): give a loaded host
    # a few seconds to connect both devices and see a revolution.
    res = CliRunner().invoke(app, [*args, "--duration", "3"])
    assert res.exit_code == 0, res.output
    assert "'scan'" in res.output
    reader, recs = _read(out)
    with reader:
        assert any(isinstance(r, Scan) for r in recs) and any(isinstance(r, Odometry) for r in recs)
