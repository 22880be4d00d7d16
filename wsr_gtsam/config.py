"""The one typed configuration: paper symbols as names, §6.2 as the `paper` preset.

Sections are frozen dataclasses. Matrices are written in TOML either as a list
of n numbers (the diagonal) or as an n×n nested list. ``load_config`` reads a
TOML file over a preset and validates every key; ``dump_config`` writes the
configuration in force beside a result.

The two presets:

* ``paper`` — §6.2 of Nemoto et al. (2023) verbatim, the method as published.
* ``default`` — ours (see ``default_config``): the frame-aware estimator.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import numpy as np
import tomli_w

from wsr_gtsam.errors import ConfigError

Matrix = tuple[tuple[float, ...], ...]
"""A square matrix, row-major. Use ``as_array`` to get numpy."""

PresetName = Literal["paper", "default"]


def diag(*values: float) -> Matrix:
    """A diagonal matrix as a config value."""
    n = len(values)
    return tuple(tuple(float(values[i]) if i == j else 0.0 for j in range(n)) for i in range(n))


def as_array(m: Matrix) -> np.ndarray:
    """Config matrix → float64 numpy array."""
    return np.array(m, dtype=float)


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class EkfConfig:
    """EKF of eq. 6–13. Input = velocity command, observation = odometry pose (C = I)."""

    P0: Matrix = diag(1e-3, 1e-3, 1e-3)  # initial covariance of (x, y, θ)
    Q: Matrix = diag(1e-3, 1e-3)  # input noise covariance of (v, ω)
    R: Matrix = diag(1e-3, 1e-3, 1e-3)  # observation noise covariance of (x, y, θ)
    command_timeout_s: float = 0.5  # a command older than this is taken as zero
    max_gap_s: float = 1.0  # odometry gap beyond which the EKF restarts instead of predicting
    # --- beyond the paper (core/ekf.py "gyro-aided"); `paper` keeps command/command
    yaw_rate_source: Literal["command", "gyro"] = "command"  # ω input: command or IMU yaw rate
    # v input: command or odometry Δs/Δt (gyro-aided steps; without a gyro, command only)
    speed_source: Literal["command", "odometry"] = "command"
    # gyro-aided steps: Q_gyro is a noise *density* of (v, ω) — (m/s)²·s, (rad/s)²·s — so the
    # per-step input covariance is Q_gyro/Δt; R_gyro the odometry-pose covariance in those steps
    Q_gyro: Matrix = diag(1e-6, 2.5e-7)
    R_gyro: Matrix = diag(18.0, 18.0, 72.0)
    imu_timeout_s: float = 0.1  # no gyro sample within this before an odometry stamp: fall back
    gyro_noise_density: float = 5e-4  # rad/s per √Hz, white noise of the yaw rate
    gyro_bias_prior_sigma: float = 0.01  # rad/s, bias σ before any stationary data
    gyro_bias_walk: float = 1e-4  # rad/s per √s, bias random walk (tracked at every stop)
    # stationary (core/ekf.py): zero command for still_settle_s after motion, odometry within
    # still_tolerance_* (a few encoder ticks) of where it settled
    still_settle_s: float = 0.5
    still_tolerance_m: float = 2e-4
    still_tolerance_rad: float = 1e-3
    # gyro bias readings from zero-command stretches ("stops", core/ekf.py): one per stop or
    # per stop_window_s; odometry's share of the reading's variance: heading σ at the two ends
    # (encoder quantisation), turn-scale and curvature σ on what it moved; a stretch that
    # moved more than stop_max_* is no stop; a reading beyond stop_gate_sigma is dropped
    stop_window_s: float = 1.0
    stop_min_s: float = 0.2  # shorter zero-command stretches (a command crossing zero) read nothing
    stop_heading_sigma_rad: float = 2e-4
    stop_turn_scale_sigma: float = 0.03
    stop_curvature_sigma_radpm: float = 0.06
    stop_max_turn_rad: float = 0.05
    stop_max_dist_m: float = 0.01
    stop_gate_sigma: float = 4.0


@dataclass(frozen=True)
class KeyframeConfig:
    """Thinning of EKF states into pose-graph vertices (whichever threshold is hit first)."""

    distance_m: float = 0.05
    heading_rad: float = 0.10
    interval_s: float = 1.0
    # the time threshold only fires once the robot has moved at least this much
    # since the last keyframe, so a standing robot yields no chain of identical poses
    min_motion_m: float = 0.002
    min_turn_rad: float = 0.005


@dataclass(frozen=True)
class LoopConfig:
    """Loop detection, Algorithm 1."""

    d_thr: float = 1.0  # m travelled since the loop start before candidates count
    V_thr: float = 0.05  # threshold on V_t (eq. 15)
    W: Matrix = diag(3.0, 3.0, 0.5)  # weight of V_t
    gate: Literal["fixed", "mahalanobis"] = "fixed"  # `fixed`: V < V_thr (paper)
    chi2_gate: float = 11.34  # mahalanobis gate, χ²(3) at 99 %
    # a loop end must be the minimum of V over this much travel either side (0 = Algorithm 1)
    confirm_m: float = 0.0
    verify_with_frame: bool = False  # align frame dots near s and e (frame-aware)


@dataclass(frozen=True)
class AdjustConfig:
    """Pose adjustment, eq. 16–19."""

    r: tuple[float, float, float] = (0.0, 0.0, 0.262)  # prior offset r_{s,e}
    S: Matrix = diag(10.0, 10.0, 10.0)  # covariance of the loop term
    K: Matrix = diag(1e-6, 1e-6, 1e-6)  # covariance of the prior on x0
    between: Literal["eq19", "odometry_model"] = "eq19"
    # Floor on Σ_t eigenvalues when eq. 19 is indefinite (paper runs: every edge, σ ≈ 0.03 mm
    # or rad in 1–2 directions). Kept at 1e-9: it is not what made iSAM2 slow (a chain at
    # information 1e4 scales the same), and the Cholesky "indeterminant" failure it caused is
    # removed by QR in IncrementalSolver. Physically, 4096-tick encoders on r = 33 mm wheels
    # (b = 0.16 m) bound a relative pose at ~2e-10 m² (x, y) and ~3e-8 rad² (θ); a per-axis
    # floor of that kind would be the principled one but changes the paper preset's answer.
    eigen_floor: float = 1e-9
    # odometry error model (used when between = "odometry_model"); std devs
    sigma_xy_per_sqrt_m: float = 0.01  # m per √m driven
    sigma_theta_per_sqrt_m: float = 0.01  # rad per √m driven
    sigma_theta_per_sqrt_rad: float = 0.02  # rad per √rad turned
    sigma_xy_per_sqrt_rad: float = 0.005  # m per √rad turned (wheel scrub in turns in place)
    solver: Literal["isam2", "lm", "plain"] = "lm"
    # variance floor added to odometry-model Σ (m², m², rad²) so a near-still edge stays PD
    odometry_floor: float = 1e-8


@dataclass(frozen=True)
class ScanConfig:
    """Turning scans into frame dots (DESIGN.md, issue 4)."""

    mount_xyz: tuple[float, float, float] = (0.0, 0.0, 0.17)  # used if the log has no /tf_static
    mount_quat_xyzw: tuple[float, float, float, float] = (0.5, 0.5, 0.5, 0.5)
    frame_band_m: tuple[float, float] = (0.003, 0.06)  # base_link z of frame candidates
    cluster_gap_m: float = 0.02  # gap in |y| that splits clusters
    min_cluster_points: int = 2  # a nearer cluster with fewer points is taken as noise
    face_tolerance_m: float = 0.005  # |y| spread of the vertical inner face within a cluster
    # The gap grows with |y|: range noise is ~1 % of the range, so a far face's
    # few rays would otherwise split and the nearest (inward) part be kept.
    cluster_gap_per_m: float = 0.02
    # A cluster with fewer points (a far face: a handful of rays) is too sparse for
    # the lateral-spread rule; its face is every point clearly below the cluster's
    # top (by sparse_top_margin_m), trimmed symmetrically about their median.
    sparse_face_points: int = 8
    sparse_top_margin_m: float = 0.004


@dataclass(frozen=True)
class ShapeConfig:
    """Window shape fit."""

    kind: Literal["auto", "rectangle", "polygon"] = "auto"
    loss_scale_m: float = 0.01  # robust loss scale
    monte_carlo_samples: int = 32  # pose draws for the σ of the paper preset's optimised stage
    max_fit_dots: int = 20000  # deterministic thinning above this (along the trajectory)
    min_edge_m: float = 0.10  # shortest straight edge a polygon may have
    min_edge_coverage: float = 0.25  # fraction of each edge that must carry dots
    segment_radius_m: float = 0.05  # neighbourhood for local edge direction (polygon)
    # Dots within 3 loss scales of the outline, or no fit at that scale. A drifted
    # outline passes at a coarser scale (max_loss_scale_m), so this can stay strict
    # enough that a rectangle over one arm of an L (≈ 63 % inliers) is refused.
    min_inlier_fraction: float = 0.75
    # Twisted (drifted) outlines are refitted at doubled loss scales up to this (m);
    # beyond it a rectangle band (3 scales) would swallow an L's notch.
    max_loss_scale_m: float = 0.04


@dataclass(frozen=True)
class WindowGraphConfig:
    """Frame-aware estimation (beyond the paper): the window in the graph."""

    enabled: bool = False
    calibrate_odometry: bool = False
    use_imu: bool = False
    dot_sigma_m: float = 0.005
    loss_scale_m: float = 0.01
    # --- below: window_graph.py (issue 5); σ of a dot = hypot(dot_sigma_m, dot_sigma_per_m·range)
    dot_sigma_per_m: float = 0.005  # range-proportional part (RPLIDAR: ~0.5–1 % of range)
    summary: Literal["quadratic", "stacked", "per_dot"] = "quadratic"  # dot factor form
    # quadratic summaries and the odometry edge of a keyframe in one factor (speed)
    group_by_keyframe: bool = True
    # ... and this many consecutive keyframes in one vectorised factor (speed; 1: per keyframe)
    factor_block_keyframes: int = 16
    rounds: int = 3  # association + IRLS rounds of the last stage, each a LM solve
    initial_gate_m: float = 0.10  # association gate of the first round (EKF-stage window)
    gate_m: float = 0.03  # ... shrinking geometrically to this in the last round
    far_side_m: float = 0.5  # a dot farther than this from the laser counts as far-side
    max_iterations: int = 30  # LM iterations per round
    calibration_prior_sigma: tuple[float, float, float] = (0.05, 0.05, 0.05)  # s_d, s_θ, c (1/m)
    # Odometry noise once calibrated: slip only. The paper robot's slip (0.5 %,
    # correlated over ~0.5 s) gives ≈ 1–2 mm per √m along the track; the
    # pose-graph's adjust.sigma_xy_per_sqrt_m (1 cm/√m) would leave the window's
    # long side to the far-side dots alone. Heading σ comes from adjust.*.
    odometry_sigma_along_per_sqrt_m: float = 0.003
    # A roll of the laser bracket by δ shifts every frame-height dot by ≈ δ·0.15 m
    # along base_link y (near side out, far side in): estimated as one offset.
    calibrate_mount: bool = False
    mount_prior_sigma_m: float = 0.005
    # The bracket's rotation error (roll, pitch, yaw) as a variable: a yaw turns the
    # scan about the laser (a dot 1.6 m off moves 1.6 mm per mrad, across its ray), a
    # roll shifts every dot sideways, a pitch along the track (AnchoredDots.mount_columns).
    calibrate_mount_rotation: bool = False
    mount_rotation_prior_sigma_rad: float = 0.02  # a bent bracket: ~1°
    odometry_floor_m: float = 1e-4  # σ floor of a keyframe edge
    odometry_huber_k: float = 0.0  # Huber threshold (σ units) on odometry+gyro factors, 0: Gaussian
    odometry_floor_rad: float = 1e-4
    gyro_noise_rad_per_sqrt_s: float = 5e-4  # heading random walk of the integrated gyro
    gyro_floor_rad: float = 2e-4  # σ floor of a keyframe edge's gyro turn
    gyro_bias_prior_sigma: float = 0.01  # rad/s, first bias segment without stationary data
    gyro_bias_walk: float = 1e-4  # rad/s per √s
    gyro_scale_prior_sigma: float = 0.02  # multiplier on the yaw rate, around 1
    # one gyro-bias variable per this much time: the harsh MPU's bias walks ~0.3 mrad/s
    # in 10 s: mrad of heading within a 25 s segment (harsh corners mean 4.1 → 3.2 mm)
    bias_segment_s: float = 10.0
    stage_m: float = 2.0  # batch solve over growing prefixes of this much path, doubling
    stage_max_step_m: float = 1.5  # ... adding at most this much path per stage
    systematic_sigma_m: float = 0.001  # floor (quadrature) on reported side/corner σ
    # frame_loops.py: loops measured by aligning the dots near x_s and x_e
    loop_radius_m: float = 0.4  # path either side of a loop end whose dots are aligned
    loop_drift_per_m: float = 0.03  # EKF relative-pose σ after a loop (and the search gate) per m
    loop_gate_m: float = 0.10  # base search gate for returns to the start (m)
    loop_max_rms_m: float = 0.01  # reject: RMS point-to-line distance after alignment
    loop_min_inliers: float = 0.6  # reject: fraction of dots paired within 5 cm
    loop_cov_inflation: float = 10.0  # dots of one cloud share pose errors: σ² × this
    # Measured loops as factors in the joint graph: off, the window already ties
    # every lap together, and an ICP offset from EKF-placed local clouds is a few
    # mm / ~10 mrad off (seed 100, 0.9×1.8 3 laps: corners 2.4 → 5.6 mm with them).
    loop_factors: bool = False


@dataclass(frozen=True)
class TopicsConfig:
    """Topic names (remappable)."""

    cmd_vel: str = "/cmd_vel"
    odom: str = "/odom"
    imu: str = "/imu"
    scan: str = "/scan"
    tf_static: str = "/tf_static"
    ground_truth: str = "/ground_truth"


# --------------------------------------------------------------------------- input checks


@dataclass(frozen=True)
class InputConfig:
    """Limits past which a logged message is physically impossible or inconsistent.

    Odometry, commands and gyro samples beyond the speed or yaw-rate limit are
    dropped and counted (a robot on a window moves well under 1 m/s). A stamp
    jump or gap beyond ``max_gap_s`` on any stream is an error naming the topic
    and the stamp (a wrapped int32 seconds field jumps by ~4.3e9 s). A
    quaternion whose norm is off 1 by more than ``quaternion_tolerance`` is a
    dropped message (odometry, IMU with an orientation) or an error (tf). A scan
    whose ``angle_max`` differs from ``angle_min + (n−1)·angle_increment`` by
    more than one increment plus ``scan_angle_tolerance_rad``, or whose increment
    is zero or not finite, is an error (a negative increment is a clockwise scan). A
    header stamp off its recording time by more than ``max_stamp_skew_s`` beyond
    the topic's usual offset (where the log times are usable) is a dropped message.
    """

    max_speed_mps: float = 5.0  # m/s, |v| and the pose step over Δt
    max_yaw_rate_radps: float = 20.0  # rad/s, |ω| and the heading step over Δt
    max_gap_s: float = 3600.0  # s, largest jump or gap between stamps of a stream
    quaternion_tolerance: float = 1e-3  # |‖q‖ − 1| allowed
    scan_angle_tolerance_rad: float = 1e-3  # rad, beyond one increment of slack
    max_rejected_in_a_row: int = 100  # consecutive impossible odometry steps: an error
    # s: a header stamp this far from its message's recording time (MCAP log time),
    # relative to the topic's median offset, is misplaced: dropped, counted
    max_stamp_skew_s: float = 2.0
    # s: a hole this long in the odometry where a damaged log lost data leaves too
    # little to place the window by (a corner driven unseen): an error, not a guess
    max_damage_hole_s: float = 4.0
    # the share of a damaged log's messages lost with its damaged chunks beyond
    # which what is left is too little to estimate from (an error)
    max_damage_lost_fraction: float = 0.25


@dataclass(frozen=True)
class Config:
    """Everything the estimator and the CLI read."""

    preset: PresetName = "paper"
    ekf: EkfConfig = field(default_factory=EkfConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    loops: LoopConfig = field(default_factory=LoopConfig)
    adjust: AdjustConfig = field(default_factory=AdjustConfig)
    scan: ScanConfig = field(default_factory=ScanConfig)
    shape: ShapeConfig = field(default_factory=ShapeConfig)
    window: WindowGraphConfig = field(default_factory=WindowGraphConfig)
    topics: TopicsConfig = field(default_factory=TopicsConfig)
    input: InputConfig = field(default_factory=InputConfig)


# --------------------------------------------------------------------------- presets


def paper_config() -> Config:
    """§6.2 of the paper, verbatim."""
    return Config(preset="paper")


def default_config() -> Config:
    """Our preset: the frame-aware estimator, noise from the robot's error model.

    How the core values are derived (issue 2):

    * Between edges: eq. 19 on a steady-state EKF is indefinite on practically
      every edge (it then collapses to the eigenvalue floor and the chain turns
      rigid), so ``default`` uses an odometry error model instead: per edge of
      length Δs (m) and turn Δφ (rad), σ_x² = σ_y² = a²·Δs + e²·|Δφ| and
      σ_θ² = b²·Δs + c²·|Δφ|, with a = 0.01 m/√m, b = 0.01 rad/√m,
      c = 0.02 rad/√rad, e = 0.005 m/√rad (a turn in place scrubs the wheels;
      without e such an edge would be rigid to 0.1 mm and the problem
      ill-conditioned). On a 3-lap run of the 0.9 × 1.8 m window (≈ 16 m,
      ≈ 19 rad turned) that is σ_xy ≈ 4 cm and σ_θ ≈ 0.09 rad of accumulated
      drift, the "few cm" measured on this robot's logs.
    * Loop term: r = 0, and S allows for the true offset between the loop's
      start and the first local minimum of V (which are not the same physical
      place): along-track up to half a keyframe spacing (≤ 2.5 cm), plus the
      lateral and heading repeatability of driving along the frame
      (≈ 2 cm; ≈ 0.1 rad — the paper's own r_θ = 0.262 shows the return heading
      can differ by degrees): S = diag(0.03², 0.03², 0.1²).
    * Loop gate: Mahalanobis test of x_e − x_s − r against the covariance
      propagated along the chain from s plus S (χ²(3) at 99 %), instead of the
      fixed V_thr, which misses loops once drift exceeds ≈ 13 cm; and the
      minimum of V must hold over ±0.2 m of travel (``confirm_m``), the scale of
      the heading wiggle of frame following, which makes spurious minima.
    * EKF, gyro-aided (``core/ekf.py``): ω input = the bias-corrected IMU yaw
      rate integrated between odometry stamps, v input = the odometry's own
      forward displacement (measured better than the command: 28.7 vs 31.2 mm
      trajectory RMS on the bundled paper recording). Values from the
      simulator's documented noise (``sim/presets.py``), taking the worse of
      ``paper`` and ``harsh`` so both are covered:
      ``Q_gyro`` = diag(q_v, q_ω) as densities: q_ω = n² with the gyro white
      noise n = 5e-4 rad/s/√Hz; q_v = (3 mm/√m)² · 0.1 m/s ≈ 1e-6 (m/s)²·s,
      the slip's along-track error (0.5 %, correlated 0.5 s).
      ``R_gyro``: odometry's absolute error is a drift (≈ 0.1 m and 0.2 rad
      over a 3-lap run) correlated over about a lap (T_c ≈ 60 s); a
      correlated error of σ carries one independent measurement's worth per
      T_c, so at f = 30 Hz the per-message R = σ²·f·T_c = diag(18, 18, 72).
      The odometry pose then hardly pulls (the wheel heading, 1.4 % off per
      turn against the gyro's 0.3 %, is the poor one).
      Bias: prior σ 0.01 rad/s, walk 1e-4 rad/s/√s (``harsh``), read at every
      stop as (∫gyro − odometry turn)/T. Stillness (pose held) needs 0.5 s of
      zero command (≈ 5 motor time constants plus the velocity loop's noise
      tail; the simulator's corner pauses of 0.3 s never settle) and odometry
      within 0.2 mm / 1 mrad (≈ 3 encoder ticks) of its rest pose. The stop
      reading's odometry variance: σ_q = 2e-4 rad (one tick on one wheel turns
      2π/4096·r/b = 3.2e-4 rad, uniform, at two ends), turn-scale σ 0.03
      and curvature σ 0.06 rad/m (``harsh``) on what it moved; stops shorter than
      0.2 s or moving over 0.05 rad / 1 cm read nothing. Without /imu the
      steps fall back to the command for ω with the §6.2 ``Q`` and ``R`` (a
      ≈ 1 s smoothing of odometry: within 1 mm of the odometry's corner RMS
      on the bundled recordings stripped of /imu; R = 1e-5·I would follow
      odometry closer there but loses to it on the synthetic runs whose
      commands are exact).

    Frame-aware parts (issue 5, ``core/window_graph.py``):

    * ``scan.min_cluster_points = 1``: at 0.9° resolution the far frame face
      1.6 m across the window is hit by one ray per scan; dropping those leaves
      the window's long side to the odometry scale alone (−4.6 mm on the bundled
      paper recording, +0.1 mm with them). A lone spurious nearer return is then
      taken for the face of that scan, which the graph's robust loss and
      association gate reject.
    """
    return Config(
        preset="default",
        ekf=EkfConfig(yaw_rate_source="gyro", speed_source="odometry"),
        adjust=AdjustConfig(
            between="odometry_model",
            r=(0.0, 0.0, 0.0),
            S=diag(0.03**2, 0.03**2, 0.1**2),
        ),
        loops=LoopConfig(gate="mahalanobis", confirm_m=0.2, verify_with_frame=True),
        scan=ScanConfig(min_cluster_points=1),
        window=WindowGraphConfig(
            enabled=True, calibrate_odometry=True, use_imu=True, calibrate_mount_rotation=True
        ),
    )


PRESETS: dict[str, typing.Callable[[], Config]] = {"paper": paper_config, "default": default_config}


def preset(name: str) -> Config:
    """The named preset (``paper`` or ``default``)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None


# --------------------------------------------------------------------------- validation


def _is_matrix(hint: Any) -> bool:
    return bool(hint == Matrix)


def _coerce(value: Any, hint: Any, key: str) -> Any:
    """Check ``value`` against a type hint and convert it (lists → tuples, ints → floats)."""
    origin = get_origin(hint)
    if _is_matrix(hint):
        return _coerce_matrix(value, key)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if not np.isfinite(value):
            raise ConfigError(f"{key}: must be finite, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if origin is Literal:
        if value not in get_args(hint):
            raise ConfigError(f"{key}: expected one of {list(get_args(hint))}, got {value!r}")
        return value
    if origin is tuple:
        args = get_args(hint)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list of {len(args)}, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
        return tuple(
            _coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if origin in (typing.Union, types.UnionType):
        for arg in get_args(hint):
            try:
                return _coerce(value, arg, key)
            except ConfigError:
                continue
        raise ConfigError(f"{key}: {value!r} does not match {hint}")
    raise ConfigError(f"{key}: unsupported type {hint}")  # pragma: no cover


def _coerce_matrix(value: Any, key: str) -> Matrix:
    if not isinstance(value, list | tuple) or not value:
        raise ConfigError(f"{key}: expected a diagonal list or a square nested list")
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        rows = diag(*value)
    else:
        n = len(value)
        if not all(isinstance(r, list | tuple) and len(r) == n for r in value):
            raise ConfigError(f"{key}: expected a square {n}×{n} nested list")
        rows = tuple(tuple(float(_coerce(v, float, key)) for v in r) for r in value)
    arr = np.array(rows)
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{key}: must be finite")
    return rows


_SHAPES: dict[str, int] = {"P0": 3, "Q": 2, "R": 3, "W": 3, "S": 3, "K": 3}
_SHAPES.update(Q_gyro=2, R_gyro=3)  # gyro-aided EKF (beyond the paper)
_COVARIANCES = {"P0", "Q", "R", "S", "K", "Q_gyro", "R_gyro"}


def _check_matrix(name: str, key: str, m: Matrix) -> None:
    n = _SHAPES.get(name)
    arr = as_array(m)
    if n is not None and arr.shape != (n, n):
        raise ConfigError(f"{key}: expected {n}×{n} (or {n} diagonal values), got {arr.shape}")
    if not np.allclose(arr, arr.T):
        raise ConfigError(f"{key}: must be symmetric")
    eig = np.linalg.eigvalsh(arr)
    if name in _COVARIANCES and np.any(eig <= 0):
        raise ConfigError(f"{key}: a covariance must be positive definite (eigenvalues {eig})")
    if name == "W" and np.any(eig < 0):
        raise ConfigError(f"{key}: weight must be positive semi-definite")


def _build(cls: type, data: Mapping[str, Any], base: Any, prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            raise ConfigError(f"unknown key {prefix}{k!r}; known: {sorted(names)}")
    changes: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        key = f"{prefix}{f.name}"
        hint = hints[f.name]
        value = data[f.name]
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{key}: expected a table")
            changes[f.name] = _build(
                typing.cast(type, hint), value, getattr(base, f.name), f"{key}."
            )
            continue
        coerced = _coerce(value, hint, key)
        if _is_matrix(hint):
            _check_matrix(f.name, key, coerced)
        changes[f.name] = coerced
    return dataclasses.replace(base, **changes)


def _validate(cfg: Config) -> None:
    """Cross-field checks that a single value cannot express."""
    for section in dataclasses.fields(cfg):
        obj = getattr(cfg, section.name)
        if not dataclasses.is_dataclass(obj):
            continue
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            key = f"{section.name}.{f.name}"
            if _is_matrix(typing.get_type_hints(type(obj))[f.name]):
                _check_matrix(f.name, key, v)
            elif isinstance(v, float) and not isinstance(v, bool) and v < 0:
                raise ConfigError(f"{key}: must not be negative, got {v}")
    lo, hi = cfg.scan.frame_band_m
    if not lo < hi:
        raise ConfigError(f"scan.frame_band_m: lower bound {lo} must be below upper {hi}")


def config_from_dict(data: Mapping[str, Any], base: Config | None = None) -> Config:
    """Build a validated Config from a nested mapping over ``base`` (or the preset it names)."""
    if base is None:
        name = data.get("preset", "default")
        if not isinstance(name, str):
            raise ConfigError(f"preset: expected a string, got {name!r}")
        base = preset(name)
    elif "preset" in data and data["preset"] != base.preset:
        base = preset(str(data["preset"]))
    cfg = _build(Config, data, base, "")
    _validate(cfg)
    return cfg


def load_config(path: str | Path, base: Config | None = None) -> Config:
    """Read a TOML file; keys absent from it keep the values of ``base`` (or its preset)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such configuration file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    try:
        return config_from_dict(data, base)
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """Nested plain dict (lists, not tuples) of a Config, as TOML writes it."""

    def plain(v: Any) -> Any:
        if isinstance(v, tuple) and v and isinstance(v[0], tuple):
            arr = np.array(v)
            if np.array_equal(arr, np.diag(np.diag(arr))):
                return [float(x) for x in np.diag(arr)]  # a diagonal matrix as its diagonal
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return v

    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = {g.name: plain(getattr(v, g.name)) for g in dataclasses.fields(v)}
        else:
            out[f.name] = plain(v)
    return out


def dump_config(cfg: Config, path: str | Path) -> Path:
    """Write the configuration in force as TOML (loadable by ``load_config``)."""
    p = Path(path)
    p.write_text(tomli_w.dumps(config_to_dict(cfg)), encoding="utf-8")
    return p
