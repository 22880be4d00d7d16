"""EKF of eq. 6–13: hand-computed steps, the runner, and the special cases."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from wsr_gtsam.config import EkfConfig, as_array, diag
from wsr_gtsam.core.ekf import (
    Ekf,
    ekf_predict,
    ekf_step,
    ekf_update,
    integrate_rate,
    integrate_rate_seq,
    predict_flat,
    run_ekf,
    update_flat,
)
from wsr_gtsam.core.geometry import wrap
from wsr_gtsam.errors import InputError

CFG = EkfConfig()  # §6.2: P0 = Q = R = 1e-3 I
S = 1_000_000_000


def test_step_equals_hand_computation() -> None:
    x = np.array([0.0, 0.0, 0.0])
    P = np.eye(3) * 1e-3
    Q, R = np.eye(2) * 1e-3, np.eye(3) * 1e-3
    u, dt = np.array([0.1, 0.2]), 0.5
    y = np.array([0.06, 0.01, 0.09])
    # prediction (eq. 6–9) by hand at θ = 0: x⁻ = (0.05, 0, 0.1)
    # A = [[1,0,0],[0,1,0.05],[0,0,1]], B = [[0.5,0],[0,0],[0,0.5]]
    xp_hand = np.array([0.05, 0.0, 0.1])
    A = np.array([[1, 0, 0], [0, 1, 0.05], [0, 0, 1.0]])
    B = np.array([[0.5, 0], [0, 0], [0, 0.5]])
    Pp_hand = A @ P @ A.T + B @ Q @ B.T
    assert np.allclose(Pp_hand, [[1.25e-3, 0, 0], [0, 1.0025e-3, 5e-5], [0, 5e-5, 1.25e-3]])
    xp, Pp = ekf_predict(x, P, u, dt, Q)
    assert np.allclose(xp, xp_hand) and np.allclose(Pp, Pp_hand)
    # update (eq. 10–13), C = I: G = P⁻ (P⁻ + R)⁻¹
    G = Pp_hand @ np.linalg.inv(Pp_hand + R)
    x_hand = xp_hand + G @ (y - xp_hand)
    P_hand = (np.eye(3) - G) @ Pp_hand
    xn, Pn = ekf_step(x, P, u, dt, y, Q, R)
    assert np.allclose(xn, x_hand, atol=1e-15)
    assert np.allclose(Pn, P_hand, atol=1e-15)
    # x: G_xx = 1.25/2.25 → 0.05 + 0.5556·0.01
    assert np.isclose(xn[0], 0.05 + 1.25 / 2.25 * 0.01)


def test_heading_innovation_is_wrapped() -> None:
    x = np.array([0.0, 0.0, np.pi - 0.01])
    y = np.array([0.0, 0.0, -np.pi + 0.01])  # 0.02 rad ahead, across the ±π seam
    xn, _ = ekf_update(x, np.eye(3) * 1e-3, y, np.eye(3) * 1e-3)
    assert abs(wrap(xn[2] - np.pi)) < 0.011  # halfway: at the seam, not near 0
    assert -np.pi < xn[2] <= np.pi


def test_runner_equals_per_step_function() -> None:
    rng = np.random.default_rng(3)
    n = 50
    ts = S + np.arange(n, dtype=np.int64) * 50_000_000
    ys = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)
    us = rng.normal(0, 0.2, (n, 2))
    run = run_ekf(CFG, ts, ys, ts, us)  # a command at every odometry stamp
    x, P = ys[0].copy(), np.eye(3) * 1e-3
    Q, R = np.eye(2) * 1e-3, np.eye(3) * 1e-3
    assert np.allclose(run.poses[0], x)
    for i in range(1, n):
        x, P = ekf_step(x, P, us[i - 1], 0.05, ys[i], Q, R)
        assert np.allclose(run.poses[i], x, atol=1e-12)
        assert np.allclose(run.covariances[i], P, atol=1e-15)


def test_dt_comes_from_stamps_and_command_splits_interval() -> None:
    ekf = Ekf(CFG)
    ekf.add_odometry(S, np.zeros(3))
    ekf.add_command(S, 0.2, 0.0)
    ekf.add_command(S + 100_000_000, 0.0, 0.0)  # stops after 0.1 s
    x, _ = ekf.add_odometry(S + 300_000_000, np.zeros(3), None)
    # prediction moved 0.02 m (0.2 m/s · 0.1 s), then the update pulled toward y = 0
    xp, Pp = ekf_predict(np.zeros(3), np.eye(3) * 1e-3, np.array([0.2, 0.0]), 0.1, np.eye(2) * 1e-3)
    xp, Pp = ekf_predict(xp, Pp, np.zeros(2), 0.2, np.eye(2) * 1e-3)
    xe, _ = ekf_update(xp, Pp, np.zeros(3), np.eye(3) * 1e-3)
    assert np.allclose(x, xe)
    assert ekf.stats.n_predictions == 2


def test_command_timeout_zeroes_input() -> None:
    cfg = EkfConfig(command_timeout_s=0.5, max_gap_s=10.0)
    ekf = Ekf(cfg)
    ekf.add_odometry(S, np.zeros(3))
    ekf.add_command(S, 0.1, 0.0)
    # no odometry update pull: huge R makes x̂ ≈ prediction
    ekf.R = np.eye(3) * 1e12
    x, _ = ekf.add_odometry(S + 2_000_000_000, np.zeros(3))
    assert np.isclose(x[0], 0.1 * 0.5, atol=1e-9)  # moved only during the 0.5 s it held


def test_missing_cmd_vel_falls_back_to_odometry_twist(caplog: pytest.LogCaptureFixture) -> None:
    ekf = Ekf(CFG)
    ekf.R = np.eye(3) * 1e12
    ekf.add_odometry(S, np.zeros(3), np.array([0.2, 0.0]))
    with caplog.at_level(logging.WARNING):
        x, _ = ekf.add_odometry(S + 500_000_000, np.zeros(3), np.array([0.2, 0.0]))
    assert np.isclose(x[0], 0.1, atol=1e-9)
    assert ekf.stats.n_twist_fallback == 1
    assert "odometry twist" in caplog.text


def test_gap_restarts_instead_of_huge_prediction() -> None:
    ekf = Ekf(CFG)
    ekf.add_odometry(S, np.zeros(3))
    ekf.add_command(S, 0.2, 0.0)
    x, P = ekf.add_odometry(S + 100 * S, np.array([1.0, 2.0, 3.0]))
    assert np.allclose(x, [1.0, 2.0, 3.0])
    assert np.allclose(P, np.eye(3) * 1e-3)
    assert ekf.stats.n_gap_resets == 1


def test_late_command_and_backwards_odometry() -> None:
    ekf = Ekf(CFG)
    ekf.add_odometry(S + 1000, np.zeros(3))
    ekf.add_command(S, 0.1, 0.0)  # older than the filter time
    assert ekf.stats.n_late_commands == 1
    with pytest.raises(InputError, match="not after"):
        ekf.add_odometry(S, np.zeros(3))


def test_runner_rejects_nan_and_unsorted() -> None:
    with pytest.raises(InputError, match="NaN"):
        run_ekf(CFG, [S, S + 1], [[0, 0, 0], [np.nan, 0, 0]])
    with pytest.raises(InputError, match="increase"):
        run_ekf(CFG, [S + 1, S], [[0, 0, 0], [0, 0, 0]])


def test_ekf_smooths_toward_commands_with_paper_values() -> None:
    """With §6.2 values the filter follows odometry with ~1 s smoothing."""
    cfg = EkfConfig(P0=diag(1e-3, 1e-3, 1e-3))
    n = 200
    ts = S + np.arange(n, dtype=np.int64) * 50_000_000
    ys = np.zeros((n, 3))
    ys[100:, 0] = 0.1  # odometry jumps by 10 cm, commands say standing
    run = run_ekf(cfg, ts, ys, [S], [[0.0, 0.0]])
    # after 1 s (20 steps) the estimate has moved most of the way, not all at once
    assert 0.0 < run.poses[100, 0] < 0.05
    assert 0.05 < run.poses[130, 0] < 0.1


# ---------------------------------------------------------------- gyro-aided (default preset)

GYRO = EkfConfig(yaw_rate_source="gyro", speed_source="odometry")
MS = 1_000_000


def test_paper_preset_is_the_command_filter_and_ignores_the_gyro() -> None:
    from wsr_gtsam.config import default_config, paper_config

    assert paper_config().ekf == EkfConfig()
    assert paper_config().ekf.yaw_rate_source == "command"
    assert default_config().ekf.yaw_rate_source == "gyro"
    rng = np.random.default_rng(4)
    n = 40
    ts = S + np.arange(n, dtype=np.int64) * 33 * MS
    ys = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)
    us = rng.normal(0, 0.2, (n, 2))
    gt = S + np.arange(4 * n, dtype=np.int64) * 10 * MS
    a = run_ekf(CFG, ts, ys, ts, us)
    b = run_ekf(CFG, ts, ys, ts, us, imu_stamps_ns=gt, imu_yaw_rates=rng.normal(0, 1, 4 * n))
    assert np.array_equal(a.poses, b.poses) and np.array_equal(a.covariances, b.covariances)
    assert b.stats.n_gyro_steps == 0


def test_gyro_step_equals_hand_computation() -> None:
    ekf = Ekf(GYRO)
    ekf.add_imu(S - 5 * MS, 0.1)
    ekf.add_odometry(S, np.zeros(3))
    ekf.add_command(S, 0.1, 0.3)  # moving: not stationary; its ω is not used
    ekf.add_imu(S + 10 * MS, 0.2)
    ekf.add_imu(S + 30 * MS, 0.4)
    y = np.array([0.004, 0.0002, 0.011])
    x, P = ekf.add_odometry(S + 40 * MS, y)
    # ∫ω over [0, 40 ms] of the linear interpolation, the last sample held:
    # ω(0) = 0.1 + 5/15·0.1; knots 0, 10, 30, 40 ms
    w0 = 0.1 + 0.1 / 3
    integral = 0.01 * (w0 + 0.2) / 2 + 0.02 * (0.2 + 0.4) / 2 + 0.01 * 0.4
    dt = 0.04
    u = np.array([0.004 / dt, integral / dt])  # v = odometry forward Δx / Δt, bias 0
    xp_hand = np.array([u[0] * dt, 0.0, integral])
    A = np.array([[1, 0, 0], [0, 1, u[0] * dt], [0, 0, 1.0]])
    B = np.array([[dt, 0], [0, 0], [0, dt]])
    Pp_hand = A @ as_array(GYRO.P0) @ A.T + B @ (as_array(GYRO.Q_gyro) / dt) @ B.T
    G = Pp_hand @ np.linalg.inv(Pp_hand + as_array(GYRO.R_gyro))
    x_hand = xp_hand + G @ (y - xp_hand)
    P_hand = (np.eye(3) - G) @ Pp_hand
    assert np.isclose(integral, 0.011666666666666667)
    assert np.allclose(x, x_hand, atol=1e-15) and np.allclose(P, P_hand, atol=1e-15)
    assert ekf.stats.n_gyro_steps == 1 and ekf.stats.n_gyro_fallback == 0


def test_interleaved_gyro_samples_are_integrated_not_sampled() -> None:
    """IMU at 100 Hz between 30 Hz odometry: the heading is ∫ω, not Σ ω_last·Δt."""
    ekf = Ekf(dataclasses.replace(GYRO, R_gyro=diag(1e12, 1e12, 1e12)))  # no pull
    gt = S + np.arange(0, 301, dtype=np.int64) * 10 * MS
    gw = 0.5 * (gt - S) * 1e-9  # a ramp: ω = 0.5 t rad/s
    ts = S + np.arange(0, 101, dtype=np.int64) * 30 * MS
    k = 0
    last_sample_sum = 0.0
    for i, t in enumerate(ts):
        while k < len(gt) and gt[k] <= t:
            ekf.add_imu(int(gt[k]), float(gw[k]))
            k += 1
        ekf.add_command(int(t), 0.1, 0.0)  # driving (not stationary), ω from the gyro
        if i > 0:
            last_sample_sum += gw[k - 1] * 0.03
        x, _ = ekf.add_odometry(int(t), np.zeros(3))
    # exact ∫0^3 s 0.5 t dt = 2.25 rad (trapezoid is exact on a linear signal)
    assert np.isclose(x[2], wrap(2.25), atol=1e-9)
    assert abs(wrap(last_sample_sum) - wrap(2.25)) > 0.02  # what "the last one" would give


def test_stationary_periods_learn_the_bias_and_hold_the_pose() -> None:
    rng = np.random.default_rng(7)
    bias, noise = 0.003, 5e-4  # rad/s, rad/s/√Hz
    ekf = Ekf(GYRO)
    t = S
    gt = S
    # 2 s standing still: zero command, odometry unchanged
    ekf.add_command(S, 0.0, 0.0)
    for _ in range(60):
        while gt <= t:
            ekf.add_imu(gt, bias + noise * np.sqrt(100) * rng.standard_normal())
            gt += 10 * MS
        x, _ = ekf.add_odometry(t, np.zeros(3))
        t += round(1e9 / 30)
    assert np.allclose(x, 0.0)  # a standing robot does not turn on the gyro bias
    # at rest from the start: every interval still; one bias reading per stop_window_s (1 s),
    # the rest of the stop is read when it ends
    assert ekf.stats.n_still_steps == 59 and ekf.stats.n_bias_updates == 1
    sigma = noise / np.sqrt(1.0)  # σ of the mean over the first window
    assert abs(ekf.gyro_bias - bias) < 4 * sigma
    # then turning at 0.2 rad/s for 1 s: the corrected rate, not the raw one
    ekf.add_command(t, 0.0, 0.2)
    th_odo = 0.0
    for _ in range(30):
        while gt <= t:
            ekf.add_imu(gt, 0.2 + bias)
            gt += 10 * MS
        th_odo += 0.2 * 1.03 / 30  # odometry over-counts the turn by 3 %
        x, _ = ekf.add_odometry(t, np.array([0.0, 0.0, th_odo]))
        t += round(1e9 / 30)
    # the gyro's turn (its bias error over 1 s, one sample interval of the start), not odometry's
    assert abs(x[2] - 0.2) < 4 * sigma * 1.0 + 0.2 * 0.01
    assert abs(x[2] - th_odo) > 0.004
    assert ekf.stats.n_bias_updates == 2  # the stop's remainder, read when the turn began


def test_a_stop_after_motion_settles_before_holding_and_reads_gyro_minus_odometry() -> None:
    """The wheels' velocity loop keeps the body turning slowly after a zero command.

    Counting that as standing still would teach the bias the wiggle, and the EKF
    stage would then lose to raw odometry.
    """
    bias, wiggle = 0.003, 0.005  # rad/s: gyro bias; the body's slow turn while stopping
    ekf = Ekf(GYRO)
    dt_ns = round(1e9 / 30)
    t, gt, th = S, S, 0.0
    ekf.add_command(S, 0.1, 0.0)  # driving straight for 1 s (the gyro reads only its bias)
    xs = []
    for i in range(60):
        if i == 30:
            ekf.add_command(t, 0.0, 0.0)  # stop: the body still turns at `wiggle` for 1 s
        rate = wiggle if i > 30 else 0.0
        while gt <= t:
            ekf.add_imu(gt, bias + rate)
            gt += 10 * MS
        if i > 30:
            th += wiggle / 30
        x, _ = ekf.add_odometry(t, np.array([0.1 * min(i, 30) / 30, 0.0, th]))
        xs.append(x)
        t += dt_ns
    # the stop is not taken for stillness before still_settle_s of zero command: the heading
    # follows the gyro's turn (bias not yet known: the raw rate) rather than freezing
    n_settle = round(GYRO.still_settle_s * 30)
    assert ekf.stats.n_still_steps == 0  # odometry turned 5 mrad: beyond still_tolerance_rad
    assert xs[30 + n_settle][2] > 0.5 * wiggle * GYRO.still_settle_s
    ekf.add_command(t, 0.1, 0.0)  # drive on: the stop ends and is read
    ekf.add_imu(gt, bias)
    ekf.add_odometry(t, np.array([1.0, 0.0, th]))
    assert ekf.stats.n_bias_updates == 1
    # (∫ω_gyro − Δθ_odometry)/T: the bias, not bias + wiggle
    assert abs(ekf.gyro_bias - bias) < 0.05 * bias


def test_no_imu_falls_back_to_the_paper_step(caplog: pytest.LogCaptureFixture) -> None:
    rng = np.random.default_rng(5)
    n = 30
    ts = S + np.arange(n, dtype=np.int64) * 33 * MS
    ys = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)
    us = rng.normal(0, 0.2, (n, 2))
    with caplog.at_level(logging.INFO):
        g = run_ekf(GYRO, ts, ys, ts, us)
    p = run_ekf(dataclasses.replace(GYRO, yaw_rate_source="command"), ts, ys, ts, us)
    assert np.allclose(g.poses, p.poses, atol=1e-15)
    assert g.stats.n_gyro_fallback == n - 1
    # said once, and only as info: with no gyro sample at all the log reader warns instead
    said = [r for r in caplog.records if "EKF yaw rate from the command" in r.getMessage()]
    assert [r.levelno for r in said] == [logging.INFO]


def test_gyro_config_is_validated() -> None:
    from wsr_gtsam.config import config_from_dict
    from wsr_gtsam.errors import ConfigError

    with pytest.raises(ConfigError, match=r"ekf\.Q_gyro"):
        config_from_dict({"ekf": {"Q_gyro": [1e-6, 1e-7, 1e-7]}})
    with pytest.raises(ConfigError, match=r"ekf\.yaw_rate_source"):
        config_from_dict({"ekf": {"yaw_rate_source": "compass"}})


@given(
    st.lists(st.floats(-2.0, 2.0), min_size=2, max_size=12),
    st.integers(0, 100),
    st.integers(0, 100),
)
def test_integrate_rate_is_additive_and_exact_on_lines(
    rates: list[float], fa: int, fb: int
) -> None:
    ts = S + np.arange(len(rates), dtype=np.int64) * 10 * MS
    w = np.array(rates)
    end = int(ts[-1])
    a, b = sorted((S + (end - S) * fa // 100, S + (end - S) * fb // 100))
    whole = integrate_rate(ts, w, S, end)
    assert np.isclose(
        integrate_rate(ts, w, S, a) + integrate_rate(ts, w, a, b) + integrate_rate(ts, w, b, end),
        whole,
        atol=1e-12,
    )
    # a line c0 + c1 t sampled anywhere integrates exactly
    tl = (ts - S) * 1e-9
    line = 0.3 + w[0] * tl
    T = (end - S) * 1e-9
    assert np.isclose(integrate_rate(ts, line, S, end), 0.3 * T + w[0] * T**2 / 2, atol=1e-12)


@pytest.mark.parametrize("noise", ["paper", "harsh"])
def test_default_ekf_beats_odometry_on_a_simulated_drifting_run(noise: str) -> None:
    """The default EKF stage no farther from truth than raw odometry (here: closer)."""
    from wsr_gtsam.config import default_config
    from wsr_gtsam.core.estimator import Estimator
    from wsr_gtsam.core.metrics import trajectory_errors
    from wsr_gtsam.records import Scan, TruePose
    from wsr_gtsam.sim.simulate import sim_config_from_options, simulate

    sc = sim_config_from_options(
        window="0.8x1.2", laps=2, direction="cw", noise=noise, scan_resolution_deg=3.6
    )
    sim = simulate(dataclasses.replace(sc, scan_hz=1.0), seed=5)
    est = Estimator(default_config())
    for r in sim.records:
        if not isinstance(r, Scan):  # scans play no part in the EKF
            est.add(r)
    truth = [r for r in sim.records if isinstance(r, TruePose)]
    tt = np.array([r.stamp_ns for r in truth])
    tp = np.array([[r.x, r.y, r.theta] for r in truth])
    odo, ekf = est.odometry(), est.ekf_states()
    o_pos, o_head = trajectory_errors(odo.stamps_ns, odo.poses, tt, tp)
    e_pos, e_head = trajectory_errors(ekf.stamps_ns, ekf.poses, tt, tp)
    stats = est.stats()
    print(
        f"\n[{noise}, cw, 2 laps] RMS vs truth: odometry {o_pos * 1e3:.1f} mm "
        f"{np.degrees(o_head):.2f}°, default EKF {e_pos * 1e3:.1f} mm {np.degrees(e_head):.2f}° "
        f"(gyro bias {stats['ekf_gyro_bias_radps']:.5f} rad/s)"
    )
    assert stats["ekf_gyro_steps"] > 0 and stats["ekf_gyro_fallback_steps"] == 0
    assert e_pos < o_pos and e_head < o_head


def test_default_ekf_no_worse_than_odometry_on_a_seed_it_lost_before() -> None:
    """Stage ordering (optimised < EKF ≤ measured): 0.9×1.8 m, 3 laps ccw, seed 107, paper noise.

    Before stops had to settle, the bias learnt the wheels' wiggle at every
    corner and the EKF ended 180 mrad off against odometry's 164 (trajectory
    RMS 74 vs 63 mm, heading RMS 116 vs 99 mrad at the full rate).
    """
    from wsr_gtsam.config import default_config
    from wsr_gtsam.core.estimator import Estimator
    from wsr_gtsam.core.metrics import trajectory_errors
    from wsr_gtsam.records import Scan, TruePose
    from wsr_gtsam.sim.simulate import sim_config_from_options, simulate

    sc = sim_config_from_options(window="0.9x1.8", laps=3, direction="ccw", noise="paper")
    # scans play no part in the EKF (and do not change the drive): as few as possible
    sim = simulate(dataclasses.replace(sc, scan_hz=1.0, scan_resolution_deg=3.6), seed=107)
    est = Estimator(default_config())
    for r in sim.records:
        if not isinstance(r, Scan):
            est.add(r)
    truth = [r for r in sim.records if isinstance(r, TruePose)]
    tt = np.array([r.stamp_ns for r in truth])
    tp = np.array([[r.x, r.y, r.theta] for r in truth])
    odo, ekf = est.odometry(), est.ekf_states()
    o_pos, o_head = trajectory_errors(odo.stamps_ns, odo.poses, tt, tp)
    e_pos, e_head = trajectory_errors(ekf.stamps_ns, ekf.poses, tt, tp)
    assert e_pos < 0.85 * o_pos and e_head < 0.85 * o_head
    # the bias read at the start, the corner stops and the end, against the simulator's
    # 1.7 mrad/s (+ a 2e-5 rad/s/√s walk, ≈ 0.3 mrad/s over the run)
    assert est.stats()["ekf_gyro_bias_updates"] >= 8
    assert abs(est.stats()["ekf_gyro_bias_radps"] - 0.0017) < 0.0008


# --- the hand-expanded fast path equals the numpy reference (eq. 6–13) ---------------

_angle = st.floats(-4.0, 4.0)
_small = st.floats(-1.0, 1.0)


def _spd(values: list[float], n: int, scale: float) -> np.ndarray:
    """A symmetric positive-definite n×n matrix of magnitude ``scale`` from free values."""
    L = np.array(values[: n * n]).reshape(n, n)
    return scale * (L @ L.T + 0.1 * np.eye(n))


@given(
    st.lists(_small, min_size=3, max_size=3),
    _angle,
    st.lists(_small, min_size=9, max_size=9),
    st.lists(_small, min_size=4, max_size=4),
    st.floats(-1.0, 1.0),
    st.floats(-3.0, 3.0),
    st.floats(1e-4, 2.0),
    st.floats(1e-9, 1.0),
)
def test_predict_flat_equals_ekf_predict(
    xy: list[float],
    th: float,
    p: list[float],
    q: list[float],
    v: float,
    w: float,
    dt: float,
    scale: float,
) -> None:
    x = np.array([xy[0], xy[1], th])
    P, Q = _spd(p, 3, scale), _spd(q, 2, scale)
    xr, Pr = ekf_predict(x, P, np.array([v, w]), dt, Q)
    xf, Pf = predict_flat(x.tolist(), P.ravel().tolist(), v, w, dt, Q.ravel().tolist())
    np.testing.assert_allclose(xf[:2], xr[:2], rtol=1e-12, atol=1e-15)
    assert abs(wrap(xf[2] - xr[2])) <= 1e-12 and -np.pi < xf[2] <= np.pi
    np.testing.assert_allclose(np.reshape(Pf, (3, 3)), Pr, rtol=1e-10, atol=1e-14 * scale)


@given(
    st.lists(_small, min_size=3, max_size=3),
    _angle,
    st.lists(_small, min_size=3, max_size=3),
    _angle,
    st.lists(_small, min_size=9, max_size=9),
    st.lists(_small, min_size=9, max_size=9),
    st.floats(1e-9, 1.0),
)
def test_update_flat_equals_ekf_update(
    xy: list[float],
    th: float,
    yxy: list[float],
    yth: float,
    p: list[float],
    r: list[float],
    scale: float,
) -> None:
    x, y = np.array([xy[0], xy[1], th]), np.array([yxy[0], yxy[1], yth])
    P, R = _spd(p, 3, scale), _spd(r, 3, scale)
    xr, Pr = ekf_update(x, P, y, R)
    out = update_flat(x.tolist(), P.ravel().tolist(), y.tolist(), R.ravel().tolist())
    assert out is not None
    xf, Pf = out
    np.testing.assert_allclose(xf[:2], xr[:2], rtol=1e-9, atol=1e-12)
    assert abs(wrap(xf[2] - xr[2])) <= 1e-9 and -np.pi < xf[2] <= np.pi
    np.testing.assert_allclose(np.reshape(Pf, (3, 3)), Pr, rtol=1e-8, atol=1e-12 * scale)
    assert Pf[1] == Pf[3] and Pf[2] == Pf[6] and Pf[5] == Pf[7]  # symmetrised like the reference


def test_update_flat_says_when_the_innovation_covariance_is_singular() -> None:
    zero = [0.0] * 9
    assert update_flat([0.0, 0.0, 0.0], zero, [0.1, 0.0, 0.0], zero) is None
    ekf = Ekf(CFG)
    ekf.add_odometry(S, np.zeros(3))
    ekf.P, ekf.R = np.zeros((3, 3)), np.zeros((3, 3))
    ekf.Q = np.zeros((2, 2))
    with pytest.raises(np.linalg.LinAlgError):  # the reference's answer to a singular P + R
        ekf.add_odometry(S + 30 * MS, np.zeros(3))


@given(
    st.lists(st.floats(-2.0, 2.0), min_size=1, max_size=8),
    st.lists(st.integers(1, 30), min_size=8, max_size=8),
    st.integers(-40, 300),
    st.integers(0, 300),
)
def test_integrate_rate_seq_equals_integrate_rate(
    rates: list[float], gaps: list[int], a: int, span: int
) -> None:
    ts = S + np.cumsum(gaps[: len(rates)]).astype(np.int64) * MS
    t0, t1 = S + a * MS, S + (a + span) * MS
    ref = integrate_rate(ts, np.array(rates), t0, t1)
    assert np.isclose(integrate_rate_seq(ts.tolist(), rates, t0, t1), ref, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("cfg", [CFG, GYRO])
def test_filter_equals_a_reference_replay_of_its_steps(cfg: EkfConfig) -> None:
    """The whole filter (fast path) against ekf_predict/ekf_update driven step by step."""
    rng = np.random.default_rng(11)
    n = 40
    ts = S + np.arange(n, dtype=np.int64) * 33 * MS
    ys = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)
    us = rng.normal(0, 0.2, (n, 2))
    gt = S + np.arange(4 * n, dtype=np.int64) * 10 * MS
    gw = rng.normal(0, 0.3, 4 * n)
    run = run_ekf(cfg, ts, ys, ts, us, imu_stamps_ns=gt, imu_yaw_rates=gw)
    x, P = ys[0].copy(), as_array(cfg.P0)
    gyro = cfg.yaw_rate_source == "gyro"
    Q = as_array(cfg.Q_gyro if gyro else cfg.Q)
    R = as_array(cfg.R_gyro if gyro else cfg.R)
    for i in range(1, n):
        dt = (ts[i] - ts[i - 1]) * 1e-9
        if gyro:
            known = gt <= ts[i]
            w = integrate_rate(gt[known], gw[known], int(ts[i - 1]), int(ts[i])) / dt
            v = float(
                np.cos(ys[i - 1, 2]) * (ys[i, 0] - ys[i - 1, 0])
                + np.sin(ys[i - 1, 2]) * (ys[i, 1] - ys[i - 1, 1])
            )
            x, P = ekf_predict(x, P, np.array([v / dt, w]), dt, Q / dt)
        else:
            x, P = ekf_predict(x, P, us[i - 1], dt, Q)
        x, P = ekf_update(x, P, ys[i], R)
        np.testing.assert_allclose(run.poses[i], x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(run.covariances[i], P, rtol=1e-9, atol=1e-15)


def _integrate_rate_seq_two_pass(
    stamps_ns: list[int], rates: list[float], t0_ns: int, t1_ns: int
) -> float:
    """The earlier form of ``integrate_rate_seq``: knots and values listed, then summed."""
    from wsr_gtsam.core.ekf import _interp

    if t1_ns <= t0_ns:
        return 0.0
    xp = [(s - t0_ns) * 1e-9 for s in stamps_ns]
    knots, vals = [0.0], [_interp(0.0, xp, rates)]
    for i in range(len(stamps_ns)):
        if t0_ns < stamps_ns[i] < t1_ns:
            knots.append(xp[i])
            vals.append(float(rates[i]))
    k1 = (t1_ns - t0_ns) * 1e-9
    knots.append(k1)
    vals.append(_interp(k1, xp, rates))
    total = 0.0
    for i in range(len(knots) - 1):
        total += 0.5 * (vals[i + 1] + vals[i]) * (knots[i + 1] - knots[i])
    return total


@given(
    st.lists(st.floats(-5.0, 5.0), min_size=1, max_size=10),
    st.lists(st.integers(1, 40), min_size=10, max_size=10),
    st.integers(-60, 400),
    st.integers(0, 400),
)
def test_one_pass_integral_equals_the_two_pass_form_exactly(
    rates: list[float], gaps: list[int], a: int, span: int
) -> None:
    ts = (S + np.cumsum(gaps[: len(rates)]).astype(np.int64) * MS).tolist()
    t0, t1 = S + a * MS, S + (a + span) * MS
    assert integrate_rate_seq(ts, rates, t0, t1) == _integrate_rate_seq_two_pass(ts, rates, t0, t1)


def test_noise_matrices_are_replaced_whole_and_read_only() -> None:
    """The float steps use the flat copy made when a matrix is set: no stale copy."""
    ekf = Ekf(GYRO)
    with pytest.raises(ValueError, match="read-only"):
        ekf.R_gyro[0, 0] = 1.0
    ekf.R_gyro = np.eye(3) * 1e12
    assert ekf._r_gyro == (np.eye(3) * 1e12).ravel().tolist()
    q = np.diag([1e-3, 2e-3])
    ekf.Q = q
    assert ekf._q == q.ravel().tolist() and np.array_equal(ekf.Q, q)
