"""Planar geometry: wrapping, pose composition against GTSAM's Pose2, point placement."""

from __future__ import annotations

import gtsam
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from wsr_gtsam.core.geometry import (
    compose,
    compose_points,
    relative_pose,
    rot,
    to_local,
    wrap,
    wrap_angle,
)

angles = st.floats(-50.0, 50.0, allow_nan=False)
coords = st.floats(-5.0, 5.0, allow_nan=False)
poses = st.tuples(coords, coords, angles).map(np.array)


@given(angles)
def test_wrap_range_and_equivalence(a: float) -> None:
    w = wrap(a)
    assert -np.pi < w <= np.pi
    assert np.isclose(np.cos(w), np.cos(a)) and np.isclose(np.sin(w), np.sin(a), atol=1e-9)
    assert abs(wrap_angle(a) - w) < 1e-12


def test_wrap_boundaries() -> None:
    assert wrap(np.pi) == np.pi
    assert wrap(-np.pi) == np.pi
    assert np.allclose(wrap_angle(np.array([3 * np.pi, -3 * np.pi, 0.0])), [np.pi, np.pi, 0.0])
    assert isinstance(wrap_angle(7.0), float)


@settings(max_examples=50)
@given(poses, poses)
def test_relative_pose_is_pose2_between_and_compose_inverts_it(a, b) -> None:
    d = relative_pose(a, b)
    g = gtsam.Pose2(*a).between(gtsam.Pose2(*b))
    assert np.allclose(d, [g.x(), g.y(), g.theta()], atol=1e-9)
    back = compose(a, d)
    assert np.allclose(back[:2], b[:2], atol=1e-9)
    assert abs(wrap(back[2] - b[2])) < 1e-9


@settings(max_examples=30)
@given(poses)
def test_compose_points_is_pose2_transform_from_and_to_local_inverts_it(p) -> None:
    pts = np.array([[0.3, -0.2], [1.5, 0.7], [-0.4, 0.0]])
    world = compose_points(p, pts)
    g = gtsam.Pose2(*p)
    expect = np.array([g.transformFrom(gtsam.Point2(*q)) for q in pts])
    assert np.allclose(world, expect, atol=1e-9)
    assert np.allclose(to_local(p, world), pts, atol=1e-9)
    # one pose per point gives the same as the broadcast pose
    assert np.allclose(compose_points(np.tile(p, (3, 1)), pts), world, atol=1e-12)
    assert np.allclose(rot(p[2]) @ pts[1] + p[:2], world[1], atol=1e-9)
