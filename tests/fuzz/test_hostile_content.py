"""Valid MCAP with hostile content through the pipeline: refused with a one-line error
naming the file (and topic and stamp), or its impossible messages dropped and counted."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import benchmarks.fuzz as fz
from wsr_gtsam.config import preset
from wsr_gtsam.core.graph import BetweenEdge, PoseGraph
from wsr_gtsam.core.solvers import solve_lm
from wsr_gtsam.core.window import gyro_data
from wsr_gtsam.errors import EstimationError, WarningTally, WsrError
from wsr_gtsam.io.log import LogReader
from wsr_gtsam.pipeline import optimize_log, solver_stage


def _case(base: fz.Base, tmp: Path, name: str, fn: fz.MsgFn) -> Path:
    p = tmp / f"{name}.mcap"
    p.write_bytes(fz.rewrite(base.data, fn))
    return p


def _error(path: Path, preset_name: str = "paper") -> str:
    with pytest.raises(WsrError) as e:
        optimize_log(path, preset(preset_name))
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg
    return msg


def test_wrapped_int32_stamps_are_an_error(fuzz_base: fz.Base, tmp_path: Path) -> None:
    p = _case(fuzz_base, tmp_path, "wrap", fz._shift_stamps(2**31 - 10, wrap=True))
    msg = _error(p)
    assert "is negative" in msg and "int32" in msg and " of message " in msg


def test_a_gap_beyond_the_limit_is_an_error(fuzz_base: fz.Base, tmp_path: Path) -> None:
    p = _case(fuzz_base, tmp_path, "gap", fz._gap(10**6))
    msg = _error(p)
    assert "jumps by +1e+06 s" in msg and "input.max_gap_s" in msg and " at stamp " in msg


def test_gyro_bias_variables_do_not_grow_with_a_gap() -> None:
    """Only the bias segments that hold keyframe edges get a variable."""
    gap_ns = 10**17  # ~3 years: ~1e7 empty 10 s segments
    key = np.concatenate([np.arange(0, 20, 0.5), 1e8 + np.arange(0, 20, 0.5)])
    key_ns = (key * 1e9).astype(np.int64)
    key_ns[40:] = gap_ns + (np.arange(0, 20, 0.5) * 1e9).astype(np.int64)
    imu = np.sort(np.concatenate([key_ns, key_ns + 1000]))
    poses = np.zeros((len(key_ns), 3))
    g = gyro_data(imu, np.zeros(len(imu)), key_ns, key_ns, poses, segment_s=10.0)
    assert g.n_segments == 4
    assert g.steps is not None and g.steps[1] == gap_ns // 10**10 - 1
    assert int(g.segment.max()) == 3


@pytest.mark.parametrize(
    ("name", "change", "field"),
    [
        ("negated", fz._negate_increment, "inconsistent scan geometry"),
        ("zero", fz._increment(0.0), "angle_increment is 0"),
        ("nan", fz._increment(float("nan")), "angle_increment is nan"),
        ("angle_max", fz._angle_max, "angle_max is"),
    ],
)
def test_inconsistent_scan_geometry_is_an_error(
    fuzz_base: fz.Base, tmp_path: Path, name: str, change: object, field: str
) -> None:
    p = _case(fuzz_base, tmp_path, name, fz._on("/scan", 3, change, 0))  # type: ignore[arg-type]
    msg = _error(p)
    assert "/scan at stamp " in msg and field in msg


@pytest.mark.parametrize("k", [3.7, 0.0])
def test_odometry_quaternions_off_norm_are_dropped_and_counted(
    fuzz_base: fz.Base, tmp_path: Path, k: float
) -> None:
    p = _case(fuzz_base, tmp_path, f"q{k}", fz._on("/odom", 4, fz._scale_quat(k), 0))
    r = optimize_log(p, preset("default"))
    total = LogReader(fuzz_base.path).summary().topics["/odom"].count
    kept = r.log_summary.topics["/odom"].count
    w = [x for x in r.warnings if "quaternion" in x]
    assert len(w) == 1 and w[0].startswith(f"/odom: {total // 4} of {total} messages dropped")
    assert kept == total - total // 4 and r.estimate.stats["n_odom"] == kept
    assert r.stages["optimized"].shape is not None
    assert fz._window_error_of(r.stages["optimized"].shape, fuzz_base.corners) < 0.010


def test_every_odometry_quaternion_off_norm_is_an_error(fuzz_base: fz.Base, tmp_path: Path) -> None:
    p = _case(fuzz_base, tmp_path, "qall", fz._on("/odom", 1, fz._scale_quat(3.7), 0))
    msg = _error(p)
    assert "/odom at stamp" in msg and "quaternion" in msg and "3.7" in msg


def test_a_tf_quaternion_off_norm_is_an_error(fuzz_base: fz.Base, tmp_path: Path) -> None:
    p = _case(fuzz_base, tmp_path, "tf", fz._on("/tf_static", 1, fz._tf_quat(1.5), 0))
    msg = _error(p)
    assert "/tf_static" in msg and "base_link → laser" in msg and "norm 1.5" in msg


def test_absurd_odometry_is_dropped_and_counted(fuzz_base: fz.Base, tmp_path: Path) -> None:
    """One step of ~1e9 m/s every 50 messages: those messages go, the window stays right."""
    p = _case(fuzz_base, tmp_path, "speed", fz._on("/odom", 50, fz._absurd_speed, 0))
    for name in ("paper", "default"):
        r = optimize_log(p, preset(name))
        n = r.log_summary.topics["/odom"].count
        assert r.estimate.stats["rejected_odom"] == n // 50
        assert any("physically impossible" in w for w in r.warnings)
        assert r.stages["optimized"].shape is not None
        err = fz._window_error_of(r.stages["optimized"].shape, fuzz_base.corners, name != "paper")
        assert err < 0.010


@pytest.mark.parametrize("every", [2, 3, 10])
def test_misplaced_stamps_are_dropped_not_resorted(
    fuzz_base: fz.Base, tmp_path: Path, every: int
) -> None:
    """Header stamps 5 s before their recording time: re-sorting them would put scans,
    gyro and odometry at the wrong time; they are dropped, counted, the window stays."""
    p = _case(fuzz_base, tmp_path, f"back{every}", fz._backwards(every))
    r = optimize_log(p, preset("default"))
    total = LogReader(fuzz_base.path).summary().topics
    for topic in ("/odom", "/scan", "/imu"):
        n = total[topic].count
        assert any(
            w.startswith(f"{topic}: {n // every} of {n} messages dropped") for w in r.warnings
        )
    assert r.stages["optimized"].shape is not None
    assert fz._window_error_of(r.stages["optimized"].shape, fuzz_base.corners) < 0.010


def test_odometry_that_jumps_and_stays_is_an_error(fuzz_base: fz.Base, tmp_path: Path) -> None:
    def jump(topic: str, msg: object, t: int, i: int) -> list[tuple[object, int]]:
        if topic == "/odom" and i >= 200:
            msg.pose.pose.position.x += 1e4  # type: ignore[attr-defined]
        return [(msg, t)]

    jump.only = "/odom"  # type: ignore[attr-defined]  # decode just the odometry
    msg = _error(_case(fuzz_base, tmp_path, "jump", jump))
    assert "/odom message at stamp" in msg and "in a row" in msg


def test_content_errors_name_the_file(fuzz_base: fz.Base, tmp_path: Path) -> None:
    msg = _error(_case(fuzz_base, tmp_path, "nan", fz._on("/odom", 60, fz._nan_pose, 0)))
    assert "/odom message at stamp" in msg and "y is nan" in msg


def test_solver_failure_is_a_project_error_naming_the_stage() -> None:
    """An ill-posed graph (a 1e9 m step of wildly uneven covariance) fails in the
    marginals: an EstimationError naming the stage, not GTSAM's RuntimeError."""
    import gtsam

    g = PoseGraph(prior_cov=np.eye(3) * 1e-6)
    g.initial = [np.zeros(3), np.array([1e9, 0.0, 0.0])]
    step = np.array([1e9, 0.0, 0.0])
    g.between = [BetweenEdge(0, 1, step, np.diag([1e30, 1e-30, 1e-30]), False)]
    with pytest.raises(EstimationError, match=r"^pose adjustment \(LM\) marginals: Indeterminate"):
        solve_lm(g)
    # anything else GTSAM throws inside a pipeline stage is named the same way
    fg, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
    fg.add(gtsam.BetweenFactorPose2(1, 2, gtsam.Pose2(), noise))
    values.insert(1, gtsam.Pose2())
    values.insert(2, gtsam.Pose2())
    with (
        pytest.raises(EstimationError, match=r"^window graph: the solver failed: Indeterminate"),
        solver_stage("window graph"),
    ):
        gtsam.Marginals(fg, values)


@contextlib.contextmanager
def _stderr_log() -> Iterator[None]:
    """The CLI's stderr log line format on the root logger, for the duration."""
    root = logging.getLogger()
    h = logging.StreamHandler()
    h.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    root.addHandler(h)
    try:
        yield
    finally:
        root.removeHandler(h)


def test_repeated_warnings_are_one_line_per_kind(capsys: pytest.CaptureFixture[str]) -> None:
    with _stderr_log():
        tally = WarningTally.install(defer=True)
        lg = logging.getLogger("wsr_gtsam.test")
        for i in range(12):
            lg.warning(
                "/odom message at stamp %d ns is not after %d ns: dropped (%d so far)", i, i, i
            )
        lg.warning("something else")
        assert capsys.readouterr().err == ""
        tally.flush()
    lines = capsys.readouterr().err.splitlines()
    assert lines == [
        "WARNING wsr_gtsam.test: /odom message at stamp 0 ns is not after 0 ns: dropped (0 so far)"
        " [×12]",
        "WARNING wsr_gtsam.test: something else",
    ]


def _damage_chunks(base: fz.Base, tmp: Path, which: list[int]) -> Path:
    from tests.io.test_log import _chunk_spans

    data = bytearray(base.data)
    spans = _chunk_spans(base.path)
    for k in which:
        a, b = spans[k]
        data[(a + b) // 2] ^= 0x10
    p = tmp / f"chunks{'_'.join(map(str, which))}.mcap"
    p.write_bytes(bytes(data))
    return p


def test_one_damaged_chunk_is_recovered_with_a_warning(fuzz_base: fz.Base, tmp_path: Path) -> None:
    p = _damage_chunks(fuzz_base, tmp_path, [4])
    r = optimize_log(p, preset("default"))
    w = r.warnings[0]
    assert w.startswith(f"{p}: recovered from damage: 1 damaged chunk skipped")
    assert " messages over " in w and " s of log time lost" in w
    assert r.stages["optimized"].shape is not None
    assert fz._window_error_of(r.stages["optimized"].shape, fuzz_base.corners) < 0.010


def test_a_long_hole_from_damage_is_an_error(fuzz_base: fz.Base, tmp_path: Path) -> None:
    msg = _error(_damage_chunks(fuzz_base, tmp_path, [1, 2]), "default")
    assert "damaged: /odom has a hole of " in msg and "input.max_damage_hole_s" in msg


def test_stamps_on_a_faster_clock_are_not_taken_for_misplaced(
    fuzz_base: fz.Base, tmp_path: Path
) -> None:
    """Simulated time at 1.5× the recorder's clock: the offsets drift by design."""
    first: list[int] = []

    def faster(topic: str, item: tuple[str, bytes], t: int, i: int) -> list[tuple[bytes, int]]:
        first.append(t) if not first else None
        return [(item[1], first[0] + round((t - first[0]) / 1.5))]  # log time runs slower

    faster.raw = True  # type: ignore[attr-defined]
    r = optimize_log(_case(fuzz_base, tmp_path, "fast", faster), preset("paper"))
    assert not any("max_stamp_skew_s" in w for w in r.warnings)
    assert r.estimate.stats["n_odom"] == LogReader(fuzz_base.path).summary().topics["/odom"].count


def test_too_much_lost_to_damage_is_an_error(fuzz_base: fz.Base, tmp_path: Path) -> None:
    """Four chunks of twelve lost, none adjacent: no long hole, but too little left."""
    msg = _error(_damage_chunks(fuzz_base, tmp_path, [1, 3, 5, 7]), "default")
    assert " messages lost (" in msg and "input.max_damage_lost_fraction" in msg


def test_a_warning_the_command_printed_itself_is_not_logged_again(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``forget`` drops a tallied warning whose exact text the command already showed."""
    with _stderr_log():
        tally = WarningTally.install(defer=True)
        lg = logging.getLogger("wsr_gtsam.test")
        lg.warning("%s: recovered from damage: %d damaged chunk skipped", "a.mcap", 1)
        lg.warning("odometry gap of 2.7 s: EKF restarted")
        tally.forget(["a.mcap: recovered from damage: 1 damaged chunk skipped"])
        tally.flush()
    lines = capsys.readouterr().err.splitlines()
    assert lines == ["WARNING wsr_gtsam.test: odometry gap of 2.7 s: EKF restarted"]
