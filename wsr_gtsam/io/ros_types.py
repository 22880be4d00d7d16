"""Conversion between the typed records and ROS 2 message objects (rosbags types).

No file I/O here: :mod:`wsr_gtsam.io.log` moves the bytes. Message classes and
CDR (de)serialisation come from the ``rosbags`` type store for ROS 2 Humble
(the messages used here are identical in Jazzy). Stamps are integer ns;
poses in ``odom``; REP-103 axes.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable, Mapping, Sequence
from functools import lru_cache
from typing import Any

import numpy as np
import numpy.typing as npt
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from wsr_gtsam.errors import LogError
from wsr_gtsam.records import Command, Imu, Mount, Odometry, Record, Scan, TruePose

TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
IMU = "sensor_msgs/msg/Imu"
LASER_SCAN = "sensor_msgs/msg/LaserScan"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
PATH = "nav_msgs/msg/Path"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
POLYGON_STAMPED = "geometry_msgs/msg/PolygonStamped"

# Types whose CDR payload starts with std_msgs/Header: the stamp sits at a fixed
# offset, so the reader can sort without decoding (see ``header_stamp_ns``).
HEADER_TYPES = frozenset({TWIST_STAMPED, ODOMETRY, IMU, LASER_SCAN, PATH, POINT_CLOUD2})

_STAMP_LE = struct.Struct("<iI")
_STAMP_BE = struct.Struct(">iI")
_ZERO36 = np.zeros(36, dtype=np.float64)
_ZERO9 = np.zeros(9, dtype=np.float64)
_NO_ORIENTATION = np.array([-1.0, 0, 0, 0, 0, 0, 0, 0, 0])  # REP-145: orientation unknown
_NS = 1_000_000_000


@lru_cache(maxsize=1)
def _base_store() -> Typestore:
    return get_typestore(Stores.ROS2_HUMBLE)


def typestore() -> Typestore:
    """The shared type store (ROS 2 Humble definitions plus any registered from logs)."""
    return _base_store()


def ensure_type(name: str, schema_text: str | None) -> bool:
    """Make ``name`` known to the type store, registering it from a ros2msg schema if needed.

    Returns False when the type is unknown and the schema cannot define it.
    """
    store = typestore()
    if name in store.types:
        return True
    if not schema_text:
        return False
    try:
        store.register(get_types_from_msg(schema_text, name))
    except Exception:
        return False
    return name in store.types


def msgdef_text(name: str) -> str:
    """ros2msg schema text of a type (the concatenated form ``ros2 bag`` writes)."""
    return typestore().generate_msgdef(name, ros_version=2)[0]


def serialize(msg: object, msgtype: str) -> bytes:
    """CDR (little-endian) bytes of a message object."""
    return bytes(typestore().serialize_cdr(msg, msgtype))


def deserialize(raw: bytes | memoryview, msgtype: str) -> Any:
    """Message object from CDR bytes."""
    return typestore().deserialize_cdr(raw, msgtype)


def header_stamp_ns(raw: bytes | memoryview) -> int:
    """Header stamp (ns) of a CDR message whose first field is std_msgs/Header."""
    fmt = _STAMP_LE if raw[1] else _STAMP_BE
    sec, nsec = fmt.unpack_from(raw, 4)
    return sec * _NS + nsec


# --- small helpers -------------------------------------------------------------------


def _t() -> Mapping[str, Any]:
    return typestore().types


def _time(stamp_ns: int) -> Any:
    if stamp_ns < 0:
        raise LogError(f"stamp {stamp_ns} ns is negative: ROS time starts at 0")
    sec, nsec = divmod(int(stamp_ns), _NS)
    if sec >= 2**31:
        raise LogError(f"stamp {stamp_ns} ns does not fit a ROS 2 time (int32 seconds)")
    return _t()["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def header(stamp_ns: int, frame_id: str) -> Any:
    """std_msgs/Header for a stamp (ns) and frame."""
    return _t()["std_msgs/msg/Header"](stamp=_time(stamp_ns), frame_id=frame_id)


def _stamp(h: Any) -> int:
    return int(h.stamp.sec) * _NS + int(h.stamp.nanosec)


def yaw_quaternion(theta: float) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of a rotation by ``theta`` rad about z."""
    return (0.0, 0.0, math.sin(theta / 2.0), math.cos(theta / 2.0))


def quaternion_yaw(x: float, y: float, z: float, w: float) -> float:
    """Yaw (rad, about z, wrapped to (−π, π]) of a quaternion (x, y, z, w)."""
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return math.pi if yaw == -math.pi else yaw


def _vec3(x: float, y: float, z: float) -> Any:
    return _t()["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))


def _pose(x: float, y: float, theta: float) -> Any:
    T = _t()
    qx, qy, qz, qw = yaw_quaternion(theta)
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
    )


# --- records → messages ---------------------------------------------------------------


def twist_msg(cmd: Command) -> Any:
    """geometry_msgs/Twist of a command (no stamp: the log time carries it)."""
    return _t()[TWIST](linear=_vec3(cmd.v, 0, 0), angular=_vec3(0, 0, cmd.omega))


def twist_stamped_msg(cmd: Command, frame_id: str = "base_link") -> Any:
    """geometry_msgs/TwistStamped of a command."""
    return _t()[TWIST_STAMPED](header=header(cmd.stamp_ns, frame_id), twist=twist_msg(cmd))


def odometry_msg(
    stamp_ns: int,
    x: float,
    y: float,
    theta: float,
    v: float = 0.0,
    omega: float = 0.0,
    *,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
) -> Any:
    """nav_msgs/Odometry: planar pose in ``frame_id``, body twist in ``child_frame_id``."""
    T = _t()
    return T[ODOMETRY](
        header=header(stamp_ns, frame_id),
        child_frame_id=child_frame_id,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=_pose(x, y, theta), covariance=_ZERO36.copy()
        ),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T[TWIST](linear=_vec3(v, 0, 0), angular=_vec3(0, 0, omega)),
            covariance=_ZERO36.copy(),
        ),
    )


def imu_msg(imu: Imu, frame_id: str = "base_link") -> Any:
    """sensor_msgs/Imu with gyro and accelerometer; orientation marked unknown (cov[0] = −1)."""
    T = _t()
    return T[IMU](
        header=header(imu.stamp_ns, frame_id),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=_NO_ORIENTATION.copy(),
        angular_velocity=_vec3(*imu.gyro),
        angular_velocity_covariance=_ZERO9.copy(),
        linear_acceleration=_vec3(*imu.accel),
        linear_acceleration_covariance=_ZERO9.copy(),
    )


def scan_msg(scan: Scan, frame_id: str = "laser") -> Any:
    """sensor_msgs/LaserScan of a scan; ``angle_max`` is the angle of the last ray."""
    n = len(scan.ranges)
    intensities = (
        np.zeros(0, np.float32)
        if scan.intensities is None
        else np.ascontiguousarray(scan.intensities, dtype=np.float32)
    )
    return _t()[LASER_SCAN](
        header=header(scan.stamp_ns, frame_id),
        angle_min=float(scan.angle_min),
        angle_max=float(scan.angle_min + scan.angle_increment * max(n - 1, 0)),
        angle_increment=float(scan.angle_increment),
        time_increment=float(scan.time_increment),
        scan_time=float(scan.scan_time),
        range_min=float(scan.range_min),
        range_max=float(scan.range_max),
        ranges=np.ascontiguousarray(scan.ranges, dtype=np.float32),
        intensities=intensities,
    )


def tf_static_msg(mount: Mount, stamp_ns: int = 0) -> Any:
    """tf2_msgs/TFMessage holding the one transform ``mount.parent → mount.child``."""
    T = _t()
    tf = T["geometry_msgs/msg/TransformStamped"](
        header=header(stamp_ns, mount.parent),
        child_frame_id=mount.child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=_vec3(*mount.translation),
            rotation=T["geometry_msgs/msg/Quaternion"](
                x=float(mount.rotation[0]),
                y=float(mount.rotation[1]),
                z=float(mount.rotation[2]),
                w=float(mount.rotation[3]),
            ),
        ),
    )
    return T[TF_MESSAGE](transforms=[tf])


def path_msg(
    stamp_ns: int,
    poses: npt.ArrayLike,
    *,
    stamps_ns: Sequence[int] | None = None,
    frame_id: str = "odom",
) -> Any:
    """nav_msgs/Path of planar poses: ``poses`` (N, 3) = (x m, y m, θ rad) in ``frame_id``.

    Each pose is stamped with ``stamps_ns[i]`` if given, else with ``stamp_ns``.
    """
    P = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    if stamps_ns is not None and len(stamps_ns) != len(P):
        raise LogError(f"path_msg: {len(stamps_ns)} stamps for {len(P)} poses")
    T = _t()
    items = [
        T["geometry_msgs/msg/PoseStamped"](
            header=header(stamp_ns if stamps_ns is None else int(stamps_ns[i]), frame_id),
            pose=_pose(*P[i]),
        )
        for i in range(len(P))
    ]
    return T[PATH](header=header(stamp_ns, frame_id), poses=items)


def pointcloud_msg(stamp_ns: int, xyz: npt.ArrayLike, *, frame_id: str = "odom") -> Any:
    """sensor_msgs/PointCloud2 of points ``xyz`` (N, 3) m in ``frame_id``: float32 x, y, z."""
    P = np.ascontiguousarray(np.asarray(xyz, dtype=np.float32).reshape(-1, 3))
    T = _t()
    Field = T["sensor_msgs/msg/PointField"]
    fields = [Field(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
    return T[POINT_CLOUD2](
        header=header(stamp_ns, frame_id),
        height=1,
        width=len(P),
        fields=fields,
        is_bigendian=False,
        point_step=12,
        row_step=12 * len(P),
        data=P.view(np.uint8).reshape(-1).copy(),
        is_dense=bool(np.isfinite(P).all()),
    )


def polygon_msg(stamp_ns: int, corners: npt.ArrayLike, *, frame_id: str = "odom") -> Any:
    """geometry_msgs/PolygonStamped of planar corners (M, 2) m in ``frame_id`` (z = 0)."""
    C = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    T = _t()
    pts = [T["geometry_msgs/msg/Point32"](x=float(x), y=float(y), z=0.0) for x, y in C]
    return T[POLYGON_STAMPED](
        header=header(stamp_ns, frame_id), polygon=T["geometry_msgs/msg/Polygon"](points=pts)
    )


def pointcloud_xyz(msg: Any) -> npt.NDArray[np.float32]:
    """(N, 3) float32 points of a PointCloud2 with float32 x, y, z fields (any point_step)."""
    offs = {f.name: int(f.offset) for f in msg.fields if int(f.datatype) == 7}
    if not {"x", "y", "z"} <= offs.keys():
        raise LogError("PointCloud2 has no float32 x, y, z fields")
    n = int(msg.width) * int(msg.height)
    dt = np.dtype(
        {
            "names": ["x", "y", "z"],
            "formats": ["<f4" if not msg.is_bigendian else ">f4"] * 3,
            "offsets": [offs["x"], offs["y"], offs["z"]],
            "itemsize": int(msg.point_step),
        }
    )
    rec = np.frombuffer(np.asarray(msg.data, dtype=np.uint8).tobytes(), dtype=dt, count=n)
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)


# --- messages → records ---------------------------------------------------------------


def command_from_twist(msg: Any, stamp_ns: int) -> Command:
    """Command from a Twist (stamp supplied by the caller: the log time)."""
    return Command(stamp_ns=stamp_ns, v=float(msg.linear.x), omega=float(msg.angular.z))


def command_from_twist_stamped(msg: Any) -> Command:
    """Command from a TwistStamped (its header stamp)."""
    return command_from_twist(msg.twist, _stamp(msg.header))


def odometry_from_msg(msg: Any) -> Odometry:
    """Odometry record: pose (x, y, yaw from the quaternion) and body twist (v, ω)."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    tw = msg.twist.twist
    return Odometry(
        stamp_ns=_stamp(msg.header),
        x=float(p.x),
        y=float(p.y),
        theta=quaternion_yaw(q.x, q.y, q.z, q.w),
        v=float(tw.linear.x),
        omega=float(tw.angular.z),
    )


def true_pose_from_msg(msg: Any) -> TruePose:
    """TruePose from a ground-truth Odometry message."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    return TruePose(
        stamp_ns=_stamp(msg.header),
        x=float(p.x),
        y=float(p.y),
        theta=quaternion_yaw(q.x, q.y, q.z, q.w),
    )


def imu_from_msg(msg: Any) -> Imu:
    """Imu record: angular velocity (rad/s) and linear acceleration (m/s²)."""
    g, a = msg.angular_velocity, msg.linear_acceleration
    return Imu(
        stamp_ns=_stamp(msg.header),
        gyro=(float(g.x), float(g.y), float(g.z)),
        accel=(float(a.x), float(a.y), float(a.z)),
    )


def scan_from_msg(msg: Any) -> Scan:
    """Scan record; ranges copied out of the message buffer (float32), empty intensities → None."""
    inten = msg.intensities
    return Scan(
        stamp_ns=_stamp(msg.header),
        angle_min=float(msg.angle_min),
        angle_increment=float(msg.angle_increment),
        time_increment=float(msg.time_increment),
        scan_time=float(msg.scan_time),
        range_min=float(msg.range_min),
        range_max=float(msg.range_max),
        ranges=np.array(msg.ranges, dtype=np.float32),
        intensities=np.array(inten, dtype=np.float32) if len(inten) else None,
    )


# --- tf chains ------------------------------------------------------------------------

Transform = tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]  # (quaternion xyzw, t)


def _qmul(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def _qrot(q: npt.NDArray[np.float64], v: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    qv = np.array([v[0], v[1], v[2], 0.0])
    conj = np.array([-q[0], -q[1], -q[2], q[3]])
    return _qmul(_qmul(q, qv), conj)[:3]


def _compose(a: Transform, b: Transform) -> Transform:
    # T_ac = T_ab ∘ T_bc: rotate b's translation into a, then offset.
    return _qmul(a[0], b[0]), _qrot(a[0], b[1]) + a[1]


def _invert(a: Transform) -> Transform:
    conj = np.array([-a[0][0], -a[0][1], -a[0][2], a[0][3]])
    return conj, -_qrot(conj, a[1])


def transforms_from_tf(
    msgs: Iterable[Any], tolerance: float = 1e-3
) -> dict[str, tuple[str, Transform]]:
    """child frame → (parent frame, transform parent→child) from TFMessages; later wins.

    A rotation whose norm is off 1 by more than ``tolerance`` is an error: normalising
    it would silently turn a damaged mount into a wrong one.
    """
    out: dict[str, tuple[str, Transform]] = {}
    for msg in msgs:
        for tf in msg.transforms:
            r, t = tf.transform.rotation, tf.transform.translation
            q = np.array([r.x, r.y, r.z, r.w], dtype=np.float64)
            norm = float(np.linalg.norm(q))
            if not math.isfinite(norm) or not abs(norm - 1.0) <= tolerance:
                raise LogError(
                    f"tf {tf.header.frame_id} → {tf.child_frame_id} at stamp"
                    f" {_stamp(tf.header)} ns: rotation quaternion has norm {norm:.6g}"
                    f" (must be 1 within {tolerance:g})"
                )
            out[str(tf.child_frame_id).lstrip("/")] = (
                str(tf.header.frame_id).lstrip("/"),
                (q / norm, np.array([t.x, t.y, t.z], dtype=np.float64)),
            )
    return out


def _to_root(tree: Mapping[str, tuple[str, Transform]], frame: str) -> dict[str, Transform]:
    """{name: T_root_name} for ``frame`` and each of its ancestors up to the tree's root."""
    names = [frame]
    while names[-1] in tree:
        parent = tree[names[-1]][0]
        if parent in names:
            raise LogError(f"tf_static: frames form a cycle through {parent!r}")
        names.append(parent)
    acc: Transform = (np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3))
    out = {names[-1]: acc}
    for name in reversed(names[:-1]):
        acc = _compose(acc, tree[name][1])
        out[name] = acc
    return out


def mount_from_tf(tree: Mapping[str, tuple[str, Transform]], base: str, laser: str) -> Mount | None:
    """Mount base → laser composed through any intermediate frames; None if not connected."""
    base, laser = base.lstrip("/"), laser.lstrip("/")
    up_b, up_l = _to_root(tree, base), _to_root(tree, laser)
    if base == laser or not up_b.keys() & up_l.keys():
        return None
    # Both chains end at the same root: T_base_laser = T_root_base⁻¹ ∘ T_root_laser.
    q, t = _compose(_invert(up_b[base]), up_l[laser])
    return Mount(
        translation=(float(t[0]), float(t[1]), float(t[2])),
        rotation=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
        parent=base,
        child=laser,
    )


# --- fast decoding: CDR bytes → records -------------------------------------------------
# The reference path is ``deserialize`` + ``*_from_msg``: rosbags builds a full message
# object (nested dataclasses, every covariance array) for every message, most of the
# cost of reading a log. For the stream types the reader needs, these read just the
# record's fields at their offsets in little-endian CDR (encapsulation 0x0001, the
# encoding every ROS 2 tool writes; anything else falls back to the reference path).
# CDR aligns each primitive to its size, counted from the end of the 4-byte
# encapsulation header; strings are a uint32 length (with the NUL) then the bytes.
# They equal the reference path (tests/io/test_ros_types.py).

_U32_LE = struct.Struct("<I")
_HDR_LE = struct.Struct("<iII")  # stamp sec, nanosec, frame_id length
_D3_LE = struct.Struct("<3d")
_D7_LE = struct.Struct("<7d")
_F7_LE = struct.Struct("<7f")
_D6_LE = struct.Struct("<6d")

FastDecoder = Callable[[bytes | memoryview, int], Record]


class CdrError(ValueError):
    """A CDR payload shorter or longer than its type allows."""


def _align(pos: int, n: int) -> int:
    return pos + (-(pos - 4)) % n


def _after_header(raw: bytes | memoryview) -> tuple[int, int]:
    """(stamp ns, position after frame_id) of a payload starting with std_msgs/Header."""
    sec, nsec, n = _HDR_LE.unpack_from(raw, 4)
    return sec * _NS + nsec, 16 + n


def _after_string(raw: bytes | memoryview, pos: int) -> int:
    pos = _align(pos, 4)
    (n,) = _U32_LE.unpack_from(raw, pos)
    return pos + 4 + n


def _check_end(raw: bytes | memoryview, end: int) -> None:
    # rosbags' rule: at most 3 bytes of padding after the last field
    if end > len(raw) or end + 3 < len(raw):
        raise CdrError(f"CDR size mismatch: {len(raw)} B for a {end} B message")


def _odometry_fields(raw: bytes | memoryview) -> tuple[int, tuple[float, ...], float, float]:
    stamp, pos = _after_header(raw)
    pos = _align(_after_string(raw, pos), 8)  # child_frame_id, then pose (float64)
    pose = _D7_LE.unpack_from(raw, pos)  # position x y z, orientation x y z w
    tw = pos + 56 + 36 * 8  # after the pose covariance: twist linear, angular
    lin_x, _, _, _, _, ang_z = _D6_LE.unpack_from(raw, tw)
    _check_end(raw, tw + 48 + 36 * 8)
    return stamp, pose, lin_x, ang_z


def odometry_quaternion(raw: bytes | memoryview) -> tuple[float, float, float, float]:
    """The pose orientation (x, y, z, w) of a little-endian CDR Odometry payload."""
    _stamp, p, _v, _w = _odometry_fields(raw)
    return p[3], p[4], p[5], p[6]


def imu_orientation(raw: bytes | memoryview) -> tuple[tuple[float, float, float, float], float]:
    """Orientation (x, y, z, w) and its covariance[0] (−1: none) of a LE CDR Imu payload."""
    _stamp, pos = _after_header(raw)
    pos = _align(pos, 8)
    q = struct.unpack_from("<4d", raw, pos)
    (cov0,) = struct.unpack_from("<d", raw, pos + 32)
    return (q[0], q[1], q[2], q[3]), cov0


def scan_geometry(raw: bytes | memoryview) -> tuple[float, float, float, int]:
    """(angle_min, angle_max, angle_increment, ray count) of a LE CDR LaserScan payload."""
    _stamp, pos = _after_header(raw)
    pos = _align(pos, 4)
    a_min, a_max, a_inc = struct.unpack_from("<3f", raw, pos)
    at = _align(pos + 28, 4)
    (n,) = _U32_LE.unpack_from(raw, at)
    return a_min, a_max, a_inc, n


def _fast_odometry(raw: bytes | memoryview, _log_stamp: int) -> Odometry:
    stamp, p, v, w = _odometry_fields(raw)
    return Odometry(stamp, p[0], p[1], quaternion_yaw(p[3], p[4], p[5], p[6]), v, w)


def _fast_true_pose(raw: bytes | memoryview, _log_stamp: int) -> TruePose:
    stamp, p, _, _ = _odometry_fields(raw)
    return TruePose(stamp, p[0], p[1], quaternion_yaw(p[3], p[4], p[5], p[6]))


def _fast_imu(raw: bytes | memoryview, _log_stamp: int) -> Imu:
    stamp, pos = _after_header(raw)
    pos = _align(pos, 8)
    gyro = pos + 32 + 72  # after orientation (4 d) and its covariance (9 d)
    acc = gyro + 24 + 72
    _check_end(raw, acc + 24 + 72)
    return Imu(stamp, _D3_LE.unpack_from(raw, gyro), _D3_LE.unpack_from(raw, acc))


def _float32s(raw: bytes | memoryview, pos: int) -> tuple[npt.NDArray[np.float32], int]:
    pos = _align(pos, 4)
    (n,) = _U32_LE.unpack_from(raw, pos)
    if pos + 4 + 4 * n > len(raw):
        raise CdrError(f"float32 sequence of {n} runs past the message")
    return np.frombuffer(raw, dtype="<f4", count=n, offset=pos + 4).astype(
        np.float32
    ), pos + 4 + 4 * n


def _fast_scan(raw: bytes | memoryview, _log_stamp: int) -> Scan:
    stamp, pos = _after_header(raw)
    pos = _align(pos, 4)
    a_min, _a_max, a_inc, t_inc, scan_time, r_min, r_max = _F7_LE.unpack_from(raw, pos)
    ranges, pos = _float32s(raw, pos + 28)
    inten, pos = _float32s(raw, pos)
    _check_end(raw, pos)
    return Scan(
        stamp_ns=stamp,
        angle_min=a_min,
        angle_increment=a_inc,
        time_increment=t_inc,
        scan_time=scan_time,
        range_min=r_min,
        range_max=r_max,
        ranges=ranges,
        intensities=inten if len(inten) else None,
    )


def _twist_at(raw: bytes | memoryview, pos: int) -> tuple[float, float]:
    lin_x, _, _, _, _, ang_z = _D6_LE.unpack_from(raw, pos)
    _check_end(raw, pos + 48)
    return lin_x, ang_z


def _fast_twist(raw: bytes | memoryview, log_stamp: int) -> Command:
    v, w = _twist_at(raw, 4)
    return Command(stamp_ns=log_stamp, v=v, omega=w)


def _fast_twist_stamped(raw: bytes | memoryview, _log_stamp: int) -> Command:
    stamp, pos = _after_header(raw)
    v, w = _twist_at(raw, _align(pos, 8))
    return Command(stamp_ns=stamp, v=v, omega=w)


_FAST: dict[tuple[str, str], FastDecoder] = {
    (TWIST, "cmd_vel"): _fast_twist,
    (TWIST_STAMPED, "cmd_vel"): _fast_twist_stamped,
    (ODOMETRY, "odom"): _fast_odometry,
    (IMU, "imu"): _fast_imu,
    (LASER_SCAN, "scan"): _fast_scan,
    (ODOMETRY, "ground_truth"): _fast_true_pose,
}


def fast_decoder(msgtype: str, role: str) -> FastDecoder | None:
    """Direct CDR → record decoder for a stream (``raw``, log stamp ns), or None.

    The decoder handles little-endian CDR only: call it when ``raw[:2] == b"\\0\\1"``
    and use ``deserialize`` + the ``*_from_msg`` converters otherwise. It raises
    ``struct.error`` or ``ValueError`` on a payload that does not fit the type.
    """
    return _FAST.get((msgtype, role))


def is_cdr_le(raw: bytes | memoryview) -> bool:
    """True for the little-endian plain CDR encapsulation (0x0001) the fast decoders read."""
    return len(raw) >= 4 and raw[0] == 0 and raw[1] == 1
