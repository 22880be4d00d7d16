"""Streams of one fixed layout read as columns: header stamps, quaternion norms, records.

A topic written by one node has every message of the same length with the same
frame names, so each field sits at the same offset in every payload. The reader
then takes the stamps and the checked quaternions of all its messages at once with
numpy (instead of unpacking each message in Python at the scan), and the decoded
records are built from those columns in blocks. Anything else — big-endian CDR,
varying lengths or frame names — returns None and is read message by message
(``ros_types``' direct decoders or the rosbags deserialiser); both give the same
records (tests/io/test_log_columns.py).

Offsets follow little-endian CDR as ``ros_types`` reads it: every primitive aligned
to its size counted from the end of the 4-byte encapsulation header, strings a
uint32 length (with the NUL) then the bytes. Internal to :mod:`wsr_gtsam.io.log`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from wsr_gtsam.io import ros_types as rt
from wsr_gtsam.records import Imu, Odometry, Record, TruePose

_NS = 1_000_000_000
BLOCK = 128  # records built per block as the merge reaches them (small: they stay in cache)


@dataclass
class Columns:
    """One stream's fields (N rows each), in the stream's message order.

    ``stamps_ns`` the header stamps; ``quat`` the orientation (x, y, z, w) whose norm
    the reader checks (absent where the message carries none: an IMU's covariance[0]
    of −1); ``values`` the record fields the decoder needs, one float64 column each.
    """

    kind: str  # "odometry" (odom, ground_truth) or "imu"
    stamps_ns: npt.NDArray[np.int64]
    quat: npt.NDArray[np.float64]  # (N, 4)
    has_quat: npt.NDArray[np.bool_]  # (N,)
    values: npt.NDArray[np.float64]  # (N, k): odometry x y v ω; imu gyro xyz, accel xyz

    def take(self, keep: npt.NDArray[np.bool_]) -> Columns:
        """The rows where ``keep`` is true."""
        return Columns(
            self.kind, self.stamps_ns[keep], self.quat[keep], self.has_quat[keep], self.values[keep]
        )

    def quaternion_norms(self) -> npt.NDArray[np.float64]:
        """‖q‖ per message in the order ``ros_types`` sums it (NaN for a non-finite q)."""
        q = self.quat
        n = np.sqrt(
            ((q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1]) + q[:, 2] * q[:, 2]) + q[:, 3] * q[:, 3]
        )
        return np.where(np.isfinite(q).all(axis=1), n, np.nan)

    def records(self, role: str, lo: int, hi: int) -> list[Record]:
        """The records of rows ``lo`` to ``hi`` (as the direct decoders make them)."""
        # one flat list per column: a list per row would be a container per message
        t = self.stamps_ns[lo:hi].tolist()
        v = [self.values[lo:hi, j].tolist() for j in range(self.values.shape[1])]
        if self.kind == "imu":
            return [
                Imu(s, (gx, gy, gz), (ax, ay, az))
                for s, gx, gy, gz, ax, ay, az in zip(t, *v, strict=True)
            ]
        yaw = rt.quaternion_yaw
        q = [self.quat[lo:hi, j].tolist() for j in range(4)]
        th = [yaw(qx, qy, qz, qw) for qx, qy, qz, qw in zip(*q, strict=True)]
        if role == "ground_truth":
            return [TruePose(s, x, y, a) for s, x, y, a in zip(t, v[0], v[1], th, strict=True)]
        return [
            Odometry(s, x, y, a, vv, w)
            for s, x, y, a, vv, w in zip(t, v[0], v[1], th, v[2], v[3], strict=True)
        ]


def _rows(raws: Sequence[memoryview | bytes]) -> npt.NDArray[np.uint8] | None:
    """The payloads as the rows of one (N, L) byte array: all little-endian CDR, one length."""
    n = len(raws)
    if n == 0:
        return None
    size = len(raws[0])
    if size < 16 or any(len(r) != size for r in raws):
        return None
    a = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(n, size)
    if not (np.all(a[:, 0] == 0) and np.all(a[:, 1] == 1)):
        return None
    return a


def _col(a: npt.NDArray[np.uint8], at: int, dtype: str, k: int = 1) -> npt.NDArray[np.generic]:
    """``k`` values of ``dtype`` from byte ``at`` of every row: (N, k)."""
    width = np.dtype(dtype).itemsize
    return np.ascontiguousarray(a[:, at : at + width * k]).view(dtype).reshape(len(a), k)


def _same_u32(a: npt.NDArray[np.uint8], at: int) -> int | None:
    """The uint32 at byte ``at`` when every row holds the same one (a string length)."""
    if at + 4 > a.shape[1]:
        return None
    v = _col(a, at, "<u4")[:, 0]
    return int(v[0]) if np.all(v == v[0]) else None


def _fits(size: int, end: int) -> bool:
    """The rosbags rule ``ros_types`` applies: at most 3 bytes of padding after the end."""
    return end <= size <= end + 3


def _stamps(a: npt.NDArray[np.uint8]) -> npt.NDArray[np.int64]:
    sec = _col(a, 4, "<i4")[:, 0].astype(np.int64)
    return sec * _NS + _col(a, 8, "<u4")[:, 0].astype(np.int64)


def columns(role: str, msgtype: str, raws: Sequence[memoryview | bytes]) -> Columns | None:
    """The columns of an odometry, ground-truth or IMU stream of one layout, else None."""
    kind = {
        (rt.ODOMETRY, "odom"): "odometry",
        (rt.ODOMETRY, "ground_truth"): "odometry",
        (rt.IMU, "imu"): "imu",
    }.get((msgtype, role))
    if kind is None:
        return None
    a = _rows(raws)
    if a is None:
        return None
    size = a.shape[1]
    n_frame = _same_u32(a, 12)
    if n_frame is None:
        return None
    pos = 16 + n_frame  # after the header's frame_id
    if kind == "imu":
        pos = rt._align(pos, 8)
        gyro = pos + 32 + 72  # after orientation (4 d) and its covariance (9 d)
        acc = gyro + 24 + 72
        if not _fits(size, acc + 24 + 72):
            return None
        quat = _col(a, pos, "<f8", 4).astype(np.float64)
        cov0 = _col(a, pos + 32, "<f8")[:, 0]
        values = np.hstack([_col(a, gyro, "<f8", 3), _col(a, acc, "<f8", 3)]).astype(np.float64)
        return Columns(kind, _stamps(a), quat, cov0 != -1.0, values)
    at = rt._align(pos, 4)
    n_child = _same_u32(a, at)
    if n_child is None:
        return None
    pose = rt._align(at + 4 + n_child, 8)
    tw = pose + 56 + 36 * 8  # after the pose covariance: twist linear, angular
    if not _fits(size, tw + 48 + 36 * 8):
        return None
    p = _col(a, pose, "<f8", 7).astype(np.float64)
    t = _col(a, tw, "<f8", 6).astype(np.float64)
    values = np.column_stack([p[:, 0], p[:, 1], t[:, 0], t[:, 5]])
    return Columns(kind, _stamps(a), np.ascontiguousarray(p[:, 3:7]), np.ones(len(a), bool), values)
