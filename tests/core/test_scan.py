"""Scan → base_link points → frame face points."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.core.synthetic_scans import cast, rectangle, synthetic_log
from wsr_gtsam.config import ScanConfig
from wsr_gtsam.core.scan import (
    LEFT,
    RIGHT,
    FrameTop,
    ScanPoints,
    extract_faces,
    frame_face_points,
    frame_face_points_reference,
    scan_points_base,
    scan_points_base_reference,
)
from wsr_gtsam.errors import EstimationError, InputError
from wsr_gtsam.records import Mount, Scan


def _scan(ranges: list[float], **kw: float) -> Scan:
    args = dict(
        stamp_ns=1_000,
        angle_min=-np.pi / 2,
        angle_increment=np.pi / 2,
        time_increment=0.01,
        scan_time=0.1,
        range_min=0.15,
        range_max=10.0,
    )
    args.update(kw)
    return Scan(ranges=np.array(ranges, dtype=np.float32), **args)  # type: ignore[arg-type]


def test_default_mount_puts_laser_x_along_base_y_and_laser_y_up() -> None:
    # rays at −90°, 0°, +90°: laser −y (down), +x (left), +y (up)
    pts = scan_points_base(_scan([1.0, 1.0, 1.0]), Mount())
    np.testing.assert_allclose(pts.xyz[0], [0, 0, 0.17 - 1.0], atol=1e-7)
    np.testing.assert_allclose(pts.xyz[1], [0, 1.0, 0.17], atol=1e-7)
    np.testing.assert_allclose(pts.xyz[2], [0, 0, 1.17], atol=1e-7)


def test_ray_stamps_follow_time_increment() -> None:
    pts = scan_points_base(_scan([1.0, 1.0, 1.0]), Mount())
    np.testing.assert_array_equal(pts.stamps_ns, [1_000, 1_000 + 10_000_000, 1_000 + 20_000_000])


def test_invalid_rays_are_dropped_and_counted_once_by_reason() -> None:
    scan = _scan(
        [np.nan, np.inf, 0.0, 0.1, 11.0, 1.0, -np.inf],
        angle_increment=0.1,
    )
    pts = scan_points_base(scan, Mount())
    assert pts.invalid == {"nan": 1, "inf": 2, "nonpositive": 1, "below_min": 1, "above_max": 1}
    assert pts.n_valid == 1 and pts.n_rays == 7
    assert pts.ray_index.tolist() == [5]


def test_non_finite_scan_parameter_is_an_input_error() -> None:
    with pytest.raises(InputError, match="angle_increment"):
        scan_points_base(_scan([1.0], angle_increment=float("nan")), Mount())


@settings(max_examples=40, deadline=None)
@given(
    tx=st.floats(-0.1, 0.1),
    ty=st.floats(-0.1, 0.1),
    tz=st.floats(0.05, 0.3),
    q=st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1),
    r=st.floats(0.2, 5.0),
    a=st.floats(-np.pi, np.pi),
)
def test_points_are_a_rigid_transform_of_the_laser_points(tx, ty, tz, q, r, a) -> None:  # type: ignore[no-untyped-def]
    mount = Mount(translation=(tx, ty, tz), rotation=q)
    pts = scan_points_base(_scan([r], angle_min=a, angle_increment=0.0), mount)
    # distance from the laser origin is the range; the rotation is proper
    assert np.linalg.norm(pts.xyz[0] - np.array([tx, ty, tz])) == pytest.approx(r, rel=1e-5)
    R = mount.matrix()
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def _points_from(xyz: np.ndarray, origin: tuple[float, float, float] | None = None):  # type: ignore[no-untyped-def]
    from wsr_gtsam.core.scan import ScanPoints

    n = len(xyz)
    return ScanPoints(
        xyz=np.asarray(xyz, float),
        stamps_ns=np.arange(n, dtype=np.int64),
        ray_index=np.arange(n, dtype=np.int64),
        scan_stamp_ns=0,
        n_rays=n,
        origin_m=None if origin is None else np.asarray(origin, float),
    )


def test_face_is_the_vertical_part_of_the_nearest_cluster() -> None:
    face = [[0, 0.15, z] for z in (0.005, 0.01, 0.015, 0.02, 0.025)]
    top = [[0, 0.15 + d, 0.03] for d in (0.001, 0.004, 0.01, 0.02, 0.03)]
    clutter = [[0, 2.0, 0.01], [0, 2.01, 0.02]]  # a room wall's foot, far away
    glass_below = [[0, 0.1, -0.02]]
    fp = frame_face_points(_points_from(face + top + clutter + glass_below), ScanConfig())
    assert len(fp) == 5
    np.testing.assert_allclose(fp.y, 0.15)
    assert set(fp.side.tolist()) == {LEFT}
    assert fp.face_y_m[LEFT] == pytest.approx(0.15)
    assert np.isnan(fp.face_y_m[RIGHT])


def test_both_sides_and_a_lone_noise_point_is_skipped() -> None:
    right = [[0, -0.2, z] for z in (0.005, 0.01, 0.015)]
    stray = [[0, -0.05, 0.01]]  # single point nearer than the frame
    left_far = [[0, 0.7, 0.01], [0, 0.7, 0.02]]  # the opposite frame
    fp = frame_face_points(_points_from(right + stray + left_far), ScanConfig())
    assert fp.face_y_m[RIGHT] == pytest.approx(0.2)
    assert fp.face_y_m[LEFT] == pytest.approx(0.7)
    # both faces are sparse: each one's highest point is taken as the frame's top
    assert len(fp) == 3
    assert not np.any(np.isclose(fp.y, -0.05))


def test_sparse_far_face_is_chosen_by_height_not_by_lateral() -> None:
    """A far face's few noisy rays: the mean is kept, not the inward-most (no bias)."""
    far = 1.0
    # ±25 mm of range noise: wider than cluster_gap_m, within the range-grown gap
    face = [[0, far - 0.025, 0.006], [0, far + 0.025, 0.014], [0, far, 0.022]]
    top = [[0, far + 0.02, 0.031]]  # the frame's top, just outward of the edge
    fp = frame_face_points(_points_from(face + top), ScanConfig())
    assert len(fp) == 3
    assert fp.face_y_m[LEFT] == pytest.approx(far)
    np.testing.assert_allclose(np.sort(fp.y), [far - 0.025, far, far + 0.025])


def test_a_frame_top_without_its_face_gives_no_face() -> None:
    """Near frame hidden by the body: the band holds only the frame's top, no face to take.

    In the drivers' lap test (0.15 m from the frame, 1.8° rays) the body hides the
    near face on every straight; taking a point of the top as the face put a dot
    1–5 cm outward of the edge and the window came out 1–1.5 cm long.
    """
    flat = [[0, 0.159, 0.030], [0, 0.171, 0.029], [0, 0.180, 0.032], [0, 0.188, 0.033]]
    # one point 6 mm under the highest, but within the margin of the top's median
    noisy = [[0, 0.158, 0.031], [0, 0.165, 0.034], [0, 0.183, 0.028], [0, 0.192, 0.031]]
    far = [[0, -0.30, 0.004], [0, -0.30, 0.015], [0, -0.327, 0.026]]  # the opposite face
    for top in (flat, noisy):
        for cfg in (ScanConfig(), ScanConfig(min_cluster_points=1)):
            points = _points_from(np.array(top + far))
            fp = frame_face_points(points, cfg)
            assert set(fp.side.tolist()) == {RIGHT}
            assert np.isnan(fp.face_y_m[LEFT])
            _assert_same_faces(fp, frame_face_points_reference(points, cfg))
    # a lone far ray is taken as that face when it lies below the frame's top as
    # learned from a dense face (it may be all a far face gives); without the top
    # it may be the top itself, up to a frame width outward: not taken
    one = _points_from(np.array([[0, 1.6, 0.018]]))
    cfg = ScanConfig(min_cluster_points=1)
    for top, want in ((0.03, 1.6), (float("nan"), float("nan")), (0.02, float("nan"))):
        lone = frame_face_points(one, cfg, top)
        _assert_same_faces(lone, frame_face_points_reference(one, cfg, top))
        assert lone.face_y_m[LEFT] == pytest.approx(want, nan_ok=True)


def test_synthetic_scans_give_face_points_on_the_true_face() -> None:
    corners = rectangle(0.9, 1.8)
    log = synthetic_log(corners, laps=1)
    faces, stats = extract_faces(log.scans[:30], log.mount, ScanConfig())
    assert stats.n_scans_with_face == 30
    # the first scans run along the bottom edge: its frame 0.15 m to the right, the
    # opposite (top) frame 1.65 m to the left when a ray happens to meet its 3 cm face
    for f in faces[:10]:
        assert f.face_y_m[RIGHT] == pytest.approx(0.15, abs=1e-6)
        left = f.face_y_m[LEFT]
        assert np.isnan(left) or left == pytest.approx(1.8 - 0.15, abs=1e-3)


def test_no_frame_in_any_scan_says_so() -> None:
    corners = rectangle(0.9, 1.8)
    log = synthetic_log(corners, laps=1)
    # scan the same poses against a window far too large for the frame band to be seen
    blank = [
        Scan(
            s.stamp_ns,
            s.angle_min,
            s.angle_increment,
            s.time_increment,
            s.scan_time,
            s.range_min,
            s.range_max,
            np.full_like(s.ranges, np.inf),
        )
        for s in log.scans[:50]
    ]
    with pytest.raises(EstimationError, match="0 of 50 scans saw the frame band"):
        extract_faces(blank, log.mount, ScanConfig())


def test_caster_hits_a_face_at_the_right_range() -> None:
    r = cast(
        np.array([[0.5, 0.5, 0.17]]),
        np.array([[0.0, -np.cos(np.pi / 4), -np.sin(np.pi / 4)]]),
        rectangle(1.0, 1.0),
    )
    # a 45° ray down towards the edge y = 0 meets the face at z = 0.17 − 0.5 < 0 → the floor
    assert r[0] == pytest.approx((0.17 + 0.01) * np.sqrt(2))


# --- the fast path equals the readable reference -------------------------------------

_range = st.one_of(
    st.floats(-1.0, 12.0),
    st.sampled_from([np.nan, np.inf, -np.inf, 0.0, 0.15, 10.0]),
)


@settings(max_examples=60, deadline=None)
@given(
    ranges=st.lists(_range, min_size=0, max_size=40),
    angle_min=st.floats(-np.pi, np.pi),
    angle_increment=st.floats(-0.2, 0.2),
    time_increment=st.floats(0.0, 1e-3),
    range_min=st.floats(-0.5, 1.0),
    t=st.tuples(*[st.floats(-0.2, 0.2)] * 3),
    q=st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1),
)
def test_scan_points_base_equals_reference(  # type: ignore[no-untyped-def]
    ranges, angle_min, angle_increment, time_increment, range_min, t, q
) -> None:
    scan = _scan(
        ranges,
        angle_min=angle_min,
        angle_increment=angle_increment,
        time_increment=time_increment,
        range_min=range_min,
    )
    mount = Mount(translation=t, rotation=q)
    ref, fast = scan_points_base_reference(scan, mount), scan_points_base(scan, mount)
    assert fast.invalid == ref.invalid
    assert sum(fast.invalid.values()) + fast.n_valid == fast.n_rays == len(ranges)
    np.testing.assert_array_equal(fast.ray_index, ref.ray_index)
    np.testing.assert_array_equal(fast.stamps_ns, ref.stamps_ns)
    assert fast.xyz.shape == ref.xyz.shape
    np.testing.assert_allclose(fast.xyz, ref.xyz, rtol=0, atol=1e-12)


_coord = st.floats(-0.6, 0.6)
_height = st.one_of(st.floats(-0.02, 0.08), st.sampled_from([0.003, 0.06, 0.03]))


@settings(max_examples=80, deadline=None)
@given(
    pts=st.lists(st.tuples(_coord, _height), min_size=0, max_size=40),
    snap=st.booleans(),
    min_points=st.integers(1, 3),
    origin=st.sampled_from([None, (0.0, 0.0, 0.17), (0.01, -0.02, 0.1)]),
    top=st.one_of(st.just(float("nan")), st.floats(0.0, 0.07)),
    bead=st.one_of(st.just(float("nan")), st.floats(-0.008, -0.001)),
    far=st.one_of(
        st.none(), st.dictionaries(st.sampled_from([LEFT, RIGHT]), st.floats(0.3, 0.65), max_size=2)
    ),
)
def test_frame_face_points_equals_reference(pts, snap, min_points, origin, top, bead, far) -> None:  # type: ignore[no-untyped-def]
    # snapped lateral values make ties, exact medians and equal-height points likely;
    # with the laser's origin the neighbour-ray rules run on whatever rays are adjacent
    xyz = [[0.0, round(y, 2) if snap else y, z] for y, z in pts]
    points = _points_from(np.array(xyz, dtype=float).reshape(-1, 3), origin)
    cfg = ScanConfig(min_cluster_points=min_points, sparse_face_points=8 if snap else 4)
    # far: the far faces learned across scans, what far points' rays are read at
    ref = frame_face_points_reference(points, cfg, top, bead, far)
    fast = frame_face_points(points, cfg, top, bead, far)
    _assert_same_faces(fast, ref)


def _assert_same_faces(fast, ref) -> None:  # type: ignore[no-untyped-def]
    np.testing.assert_array_equal(fast.xyz, ref.xyz)
    np.testing.assert_array_equal(fast.side, ref.side)
    np.testing.assert_array_equal(fast.stamps_ns, ref.stamps_ns)
    np.testing.assert_array_equal(fast.ray_index, ref.ray_index)
    assert fast.side.dtype == ref.side.dtype and fast.ray_index.dtype == ref.ray_index.dtype
    assert fast.n_band == ref.n_band
    np.testing.assert_array_equal(fast.sigma_m, ref.sigma_m)
    np.testing.assert_array_equal(fast.bias_m, ref.bias_m)
    assert fast.top_z_m == ref.top_z_m or (np.isnan(fast.top_z_m) and np.isnan(ref.top_z_m))
    assert fast.bead_samples_m == ref.bead_samples_m
    for side in (LEFT, RIGHT):
        a, b = fast.face_y_m[side], ref.face_y_m[side]
        assert a == b or (np.isnan(a) and np.isnan(b))


def test_fast_extraction_equals_reference_on_a_bundled_recording() -> None:
    from pathlib import Path

    from wsr_gtsam.io.log import LogReader

    path = Path(__file__).resolve().parents[2] / "recordings" / "paper_900x1800.mcap"
    with LogReader(path) as reader:
        scans = [r for r in reader.records() if isinstance(r, Scan)][::6]
        mount = reader.mount
    assert mount is not None and len(scans) > 200
    cfg = ScanConfig()
    n_faces = 0
    top = FrameTop()
    for scan in scans:
        ref_pts = scan_points_base_reference(scan, mount)
        pts = scan_points_base(scan, mount)
        np.testing.assert_allclose(pts.xyz, ref_pts.xyz, rtol=0, atol=1e-12)
        fast = frame_face_points(pts, cfg, top.value, top.bead_offset_m)
        ref = frame_face_points_reference(ref_pts, cfg, top.value, top.bead_offset_m)
        _assert_same_faces(fast, ref)
        top.update(fast)
        n_faces += len(fast)
    assert n_faces > 3 * len(scans)  # the recording's scans do see the frame


def _gasket_face(n_face: int) -> list[list[float]]:
    """A near face at |y| = 0.2 m (right side) with a gasket lip in the glass corner.

    ``n_face`` points on the face above the lip's 7 mm, two on the lip (inward by
    4 and 6 mm, below 8 mm) and the frame's top.
    """
    face = [[0, -0.2, 0.010 + 0.004 * k] for k in range(n_face)]
    lip = [[0, -0.194, 0.004], [0, -0.196, 0.0065]]
    top = [[0, -0.2 - d, 0.03] for d in (0.004, 0.01, 0.02, 0.03)] if n_face > 2 else []
    return face + lip + top


@pytest.mark.parametrize("n_face", [2, 4])  # sparse and dense near faces
def test_a_near_face_is_read_above_the_gasket_in_the_glass_corner(n_face: int) -> None:
    pts = _points_from(_gasket_face(n_face))
    top = 0.03  # the frame's top, as the dense faces of earlier scans showed it
    fp = frame_face_points(pts, ScanConfig(), top)
    ref = frame_face_points_reference(pts, ScanConfig(), top)
    np.testing.assert_array_equal(ref.xyz, fp.xyz)
    assert fp.face_y_m[RIGHT] == pytest.approx(0.2)
    np.testing.assert_allclose(np.abs(fp.y), 0.2)
    assert len(fp) == n_face


def test_a_plain_near_face_keeps_its_lowest_points() -> None:
    face = [[0, -0.2, z] for z in (0.004, 0.0065, 0.01, 0.014, 0.018)]
    top = [[0, -0.2 - d, 0.03] for d in (0.004, 0.01, 0.02, 0.03)]
    fp = frame_face_points(_points_from(face + top), ScanConfig())
    assert len(fp) == 5 and fp.face_y_m[RIGHT] == pytest.approx(0.2)


def _dark_near_face(*rows: tuple[float, float]) -> ScanPoints:
    """A sparse near face (right side): ``(|y|, z)`` of its one or two rays, m."""
    return _points_from(np.array([[0.0, -y, z] for y, z in rows], dtype=float))


def test_a_bead_learned_across_scans_reads_a_dark_near_face_past_it() -> None:
    """A dark frame gives the near face one or two rays a scan: one scan cannot tell a bead.

    Scans whose two rays straddle the bead zone (one on the face at 0.2 m, one
    on a gasket 5 mm inward) teach the bead; afterwards a scan with one ray
    above the zone is read from it alone, and a scan with only bead rays is
    moved out by the learned offset. Without the learned bead both stay inward.
    """
    cfg, top_z = ScanConfig(), 0.03  # the top as earlier dense faces showed it
    state = FrameTop(cfg)
    for _ in range(cfg.bead_learn_min_points):
        state.update(frame_face_points(_dark_near_face((0.2, 0.012), (0.195, 0.005)), cfg, top_z))
    bead = state.bead_offset_m
    assert bead == pytest.approx(-0.005)
    straddle = _dark_near_face((0.2, 0.013), (0.1955, 0.0055))
    only_bead = _dark_near_face((0.195, 0.005), (0.1955, 0.006))
    for pts in (straddle, only_bead):
        fast = frame_face_points(pts, cfg, top_z, bead)
        _assert_same_faces(fast, frame_face_points_reference(pts, cfg, top_z, bead))
        assert fast.face_y_m[RIGHT] == pytest.approx(0.2, abs=0.001)
        np.testing.assert_allclose(np.abs(fast.y), 0.2, atol=0.001)
        # without it: the bead rays are taken as the face, inward
        plain = frame_face_points(pts, cfg, top_z)
        assert plain.face_y_m[RIGHT] < 0.2 - 0.002


def test_a_low_face_with_a_round_top_edge_is_not_taken_for_a_bead() -> None:
    """A low dense face (11 mm) whose rays above the bead zone land on its rounded top edge.

    Those rays lie outward of the face, so its lower rays look inward of them;
    only the face ``near_edge_guard_m`` below the top may serve as the plain
    part a bead is measured from, and here there is none: no bead is learned,
    and the face stays where its lower rays are.
    """
    face = [[0.0, -0.2, 0.003 + 0.001 * k] for k in range(5)]
    edge = [[0.0, -0.2005 - 0.0005 * k, 0.0085 + 0.0005 * k] for k in range(5)]  # from 8.5 mm
    top = [[0.0, -0.2 - d, 0.011] for d in (0.005, 0.01, 0.02, 0.03)]
    pts = _points_from(np.array(face + edge + top, dtype=float))
    cfg = ScanConfig()
    state = FrameTop(cfg)
    for _ in range(2 * cfg.bead_learn_min_points):
        fp = frame_face_points(pts, cfg, float("nan"), state.bead_offset_m)
        _assert_same_faces(
            fp, frame_face_points_reference(pts, cfg, float("nan"), state.bead_offset_m)
        )
        state.update(fp)
    assert np.isnan(state.bead_offset_m)
    assert fp.face_y_m[RIGHT] == pytest.approx(0.2, abs=0.0003)


def test_a_learned_bead_does_not_move_a_dense_face_onto_the_top() -> None:
    """A learned bead reads a dense face above the bead zone only where a bead can be.

    The face's rays (0.185 m) are all low, and the points above the zone are
    the top's (15–45 mm outward): none of the low points lies within a bead's
    height inward of those, so they are a face, not a bead, and stay the face.
    """
    face = [[0.0, -0.185, 0.003 + 0.001 * k] for k in range(5)]
    top = [[0.0, -0.2 - 0.01 * k, 0.011 + 0.0005 * k] for k in range(4)]
    pts = _points_from(np.array(face + top, dtype=float))
    cfg, bead = ScanConfig(), -0.003
    fp = frame_face_points(pts, cfg, float("nan"), bead)
    _assert_same_faces(fp, frame_face_points_reference(pts, cfg, float("nan"), bead))
    assert fp.face_y_m[RIGHT] == pytest.approx(0.185, abs=0.0005)
