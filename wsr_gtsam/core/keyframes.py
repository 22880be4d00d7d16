"""Keyframe thinning: which EKF states become pose-graph vertices (the paper thins too, §6).

A new keyframe is taken when, since the last one, the robot has moved
``distance_m`` (straight-line, m) or turned ``heading_rad`` (wrapped, rad), or
``interval_s`` has passed *and* it has moved at least ``min_motion_m`` /
``min_turn_rad`` — so a standing robot adds no vertices and a log with no
motion gives a single-pose graph.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from wsr_gtsam.config.schema import KeyframeConfig
from wsr_gtsam.core.geometry import wrap
from wsr_gtsam.types import FloatArray


@dataclass(frozen=True, slots=True)
class Keyframe:
    """A pose-graph vertex: keyframe ``k`` taken from EKF state ``ekf_index``."""

    k: int
    stamp_ns: int
    ekf_index: int  # index into the estimator's full-rate EKF states / odometry
    measured: FloatArray  # (3,) odometry pose at the stamp, odom
    ekf: FloatArray  # (3,) EKF estimate x̂, odom
    P: FloatArray  # (3, 3) EKF covariance


class KeyframeSelector:
    """Decides, state by state, whether an EKF state becomes a keyframe."""

    def __init__(self, config: KeyframeConfig) -> None:
        self.config = config
        self._last: tuple[float, float, float] | None = None
        self._last_t = 0

    def offer(self, stamp_ns: int, pose: Sequence[float] | FloatArray) -> bool:
        """True if the state at ``stamp_ns`` (pose in odom) is to be a keyframe."""
        c = self.config
        last = self._last
        if last is None:
            self._take(stamp_ns, pose)
            return True
        # np.hypot on floats: libm's hypot, which rounds differently from math.hypot
        dist = float(np.hypot(float(pose[0]) - last[0], float(pose[1]) - last[1]))
        turn = abs(wrap(float(pose[2]) - last[2]))
        take = dist >= c.distance_m or turn >= c.heading_rad
        if not take and (stamp_ns - self._last_t) * 1e-9 >= c.interval_s:
            take = dist >= c.min_motion_m or turn >= c.min_turn_rad
        if take:
            self._take(stamp_ns, pose)
        return take

    def _take(self, stamp_ns: int, pose: Sequence[float] | FloatArray) -> None:
        self._last = (float(pose[0]), float(pose[1]), float(pose[2]))
        self._last_t = stamp_ns
