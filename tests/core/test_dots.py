"""Frame dots: pose interpolation at ray instants, keyframe anchoring, rigid placement."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.core.synthetic_scans import _dist_to_outline, l_shape, rectangle, synthetic_log
from wsr_gtsam.config import ScanConfig
from wsr_gtsam.core.dots import (
    FrameDots,
    anchor_dots,
    interpolate_poses,
    near_side_mask,
    place,
)
from wsr_gtsam.core.geometry import compose_points
from wsr_gtsam.core.scan import FacePoints, extract_faces
from wsr_gtsam.errors import EstimationError, InputError
from wsr_gtsam.records import Mount


def test_interpolation_is_linear_and_wraps_heading() -> None:
    st_ns = np.array([0, 1_000_000_000])
    poses = np.array([[0.0, 0.0, np.pi - 0.1], [1.0, 2.0, -np.pi + 0.1]])
    out = interpolate_poses(st_ns, poses, [500_000_000])
    np.testing.assert_allclose(out[0, :2], [0.5, 1.0])
    # halfway across the ±π seam, not through 0
    assert abs(abs(out[0, 2]) - np.pi) < 1e-9


def test_backwards_stamps_are_rejected() -> None:
    with pytest.raises(InputError, match="goes backwards"):
        interpolate_poses([0, 2, 1], np.zeros((3, 3)), [1])


def _one_face(stamp: int, xy: tuple[float, float]) -> FacePoints:
    return FacePoints(
        xyz=np.array([[xy[0], xy[1], 0.01]]),
        side=np.array([1 if xy[1] > 0 else -1], dtype=np.int8),
        stamps_ns=np.array([stamp]),
        ray_index=np.array([0]),
        scan_stamp_ns=stamp,
        n_band=1,
    )


@settings(max_examples=40, deadline=None)
@given(
    dx=st.floats(-1, 1),
    dy=st.floats(-1, 1),
    dth=st.floats(-np.pi, np.pi),
    t=st.integers(0, 10**9),
)
def test_dots_move_rigidly_with_their_keyframe(dx: float, dy: float, dth: float, t: int) -> None:
    src_t = np.array([0, 10**9])
    src = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.8]])
    faces = [_one_face(t, (0.02, 0.15))]
    dots = anchor_dots(faces, src_t, src, src_t)
    world = place(dots, interpolate_poses(src_t, src, src_t))
    expect = compose_points(interpolate_poses(src_t, src, [t]), np.array([[0.02, 0.15]]))
    np.testing.assert_allclose(world, expect, atol=1e-9)
    # move the keyframe: the dot's position in that keyframe's frame is unchanged
    kf = interpolate_poses(src_t, src, src_t)
    moved = kf.copy()
    moved[dots.keyframe[0]] += [dx, dy, dth]
    w2 = place(dots, moved)
    back = w2 - moved[dots.keyframe, :2]
    c, s = np.cos(moved[dots.keyframe[0], 2]), np.sin(moved[dots.keyframe[0], 2])
    local = np.array([c * back[0, 0] + s * back[0, 1], -s * back[0, 0] + c * back[0, 1]])
    np.testing.assert_allclose(local, dots.offset[0], atol=1e-9)


def test_keyframe_is_the_nearest_earlier_one() -> None:
    src_t = np.array([0, 3 * 10**9])
    src = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    faces = [_one_face(t, (0.0, 0.15)) for t in (0, 999_999_999, 10**9, 2_500_000_000)]
    dots = anchor_dots(faces, src_t, src, [0, 10**9, 2 * 10**9])
    assert dots.keyframe.tolist() == [0, 0, 1, 2]


def test_rays_outside_the_pose_span_are_dropped_and_all_outside_is_an_error() -> None:
    src_t = np.array([10, 20])
    src = np.zeros((2, 3))
    dots = anchor_dots([_one_face(5, (0, 0.1)), _one_face(15, (0, 0.1))], src_t, src, src_t)
    assert len(dots) == 1 and dots.stamps_ns.tolist() == [15]
    with pytest.raises(EstimationError, match="outside the poses' time span"):
        anchor_dots([_one_face(50, (0, 0.1))], src_t, src, src_t)


def test_place_rejects_missing_keyframes() -> None:
    dots = anchor_dots([_one_face(15, (0, 0.1))], [10, 20], np.zeros((2, 3)), [10, 15])
    with pytest.raises(InputError, match="keyframe 1"):
        place(dots, np.zeros((1, 3)))


@pytest.mark.parametrize(
    ("corners", "mount", "direction"),
    [
        (rectangle(0.9, 1.8), Mount(), "ccw"),
        (l_shape(), Mount(translation=(0.04, 0.02, 0.15)), "cw"),
    ],
)
def test_true_poses_place_every_dot_on_the_outline(corners, mount, direction) -> None:  # type: ignore[no-untyped-def]
    log = synthetic_log(corners, mount=mount, direction=direction)
    faces, _ = extract_faces(log.scans, log.mount, ScanConfig())
    kst = log.pose_stamps_ns[::25]
    dots = anchor_dots(faces, log.pose_stamps_ns, log.poses, kst)
    xy = place(dots, interpolate_poses(log.pose_stamps_ns, log.poses, kst))
    assert np.max(_dist_to_outline(xy, corners)) < 1e-6
    near = near_side_mask(dots)
    # the followed frame is on the right for ccw laps, on the left for cw laps
    expect_side = -1 if direction == "ccw" else 1
    assert np.mean(dots.side[near] == expect_side) > 0.95
    assert np.median(dots.lateral_m[near]) == pytest.approx(0.15, abs=1e-6)


def test_dots_anchored_scan_by_scan_concatenate_to_the_dots_anchored_at_once() -> None:
    src_t = np.array([0, 10**9, 2 * 10**9])
    src = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.8], [1.5, 1.5, 1.6]])
    faces = [
        _one_face(t, (0.02, 0.15 * (-1) ** i)) for i, t in enumerate(range(0, 2 * 10**9, 3 * 10**8))
    ]
    whole = anchor_dots(faces, src_t, src, src_t)
    parts = FrameDots.concatenate([anchor_dots([f], src_t, src, src_t) for f in faces])
    for name in ("keyframe", "offset", "side", "stamps_ns", "ray_index", "lateral_m"):
        np.testing.assert_array_equal(getattr(parts, name), getattr(whole, name))
