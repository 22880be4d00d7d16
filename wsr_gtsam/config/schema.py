"""The configuration's schema: one frozen dataclass per section, paper symbols as names.

The defaults are the ``paper`` preset (§6.2 of Nemoto et al. 2023); ``presets.py``
builds ``default`` on top. Pure data: the math modules import this and nothing
else of ``config`` (no TOML, no files).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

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
    # loops measured by the frame (core/window/loops.py): the dots near x_s and x_e aligned
    frame_radius_m: float = 0.4  # path either side of a loop end whose dots are aligned
    frame_drift_per_m: float = 0.03  # EKF relative-pose σ after a loop (and search gate) per m
    frame_gate_m: float = 0.10  # base search gate for returns to the start (m)
    frame_max_rms_m: float = 0.01  # reject: RMS point-to-line distance after alignment
    frame_min_inliers: float = 0.6  # reject: fraction of dots paired within 5 cm
    frame_cov_inflation: float = 10.0  # dots of one cloud share pose errors: σ² × this
    # measured loops as factors in the window graph: off, the window already ties
    # every lap together and an ICP offset from EKF-placed clouds is a few mm off
    frame_loop_factors: bool = False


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
    # loop term: "custom" is eq. 18 as a Python factor; "auto" uses two built-in factors
    # where that is exact (S diagonal, r without translation; core/graph.py)
    loop_factor: Literal["auto", "custom"] = "custom"
    # iSAM2 elimination: QR for eq. 19's floored, ill-conditioned Σ; Cholesky otherwise
    # (with a fall-back to QR on an indeterminate system)
    isam2_qr: bool = True


@dataclass(frozen=True)
class ScanConfig:
    """Turning scans into frame dots (docs/design.md, Frame dots)."""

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
    # --- each dot's σ from its ray (core/scan.py, docs/design.md "Frame dots")
    # Range noise of the scanner along the ray: σ_r = hypot(range_sigma_m,
    # range_sigma_per_m·r), projected on the lateral direction. The A2M8's datasheet
    # gives ≤ 1 % of the range; the graph's tuned 5 mm + 0.5 % is kept as the default.
    range_sigma_m: float = 0.005
    range_sigma_per_m: float = 0.005
    # A far face's point this close below the frame's top may lie on a bevelled or
    # rounded top edge, outward of the face by up to (top_edge_m − depth): shop
    # profiles have 1–3 mm radii, chamfers up to ~1 cm.
    top_edge_m: float = 0.01
    # A far face's point this low may lie on a gasket or sealant bead in the glass
    # corner, inward of the face by up to this much (glazing beads: 5–10 mm).
    bead_height_m: float = 0.008
    # The widest frame top (façade profiles: 20–60 mm): a far ray landing on the
    # top lies outward of the face by up to this much, so it is never taken as face.
    top_width_max_m: float = 0.06
    # A dense face's points below bead_height_m may lie on a bead in the glass corner,
    # inward of the face: where they lie inward of the face above, and at least this
    # many face points are above that zone, the face is taken from those alone
    # (core/scan/reference.py, _dense_face).
    near_face_min_points: int = 2
    # ... for a sparse face (too few rays for the dense rule) only when it is this near:
    # the followed frame (core/scan/rules.py, _above_bead)
    near_face_max_m: float = 0.5
    # Tilt of the scan plane against the frame that nothing in one scan shows (a
    # bracket's roll or pitch, the floor's slope): a far face's heights appear
    # shifted by up to this × its lateral distance, so the in-band part of a low face
    # seen from far may be that much smaller (core/scan/rules.py, _blind_bound). 0: the
    # face's heights as the near side shows them; a bracket's 0.5° tolerance (0.0087)
    # would mark most far faces beyond ~1.5 m as possibly blind and leave the sides to
    # the odometry's distance scale.
    blind_tilt_rad: float = 0.0
    # A far face's band point whose steeper neighbour ray returned just below the band
    # nearer by more than this many σ of the pair's lateral noise landed on the
    # frame's top: the neighbour is the face (core/scan/rules.py, _top_landed_to_face).
    # inf: off.
    top_landed_sigmas: float = 2.0
    # A bead in the glass corner learned across scans (core/scan/fast.py, FrameTop): a
    # dark or low near face gives one or two rays a scan, too few to tell a bead from
    # noise; the bead-zone points' offsets from the face above them, of the last this
    # many such points, tell it (rules._learned_bead_offset) ...
    bead_learn_points: int = 400
    # ... once there are at least this many.
    bead_learn_min_points: int = 20
    # The plain face those offsets are taken from ends this far below the frame's top:
    # above it a near face's rays may be on the top's rounded or bevelled edge, outward
    # (extrusions' visible edges: 1–3 mm radii or chamfers), and a low face would look
    # as if its lower part stood inward on a bead (rules._bead_reference).
    near_edge_guard_m: float = 0.004


@dataclass(frozen=True)
class ShapeConfig:
    """Window shape fit."""

    kind: Literal["auto", "rectangle", "polygon"] = "auto"
    loss_scale_m: float = 0.01  # robust loss scale of a dot's distance (shape fit and graph)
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
    # σ of a dot = its own from its ray (scan.range_sigma_*), hypot(dot_sigma_m,
    # dot_sigma_per_m·range) where it has none (core/window/assemble.py, dot_sigmas); its
    # Cauchy loss scale is shape.loss_scale_m at dot_sigma_m; the gyro bias prior and walk
    # are the EKF's (ekf.gyro_bias_prior_sigma, ekf.gyro_bias_walk)
    dot_sigma_per_m: float = 0.005  # range-proportional part (RPLIDAR: ~0.5–1 % of range)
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
    gyro_scale_prior_sigma: float = 0.02  # multiplier on the yaw rate, around 1
    # one gyro-bias variable per this much time: short enough that a walking bias stays
    # constant within a segment (benchmarks/results/window_graph_notes.md, "Gyro")
    bias_segment_s: float = 10.0
    stage_m: float = 2.0  # batch solve over growing prefixes of this much path, doubling
    stage_max_step_m: float = 1.5  # ... adding at most this much path per stage
    systematic_sigma_m: float = 0.001  # floor (quadrature) on reported side/corner σ
    # Adds the far dots' profile-bias bounds (scan.top_edge_m, scan.bead_height_m: a
    # point on a bevelled top edge or a bead) to their σ as one shared term per edge and
    # sign, shrunk where the edge's dense-face dots pin it (assemble.graph_dot_sigma).
    # On by default: the extraction keeps such points (a far face seen only through its
    # top edge) on the understanding that their bias is modelled. Off: each dot's own σ.
    profile_bias: bool = True
    # Adds to each edge's reported σ the excess disagreement between its near-face and
    # far-face dots, an error common to one group that the independent dot noise cannot
    # show (core/window/systematic.py). Reported σ only: the estimate is unchanged.
    edge_disagreement: bool = True
    # An edge whose near-face dots all fell outside the gate together was misplaced,
    # not its dots: the near dots (range ≤ far_side_m) no edge gated, lying within
    # recentre_m of one edge's line, are searched for a common offset held by at
    # least recentre_min_dots of them; there the edge's gate is centred for those
    # dots (core/window/assemble.py, associate). 0: off.
    recentre_m: float = 0.3
    recentre_min_dots: int = 30
    # The batch's stages before the last as a fixed-lag smoother (core/window/stages.py):
    # at most about this many keyframes optimised per stage, the older ones marginalised;
    # 0: every stage re-solves its whole prefix from scratch (cost quadratic in the drive).
    stage_window_keyframes: int = 150
    # ... and a block of keyframes re-associated and rebuilt only once what places its
    # dots (its poses, the window's corners, the mount) moved more than this (m)
    stage_reassociate_m: float = 0.001
    # When no fit of the dots alone gives the initial window (the near frame hidden from
    # a low laser, room walls and boxes in the band), the rectangle around the robot's
    # path (core/shape/around_path.py): each edge the innermost line of dots within
    # initial_max_follow_m beyond the path, the four within initial_follow_spread_m of
    # each other (the robot follows the frame at one distance; a box is ≥ 0.1 m farther).
    initial_max_follow_m: float = 0.5
    initial_follow_spread_m: float = 0.1
    # One offset F_j per edge, along its normal, shared by its far dots that may lie
    # off the inner face (an outward bias bound: a bevelled top edge, a lone ray at a
    # blind standoff that may be on the top), zero-mean with σ from those bounds
    # (core/window/assemble.py, far_offset_priors): the near face pins the edge and the
    # path, the far dots their offset. Off: their bounds enter as shared dot σ.
    far_face_offset: bool = True
    # ... and for far dots bounded inward (a bead, the glass corner: scan.bead_height_m),
    # in classes of their own; off by default: it costs the harsh accuracy scenario
    # 0.6 mm of side where the bead's pinned shared σ term does better
    far_face_offset_inward: bool = False
    # Adds to the reported σ of sides, corners and heading what a bias common to each
    # edge's far dots (those on no F_j) does to the estimate, through the graph's own
    # response to a shift of them (core/window/far_face_sigma.py): where the path can
    # absorb such a bias (distance scale, curvature) nothing else shows it. Its RMS is
    # the spread between the edge's far-face standoff classes beyond their noise, in
    # quadrature with the RMS of a bias anywhere from scan.bead_height_m inside the face
    # to scan.top_edge_m outside it, times this calibration (dimensionless; 1: none,
    # 0: off). Reported σ only: the estimate is unchanged.
    far_face_bias_scale: float = 1.0
    # Levenberg–Marquardt of the batch stops once the next step, predicted from the
    # last accepted one, moves no variable by more than this (its tangent unit: m, rad,
    # m⁻¹, rad/s; 0: GTSAM's error tolerances only): the answer has stopped changing
    # at that level, and the linearisation that would only confirm it is saved
    # (core/window/levenberg.py).
    # lm_step_tol: the last stage's rounds; stage_lm_step_tol: the stages before it,
    # which only bring the new keyframes near the answer.
    lm_step_tol: float = 1e-5
    stage_lm_step_tol: float = 1e-4
    # With far_face_offset_inward: the prior of an inward far-face offset F_jc (a bead's
    # class) is the interval its dots' bounds allow, flat inside, from the face to the
    # class's mean bound inward (core/window/assemble.py, offset_box): a point at bead
    # height cannot lie outward of the face, where the frame is solid. Off: the
    # zero-mean Gaussian, which drops the bound's sign. Off by default: on worlds 0-99
    # of the random family it fixes the worlds whose few unbounded far dots are biased
    # and breaks as many whose bead-zone dots are (benchmarks/results/robustness_graph_box.md).
    far_face_offset_box: bool = False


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
