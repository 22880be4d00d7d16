"""One-layout streams read as columns give the records and checks of the per-message path."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from wsr_gtsam.io import ros_types as rt
from wsr_gtsam.io.log.columns import columns

_f = st.floats(-1e3, 1e3, allow_nan=False)
_q = st.tuples(_f, _f, _f, _f) | st.just((0.0, 0.0, math.nan, 1.0))


def _odometry(
    stamp: int, p: tuple[float, ...], q: tuple[float, ...], frame: str, child: str
) -> bytes:
    msg = rt.odometry_msg(stamp, p[0], p[1], 0.0, p[2], p[3], frame_id=frame, child_frame_id=child)
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = q
    return bytes(rt.serialize(msg, rt.ODOMETRY))


def _imu(stamp: int, g: tuple[float, ...], q: tuple[float, ...], cov0: float, frame: str) -> bytes:
    from wsr_gtsam.records import Imu

    msg = rt.imu_msg(Imu(stamp, (g[0], g[1], g[2]), (g[3], g[4], g[5])), frame)
    o = msg.orientation
    o.x, o.y, o.z, o.w = q
    msg.orientation_covariance[0] = cov0
    return bytes(rt.serialize(msg, rt.IMU))


def _reprs(records: list[Any]) -> list[str]:
    """Records compared by repr: exact floats, NaN equal to NaN (a NaN quaternion's yaw)."""
    return [repr(r) for r in records]


def _norm(q: tuple[float, ...]) -> float:
    """The reader's per-message norm (``LogReader._quaternion_norm``)."""
    return math.sqrt(sum(v * v for v in q)) if all(math.isfinite(v) for v in q) else math.nan


_stamp = st.integers(0, 2**31 - 1).map(lambda s: s * 1_000_000_000 + 123)


@settings(max_examples=40, deadline=None)
@given(
    rows=st.lists(st.tuples(_stamp, st.tuples(_f, _f, _f, _f), _q), min_size=1, max_size=20),
    frame=st.sampled_from(["odom", "map", "o"]),
    child=st.sampled_from(["base_link", "b", ""]),
    role=st.sampled_from(["odom", "ground_truth"]),
)
def test_odometry_columns_equal_the_direct_decoder(
    rows: list[tuple[int, tuple[float, ...], tuple[float, ...]]], frame: str, child: str, role: str
) -> None:
    raws = [_odometry(t, p, q, frame, child) for t, p, q in rows]
    cols = columns(role, rt.ODOMETRY, raws)
    assert cols is not None
    dec = rt.fast_decoder(rt.ODOMETRY, role)
    assert dec is not None
    assert _reprs(cols.records(role, 0, len(raws))) == _reprs([dec(r, 0) for r in raws])
    assert cols.stamps_ns.tolist() == [rt.header_stamp_ns(r) for r in raws]
    want = [_norm(rt.odometry_quaternion(r)) for r in raws]
    np.testing.assert_array_equal(cols.quaternion_norms(), want)  # NaN where NaN, else equal
    # blocks: any slice gives the same records as the whole
    k = len(raws) // 2
    whole = cols.records(role, 0, k) + cols.records(role, k, len(raws))
    assert _reprs(whole) == _reprs([dec(r, 0) for r in raws])


@settings(max_examples=40, deadline=None)
@given(
    rows=st.lists(
        st.tuples(_stamp, st.tuples(_f, _f, _f, _f, _f, _f), _q, st.sampled_from([-1.0, 0.0, 0.5])),
        min_size=1,
        max_size=20,
    ),
    frame=st.sampled_from(["imu_link", "base_link", ""]),
)
def test_imu_columns_equal_the_direct_decoder(
    rows: list[tuple[int, tuple[float, ...], tuple[float, ...], float]], frame: str
) -> None:
    raws = [_imu(t, g, q, c, frame) for t, g, q, c in rows]
    cols = columns("imu", rt.IMU, raws)
    assert cols is not None
    dec = rt.fast_decoder(rt.IMU, "imu")
    assert dec is not None
    assert _reprs(cols.records("imu", 0, len(raws))) == _reprs([dec(r, 0) for r in raws])
    checked = [rt.imu_orientation(r)[1] != -1.0 for r in raws]
    assert cols.has_quat.tolist() == checked
    want = [_norm(rt.imu_orientation(r)[0]) for r in raws]
    np.testing.assert_array_equal(cols.quaternion_norms(), want)


def test_mixed_layouts_and_big_endian_are_left_to_the_per_message_path() -> None:
    q = (0.0, 0.0, 0.0, 1.0)
    a = _odometry(1, (1.0, 2.0, 0.1, 0.2), q, "odom", "base_link")
    b = _odometry(2, (1.0, 2.0, 0.1, 0.2), q, "odom", "base")  # another child frame length
    assert columns("odom", rt.ODOMETRY, [a, a]) is not None
    assert columns("odom", rt.ODOMETRY, [a, b]) is None
    # other frame names of the same total length: the offsets differ
    c = _odometry(3, (1.0, 2.0, 0.1, 0.2), q, "odom1", "base_lin")
    assert columns("odom", rt.ODOMETRY, [a, c]) is None
    big = bytes([0, 0]) + a[2:]  # the big-endian encapsulation id
    assert columns("odom", rt.ODOMETRY, [a, big]) is None
    assert columns("odom", rt.ODOMETRY, []) is None
    assert columns("scan", rt.LASER_SCAN, [a]) is None
    assert columns("odom", rt.ODOMETRY, [a + b"\0" * 8]) is None  # padded past 3 bytes
