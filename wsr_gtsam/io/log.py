"""Logs: MCAP files with ROS 2 messages (``cdr`` encoding, ``ros2msg`` schemas), in and out.

:class:`LogWriter` writes what the simulator and the drivers produce; :class:`LogReader`
reads those, a bare ``.mcap`` from any ROS 2 tool, or a rosbag2 directory
(``metadata.yaml`` + ``.mcap`` files, or ``.db3`` via rosbags). Topics are those of
:class:`~wsr_gtsam.config.TopicsConfig` (remappable); types as in DESIGN.md.

Reading makes one non-seeking pass over each file with a small MCAP record parser of
its own (the summary section is never needed), so a file cut off mid-recording still
yields every complete chunk, plus the complete messages at the start of the cut chunk;
:meth:`LogReader.summary` reports what was lost. Messages are decoded with the
``rosbags`` CDR deserialiser only when :meth:`LogReader.records` yields them; sorting
uses the header stamp read straight from the CDR bytes.

**Ground truth metadata.** A simulated log carries the true window as the MCAP
metadata record named ``wsr.ground_truth``. MCAP metadata is a map of strings; its keys:

- ``format``: ``"wsr.ground_truth/1"``
- ``corners``: JSON array of ``[x, y]`` pairs, metres, ``odom`` frame, counter-clockwise
  (inner outline of the frame), e.g. ``"[[0.0, 0.0], [0.9, 0.0], [0.9, 1.8], [0.0, 1.8]]"``
- ``frame_height_m``: JSON number, metres
- ``extra``: JSON object of string → string (free-form notes; may be ``"{}"``)
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import struct
import zlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from wsr_gtsam.config import TopicsConfig
from wsr_gtsam.errors import ConfigError, LogError
from wsr_gtsam.io import ros_types as rt
from wsr_gtsam.io.ros_types import path_msg, pointcloud_msg, polygon_msg
from wsr_gtsam.records import Command, Imu, Mount, Odometry, Record, Scan, TruePose, WindowTruth

__all__ = [
    "GROUND_TRUTH_METADATA",
    "LogReader",
    "LogSummary",
    "LogWriter",
    "TopicSummary",
    "path_msg",
    "pointcloud_msg",
    "polygon_msg",
]

log = logging.getLogger(__name__)

GROUND_TRUTH_METADATA = "wsr.ground_truth"
_TRUTH_FORMAT = "wsr.ground_truth/1"
_MAGIC = b"\x89MCAP0\r\n"
_LIBRARY = "wsr-gtsam"

# Roles are TopicsConfig field names; each accepts these message types.
_ROLE_TYPES: dict[str, tuple[str, ...]] = {
    "cmd_vel": (rt.TWIST, rt.TWIST_STAMPED),
    "odom": (rt.ODOMETRY,),
    "imu": (rt.IMU,),
    "scan": (rt.LASER_SCAN,),
    "tf_static": (rt.TF_MESSAGE,),
    "ground_truth": (rt.ODOMETRY,),
}
_STREAM_ROLES = ("cmd_vel", "odom", "imu", "scan", "ground_truth")


def _remap_hint(
    role: str, topics: Mapping[str, Any], counts: Mapping[str, int], config: TopicsConfig
) -> str:
    """``; remap with --topic odom=/wheel/odom``: the present topics of the role's type.

    Topics another role is configured to read come last (``/ground_truth`` is an
    Odometry too), then the name most like the missing one first.
    """
    import difflib

    want = _ROLE_TYPES[role]
    taken = {getattr(config, r) for r in _ROLE_TYPES if r != role}
    missing = getattr(config, role)
    match = sorted(
        (t for t, s in topics.items() if counts.get(t) and any(w in s.msgtype for w in want)),
        key=lambda t: (t in taken, -difflib.SequenceMatcher(None, t, missing).ratio(), t),
    )
    if not match:
        return f"; remap with --topic {role}=TOPIC (or [topics] {role} in the configuration)"
    return f"; remap with --topic {role}={match[0]}" + (
        f" (also of its type: {', '.join(match[1:])})" if len(match) > 1 else ""
    )


# (type, role) → message converter of the reference decode path (None: Twist, log stamp)
_FROM_MSG: dict[tuple[str, str], Callable[[Any], Record] | None] = {
    (rt.TWIST, "cmd_vel"): None,
    (rt.TWIST_STAMPED, "cmd_vel"): rt.command_from_twist_stamped,
    (rt.ODOMETRY, "odom"): rt.odometry_from_msg,
    (rt.IMU, "imu"): rt.imu_from_msg,
    (rt.LASER_SCAN, "scan"): rt.scan_from_msg,
    (rt.ODOMETRY, "ground_truth"): rt.true_pose_from_msg,
}


# --- MCAP container parsing (non-seeking) ------------------------------------------------

_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_METADATA, _OP_DATA_END = 0x0C, 0x0F
_KNOWN_OPS = frozenset(range(0x01, 0x10))
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK = struct.Struct("<QQQI")  # start time, end time, uncompressed size, uncompressed crc


class _CorruptError(Exception):
    """Internal: a structurally invalid record (turned into a LogError naming the file)."""


@dataclass
class _Conn:
    topic: str
    msgtype: str
    encoding: str
    schema: str | None
    messages: list[tuple[int, memoryview | bytes]] = field(default_factory=list)


@dataclass
class _FileContents:
    conns: list[_Conn] = field(default_factory=list)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    truncated: bool = False
    lost_bytes: int = 0
    lost_span_ns: tuple[int, int] | None = None
    recovered_partial: int = 0
    lost_messages_estimate: int = 0


def _string(buf: memoryview, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + n
    if end > len(buf):
        raise _CorruptError("string runs past its record")
    return str(buf[pos + 4 : end], "utf-8"), end


def _string_map(buf: memoryview, pos: int) -> tuple[dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    end = pos + n
    out: dict[str, str] = {}
    while pos < end:
        k, pos = _string(buf, pos)
        v, pos = _string(buf, pos)
        out[k] = v
    return out, end


class _McapParser:
    """One pass over an MCAP byte buffer; fills schemas, channels, messages, metadata."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, _Conn] = {}
        self.out = _FileContents()
        self.msg_bytes = 0
        self.msg_count = 0
        self.last_log_time = 0

    def _schema(self, b: memoryview) -> None:
        (sid,) = _U16.unpack_from(b, 0)
        name, pos = _string(b, 2)
        enc, pos = _string(b, pos)
        (n,) = _U32.unpack_from(b, pos)
        self.schemas[sid] = (name, enc, bytes(b[pos + 4 : pos + 4 + n]))

    def _channel(self, b: memoryview) -> None:
        cid, sid = struct.unpack_from("<HH", b, 0)
        topic, pos = _string(b, 4)
        enc, pos = _string(b, pos)
        name, schema_enc, data = self.schemas.get(sid, ("", "", b""))
        if sid and sid not in self.schemas:
            raise _CorruptError(f"channel {topic} refers to schema {sid} not defined before it")
        text = data.decode("utf-8", "replace") if schema_enc in ("ros2msg", "") and data else None
        conn = _Conn(topic=topic, msgtype=name, encoding=enc, schema=text)
        self.channels[cid] = conn
        self.out.conns.append(conn)

    def _message(self, b: memoryview, pos: int, end: int) -> None:
        cid, _seq, log_time, _pub = _MSG.unpack_from(b, pos)
        conn = self.channels.get(cid)
        if conn is None:
            raise _CorruptError(f"message on channel {cid} that was never defined")
        conn.messages.append((log_time, b[pos + _MSG.size : end]))
        self.last_log_time = log_time
        self.msg_count += 1
        self.msg_bytes += end - pos

    def _records(self, b: memoryview, *, partial: bool = False) -> int:
        """Parse the records inside a chunk; returns the bytes consumed (complete records)."""
        pos, n = 0, len(b)
        while pos + 9 <= n:
            op, length = _REC.unpack_from(b, pos)
            end = pos + 9 + length
            if end > n:
                if partial:
                    return pos
                raise _CorruptError("record runs past the end of its chunk")
            if op == _OP_MESSAGE:
                self._message(b, pos + 9, end)
            elif op == _OP_SCHEMA:
                self._schema(b[pos + 9 : end])
            elif op == _OP_CHANNEL:
                self._channel(b[pos + 9 : end])
            pos = end
        if pos != n and not partial:
            raise _CorruptError("chunk ends inside a record")
        return pos

    def _chunk(self, b: memoryview, offset: int) -> None:
        _t0, _t1, size, crc = _CHUNK.unpack_from(b, 0)
        comp, pos = _string(b, _CHUNK.size)
        (n,) = _U64.unpack_from(b, pos)
        data = b[pos + 8 : pos + 8 + n]
        if len(data) != n:
            raise _CorruptError(f"chunk at byte {offset} is shorter than its length")
        raw = _decompress(comp, data, size, offset)
        if len(raw) != size:
            raise _CorruptError(
                f"chunk at byte {offset} decompresses to {len(raw)} B, not {size} B"
            )
        if crc and zlib.crc32(raw) != crc:
            raise _CorruptError(f"chunk at byte {offset} fails its CRC check")
        self._records(memoryview(raw))

    def _partial_chunk(self, b: memoryview) -> None:
        """Recover the complete messages at the start of a chunk the file cuts off."""
        self.out.lost_messages_estimate = 1  # writers end no empty chunk: at least one is lost
        if len(b) < _CHUNK.size + 4:
            return
        t0, t1, size, _crc = _CHUNK.unpack_from(b, 0)
        self.out.lost_span_ns = (t0, t1)
        try:
            comp, pos = _string(b, _CHUNK.size)
            raw = _decompress_prefix(comp, b[pos + 8 :])
        except (_CorruptError, struct.error, ValueError):
            raw = b""
        before = self.msg_count
        try:
            used = self._records(memoryview(raw), partial=True)
        except (_CorruptError, struct.error):
            used = 0
        got = self.msg_count - before
        self.out.recovered_partial = got
        # Lost messages: the chunk's unread bytes at the log's mean message size.
        mean = self.msg_bytes / self.msg_count if self.msg_count else 0.0
        left = size - used
        if left > 0:
            # With no message seen yet there is no mean size: count at least one.
            self.out.lost_messages_estimate = max(1, round(left / (mean + 9))) if mean else 1
        if got:
            self.out.lost_span_ns = (min(self.last_log_time + 1, t1), t1)

    def parse(self, data: bytes) -> _FileContents:
        n = len(data)
        if n == 0:
            raise LogError(f"{self.name}: empty file")
        if not data.startswith(_MAGIC[: min(n, 8)]):
            raise LogError(f"{self.name}: not an MCAP file (bad magic bytes)")
        if n < 8:
            raise LogError(f"{self.name}: MCAP file truncated inside its magic bytes")
        buf = memoryview(data)
        pos, footer = 8, False
        while pos < n:
            if pos + 9 > n:
                break
            op, length = _REC.unpack_from(buf, pos)
            end = pos + 9 + length
            if op not in _KNOWN_OPS and op < 0x80:
                raise LogError(f"{self.name}: corrupt record (opcode {op:#04x}) at byte {pos}")
            if end > n:
                if op == _OP_CHUNK:
                    self._partial_chunk(buf[pos + 9 : n])
                break
            body = buf[pos + 9 : end]
            try:
                if op == _OP_CHUNK:
                    self._chunk(body, pos)
                elif op == _OP_MESSAGE:
                    self._message(buf, pos + 9, end)
                elif op == _OP_SCHEMA:
                    self._schema(body)
                elif op == _OP_CHANNEL:
                    self._channel(body)
                elif op == _OP_METADATA:
                    name, p = _string(body, 0)
                    meta, _ = _string_map(body, p)
                    self.out.metadata.append((name, meta))
            except (_CorruptError, struct.error, UnicodeDecodeError) as e:
                raise LogError(f"{self.name}: corrupt {_op_name(op)} at byte {pos}: {e}") from None
            pos = end
            if op == _OP_FOOTER:
                footer = True
                break
        if not footer:
            self.out.truncated = True
            self.out.lost_bytes = n - pos
        return self.out


def _op_name(op: int) -> str:
    return {_OP_CHUNK: "chunk", _OP_MESSAGE: "message", _OP_SCHEMA: "schema"}.get(
        op, "channel" if op == _OP_CHANNEL else f"record {op:#04x}"
    )


def _decompress(comp: str, data: memoryview, size: int, offset: int) -> bytes:
    try:
        if comp == "":
            return bytes(data)
        if comp == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        if comp == "lz4":
            import lz4.frame

            return bytes(lz4.frame.decompress(data))
    except Exception as e:
        raise _CorruptError(f"chunk at byte {offset} does not decompress ({comp}): {e}") from None
    raise _CorruptError(f"chunk at byte {offset} uses unsupported compression {comp!r}")


def _decompress_prefix(comp: str, data: memoryview) -> bytes:
    """As much of a cut-off compressed stream as decodes (streaming decoders)."""
    if comp == "":
        return bytes(data)
    if comp == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompressobj().decompress(bytes(data))
    if comp == "lz4":
        import lz4.frame

        return bytes(lz4.frame.LZ4FrameDecompressor().decompress(bytes(data)))
    return b""


# --- reading -------------------------------------------------------------------------------


@dataclass(frozen=True)
class TopicSummary:
    """One topic of a log: type, message count, first/last stamp (ns; header stamp or log time)."""

    topic: str
    msgtype: str
    count: int
    start_ns: int | None
    end_ns: int | None
    backwards: int = 0  # messages whose stamp is earlier than the one before on this topic


@dataclass(frozen=True)
class LogSummary:
    """What a log holds and what was lost reading it."""

    path: str
    files: tuple[str, ...]
    topics: dict[str, TopicSummary]  # every topic in the log, used or not
    roles: dict[str, str]  # TopicsConfig key → topic name, for the topics present
    message_count: int  # messages on the topics the reader yields
    start_ns: int | None
    end_ns: int | None
    duration_s: float
    command_type: str | None  # Twist / TwistStamped, None when the log has no command
    has_mount: bool
    has_window_truth: bool
    truncated: bool
    lost_bytes: int  # bytes of the last, incomplete record(s) that could not be read
    lost_messages_estimate: int  # from the cut chunk's size; 0 if nothing was cut
    recovered_from_partial_chunk: int
    lost_span_ns: tuple[int, int] | None  # log-time span of the cut chunk not recovered
    warnings: tuple[str, ...]

    def counts(self) -> dict[str, int]:
        """Message count per topic name."""
        return {t: s.count for t, s in self.topics.items()}


def _log_files(path: Path) -> tuple[list[Path], str]:
    """The MCAP files of a log and its storage kind ("mcap" or "sqlite3")."""
    if not path.exists():
        raise LogError(f"{path}: no such file or directory")
    if path.is_file():
        return [path], "mcap"
    meta = path / "metadata.yaml"
    if not meta.is_file():
        mcaps = sorted(path.glob("*.mcap"))
        if not mcaps:
            raise LogError(f"{path}: a directory without metadata.yaml or .mcap files")
        return mcaps, "mcap"
    from ruamel.yaml import YAML

    try:
        info = YAML(typ="safe").load(meta.read_text())["rosbag2_bagfile_information"]
    except Exception as e:
        raise LogError(f"{meta}: not a rosbag2 metadata file ({e})") from None
    storage = str(info.get("storage_identifier", "mcap"))
    if str(info.get("compression_mode", "")).upper() == "FILE":
        raise LogError(f"{path}: file-compressed rosbag2 is not supported; decompress it first")
    if storage == "sqlite3":
        return [path], "sqlite3"
    if storage != "mcap":
        raise LogError(f"{path}: unsupported rosbag2 storage {storage!r}")
    rel = info.get("relative_file_paths") or [p.name for p in sorted(path.glob("*.mcap"))]
    files = [path / r for r in rel]
    for f in files:
        if not f.is_file():
            raise LogError(f"{path}: metadata.yaml lists {f.name}, which is missing")
    return files, "mcap"


def _read_sqlite(path: Path) -> _FileContents:
    """A rosbag2 sqlite3 bag, through rosbags (no truncation recovery there)."""
    from rosbags.rosbag2 import Reader

    out = _FileContents()
    try:
        with Reader(path) as r:
            conns = {
                c.id: _Conn(
                    c.topic,
                    c.msgtype,
                    getattr(c.ext, "serialization_format", "") or "cdr",
                    c.msgdef.data or None,
                )
                for c in r.connections
            }
            out.conns = list(conns.values())
            for c, t, raw in r.messages():
                conns[c.id].messages.append((t, raw))
    except Exception as e:
        raise LogError(f"{path}: cannot read rosbag2 sqlite3 bag: {e}") from None
    return out


def _truth_from_metadata(name: str, meta: dict[str, str]) -> WindowTruth:
    try:
        if meta.get("format", _TRUTH_FORMAT) != _TRUTH_FORMAT:
            raise ValueError(f"unknown format {meta['format']!r}")
        corners = json.loads(meta["corners"])
        c = tuple((float(x), float(y)) for x, y in corners)
        if len(c) < 3 or not all(math.isfinite(v) for xy in c for v in xy):
            raise ValueError("corners must be at least 3 finite [x, y] pairs")
        height = float(json.loads(meta.get("frame_height_m", "0.03")))
        extra = json.loads(meta.get("extra", "{}"))
        if not isinstance(extra, dict):
            raise ValueError("extra must be a JSON object")
    except (KeyError, ValueError, TypeError) as e:
        raise LogError(f"{name}: bad {GROUND_TRUTH_METADATA} metadata: {e}") from None
    return WindowTruth(
        corners=c, frame_height_m=height, extra={str(k): str(v) for k, v in extra.items()}
    )


class LogReader:
    """Reads a log (bare ``.mcap`` or rosbag2 directory) into typed records.

    The file is scanned when the reader is made (cheap: no message is decoded except
    ``tf_static`` and one odometry/scan message for frame names); :meth:`records`
    decodes while it yields. ``require`` names TopicsConfig keys that must have messages.

    Attributes: ``mount`` (base → laser from ``tf_static``, composed through any
    intermediate frames; the base frame is the odometry ``child_frame_id``, the laser
    frame the scans' ``frame_id``; None if absent) and ``window_truth`` (None if absent).
    """

    def __init__(
        self,
        path: str | Path,
        topics: TopicsConfig = TopicsConfig(),  # noqa: B008 - frozen, so sharing is safe
        *,
        require: tuple[str, ...] = ("odom",),
    ) -> None:
        self.path = Path(path)
        self.topics = topics
        for r in require:
            if r not in _ROLE_TYPES:
                raise ConfigError(f"require: unknown topic key {r!r} (one of {list(_ROLE_TYPES)})")
        files, storage = _log_files(self.path)
        contents: list[_FileContents] = []
        for f in files:
            if storage == "sqlite3":
                contents.append(_read_sqlite(f))
                continue
            try:
                data = f.read_bytes()
            except OSError as e:
                raise LogError(f"{f}: cannot read: {e.strerror}") from None
            contents.append(_McapParser(str(f)).parse(data))
        self._files = tuple(str(f) for f in files)
        self._contents = contents
        self._index(contents, require)

    # The scan: route channels to roles, check types, sort by stamp.
    def _index(self, contents: list[_FileContents], require: tuple[str, ...]) -> None:
        name = str(self.path)
        role_of = {getattr(self.topics, r): r for r in _ROLE_TYPES}
        by_topic: dict[str, list[_Conn]] = {}
        for fc in contents:
            for c in fc.conns:
                by_topic.setdefault(c.topic, []).append(c)
        warnings: list[str] = []
        topic_summaries: dict[str, TopicSummary] = {}
        stamps: list[np.ndarray] = []
        self._streams: list[tuple[str, str, str, list[memoryview | bytes], list[int]]] = []
        tf_msgs: list[Any] = []
        for topic, conns in by_topic.items():
            types = {c.msgtype for c in conns}
            role = role_of.get(topic)
            msgs = [m for c in conns for m in c.messages]
            if role is not None and msgs:
                msgtype = conns[0].msgtype
                if len(types) > 1:
                    raise LogError(f"{name}: {topic} carries several types {sorted(types)}")
                if msgtype not in _ROLE_TYPES[role]:
                    want = " or ".join(_ROLE_TYPES[role])
                    raise LogError(f"{name}: {topic} has type {msgtype!r}; expected {want}")
                if conns[0].encoding != "cdr":
                    raise LogError(
                        f"{name}: {topic} uses message encoding {conns[0].encoding!r}; expected cdr"
                    )
                if not rt.ensure_type(msgtype, conns[0].schema):
                    raise LogError(f"{name}: unknown message type {msgtype!r} on {topic}")
                if role == "tf_static":
                    tf_msgs.extend(self._decode(topic, msgtype, raw, t) for t, raw in msgs)
                    st = [t for t, _ in msgs]
                else:
                    try:
                        st = (
                            [rt.header_stamp_ns(raw) for _, raw in msgs]
                            if msgtype in rt.HEADER_TYPES
                            else [t for t, _ in msgs]
                        )
                    except (struct.error, IndexError):
                        raise LogError(f"{name}: corrupt {msgtype} message on {topic}") from None
                    arr = np.asarray(st, dtype=np.int64)
                    back = int(np.count_nonzero(np.diff(arr) < 0)) if len(arr) > 1 else 0
                    if back:
                        warnings.append(f"{topic}: stamps go backwards {back} times (re-sorted)")
                    self._streams.append((role, topic, msgtype, [raw for _, raw in msgs], st))
            else:
                st = [t for c in conns for t, _ in c.messages]
                back = 0
            topic_summaries[topic] = TopicSummary(
                topic=topic,
                msgtype=", ".join(sorted(types)),
                count=len(msgs),
                start_ns=min(st) if st else None,
                end_ns=max(st) if st else None,
                backwards=back if role not in (None, "tf_static") else 0,
            )

        counts = {t: s.count for t, s in topic_summaries.items()}
        present = ", ".join(sorted(t for t, c in counts.items() if c)) or "none"
        for r in require:
            topic = getattr(self.topics, r)
            if not counts.get(topic):
                cut = "; the file is truncated" if any(fc.truncated for fc in contents) else ""
                hint = _remap_hint(r, topic_summaries, counts, self.topics)
                raise LogError(
                    f"{name}: no messages on {topic} (topics present: {present}){cut}{hint}"
                )

        # Merge all streams by a stable sort: equal stamps keep the role order of
        # _STREAM_ROLES (the simulator's record order), then the order stored in the log.
        self._streams.sort(key=lambda x: _STREAM_ROLES.index(x[0]))
        stamps = [np.asarray(x[4], dtype=np.int64) for x in self._streams]
        self._order: np.ndarray
        start: int | None = None
        end: int | None = None
        if stamps:
            all_st = np.concatenate(stamps)
            self._order = np.argsort(all_st, kind="stable")
            self._starts = np.cumsum([0] + [len(s) for s in stamps])
            start, end = int(all_st.min()), int(all_st.max())
        else:
            self._order = np.zeros(0, dtype=np.int64)
            self._starts = np.zeros(1, dtype=np.int64)

        roles_present = {r: getattr(self.topics, r) for r in _ROLE_TYPES}
        roles_present = {r: t for r, t in roles_present.items() if counts.get(t)}
        cmd_type = (
            topic_summaries[self.topics.cmd_vel].msgtype if "cmd_vel" in roles_present else None
        )
        if cmd_type is None:
            warnings.append(
                f"no messages on {self.topics.cmd_vel}:"
                " the estimator falls back to the odometry twist"
            )
        if "imu" not in roles_present:
            warnings.append(
                f"no messages on {self.topics.imu}: no gyro, so the EKF takes the yaw rate"
                " from the command and the window graph estimates no gyro bias"
            )

        self.mount = self._mount(tf_msgs, warnings)
        self.window_truth: WindowTruth | None = None
        for fc in contents:
            for mname, meta in fc.metadata:
                if mname == GROUND_TRUTH_METADATA:
                    self.window_truth = _truth_from_metadata(name, meta)

        truncated = any(fc.truncated for fc in contents)
        lost = sum(fc.lost_bytes for fc in contents)
        lost_est = sum(fc.lost_messages_estimate for fc in contents)
        recovered = sum(fc.recovered_partial for fc in contents)
        span = next((fc.lost_span_ns for fc in contents if fc.lost_span_ns), None)
        if truncated:
            msg = (
                f"{name}: truncated (no MCAP footer): {lost} B of an incomplete record lost"
                + (f", about {lost_est} message(s)" if lost_est else "")
                + (f"; {recovered} messages recovered from the cut chunk" if recovered else "")
            )
            warnings.insert(0, msg)
            log.warning(msg)
        for w in warnings[1 if truncated else 0 :]:
            log.info("%s: %s", name, w)

        self._summary = LogSummary(
            path=name,
            files=self._files,
            topics=topic_summaries,
            roles=roles_present,
            message_count=len(self._order),
            start_ns=start,
            end_ns=end,
            duration_s=(end - start) / 1e9 if start is not None and end is not None else 0.0,
            command_type=cmd_type,
            has_mount=self.mount is not None,
            has_window_truth=self.window_truth is not None,
            truncated=truncated,
            lost_bytes=lost,
            lost_messages_estimate=lost_est,
            recovered_from_partial_chunk=recovered,
            lost_span_ns=span,
            warnings=tuple(warnings),
        )

    def _decode(self, topic: str, msgtype: str, raw: memoryview | bytes, stamp: int) -> Any:
        try:
            return rt.deserialize(raw, msgtype)
        except Exception as e:
            raise LogError(
                f"{self.path}: cannot decode {msgtype} on {topic} at stamp {stamp} ns: {e}"
            ) from None

    def _first(self, role: str) -> Any | None:
        for r, topic, msgtype, raws, st in self._streams:
            if r == role and raws:
                return self._decode(topic, msgtype, raws[0], st[0])
        return None

    def _mount(self, tf_msgs: list[Any], warnings: list[str]) -> Mount | None:
        if not tf_msgs:
            return None
        tree = rt.transforms_from_tf(tf_msgs)
        odom, scan = self._first("odom"), self._first("scan")
        base = (odom.child_frame_id if odom is not None else "") or "base_link"
        laser = (scan.header.frame_id if scan is not None else "") or "laser"
        mount = rt.mount_from_tf(tree, base, laser)
        if mount is None:
            warnings.append(
                f"{self.topics.tf_static}: no transform chain {base} → {laser}"
                f" (frames: {', '.join(sorted(set(tree) | {p for p, _ in tree.values()}))})"
            )
        return mount

    def records(self) -> Iterator[Record]:
        """Command/Odometry/Imu/Scan/TruePose in header-stamp order (Twist: log time).

        Ties (equal stamps) are ordered Command, Odometry, Imu, Scan, TruePose (the
        simulator's order), and within a topic by the order the messages are stored in
        the log (file order, then the rosbag2 file list). Stamps that go backwards are
        re-sorted, not dropped.
        """
        return self._merged(fast=True)

    def records_reference(self) -> Iterator[Record]:
        """:meth:`records` through the rosbags deserialiser only (the reference decode path)."""
        return self._merged(fast=False)

    def _merged(self, *, fast: bool) -> Iterator[Record]:
        # Stream and in-stream index of every merged position (searchsorted over the
        # stream offsets), as Python ints: this loop runs once per message.
        which = np.searchsorted(self._starts, self._order, side="right") - 1
        local = (self._order - self._starts[which]).tolist()
        streams = self._streams
        direct = [rt.fast_decoder(m, r) if fast else None for r, _, m, _, _ in streams]
        is_le = rt.is_cdr_le
        for i, s in zip(local, which.tolist(), strict=True):
            role, topic, msgtype, raws, st = streams[s]
            raw, stamp = raws[i], st[i]
            decode = direct[s]
            if decode is not None and is_le(raw):
                try:
                    rec = decode(raw, stamp)
                except (struct.error, ValueError) as e:
                    raise LogError(
                        f"{self.path}: cannot decode {msgtype} on {topic} at stamp {stamp} ns: {e}"
                    ) from None
            else:
                rec = self._reference_record(role, topic, msgtype, raw, stamp)
            yield rec

    def _reference_record(
        self, role: str, topic: str, msgtype: str, raw: memoryview | bytes, stamp: int
    ) -> Record:
        msg = self._decode(topic, msgtype, raw, stamp)
        f = _FROM_MSG[(msgtype, role)]
        try:
            return rt.command_from_twist(msg, stamp) if f is None else f(msg)
        except Exception as e:
            raise LogError(
                f"{self.path}: bad {msgtype} on {topic} at stamp {stamp} ns: {e}"
            ) from None

    def summary(self) -> LogSummary:
        """Per-topic counts, start/end stamps, duration, truncation losses, warnings."""
        return self._summary

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Drop the file contents held in memory."""
        self._streams = []
        self._contents = []
        self._order = np.zeros(0, dtype=np.int64)


# --- writing -------------------------------------------------------------------------------

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
    "": CompressionType.NONE,
}


def truth_metadata(truth: WindowTruth) -> dict[str, str]:
    """The ``wsr.ground_truth`` metadata map of a window truth (module docstring)."""
    return {
        "format": _TRUTH_FORMAT,
        "corners": json.dumps([[float(x), float(y)] for x, y in truth.corners]),
        "frame_height_m": json.dumps(float(truth.frame_height_m)),
        "extra": json.dumps({str(k): str(v) for k, v in truth.extra.items()}, sort_keys=True),
    }


class LogWriter:
    """Writes records as an MCAP log with ROS 2 schemas; chunked and compressed.

    Use as a context manager. With ``atomic=True`` (default) the log is written to a
    hidden ``.NAME.part`` file next to ``path`` and renamed on :meth:`close`; if the
    ``with`` block raises, the partial file is removed (nothing half-written is left).
    With ``atomic=False`` (recorders) the file is written in place and an exception
    still finishes it, so everything recorded stays readable; a crash leaves every
    chunk ended by :meth:`flush` (or by filling up) readable by :class:`LogReader`.

    ``stamped_commands`` writes commands as TwistStamped instead of Twist.
    """

    def __init__(
        self,
        path: str | Path,
        topics: TopicsConfig = TopicsConfig(),  # noqa: B008 - frozen, so sharing is safe
        *,
        chunk_size: int = 256 * 1024,
        compression: str = "zstd",
        atomic: bool = True,
        stamped_commands: bool = False,
        odom_frame: str = "odom",
        base_frame: str = "base_link",
        laser_frame: str = "laser",
        fsync: bool = True,
    ) -> None:
        self.path = Path(path)
        self.topics = topics
        if compression not in _COMPRESSION:
            raise LogError(f"{self.path}: unknown compression {compression!r} (zstd, lz4 or none)")
        if chunk_size <= 0:
            raise LogError(f"{self.path}: chunk_size must be positive, got {chunk_size}")
        self._atomic = atomic
        self._fsync = fsync
        self._stamped = stamped_commands
        self._frames = (odom_frame, base_frame, laser_frame)
        self._target = self.path.with_name(f".{self.path.name}.part") if atomic else self.path
        try:
            self._stream = self._target.open("wb")
        except OSError as e:
            raise LogError(f"{self.path}: cannot create: {e.strerror}") from None
        self._mcap = McapWriter(
            self._stream,
            chunk_size=chunk_size,
            compression=_COMPRESSION[compression],
        )
        self._mcap.start(profile="ros2", library=_LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._closed = False

    def _channel(self, topic: str, msgtype: str) -> int:
        got = self._channels.get(topic)
        if got is not None:
            if got[1] != msgtype:
                raise LogError(f"{self.path}: {topic} already carries {got[1]}, not {msgtype}")
            return got[0]
        if msgtype not in self._schemas:
            try:
                text = rt.msgdef_text(msgtype)
            except Exception:
                raise LogError(f"{self.path}: unknown message type {msgtype!r}") from None
            self._schemas[msgtype] = self._mcap.register_schema(
                name=msgtype, encoding="ros2msg", data=text.encode()
            )
        cid = self._mcap.register_channel(
            topic=topic, message_encoding="cdr", schema_id=self._schemas[msgtype]
        )
        self._channels[topic] = (cid, msgtype)
        return cid

    def _put(self, topic: str, msgtype: str, msg: object, stamp_ns: int) -> None:
        if self._closed:
            raise LogError(f"{self.path}: write after close")
        if stamp_ns < 0:
            raise LogError(f"{self.path}: {topic} stamp {stamp_ns} ns is negative")
        cid = self._channel(topic, msgtype)
        try:
            data = rt.serialize(msg, msgtype)
        except Exception as e:
            raise LogError(f"{self.path}: cannot serialise {msgtype} for {topic}: {e}") from None
        self._mcap.add_message(
            channel_id=cid, log_time=int(stamp_ns), data=data, publish_time=int(stamp_ns)
        )

    def write(self, record: Record) -> None:
        """Write one record on its topic (Command→cmd_vel, Odometry→odom, Imu→imu, Scan→scan,
        TruePose→ground_truth); the log time is the record's stamp."""
        odom_f, base_f, laser_f = self._frames
        tp = self.topics
        try:
            if isinstance(record, Command):
                if self._stamped:
                    self._put(
                        tp.cmd_vel, rt.TWIST_STAMPED, rt.twist_stamped_msg(record, base_f),
                        record.stamp_ns,
                    )  # fmt: skip
                else:
                    self._put(tp.cmd_vel, rt.TWIST, rt.twist_msg(record), record.stamp_ns)
            elif isinstance(record, Odometry):
                msg = rt.odometry_msg(
                    record.stamp_ns, record.x, record.y, record.theta, record.v, record.omega,
                    frame_id=odom_f, child_frame_id=base_f,
                )  # fmt: skip
                self._put(tp.odom, rt.ODOMETRY, msg, record.stamp_ns)
            elif isinstance(record, Imu):
                self._put(tp.imu, rt.IMU, rt.imu_msg(record, base_f), record.stamp_ns)
            elif isinstance(record, Scan):
                self._put(tp.scan, rt.LASER_SCAN, rt.scan_msg(record, laser_f), record.stamp_ns)
            elif isinstance(record, TruePose):
                msg = rt.odometry_msg(
                    record.stamp_ns, record.x, record.y, record.theta,
                    frame_id=odom_f, child_frame_id=base_f,
                )  # fmt: skip
                self._put(tp.ground_truth, rt.ODOMETRY, msg, record.stamp_ns)
            else:
                raise LogError(f"{self.path}: cannot write a {type(record).__name__}")
        except LogError as e:
            # Message builders name no file; say which log the bad record was meant for.
            if not str(e).startswith(str(self.path)):
                raise LogError(f"{self.path}: {type(record).__name__}: {e}") from None
            raise

    def write_mount(self, mount: Mount, stamp_ns: int = 0) -> None:
        """The laser mount as a ``tf_static`` TFMessage (parent → child)."""
        self._put(self.topics.tf_static, rt.TF_MESSAGE, rt.tf_static_msg(mount, stamp_ns), stamp_ns)

    def write_window_truth(self, truth: WindowTruth) -> None:
        """The true window as the ``wsr.ground_truth`` metadata record."""
        if self._closed:
            raise LogError(f"{self.path}: write after close")
        self._mcap.add_metadata(GROUND_TRUTH_METADATA, truth_metadata(truth))

    def write_message(self, topic: str, msgtype: str, msg: object, stamp_ns: int) -> None:
        """Any rosbags-typed message (e.g. from :func:`path_msg`) on ``topic`` at ``stamp_ns``."""
        self._put(topic, msgtype, msg, stamp_ns)

    def flush(self) -> None:
        """End the current chunk and push it to disk (fsync), so a crash keeps it."""
        if self._closed:
            return
        self._mcap.flush()
        if self._fsync:
            os.fsync(self._stream.fileno())

    def close(self) -> None:
        """Finish the file (summary, footer) and, if atomic, move it into place."""
        if self._closed:
            return
        self._closed = True
        try:
            self._mcap.finish()
            self._stream.flush()
            if self._fsync:
                os.fsync(self._stream.fileno())
        finally:
            self._stream.close()
        if self._atomic:
            self._target.replace(self.path)

    def abort(self) -> None:
        """Stop writing; an atomic writer removes its partial file, an in-place one finishes."""
        if self._closed:
            return
        if not self._atomic:
            self.close()
            return
        self._closed = True
        self._stream.close()
        with contextlib.suppress(FileNotFoundError):
            self._target.unlink()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
