"""Log I/O: round trips, an independent writer's logs, truncated and corrupt files."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer

from wsr_gtsam.config import TopicsConfig
from wsr_gtsam.errors import LogError
from wsr_gtsam.io import ros_types as rt
from wsr_gtsam.io.log import (
    GROUND_TRUTH_METADATA,
    LogReader,
    LogWriter,
    path_msg,
    pointcloud_msg,
    polygon_msg,
)
from wsr_gtsam.records import Command, Imu, Mount, Odometry, Record, Scan, TruePose, WindowTruth

MS = 1_000_000
TRUTH = WindowTruth(
    corners=((0.0, 0.0), (0.9, 0.0), (0.9, 1.8), (0.0, 1.8)),
    frame_height_m=0.025,
    extra={"scene": "lab", "seed": "3"},
)


def _f32(x: float) -> float:
    return float(np.float32(x))


def make_records(n: int = 40, *, seed: int = 0, rays: int = 400) -> list[Record]:
    """A time-ordered mix of every record type: odom/truth 30 Hz-ish, imu, scans."""
    rng = np.random.default_rng(seed)
    out: list[Record] = []
    for i in range(n):
        t = 1_000 * MS + i * 33 * MS + int(rng.integers(0, 1000))
        th = float(rng.uniform(-math.pi, math.pi))
        out.append(Command(t, float(rng.normal()), float(rng.normal())))
        out.append(Odometry(t, *map(float, rng.normal(size=2)), th, 0.1 * i, -0.2))
        out.append(Imu(t + 1, tuple(map(float, rng.normal(size=3))), (0.0, 0.1, 9.81)))  # type: ignore[arg-type]
        if i % 3 == 0:
            ranges = rng.uniform(0.1, 5, rays).astype(np.float32)
            ranges[::17] = np.inf
            inten = None if i % 2 else rng.uniform(0, 50, rays).astype(np.float32)
            out.append(
                Scan(t + 2, -math.pi, 2 * math.pi / rays, 1e-4, 0.1, 0.15, 12.0, ranges, inten)
            )
        out.append(TruePose(t + 3, float(i), -float(i), th))
    return out


def write_log(path: Path, records: list[Record], **kw: object) -> Path:
    with LogWriter(path, **kw) as w:  # type: ignore[arg-type]
        w.write_mount(Mount())
        w.write_window_truth(TRUTH)
        for r in records:
            w.write(r)
    return path


def assert_same(a: Record, b: Record) -> None:
    """Equal up to the float32 fields of LaserScan."""
    assert type(a) is type(b)
    if isinstance(a, Scan):
        assert isinstance(b, Scan)
        assert a.stamp_ns == b.stamp_ns
        for name in ("angle_min", "angle_increment", "time_increment", "scan_time", "range_min"):
            assert getattr(b, name) == _f32(getattr(a, name)), name
        np.testing.assert_array_equal(a.ranges, b.ranges)
        if a.intensities is None:
            assert b.intensities is None
        else:
            assert b.intensities is not None
            np.testing.assert_array_equal(a.intensities, b.intensities)
    elif isinstance(a, Odometry | TruePose):
        assert a.stamp_ns == b.stamp_ns
        assert a.x == b.x and a.y == b.y  # type: ignore[union-attr]
        assert math.isclose(math.remainder(a.theta - b.theta, math.tau), 0, abs_tol=1e-12)  # type: ignore[union-attr]
        if isinstance(a, Odometry):
            assert (a.v, a.omega) == (b.v, b.omega)  # type: ignore[union-attr]
    else:
        assert a == b


# --- round trips -----------------------------------------------------------------------


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_round_trip_every_record_type(tmp_path: Path, compression: str) -> None:
    recs = make_records()
    p = write_log(tmp_path / "a.mcap", recs, compression=compression, chunk_size=4096)
    with LogReader(p) as r:
        got = list(r.records())
        assert r.mount == Mount()
        assert r.window_truth == TRUTH
        s = r.summary()
    assert len(got) == len(recs)
    for a, b in zip(recs, got, strict=True):
        assert_same(a, b)
    assert {type(x) for x in got} == {Command, Odometry, Imu, Scan, TruePose}
    assert s.counts()["/odom"] == 40 and s.counts()["/scan"] == 14
    assert s.command_type == rt.TWIST and not s.truncated and s.lost_bytes == 0
    assert s.start_ns == recs[0].stamp_ns and s.end_ns == recs[-1].stamp_ns
    assert s.duration_s == pytest.approx((recs[-1].stamp_ns - recs[0].stamp_ns) / 1e9)
    assert s.has_mount and s.has_window_truth and s.warnings == ()


def test_written_file_is_a_valid_indexed_ros2_mcap(tmp_path: Path) -> None:
    """The seeking reader of the mcap package (uses the summary) agrees with what we wrote."""
    recs = make_records(30)
    p = write_log(tmp_path / "a.mcap", recs, chunk_size=2048)
    with p.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and len(summary.chunk_indexes) > 3
        assert reader.get_header().profile == "ros2"
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        assert schemas[rt.ODOMETRY] == "ros2msg"
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        n = sum(1 for _ in reader.iter_messages())
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert n == len(recs) + 1  # + tf_static
    assert "/tf_static" in {c.topic for c in summary.channels.values()}
    assert meta[GROUND_TRUTH_METADATA]["format"] == "wsr.ground_truth/1"


def test_stamped_commands_and_remapped_topics(tmp_path: Path) -> None:
    topics = TopicsConfig(cmd_vel="/robot/cmd", odom="/robot/odom", scan="/lidar")
    recs = [r for r in make_records(10) if not isinstance(r, Imu)]
    p = write_log(tmp_path / "a.mcap", recs, topics=topics, stamped_commands=True)
    with LogReader(p, topics, require=("odom", "scan", "cmd_vel")) as r:
        got = list(r.records())
        s = r.summary()
    assert s.command_type == rt.TWIST_STAMPED
    assert set(s.counts()) >= {"/robot/cmd", "/robot/odom", "/lidar"}
    for a, b in zip(recs, got, strict=True):
        assert_same(a, b)
    # With default topic names the remapped log has no odometry.
    with pytest.raises(LogError, match=r"no messages on /odom \(topics present: .*/robot/odom"):
        LogReader(p)


def test_twist_only_log_uses_log_time_and_missing_command_is_reported(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    cmds = [Command(i * 50 * MS, 0.1 * i, -0.1 * i) for i in range(1, 6)]
    odom = [Odometry(i * 50 * MS + 1, 0.0, 0.0, 0.0) for i in range(1, 6)]
    p = tmp_path / "twist.mcap"
    with LogWriter(p) as w:
        for c, o in zip(cmds, odom, strict=True):
            w.write(c)
            w.write(o)
    got = list(LogReader(p).records())
    assert [g for g in got if isinstance(g, Command)] == cmds

    q = tmp_path / "nocmd.mcap"
    with LogWriter(q) as w:
        for o in odom:
            w.write(o)
    with caplog.at_level(logging.INFO, logger="wsr_gtsam.io.log"):
        r = LogReader(q)
    s = r.summary()
    assert s.command_type is None and "cmd_vel" not in s.roles
    assert any("/cmd_vel" in w and "odometry twist" in w for w in s.warnings)
    assert r.mount is None and r.window_truth is None
    assert len(list(r.records())) == 5
    with pytest.raises(LogError, match=r"nocmd\.mcap: no messages on /cmd_vel"):
        LogReader(q, require=("odom", "cmd_vel"))


def test_backward_stamps_are_sorted_and_ties_ordered_by_type(tmp_path: Path) -> None:
    p = tmp_path / "back.mcap"
    stamps = [5, 3, 9, 1, 7]
    with LogWriter(p) as w:
        for k, t in enumerate(stamps):
            w.write(TruePose(t * MS, float(k), 0.0, 0.0))  # written first, must come last on ties
            w.write(Odometry(t * MS, float(k), 0.0, 0.0))
            w.write(Imu(t * MS, (0.0, 0.0, float(k))))
        w.write(Odometry(3 * MS, 99.0, 0.0, 0.0))  # a second odometry at an existing stamp
    r = LogReader(p)
    got = list(r.records())
    assert [g.stamp_ns for g in got] == sorted(g.stamp_ns for g in got)
    at3 = [g for g in got if g.stamp_ns == 3 * MS]
    assert [type(g) for g in at3] == [Odometry, Odometry, Imu, TruePose]
    assert [g.x for g in at3 if isinstance(g, Odometry)] == [1.0, 99.0]  # file order within a topic
    assert r.summary().topics["/odom"].backwards == 3  # 5→3, 9→1, 7→3
    assert any("/odom: stamps go backwards" in w for w in r.summary().warnings)


# --- an independent writer: rosbags' rosbag2 MCAP storage ------------------------------


def _bag2(path: Path, storage: StoragePlugin = StoragePlugin.MCAP) -> Path:
    """A rosbag2 (MCAP storage) like a TurtleBot3's: base_footprint → base_link → base_scan."""
    ts = rt.typestore()
    T = ts.types
    with Bag2Writer(path, version=9, storage_plugin=storage) as w:
        c_cmd = w.add_connection("/cmd_vel", rt.TWIST_STAMPED, typestore=ts)
        c_odom = w.add_connection("/odom", rt.ODOMETRY, typestore=ts)
        c_scan = w.add_connection("/scan", rt.LASER_SCAN, typestore=ts)
        c_tf = w.add_connection("/tf_static", rt.TF_MESSAGE, typestore=ts)
        c_other = w.add_connection("/rosout_like", "std_msgs/msg/String", typestore=ts)

        def tf(parent: str, child: str, t: tuple[float, float, float], yaw: float) -> object:
            q = rt.yaw_quaternion(yaw)
            return T["geometry_msgs/msg/TransformStamped"](
                header=rt.header(0, parent),
                child_frame_id=child,
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                ),
            )

        # Two static publishers, as robot_state_publisher and a static_transform_publisher.
        for msg in (
            T[rt.TF_MESSAGE](transforms=[tf("base_footprint", "base_link", (0, 0, 0.01), 0.0)]),
            T[rt.TF_MESSAGE](transforms=[tf("base_link", "base_scan", (-0.03, 0, 0.17), 0.5)]),
        ):
            w.write(c_tf, 10, ts.serialize_cdr(msg, rt.TF_MESSAGE))
        for i in range(20):
            stamp = 2_000_000_000 + i * 100 * MS
            log_time = stamp + 3 * MS  # receive time, after the header stamp
            cmd = rt.twist_stamped_msg(Command(stamp, 0.05, 0.01 * i))
            w.write(c_cmd, log_time, ts.serialize_cdr(cmd, rt.TWIST_STAMPED))
            odom = rt.odometry_msg(stamp, 0.01 * i, 0.0, 0.02 * i, child_frame_id="base_footprint")
            w.write(c_odom, log_time, ts.serialize_cdr(odom, rt.ODOMETRY))
            if i % 2 == 0:
                scan = Scan(stamp, 0.0, 0.01, 1e-4, 0.1, 0.15, 12.0, np.full(360, 1.5, np.float32))
                raw = ts.serialize_cdr(rt.scan_msg(scan, "base_scan"), rt.LASER_SCAN)
                w.write(c_scan, log_time, raw)
            other = T["std_msgs/msg/String"](data=f"hello {i}")
            w.write(c_other, log_time, ts.serialize_cdr(other, "std_msgs/msg/String"))
    return path


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_reads_rosbag2_directory_and_its_bare_mcap(tmp_path: Path, storage: StoragePlugin) -> None:
    bag = _bag2(tmp_path / "bag", storage)
    mcaps = sorted(bag.glob("*.mcap"))
    assert (bag / "metadata.yaml").is_file()
    assert len(mcaps) == (1 if storage == StoragePlugin.MCAP else 0)
    for src in (bag, *mcaps):
        r = LogReader(src, require=("odom", "scan", "cmd_vel"))
        got = list(r.records())
        s = r.summary()
        assert s.counts() == {
            "/cmd_vel": 20,
            "/odom": 20,
            "/scan": 10,
            "/tf_static": 2,
            "/rosout_like": 20,
        }
        assert s.command_type == rt.TWIST_STAMPED
        cmds = [g for g in got if isinstance(g, Command)]
        assert cmds[3] == Command(
            2_000_000_000 + 300 * MS, 0.05, 0.03
        )  # header stamp, not log time
        odo = [g for g in got if isinstance(g, Odometry)]
        assert odo[5].theta == pytest.approx(0.1) and odo[5].x == pytest.approx(0.05)
        # Mount composed through base_link: z = 0.01 + 0.17, yaw 0.5 about z.
        m = r.mount
        assert m is not None and (m.parent, m.child) == ("base_footprint", "base_scan")
        np.testing.assert_allclose(m.translation, (-0.03, 0.0, 0.18), atol=1e-12)
        np.testing.assert_allclose(m.rotation, rt.yaw_quaternion(0.5), atol=1e-12)


# --- truncated and corrupt files ---------------------------------------------------------


def _chunk_spans(path: Path) -> list[tuple[int, int]]:
    """(start, end) byte offsets of every chunk record, from the file's own index."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted(
        (c.chunk_start_offset, c.chunk_start_offset + c.chunk_length) for c in summary.chunk_indexes
    )


def _chunk_ends(path: Path) -> list[int]:
    return [e for _, e in _chunk_spans(path)]


def test_truncated_file_yields_every_complete_chunk(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    recs = make_records(60, rays=200)
    p = write_log(tmp_path / "full.mcap", recs, chunk_size=3000)
    data = p.read_bytes()
    spans = _chunk_spans(p)
    ends = [e for _, e in spans]
    assert len(spans) > 10
    inside = [(a + b) // 2 for a, b in spans] + [a + 30 for a, _ in spans]
    cuts = sorted({*np.linspace(ends[0], len(data) - 1, 25).astype(int).tolist(), *ends, *inside})
    q = tmp_path / "cut.mcap"
    for cut in cuts:
        q.write_bytes(data[:cut])
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="wsr_gtsam.io.log"):
            rd = LogReader(q, require=())
        got = list(rd.records())
        s = rd.summary()
        # Messages held by the complete chunks (the mcap package's own count of them).
        complete = sum(_messages_in(data, a, b - a) for a, b in spans if b <= cut)
        n_tf = 1  # the tf_static message is in the first chunk and is no record
        assert len(got) >= complete - n_tf
        assert len(got) <= len(recs)
        # What survives is exactly the start of what was written (write order = time order).
        assert [g.stamp_ns for g in got] == [r.stamp_ns for r in recs[: len(got)]]
        for a, b in zip(recs, got, strict=False):
            assert_same(a, b)
        if cut >= len(data) - 8:  # footer read, only the closing magic cut: nothing lost
            assert not s.truncated and len(got) == len(recs)
            continue
        assert s.truncated and s.warnings[0].startswith(f"{q}: truncated")
        assert any("truncated" in m for m in caplog.messages)
        cut_chunk = [a for a, b in spans if a < cut < b]
        if cut_chunk:
            assert s.lost_bytes == cut - cut_chunk[0]
            assert s.lost_messages_estimate > 0
            if cut - cut_chunk[0] >= 9 + 28:  # the chunk's time range survived the cut
                assert s.lost_span_ns is not None
        assert 0 <= s.lost_bytes <= cut
    # Cut inside the first chunk's header: nothing to recover, and the error says why.
    q.write_bytes(data[: spans[0][0] + 20])
    with pytest.raises(LogError, match=r"no messages on /odom .*; the file is truncated"):
        LogReader(q)
    # Cutting only the summary and footer loses no message and keeps the metadata.
    q.write_bytes(data[: ends[-1] + 1])
    rd = LogReader(q)
    assert len(list(rd.records())) == len(recs) and rd.window_truth == TRUTH
    assert rd.mount == Mount()


def _messages_in(data: bytes, start: int, length: int) -> int:
    """Message count of one chunk, decoded by the mcap package (independent of our parser)."""
    from io import BytesIO

    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    head = b"\x89MCAP0\r\n"
    recs = StreamReader(BytesIO(head + data[start : start + length]), skip_magic=False).records
    n = 0
    try:
        for r in recs:
            n += isinstance(r, Message)
    except Exception:  # the stream ends without a footer: expected here
        pass
    return n


def test_flushed_chunks_survive_a_crash(tmp_path: Path) -> None:
    """A writer that dies mid-recording (never closed) leaves every flushed chunk readable."""
    p = tmp_path / "rec.mcap"
    w = LogWriter(p, atomic=False, chunk_size=1 << 20)
    odo = [Odometry(i * MS, float(i), 0.0, 0.0) for i in range(50)]
    for o in odo[:30]:
        w.write(o)
    w.flush()
    for o in odo[30:]:
        w.write(o)  # still in the unfinished chunk, in memory only
    r = LogReader(p)  # read while the writer is still "alive"
    assert [g for g in r.records()] == odo[:30]
    assert r.summary().truncated
    w.close()
    assert list(LogReader(p).records()) == odo


def test_atomic_writer_leaves_nothing_half_written(tmp_path: Path) -> None:
    p = tmp_path / "sim.mcap"
    with pytest.raises(RuntimeError), LogWriter(p) as w:
        w.write(Odometry(0, 0.0, 0.0, 0.0))
        raise RuntimeError("simulator failed")
    assert list(tmp_path.iterdir()) == []
    q = tmp_path / "rec.mcap"
    with pytest.raises(RuntimeError), LogWriter(q, atomic=False) as w:
        w.write(Odometry(0, 0.0, 0.0, 0.0))
        raise RuntimeError("driver failed")
    assert list(LogReader(q).records()) == [Odometry(0, 0.0, 0.0, 0.0)]
    assert not LogReader(q).summary().truncated


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_corrupt_chunk_is_skipped_with_a_warning(tmp_path: Path, compression: str) -> None:
    """A chunk failing its CRC is skipped: the others are used, the loss is counted exactly."""
    recs = make_records(30)
    p = write_log(tmp_path / "ok.mcap", recs, chunk_size=3000, compression=compression)
    data = bytearray(p.read_bytes())
    spans = _chunk_spans(p)
    a, b = spans[2]
    data[(a + b) // 2] ^= 0xFF  # inside the third chunk's payload
    q = tmp_path / "bad.mcap"
    q.write_bytes(bytes(data))
    rd = LogReader(q)
    s = rd.summary()
    lost = _messages_in(p.read_bytes(), a, b - a)
    got = list(rd.records())
    assert len(got) == len(recs) - lost
    assert s.damaged_chunks == 1 and s.lost_messages_damaged == lost
    w = s.warnings[0]
    assert w.startswith(f"{q}: recovered from damage: 1 damaged chunk skipped")
    assert f"{lost} messages over" in w and " s of log time lost" in w and "\n" not in w


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"", "empty file"),
        (b"PK\x03\x04 definitely a zip file", "not an MCAP file"),
        (b"\x89MCA", "MCAP file truncated inside its magic"),
    ],
)
def test_not_an_mcap(tmp_path: Path, content: bytes, match: str) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    with pytest.raises(LogError, match=rf"x\.mcap: {match}"):
        LogReader(p)


def test_missing_paths_and_directories(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="no such file"):
        LogReader(tmp_path / "nope.mcap")
    with pytest.raises(LogError, match=r"without metadata\.yaml"):
        LogReader(tmp_path)


def test_wrong_and_unknown_message_types(tmp_path: Path) -> None:
    p = tmp_path / "wrong.mcap"
    with LogWriter(p) as w:
        w.write_message(
            "/odom", "std_msgs/msg/String", rt.typestore().types["std_msgs/msg/String"](data="x"), 5
        )
    with pytest.raises(
        LogError,
        match=r"wrong\.mcap: /odom has type 'std_msgs/msg/String'; expected nav_msgs/msg/Odometry",
    ):
        LogReader(p)
    # A type no type store knows, with an unparseable schema, on a topic we read.
    q = tmp_path / "unknown.mcap"
    with q.open("wb") as f:
        mw = McapWriter(f)
        mw.start("ros2", "test")
        sid = mw.register_schema("acme_msgs/msg/Odometry", "ros2msg", b"%% not a msg definition")
        cid = mw.register_channel("/odom", "cdr", sid)
        mw.add_message(cid, 1, b"\x00\x01\x00\x00", 1)
        mw.finish()
    with pytest.raises(LogError, match=r"unknown\.mcap: /odom has type 'acme_msgs/msg/Odometry'"):
        LogReader(q)
    with pytest.raises(LogError, match="unknown message type 'acme_msgs/msg/Nope'"):
        LogWriter(tmp_path / "w.mcap").write_message("/x", "acme_msgs/msg/Nope", object(), 0)
    with pytest.raises(LogError, match=r"neg\.mcap: Odometry: stamp -1 ns is negative"):
        LogWriter(tmp_path / "neg.mcap").write(Odometry(-1, 0.0, 0.0, 0.0))


def test_bad_ground_truth_metadata(tmp_path: Path) -> None:
    p = tmp_path / "t.mcap"
    with p.open("wb") as f:
        mw = McapWriter(f)
        mw.start("ros2", "test")
        mw.add_metadata(GROUND_TRUTH_METADATA, {"corners": "[[0, 0], [1, 0]]"})
        mw.finish()
    with pytest.raises(LogError, match=r"bad wsr\.ground_truth metadata: corners"):
        LogReader(p, require=())


# --- estimator-output messages -----------------------------------------------------------


def test_path_pointcloud_polygon_round_trip(tmp_path: Path) -> None:
    poses = np.array([[0.0, 0.0, 0.0], [0.1, 0.2, 1.0], [0.3, -0.1, -2.5]])
    xyz = np.random.default_rng(1).normal(size=(25, 3)).astype(np.float32)
    corners = np.array([[0.0, 0.0], [0.9, 0.0], [0.9, 1.8], [0.0, 1.8]])
    p = tmp_path / "out.mcap"
    with LogWriter(p) as w:
        w.write_message("/path", rt.PATH, path_msg(7 * MS, poses, stamps_ns=[1, 2, 3]), 7 * MS)
        w.write_message("/dots", rt.POINT_CLOUD2, pointcloud_msg(8 * MS, xyz), 8 * MS)
        w.write_message("/window", rt.POLYGON_STAMPED, polygon_msg(9 * MS, corners), 9 * MS)
    got: dict[str, object] = {}
    with p.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema is not None
            got[channel.topic] = rt.deserialize(message.data, schema.name)
    path = got["/path"]
    assert [ps.header.stamp.nanosec for ps in path.poses] == [1, 2, 3]  # type: ignore[attr-defined]
    back = [
        (
            ps.pose.position.x,
            ps.pose.position.y,
            rt.quaternion_yaw(*(getattr(ps.pose.orientation, k) for k in "xyzw")),
        )
        for ps in path.poses  # type: ignore[attr-defined]
    ]
    np.testing.assert_allclose(back, poses, atol=1e-12)
    np.testing.assert_array_equal(rt.pointcloud_xyz(got["/dots"]), xyz)
    poly = got["/window"]
    assert poly.header.frame_id == "odom"  # type: ignore[attr-defined]
    np.testing.assert_allclose([(q.x, q.y) for q in poly.polygon.points], corners, atol=1e-7)  # type: ignore[attr-defined]


# --- conversions (properties) -------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(st.floats(-math.pi, math.pi, allow_nan=False))
def test_yaw_quaternion_round_trip(theta: float) -> None:
    back = rt.quaternion_yaw(*rt.yaw_quaternion(theta))
    assert -math.pi < back <= math.pi
    assert abs(math.remainder(back - theta, math.tau)) < 1e-12


def _random_quat(draw: st.DrawFn) -> tuple[float, float, float, float]:
    v = np.array([draw(st.floats(-1, 1)) for _ in range(4)])
    if np.linalg.norm(v) < 1e-3:
        v = np.array([0.0, 0.0, 0.0, 1.0])
    v /= np.linalg.norm(v)
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]))


@st.composite
def _chain(draw: st.DrawFn) -> list[Mount]:
    n = draw(st.integers(1, 4))
    return [
        Mount(
            translation=tuple(draw(st.floats(-1, 1)) for _ in range(3)),  # type: ignore[arg-type]
            rotation=_random_quat(draw),
            parent=f"f{i}",
            child=f"f{i + 1}",
        )
        for i in range(n)
    ]


@settings(max_examples=60, deadline=None)
@given(_chain())
def test_mount_composes_tf_chain_like_matrices(chain: list[Mount]) -> None:
    tree = rt.transforms_from_tf([rt.tf_static_msg(m) for m in chain])
    mount = rt.mount_from_tf(tree, "f0", f"f{len(chain)}")
    assert mount is not None
    H = np.eye(4)
    for m in chain:
        Hi = np.eye(4)
        Hi[:3, :3], Hi[:3, 3] = m.matrix(), m.translation
        H = H @ Hi
    np.testing.assert_allclose(mount.matrix(), H[:3, :3], atol=1e-9)
    np.testing.assert_allclose(mount.translation, H[:3, 3], atol=1e-9)
    # And the other way round: the inverse transform.
    inv = rt.mount_from_tf(tree, f"f{len(chain)}", "f0")
    assert inv is not None
    np.testing.assert_allclose(inv.matrix(), H[:3, :3].T, atol=1e-9)
    assert rt.mount_from_tf(tree, "f0", "elsewhere") is None
