"""Planar (SE(2)) geometry: angle wrapping, rotations, pose composition, points.

Poses are ``(x, y, θ)`` in m, m, rad; angles wrap to (−π, π]. Every module
that composes poses or places points calls these, so one convention holds
everywhere (docs/design.md, Frames and units).
"""

from __future__ import annotations

import math
from typing import overload

import numpy as np

from wsr_gtsam.types import FloatArray


@overload
def wrap_angle(a: float) -> float: ...
@overload
def wrap_angle(a: FloatArray) -> FloatArray: ...
def wrap_angle(a: float | FloatArray) -> float | FloatArray:
    """Wrap angle(s) to (−π, π] (rad); a float for a scalar, else an array."""
    out = a - 2.0 * np.pi * np.ceil((np.asarray(a) - np.pi) / (2.0 * np.pi))
    return float(out) if np.ndim(out) == 0 else out


def wrap(a: float) -> float:
    """Scalar ``wrap_angle`` on plain floats: the hot paths call it per message or factor."""
    return math.pi - (math.pi - float(a)) % (2.0 * math.pi)


def rot(th: float) -> FloatArray:
    """2×2 rotation matrix of angle ``th`` (rad)."""
    c, s = np.cos(th), np.sin(th)
    return np.array([[c, -s], [s, c]])


def relative_pose(xa: FloatArray, xb: FloatArray) -> FloatArray:
    """Pose of b seen from a (``Pose2.between``, eq. 17's g), θ wrapped."""
    dp = rot(float(xa[2])).T @ (np.asarray(xb[:2]) - np.asarray(xa[:2]))
    return np.array([dp[0], dp[1], wrap(float(xb[2]) - float(xa[2]))])


def compose(xa: FloatArray, d: FloatArray) -> FloatArray:
    """``x_a ⊕ d``: the pose reached from ``x_a`` by the relative pose ``d``."""
    p = np.asarray(xa[:2]) + rot(float(xa[2])) @ np.asarray(d[:2])
    return np.array([p[0], p[1], wrap(float(xa[2]) + float(d[2]))])


def compose_points(poses: FloatArray, local_xy: FloatArray) -> FloatArray:
    """``pose ⊕ p``: body-frame points (P, 2) → world (P, 2).

    ``poses`` is one pose (3,) for all points or one per point (P, 3).
    """
    c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    x = poses[..., 0] + c * local_xy[:, 0] - s * local_xy[:, 1]
    y = poses[..., 1] + s * local_xy[:, 0] + c * local_xy[:, 1]
    return np.stack([x, y], axis=1)


def to_local(poses: FloatArray, world_xy: FloatArray) -> FloatArray:
    """``pose ⊖ p``: world points (P, 2) → body frame (P, 2); poses (3,) or (P, 3)."""
    c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    dx = world_xy[:, 0] - poses[..., 0]
    dy = world_xy[:, 1] - poses[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)
