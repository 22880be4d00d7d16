"""Typed records: the messages every part of the pipeline exchanges.

Sources (log reader, simulator, drivers) yield these; the estimator consumes
them. They carry no ROS types: the log module converts to and from ROS 2
messages. Stamps are integer nanoseconds (header stamp); SI units; poses in
the ``odom`` frame (the window plane), REP-103 axes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from wsr_gtsam.types import FloatArray


@dataclass(frozen=True, slots=True)
class Command:
    """Velocity command (EKF input u = (v, ω)): m/s forward, rad/s counter-clockwise."""

    stamp_ns: int
    v: float
    omega: float


@dataclass(frozen=True, slots=True)
class Odometry:
    """Wheel odometry (EKF observation y): pose in ``odom`` and body twist."""

    stamp_ns: int
    x: float
    y: float
    theta: float
    v: float = 0.0
    omega: float = 0.0


@dataclass(frozen=True, slots=True)
class Imu:
    """IMU sample in base_link: angular velocity (rad/s) and linear acceleration (m/s²)."""

    stamp_ns: int
    gyro: tuple[float, float, float]
    accel: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def yaw_rate(self) -> float:
        """Angular velocity about base_link z (rad/s)."""
        return self.gyro[2]


@dataclass(frozen=True, slots=True)
class Scan:
    """One revolution of the scanner, ROS LaserScan semantics, in the ``laser`` frame.

    Ray ``i`` has angle ``angle_min + i·angle_increment`` (rad, counter-clockwise
    from laser +x) and was measured at ``stamp_ns + i·time_increment`` (s).
    Invalid returns are inf/NaN/0 or outside ``[range_min, range_max]``.
    """

    stamp_ns: int
    angle_min: float
    angle_increment: float
    time_increment: float
    scan_time: float
    range_min: float
    range_max: float
    ranges: npt.NDArray[np.float32]
    intensities: npt.NDArray[np.float32] | None = None

    @property
    def angles(self) -> FloatArray:
        """Angle of every ray (rad)."""
        return np.asarray(
            self.angle_min + self.angle_increment * np.arange(len(self.ranges)), dtype=np.float64
        )


@dataclass(frozen=True, slots=True)
class Mount:
    """Static transform base_link → laser: translation (m) and quaternion (x, y, z, w).

    A point ``p_laser`` maps to ``R @ p_laser + t`` in base_link.
    """

    translation: tuple[float, float, float] = (0.0, 0.0, 0.17)
    # Default: laser x along base_link +y, laser y along +z (docs/design.md, "Laser mount").
    rotation: tuple[float, float, float, float] = (0.5, 0.5, 0.5, 0.5)
    parent: str = "base_link"
    child: str = "laser"

    def matrix(self) -> FloatArray:
        """Rotation matrix R (3×3) of the mount."""
        x, y, z, w = self.rotation
        n = np.sqrt(x * x + y * y + z * z + w * w)
        x, y, z, w = x / n, y / n, z / n, w / n
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )


@dataclass(frozen=True, slots=True)
class TruePose:
    """Simulator ground truth: the true pose of base_link in ``odom``."""

    stamp_ns: int
    x: float
    y: float
    theta: float


@dataclass(frozen=True, slots=True)
class WindowTruth:
    """The true window (simulator metadata ``wsr.ground_truth``), odom frame.

    ``corners`` is the inner outline of the frame (where the laser sees its
    inner face), counter-clockwise, metres.
    """

    corners: tuple[tuple[float, float], ...]
    frame_height_m: float = 0.03
    extra: dict[str, str] = field(default_factory=dict)


Record = Command | Odometry | Imu | Scan | TruePose
"""Anything a time-ordered source yields (Mount and WindowTruth are static)."""
