"""The incremental Estimator end to end on synthetic runs, and its handling of bad input."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.core.synthetic import T0_NS, interpolate_truth, rectangle_laps
from wsr_gtsam.config import as_array, preset
from wsr_gtsam.core.estimator import Estimator
from wsr_gtsam.core.model import compose_jacobians
from wsr_gtsam.errors import ConfigError, EstimationError, InputError
from wsr_gtsam.records import Command, Imu, Odometry, Scan, TruePose


def _feed(name: str, laps: int = 3, seed: int = 21) -> tuple[Estimator, object]:
    run = rectangle_laps(laps, seed=seed)
    est = Estimator(preset(name))
    for r in run.records:
        est.add(r)
    return est, run


def _rms(p: np.ndarray, t: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((p[:, :2] - t[:, :2]) ** 2, axis=1))))


@pytest.fixture(scope="module")
def runs() -> dict[str, tuple[Estimator, object]]:
    return {name: _feed(name) for name in ("paper", "default")}


def test_default_optimised_beats_ekf_beats_odometry(runs) -> None:
    for name in ("default", "paper"):
        est, run = runs[name]
        e = est.finish("lm")
        truth = interpolate_truth(run, e.stamps_ns)
        odo, ekf, opt = _rms(e.measured, truth), _rms(e.ekf, truth), _rms(e.optimized, truth)
        print(
            f"\n[{name}] RMS position error vs truth (m): odometry {odo:.4f}  EKF {ekf:.4f}"
            f"  optimised {opt:.4f}  ({e.n_keyframes} keyframes, {len(e.loops)} loops)"
        )
        assert ekf <= odo
        if name == "default":
            # loops only tie each lap's end to its start: a global heading drift stays
            assert opt < ekf


def test_paper_loop_term_is_far_weaker_than_the_chain(runs) -> None:
    """With S = 10·I against the tiny (floored) eq. 19 Σ, the loop term barely acts."""
    for name in ("paper", "default"):
        est, _ = runs[name]
        g = est.graph
        lp = g.loops[0]
        # covariance of x_e given x_s, compounded along the chain's between edges
        P = np.zeros((3, 3))
        x = g.initial[lp.s]
        for edge in g.between[lp.s : lp.e]:
            Jx, Jd = compose_jacobians(x, edge.d)
            P = Jx @ P @ Jx.T + Jd @ edge.sigma @ Jd.T
            x = g.initial[edge.b]
        chain_info = 1.0 / np.max(np.linalg.eigvalsh(P))
        loop_info = 1.0 / np.max(np.linalg.eigvalsh(lp.S))
        e = est.finish("lm")
        d = e.optimized - e.ekf
        change = float(np.max(np.hypot(d[:, 0], d[:, 1])))
        floored = est.stats()["n_eq19_floored"]
        print(
            f"\n[{name}] loop information {loop_info:.3g} vs chain information {chain_info:.3g}"
            f" (ratio {loop_info / chain_info:.2e}); max pose change from loop closure"
            f" {1000 * change:.3f} mm; eq. 19 floored on {floored}/{len(g.between)} edges"
        )
        if name == "paper":
            assert loop_info / chain_info < 1e-3
            assert change < 1e-3
            assert floored == len(g.between)  # steady-state EKF: eq. 19 indefinite everywhere
        else:
            assert loop_info / chain_info > 0.1
            assert change > 0.01
            assert floored == 0


def test_live_estimate_equals_batch_after_convergence(runs) -> None:
    est, _ = runs["default"]
    live = est.estimate(covariances=False)
    assert live.solver == "isam2"
    lm = est.finish("lm")
    assert np.max(np.abs(live.optimized[:, :2] - lm.optimized[:, :2])) < 5e-3
    isam = est.finish("isam2")
    assert np.max(np.abs(isam.optimized[:, :2] - lm.optimized[:, :2])) < 1e-4
    assert isam.covariances.shape == (isam.n_keyframes, 3, 3)
    assert np.all(np.linalg.eigvalsh(isam.covariances) > 0)


def test_exposes_full_rate_states_and_keyframe_indices(runs) -> None:
    est, _ = runs["default"]
    s = est.ekf_states()
    o = est.odometry()
    m = len(s.stamps_ns)
    assert s.stamps_ns.dtype == np.int64 and s.poses.shape == (m, 3)
    assert s.covariances.shape == (m, 3, 3) and o.twists.shape == (m, 2)
    for kf in est.keyframes[::50]:
        assert s.stamps_ns[kf.ekf_index] == kf.stamp_ns
        assert np.allclose(s.poses[kf.ekf_index], kf.ekf)
        assert np.allclose(o.poses[kf.ekf_index], kf.measured)


def test_plain_solver_through_finish() -> None:
    est, _ = _feed("default", laps=1)
    p, lm = est.finish("plain"), est.finish("lm")
    assert p.solver == "plain" and np.max(np.abs(p.optimized[:, :2] - lm.optimized[:, :2])) < 1e-4
    with pytest.raises(ConfigError, match="unknown solver"):
        est.finish("nope")


# ---------------------------------------------------------------------- bad input


def _odom(i: int, x: float = 0.0, **kw: float) -> Odometry:
    return Odometry(T0_NS + i * 50_000_000, x, 0.0, 0.0, **kw)


def test_nan_raises_input_error_naming_topic_and_stamp() -> None:
    est = Estimator(preset("default"))
    est.add(_odom(0))
    with pytest.raises(InputError, match=r"/odom message at stamp 1050000000 ns: x is nan"):
        est.add(_odom(1, float("nan")))
    with pytest.raises(InputError, match=r"/cmd_vel .* omega is inf"):
        est.add(Command(T0_NS, 0.1, float("inf")))
    with pytest.raises(InputError, match=r"/imu"):
        est.add(Imu(T0_NS, (0.0, 0.0, float("nan"))))
    with pytest.raises(InputError, match="not integer"):
        est.add(Odometry(1.5, 0, 0, 0))  # type: ignore[arg-type]


def test_backwards_stamp_is_dropped_and_counted(caplog: pytest.LogCaptureFixture) -> None:
    est = Estimator(preset("default"))
    est.add(_odom(0))
    est.add(_odom(2, 0.01))
    with caplog.at_level(logging.WARNING):
        est.add(_odom(1, 5.0))  # older: would teleport the robot if used
        est.add(_odom(2, 5.0))  # duplicate stamp
    est.add(_odom(3, 0.02))
    assert est.stats()["dropped_odom"] == 2
    assert len(est.ekf_states().stamps_ns) == 3
    assert np.max(est.ekf_states().poses[:, 0]) < 0.03
    assert "dropped" in caplog.text


def test_gap_resets_ekf_and_no_motion_gives_single_pose() -> None:
    est = Estimator(preset("default"))
    for i in range(100):  # standing still for 5 s
        est.add(Command(T0_NS + i * 50_000_000, 0.0, 0.0))
        est.add(_odom(i))
    e = est.estimate()
    assert e.n_keyframes == 1 and e.loops == []
    assert np.allclose(e.optimized, [[0.0, 0.0, 0.0]], atol=1e-9)
    assert np.all(np.isfinite(e.covariances))
    est.add(_odom(100 + 20 * 60, 0.3))  # a minute of silence, then 30 cm further
    assert est.stats()["ekf_gap_resets"] == 1
    assert np.allclose(est.ekf_states().poses[-1], [0.3, 0, 0])
    assert np.allclose(est.ekf_states().covariances[-1], as_array(est.config.ekf.P0))


def test_no_odometry_raises_estimation_error() -> None:
    est = Estimator(preset("paper"))
    est.add(Command(T0_NS, 0.1, 0.0))
    with pytest.raises(EstimationError, match="no odometry"):
        est.estimate()
    with pytest.raises(EstimationError, match="/odom"):
        est.finish()


def test_missing_cmd_vel_uses_twist_and_says_so() -> None:
    run = rectangle_laps(1, seed=3)
    est = Estimator(preset("default"))
    for r in run.records:
        if not isinstance(r, Command):
            est.add(r)
    st = est.stats()
    assert st["n_cmd_vel"] == 0 and st["ekf_twist_fallback_steps"] > 100
    assert len(est.finish().loops) == 1


def test_scans_buffered_until_handled_and_imu_kept() -> None:
    est = Estimator(preset("default"))
    scan = Scan(T0_NS + 10_000_000, -1.0, 0.01, 1e-4, 0.1, 0.05, 8.0, np.ones(200, np.float32))
    est.add(_odom(0))
    est.add(scan)
    est.add(Imu(T0_NS + 20_000_000, (0.0, 0.0, 0.1)))
    got: list[Scan] = []
    est.set_scan_handler(got.append)
    assert got == [] and est.pending_scans == 1  # EKF has not reached the scan's last ray
    est.add(_odom(1, 0.001))
    assert got == [scan] and est.pending_scans == 0
    assert len(est.imu) == 1 and est.stats()["n_scan"] == 1


_FIELDS = {
    "odom": ("x", "y", "theta", "v", "omega"),
    "cmd_vel": ("v", "omega"),
    "imu": ("gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"),
    "ground_truth": ("x", "y", "theta"),
}


def _record(topic: str, stamp: object, vals: list[float]) -> object:
    if topic == "odom":
        return Odometry(stamp, *vals)  # type: ignore[arg-type]
    if topic == "cmd_vel":
        return Command(stamp, *vals)  # type: ignore[arg-type]
    if topic == "imu":
        return Imu(stamp, (vals[0], vals[1], vals[2]), (vals[3], vals[4], vals[5]))  # type: ignore[arg-type]
    return TruePose(stamp, *vals)  # type: ignore[arg-type]


@settings(max_examples=80, deadline=None)
@given(
    topic=st.sampled_from(sorted(_FIELDS)),
    bad=st.lists(
        st.sampled_from([0.01, float("nan"), float("inf"), -float("inf")]), min_size=6, max_size=6
    ),
)
def test_a_non_finite_field_is_named_first_in_field_order(topic: str, bad: list[float]) -> None:
    """The handlers check all fields at once and name the first bad one, as field by field."""
    names = _FIELDS[topic]
    vals = bad[: len(names)]
    est = Estimator(preset("default"))
    first = next((n for n, v in zip(names, vals, strict=True) if not math.isfinite(v)), None)
    rec = _record(topic, T0_NS, vals)
    if first is None:
        est.add(rec)  # type: ignore[arg-type]
        return
    with pytest.raises(InputError, match=rf"/{topic} message at stamp {T0_NS} ns: {first} is "):
        est.add(rec)  # type: ignore[arg-type]


def test_numpy_integer_stamps_are_taken_and_bools_refused() -> None:
    est = Estimator(preset("default"))
    est.add(Odometry(np.int64(T0_NS), 0.0, 0.0, 0.0))  # type: ignore[arg-type]
    est.add(Imu(np.int64(T0_NS + 1), (0.0, 0.0, 0.01)))  # type: ignore[arg-type]
    assert est.stats()["n_odom"] == 1 and est.stats()["n_imu"] == 1
    assert isinstance(est.ekf_states().stamps_ns[0], np.int64)
    with pytest.raises(InputError, match="not integer"):
        est.add(Imu(True, (0.0, 0.0, 0.0)))  # type: ignore[arg-type]


def test_an_impossible_or_late_gyro_sample_is_dropped_and_counted() -> None:
    est = Estimator(preset("default"))
    lim = preset("default").input.max_yaw_rate_radps
    est.add(Imu(T0_NS + 10, (0.0, 0.0, 0.01)))
    est.add(Imu(T0_NS + 20, (0.0, 0.0, 2 * lim)))  # impossible: rejected
    est.add(Imu(T0_NS + 5, (0.0, 0.0, 0.01)))  # before the last: dropped
    est.add(Imu(T0_NS + 20, (0.0, 0.0, 0.02)))  # equal stamps are taken (not strict)
    s = est.stats()
    assert s["n_imu"] == 2 and s["rejected_imu"] == 1 and s["dropped_imu"] == 1
    assert est.imu_samples()[1].tolist() == [0.01, 0.02]
