"""Result records of the estimator: what every consumer (CLI, viz, live, benchmarks) reads.

Poses are (x, y, θ) rows in ``odom`` (m, m, rad, θ wrapped to (−π, π]); stamps
are integer nanoseconds; index ``k`` is a keyframe index.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from wsr_gtsam.types import FloatArray, IntArray


@dataclass(frozen=True, slots=True)
class Loop:
    """A detected loop (s, e) of Algorithm 1 between keyframes ``s`` < ``e``."""

    s: int
    e: int
    V: float  # V_{e} of eq. 15 at detection
    offset: tuple[float, float, float]  # r_{s,e} used in the loop factor (world-frame difference)
    verified: bool = False  # measured by aligning the frame dots (frame-aware estimator)


@dataclass(frozen=True, slots=True)
class LoopCandidate:
    """One keyframe the loop detector considered (the candidate log)."""

    k: int
    d_total: float  # m travelled since the loop start
    V: float
    accepted: bool
    reason: str  # "accepted", "below d_thr", "not a local minimum", "V >= V_thr", ...
    mahalanobis: float = float("nan")  # δᵀ(P_rel + S)⁻¹δ of the mahalanobis gate, NaN if unused


@dataclass
class Estimate:
    """The estimator's current answer (live) or final answer (batch)."""

    stamps_ns: IntArray  # (N,) keyframe stamps
    measured: FloatArray  # (N, 3) odometry poses at the keyframes
    ekf: FloatArray  # (N, 3) EKF estimates at the keyframes
    optimized: FloatArray  # (N, 3) pose-adjusted keyframes
    covariances: FloatArray  # (N, 3, 3) marginal covariance of ``optimized`` (Pose2 tangent)
    loops: list[Loop] = field(default_factory=list)
    candidates: list[LoopCandidate] = field(default_factory=list)
    stats: dict[str, float | int | str] = field(default_factory=dict)
    ekf_covariances: FloatArray = field(default_factory=lambda: np.zeros((0, 3, 3)))  # (N, 3, 3) P
    solver: str = ""  # "isam2", "lm" or "plain": what produced ``optimized``

    @property
    def n_keyframes(self) -> int:
        return len(self.stamps_ns)


@dataclass(frozen=True, slots=True)
class Calibration:
    """Robot calibration estimated jointly with the window (``default`` preset).

    Scales multiply the raw increments: true distance ≈ ``distance_scale`` ×
    wheel distance, true turn ≈ ``turn_scale`` × wheel turn +
    ``curvature_per_m`` × distance (rad/m), true yaw rate ≈ ``gyro_scale`` ×
    gyro rate − bias. ``mount_lateral_m``: the scan plane's offset along
    base_link y at frame height (a rolled bracket); ``mount_rotation_rad``: the
    bracket's small rotation. σ is the joint marginal's.
    """

    distance_scale: float
    distance_scale_std: float
    turn_scale: float
    turn_scale_std: float
    curvature_per_m: float
    curvature_std_per_m: float
    gyro_scale: float | None = None  # None: no IMU in the log
    gyro_bias_radps: tuple[float, ...] = ()  # one per bias segment
    gyro_bias_std_radps: tuple[float, ...] = ()
    gyro_bias_segment_s: float | None = None
    mount_lateral_m: float | None = None  # None: not estimated
    mount_lateral_std_m: float | None = None
    # laser bracket rotation (roll, pitch, yaw) about base_link x, y, z, rad; None: not estimated
    mount_rotation_rad: tuple[float, float, float] | None = None
    mount_rotation_std_rad: tuple[float, float, float] | None = None
