"""Logs: MCAP files with ROS 2 messages (``cdr`` encoding, ``ros2msg`` schemas), in and out.

:class:`LogWriter` writes what the simulator and the drivers produce; :class:`LogReader`
reads those, a bare ``.mcap`` from any ROS 2 tool, or a rosbag2 directory
(``metadata.yaml`` + ``.mcap`` files, or ``.db3`` via rosbags). Topics are those of
:class:`~wsr_gtsam.config.TopicsConfig` (remappable); types as in docs/design.md,
"Topics and log format".

Reading makes one non-seeking pass over each file (the summary section is never
needed), so a file cut off mid-recording still yields every complete chunk, plus the
complete messages at the start of the cut chunk. Damage is recovered as ``mcap
recover`` does: chunks are read and CRC-checked with the ``mcap`` package, a damaged
one is skipped and its messages counted as lost, broken framing is crossed by a linear
scan for the next intact chunk (:class:`_McapParser`); :meth:`LogReader.summary`
reports what was lost. Content is checked at the scan against ``input`` limits
(:class:`~wsr_gtsam.config.InputConfig`): wrapped or jumping stamps, inconsistent scan
geometry and bad tf rotations are errors; quaternions off norm 1 and misplaced stamps
are dropped and counted. :func:`repair_log` writes a whole MCAP of what is left.
Messages are decoded with the ``rosbags`` CDR deserialiser only when
:meth:`LogReader.records` yields them; sorting uses the header stamp read straight
from the CDR bytes.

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
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from wsr_gtsam.config import InputConfig, TopicsConfig
from wsr_gtsam.errors import ConfigError, LogError
from wsr_gtsam.io import ros_types as rt
from wsr_gtsam.io.ros_types import path_msg, pointcloud_msg, polygon_msg
from wsr_gtsam.records import Command, Imu, Mount, Odometry, Record, Scan, TruePose, WindowTruth

__all__ = [
    "GROUND_TRUTH_METADATA",
    "LogReader",
    "LogSummary",
    "LogWriter",
    "RepairResult",
    "TopicSummary",
    "path_msg",
    "pointcloud_msg",
    "polygon_msg",
    "repair_log",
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
_OP_MESSAGE_INDEX, _OP_METADATA, _OP_DATA_END = 0x07, 0x0C, 0x0F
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
    schema_encoding: str = ""  # as recorded (for rewriting the channel unchanged)
    schema_data: bytes = b""


@dataclass
class _FileContents:
    conns: list[_Conn] = field(default_factory=list)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    truncated: bool = False
    lost_bytes: int = 0
    lost_span_ns: tuple[int, int] | None = None
    recovered_partial: int = 0
    lost_messages_estimate: int = 0
    name: str = ""
    losses: list[_Loss] = field(default_factory=list)  # damaged chunks skipped
    damaged_spans: list[_Span] = field(default_factory=list)  # resynchronised over
    damaged_records: list[str] = field(default_factory=list)  # other records skipped
    damaged_tail: bool = False  # no intact record after a damaged span
    summary_damaged: bool = False
    orphans: int = 0  # messages on a channel whose definition was lost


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
    """One pass over an MCAP byte buffer; fills schemas, channels, messages, metadata.

    Damage is recovered the way ``mcap recover`` does it: a chunk that fails its CRC
    (or does not decompress, or holds a broken record) is skipped and its messages
    counted as lost (exactly, from the message index records that follow it); a broken
    record framing is resynchronised by a linear scan for the next intact chunk; the
    summary section is never needed, so its damage costs nothing. Chunks are read and
    checked with the ``mcap`` package (``Chunk.read``, ``breakup_chunk`` with CRC
    validation, ``MessageIndex.read``); channels whose definition was lost with a
    damaged chunk are taken from the summary section when it is intact.
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, _Conn] = {}
        self.out = _FileContents(name=name)
        self.msg_bytes = 0
        self.msg_count = 0
        self.last_log_time = 0
        self._data: bytes = b""
        self._summary_tried = False
        self._summary_channels: dict[int, tuple[str, str, int]] = {}
        self._loss: _Loss | None = None  # the skipped chunk whose message indexes follow
        self._span: _Span | None = None  # the damaged span before the next intact chunk
        self.chunk_bytes = 0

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
        self._add_channel(cid, sid, topic, enc)

    def _add_channel(self, cid: int, sid: int, topic: str, enc: str) -> _Conn:
        if sid and sid not in self.schemas:
            self._read_summary()  # its schema record may have been lost with a chunk
        name, schema_enc, data = self.schemas.get(sid, ("", "", b""))
        if sid and sid not in self.schemas:
            raise _CorruptError(f"channel {topic} refers to schema {sid} not defined before it")
        text = data.decode("utf-8", "replace") if schema_enc in ("ros2msg", "") and data else None
        conn = _Conn(topic, name, enc, text, schema_encoding=schema_enc, schema_data=data)
        self.channels[cid] = conn
        self.out.conns.append(conn)
        return conn

    def _conn(self, cid: int) -> _Conn | None:
        """The channel ``cid``, from the data section or (its record lost) the summary."""
        conn = self.channels.get(cid)
        if conn is not None:
            return conn
        self._read_summary()
        got = self._summary_channels.get(cid)
        if got is None:
            return None
        topic, enc, sid = got
        try:
            return self._add_channel(cid, sid, topic, enc)
        except _CorruptError:
            return None

    def _read_summary(self) -> None:
        """Schemas and channels of the summary section (mcap's SeekingReader), if intact."""
        if self._summary_tried:
            return
        self._summary_tried = True
        import io

        from mcap.reader import make_reader

        try:
            summary = make_reader(io.BytesIO(self._data)).get_summary()
        except Exception:  # damaged or absent: nothing to take from it
            return
        if summary is None:
            return
        for sid, sc in summary.schemas.items():
            self.schemas.setdefault(sid, (sc.name, sc.encoding, bytes(sc.data)))
        for cid, ch in summary.channels.items():
            self._summary_channels[cid] = (ch.topic, ch.message_encoding, ch.schema_id)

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

    def _read_chunk(self, b: memoryview, offset: int) -> tuple[Any, int]:
        """The chunk record (mcap ``Chunk``) and its length as its own fields give it."""
        import io

        from mcap.data_stream import ReadDataStream
        from mcap.records import Chunk

        if len(b) < _CHUNK.size + 4 + 8:
            raise _CorruptError(f"chunk at byte {offset} is shorter than its header")
        (clen,) = _U32.unpack_from(b, _CHUNK.size)
        if clen > 16:
            raise _CorruptError(f"chunk at byte {offset} names no known compression")
        (dlen,) = _U64.unpack_from(b, _CHUNK.size + 4 + clen)
        own = _CHUNK.size + 4 + clen + 8 + dlen
        if own > len(b):
            raise _CorruptError(f"chunk at byte {offset} is shorter than its length")
        try:
            chunk = Chunk.read(ReadDataStream(io.BytesIO(bytes(b[:own]))))
        except Exception as e:
            raise _CorruptError(f"chunk at byte {offset}: {e or type(e).__name__}") from None
        return chunk, own

    def _chunk(self, b: memoryview, offset: int) -> int:
        """Read one chunk's records (CRC checked); returns the chunk's own length."""
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import breakup_chunk

        chunk, own = self._read_chunk(b, offset)
        if chunk.compression not in ("", "zstd", "lz4"):
            raise _CorruptError(
                f"chunk at byte {offset} uses unsupported compression {chunk.compression!r}"
            )
        # A size beyond any compression ratio is a damaged field, not a chunk to allocate.
        if chunk.uncompressed_size > max(1 << 20, 4096 * len(chunk.data)):
            raise _CorruptError(f"chunk at byte {offset} claims {chunk.uncompressed_size} B")
        try:
            records = breakup_chunk(chunk, validate_crc=True)
        except Exception as e:
            why = "fails its CRC check" if "crc" in str(e).lower() else f"is unreadable ({e})"
            raise _CorruptError(f"chunk at byte {offset} {why}") from None
        staged: list[tuple[_Conn, int, bytes]] = []
        schemas, channels = dict(self.schemas), dict(self.channels)
        try:
            for r in records:
                if isinstance(r, Schema):
                    self.schemas[r.id] = (r.name, r.encoding, bytes(r.data))
                elif isinstance(r, Channel):
                    if r.id not in self.channels:
                        self._add_channel(r.id, r.schema_id, r.topic, r.message_encoding)
                elif isinstance(r, Message):
                    conn = self._conn(r.channel_id)
                    if conn is None:
                        self.out.orphans += 1
                        continue
                    staged.append((conn, r.log_time, r.data))
        except _CorruptError:
            self.schemas, self.channels = schemas, channels
            raise
        for conn, t, data in staged:
            conn.messages.append((t, data))
            self.last_log_time = t
            self.msg_count += 1
            self.msg_bytes += len(data) + _MSG.size
        self.chunk_bytes += len(b)
        if self._span is not None:
            self._span.after_ns = chunk.message_start_time
            self._span = None
        return own

    def _skip_chunk(self, b: memoryview | None, offset: int, why: str) -> None:
        """Count a damaged chunk as lost; its message indexes, read next, give the count."""
        t0 = t1 = None
        if b is not None and len(b) >= _CHUNK.size:
            t0, t1, _size, _crc = _CHUNK.unpack_from(b, 0)
        self._loss = _Loss(offset, why, t0, t1)
        self.out.losses.append(self._loss)

    def _message_index(self, b: memoryview) -> None:
        import io

        from mcap.data_stream import ReadDataStream
        from mcap.records import MessageIndex

        if self._loss is None:
            return
        try:
            mi = MessageIndex.read(ReadDataStream(io.BytesIO(bytes(b))))
        except Exception:
            return
        self._loss.count = (self._loss.count or 0) + len(mi.records)
        self._loss.stamps.extend(t for t, _ in mi.records)

    def _chunk_extent(self, buf: memoryview, pos: int) -> int | None:
        """A chunk record's length as its own fields give it (None: fields unreadable)."""
        n = len(buf)
        at = pos + 9 + _CHUNK.size
        if at + 4 > n:
            return None
        (clen,) = _U32.unpack_from(buf, at)
        if clen > 16 or at + 4 + clen + 8 > n:
            return None
        (dlen,) = _U64.unpack_from(buf, at + 4 + clen)
        return _CHUNK.size + 4 + clen + 8 + dlen

    def _resync(self, buf: memoryview, start: int) -> int | None:
        """Linear scan from ``start`` for the next record that reads whole: a chunk (CRC
        checked) or the data-end record. Returns its offset, or None."""
        from mcap.stream_reader import get_chunk_data_stream

        data, n = self._data, len(self._data)
        nxt_chunk, nxt_end = data.find(b"\x06", start), data.find(b"\x0f\x04", start)
        while nxt_chunk >= 0 or nxt_end >= 0:
            if nxt_end >= 0 and (nxt_chunk < 0 or nxt_end < nxt_chunk):
                pos, nxt_end = nxt_end, data.find(b"\x0f\x04", nxt_end + 1)
                if pos + 13 <= n and _REC.unpack_from(buf, pos)[1] == 4:
                    end = pos + 13
                    if end == n or data[end] in _KNOWN_OPS:
                        return pos
                continue
            pos, nxt_chunk = nxt_chunk, data.find(b"\x06", nxt_chunk + 1)
            if pos + 9 > n:
                continue
            length = _REC.unpack_from(buf, pos)[1]
            if length < _CHUNK.size + 12 or pos + 9 + length > n:
                continue
            try:
                chunk, _own = self._read_chunk(buf[pos + 9 : pos + 9 + length], pos)
                if chunk.uncompressed_crc and chunk.uncompressed_size <= max(
                    1 << 20, 4096 * len(chunk.data)
                ):
                    get_chunk_data_stream(chunk, validate_crc=True)
                    return pos
            except Exception:  # not a chunk after all: keep scanning
                pass
        return None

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
        except Exception:  # a damaged stream decodes to nothing
            raw = b""
        before = self.msg_count
        try:
            used = self._records(memoryview(raw), partial=True)
        except (_CorruptError, struct.error, UnicodeDecodeError):
            used = 0
        got = self.msg_count - before
        self.out.recovered_partial = got
        # Lost messages: the chunk's unread bytes at the log's mean message size.
        mean = self.msg_bytes / self.msg_count if self.msg_count else 0.0
        left = size - used
        if left > 0:
            # With no message seen yet there is no mean size: count at least one.
            left = min(left, 1 << 30)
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
        self._data = data
        buf = memoryview(data)
        out = self.out
        pos, footer, data_end, last_op = 8, False, False, 0
        while pos + 9 <= n:
            op, length = _REC.unpack_from(buf, pos)
            end = pos + 9 + length
            if data_end:
                # The summary section is never needed: follow its framing to the footer,
                # and stop quietly where it is damaged.
                if op not in _KNOWN_OPS:
                    out.summary_damaged = True
                    break
                if end > n:
                    break
                pos = end
                if op == _OP_FOOTER:
                    footer = True
                    break
                continue
            if op == _OP_CHUNK:
                own = self._chunk_extent(buf, pos)
                alt = pos + 9 + own if own is not None else end
                # A damaged length field would swallow the records after the chunk (or
                # cut it short): trust the chunk's own fields where they lead to a record.
                if alt != end and alt <= n and (alt == n or data[alt] in _KNOWN_OPS):
                    end = alt
            known = op in _KNOWN_OPS or op >= 0x80
            if not known or end > n:
                # A record running past the end is a cut file, unless an intact record
                # follows it (then its length field is what was damaged).
                nxt = self._resync(buf, pos + 1)
                if nxt is None and known and op == _OP_CHUNK:
                    self._partial_chunk(buf[pos + 9 : n])
                    break
                if nxt is None and known:
                    break  # a record cut off by the end of the file: truncated
                span = _Span(pos, nxt if nxt is not None else n, self.last_log_time or None)
                out.damaged_spans.append(span)
                self._span = span
                if nxt is None:
                    out.damaged_tail = True
                    pos = n
                    break
                pos, last_op = nxt, 0
                continue
            body = buf[pos + 9 : end]
            if op != _OP_MESSAGE_INDEX:
                self._loss = None
            try:
                if op == _OP_CHUNK:
                    self._chunk(body, pos)
                elif op == _OP_MESSAGE:
                    self._message(buf, pos + 9, end)
                elif op == _OP_SCHEMA:
                    self._schema(body)
                elif op == _OP_CHANNEL:
                    self._channel(body)
                elif op == _OP_MESSAGE_INDEX:
                    if self._loss is None and last_op not in (_OP_CHUNK, _OP_MESSAGE_INDEX):
                        # index records after something that is no chunk: a chunk whose
                        # record header was damaged into another kind of record
                        self._skip_chunk(None, pos, "a damaged record header")
                    self._message_index(body)
                elif op == _OP_METADATA:
                    name, p = _string(body, 0)
                    meta, _ = _string_map(body, p)
                    out.metadata.append((name, meta))
                elif op == _OP_DATA_END:
                    data_end = True
                elif op == _OP_FOOTER:
                    footer = True
            except (_CorruptError, struct.error, UnicodeDecodeError) as e:
                why = str(e) if op == _OP_CHUNK else f"corrupt {_op_name(op)}: {e}"
                self._skip_chunk(body if op == _OP_CHUNK else None, pos, why)
            pos, last_op = end, op
            if footer:
                break
        if not footer and not out.summary_damaged and not out.damaged_tail:
            out.truncated = True
            out.lost_bytes = n - pos
        per_byte = self.msg_count / self.chunk_bytes if self.chunk_bytes else 0.0
        for sp in out.damaged_spans:
            sp.messages_estimate = round((sp.end - sp.start) * per_byte)
        return out


@dataclass
class _Span:
    """Bytes [start, end) skipped by resynchronisation; log times around them (ns)."""

    start: int
    end: int
    before_ns: int | None
    after_ns: int | None = None
    messages_estimate: int = 0


@dataclass
class _Loss:
    """A damaged chunk that was skipped: where, why, its time range and message count."""

    offset: int
    why: str
    start_ns: int | None
    end_ns: int | None
    count: int | None = None  # from the message index records after it
    stamps: list[int] = field(default_factory=list)


def _op_name(op: int) -> str:
    return {_OP_CHUNK: "chunk", _OP_MESSAGE: "message", _OP_SCHEMA: "schema"}.get(
        op, "channel" if op == _OP_CHANNEL else f"record {op:#04x}"
    )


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
    damaged_chunks: int = 0  # chunks skipped (CRC, compression, broken records)
    damaged_bytes: int = 0  # bytes skipped by resynchronising over broken framing
    lost_messages_damaged: int = 0  # messages lost with them (counted or estimated)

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
    info = _bag_info(meta)
    storage = info["storage_identifier"]
    if info["compression_mode"].upper() == "FILE":
        raise LogError(f"{path}: file-compressed rosbag2 is not supported; decompress it first")
    if storage == "sqlite3":
        return [path], "sqlite3"
    if storage != "mcap":
        raise LogError(f"{meta}: storage_identifier: unsupported rosbag2 storage {storage!r}")
    rel = info["relative_file_paths"] or [p.name for p in sorted(path.glob("*.mcap"))]
    files = [path / r for r in rel]
    for f in files:
        if not f.is_file():
            raise LogError(f"{path}: metadata.yaml lists {f.name}, which is missing")
    return files, "mcap"


def _bag_info(meta: Path) -> dict[str, Any]:
    """The fields of a rosbag2 ``metadata.yaml`` this reader uses, shape-checked.

    Returns ``storage_identifier`` (str), ``compression_mode`` (str) and
    ``relative_file_paths`` (list of relative str paths, possibly empty); anything
    else of the wrong shape is a ``LogError`` naming the first wrong field.
    """
    from ruamel.yaml import YAML

    try:
        doc = YAML(typ="safe").load(meta.read_text())
    except Exception as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise LogError(f"{meta}: not a rosbag2 metadata file (YAML: {first})") from None
    top = "rosbag2_bagfile_information"
    if not isinstance(doc, dict) or top not in doc:
        got = type(doc).__name__ if not isinstance(doc, dict) else "no such key"
        raise LogError(f"{meta}: {top}: expected a mapping at the top level ({got})")
    info = doc[top]
    if not isinstance(info, dict):
        raise LogError(f"{meta}: {top}: expected a mapping, got {_yaml_kind(info)}")
    out: dict[str, Any] = {}
    for key, default in (("storage_identifier", "mcap"), ("compression_mode", "")):
        v = info.get(key, default)
        v = default if v is None else v
        if not isinstance(v, str):
            raise LogError(f"{meta}: {top}.{key}: expected a string, got {_yaml_kind(v)}")
        out[key] = v
    rel = info.get("relative_file_paths")
    rel = [] if rel is None else rel
    if not isinstance(rel, list):
        raise LogError(f"{meta}: {top}.relative_file_paths: expected a list, got {_yaml_kind(rel)}")
    for i, item in enumerate(rel):
        if not isinstance(item, str) or not item:
            raise LogError(
                f"{meta}: {top}.relative_file_paths[{i}]: expected a file name,"
                f" got {_yaml_kind(item)}"
            )
        p = Path(item)
        if p.is_absolute() or ".." in p.parts:
            raise LogError(
                f"{meta}: {top}.relative_file_paths[{i}]: {item!r} is not inside the bag"
            )
    out["relative_file_paths"] = rel
    return out


def _yaml_kind(v: object) -> str:
    if v is None:
        return "null"
    text = repr(v)
    return f"{type(v).__name__} {text if len(text) <= 40 else text[:37] + '...'}"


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


def _damage_report(fc: _FileContents) -> tuple[str, int, int, int, int]:
    """One warning line for a file's damage (empty if none), chunks, bytes, messages and
    nanoseconds of log time lost."""
    parts: list[str] = []
    lost = 0
    stamps: list[int] = []
    if fc.losses:
        counted = [x.count for x in fc.losses if x.count is not None]
        lost += sum(counted)
        for x in fc.losses:
            if x.stamps:
                stamps += [min(x.stamps), max(x.stamps)]
            elif x.start_ns is not None and x.end_ns is not None and x.end_ns >= x.start_ns:
                stamps += [x.start_ns, x.end_ns]
        first = fc.losses[0]
        n = len(fc.losses)
        what = (
            f"{n} damaged chunk{'s' * (n > 1)} skipped (first at byte {first.offset}: {first.why})"
        )
        if len(counted) < n:
            what += f"; {n - len(counted)} without a message index"
        parts.append(what)
    spans = fc.damaged_spans
    nbytes = sum(sp.end - sp.start for sp in spans)
    if spans:
        est = sum(sp.messages_estimate for sp in spans)
        lost += est
        for sp in spans:
            if sp.before_ns is not None and sp.after_ns is not None:
                stamps += [sp.before_ns, sp.after_ns]
        tail = " to the end of the file" if fc.damaged_tail else ""
        parts.append(
            f"{nbytes} B of broken records{tail} skipped over by a linear scan"
            f" (first at byte {spans[0].start}), about {est} messages"
        )
    if fc.orphans:
        lost += fc.orphans
        parts.append(f"{fc.orphans} messages on channels whose definition was lost")
    if not parts:
        return "", 0, 0, 0, 0
    secs = ""
    total = 0
    if len(stamps) >= 2:
        # each damaged piece loses the log time between its first and last message
        total = sum(hi - lo for lo, hi in zip(stamps[::2], stamps[1::2], strict=False))
        secs = f" over {total / 1e9:.2f} s of log time"
    return (
        f"{fc.name}: recovered from damage: {'; '.join(parts)}: {lost} messages{secs} lost",
        len(fc.losses),
        nbytes,
        lost,
        total,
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
        limits: InputConfig = InputConfig(),  # noqa: B008 - frozen, so sharing is safe
    ) -> None:
        self.path = Path(path)
        self.topics = topics
        self.limits = limits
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
                    self._check_stamps(topic, arr)
                    keep = self._check_skew(topic, msgs, arr, warnings)
                    if keep is not None:
                        msgs = [m for m, k in zip(msgs, keep, strict=True) if k]
                        arr = arr[keep]
                        st = arr.tolist()
                    keep = self._check_content(role, topic, msgtype, msgs, arr, warnings)
                    if keep is not None:
                        msgs = [m for m, k in zip(msgs, keep, strict=True) if k]
                        arr = arr[keep]
                        st = arr.tolist()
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
                if any(fc.losses or fc.damaged_spans for fc in contents):
                    cut += "; the file is damaged (what could be read was used)"
                hint = _remap_hint(r, topic_summaries, counts, self.topics)
                raise LogError(
                    f"{name}: no messages on {topic} (topics present: {present}){cut}{hint}"
                )

        self._check_clocks()
        if any(fc.losses or fc.damaged_spans for fc in contents):
            self._check_damage_hole()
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
        damage = [_damage_report(fc) for fc in contents]
        lost_n = sum(d[3] for d in damage)
        kept_n = sum(len(c.messages) for fc in contents for c in fc.conns)
        frac = lost_n / (lost_n + kept_n) if lost_n else 0.0
        if frac > self.limits.max_damage_lost_fraction:
            raise LogError(
                f"{name}: damaged: {lost_n} of {lost_n + kept_n} messages lost ({frac:.0%};"
                f" more than input.max_damage_lost_fraction ="
                f" {self.limits.max_damage_lost_fraction:g}): too little left to estimate"
            )
        for text, *_ in damage:
            if text:
                warnings.insert(0, text)
                log.warning("%s", text)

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
            damaged_chunks=sum(d[1] for d in damage),
            damaged_bytes=sum(d[2] for d in damage),
            lost_messages_damaged=sum(d[3] for d in damage),
        )

    # Content checks at the scan: a log that would give a wrong answer is refused (or
    # its impossible messages dropped and counted) before any estimation starts.
    def _check_stamps(self, topic: str, arr: np.ndarray) -> None:
        """Negative stamps (a wrapped int32 seconds field) or a jump past the gap limit."""
        name, lim = str(self.path), self.limits
        if not len(arr):
            return
        neg = np.flatnonzero(arr < 0)
        if len(neg):
            i = int(neg[0])
            raise LogError(
                f"{name}: {topic}: header stamp {int(arr[i])} ns of message {i} is negative"
                " (its int32 seconds wrapped, or the clock is unset)"
            )
        if len(arr) > 1:
            d = np.diff(arr)
            big = np.flatnonzero(np.abs(d) > lim.max_gap_s * 1e9)
            if len(big):
                i = int(big[0])
                raise LogError(
                    f"{name}: {topic} at stamp {int(arr[i + 1])} ns: the stamp jumps by"
                    f" {d[i] / 1e9:+.6g} s from the message before (more than"
                    f" input.max_gap_s = {lim.max_gap_s:g} s)"
                )

    def _check_skew(
        self,
        topic: str,
        msgs: list[tuple[int, memoryview | bytes]],
        arr: np.ndarray,
        warnings: list[str],
    ) -> np.ndarray | None:
        """Drop messages whose header stamp is far off their recording time (log time).

        Used only where the log times are usable: non-decreasing in file order,
        spanning time, and at the stamps' rate. The usual offset (the topic's median
        of stamp − log time) may be anything (a sensor clock); a message beyond
        ``max_stamp_skew_s`` of it is misplaced in time — re-sorting it would put its
        data at the wrong pose.
        """
        if len(msgs) < 3:
            return None
        logt = np.fromiter((t for t, _ in msgs), dtype=np.int64, count=len(msgs))
        if np.any(np.diff(logt) < 0) or logt[-1] == logt[0]:
            return None
        off = arr - logt
        # The usual offset: a median that occurs, and on a tie the later stamps — a
        # message is received after it is stamped, so extra delay is what misplaces.
        med = int(np.percentile(off, 50, method="higher"))
        bad = np.abs(off - med) > self.limits.max_stamp_skew_s * 1e9
        n = int(np.count_nonzero(bad))
        if not n:
            return None
        # Stamps on a clock running at another rate than the recorder's (simulated time
        # faster than real time) drift from the log times by design: no check then.
        kt, ka = logt[~bad], arr[~bad]
        if len(kt) < 2 or kt[-1] == kt[0] or abs((ka[-1] - ka[0]) / (kt[-1] - kt[0]) - 1) > 0.05:
            return None
        i = int(np.flatnonzero(bad)[0])
        warnings.append(
            f"{topic}: {n} of {len(msgs)} messages dropped: header stamp more than"
            f" input.max_stamp_skew_s = {self.limits.max_stamp_skew_s:g} s off their recording"
            f" time (first at stamp {int(arr[i])} ns, {(off[i] - med) / 1e9:+.6g} s)"
        )
        return np.asarray(~bad)

    def _check_damage_hole(self) -> None:
        """After damage: the longest stretch without odometry must stay estimable."""
        lim = self.limits
        for role, topic, _, _, st in self._streams:
            if role != "odom" or len(st) < 2:
                continue
            arr = np.sort(np.asarray(st, dtype=np.int64))
            d = np.diff(arr)
            i = int(np.argmax(d))
            if d[i] > lim.max_damage_hole_s * 1e9:
                raise LogError(
                    f"{self.path}: damaged: {topic} has a hole of {d[i] / 1e9:.3g} s after stamp"
                    f" {int(arr[i])} ns where data were lost (more than input.max_damage_hole_s"
                    f" = {lim.max_damage_hole_s:g} s): too little left to place the window"
                )

    def _check_clocks(self) -> None:
        """Streams on clocks too far apart to be one recording (the merged stamps' gaps)."""
        name, lim = str(self.path), self.limits
        spans = sorted((st[0], st[-1], topic) for _, topic, _, _, st in self._streams if st)
        end = None
        for lo, hi, topic in spans:
            if end is not None and lo - end[0] > lim.max_gap_s * 1e9:
                raise LogError(
                    f"{name}: {topic} at stamp {lo} ns starts {(lo - end[0]) / 1e9:.6g} s after"
                    f" {end[1]} ends (more than input.max_gap_s = {lim.max_gap_s:g} s):"
                    " the topics are on different clocks"
                )
            if end is None or hi > end[0]:
                end = (hi, topic)

    def _check_content(
        self,
        role: str,
        topic: str,
        msgtype: str,
        msgs: list[tuple[int, memoryview | bytes]],
        stamps: np.ndarray,
        warnings: list[str],
    ) -> np.ndarray | None:
        """Scan geometry (an error) and quaternion norms (a drop); the mask of kept messages."""
        name, lim = str(self.path), self.limits
        if role == "scan":
            for (t, raw), stamp in zip(msgs, stamps.tolist(), strict=True):
                self._check_scan(topic, msgtype, raw, t, stamp)
            return None
        if role not in ("odom", "ground_truth", "imu"):
            return None
        bad: list[tuple[int, float]] = []
        keep = np.ones(len(msgs), dtype=bool)
        for i, ((t, raw), stamp) in enumerate(zip(msgs, stamps.tolist(), strict=True)):
            norm = self._quaternion_norm(role, topic, msgtype, raw, t)
            if norm is not None and not abs(norm - 1.0) <= lim.quaternion_tolerance:
                keep[i] = False
                bad.append((stamp, norm))
        if not bad:
            return None
        what = "pose orientation" if role != "imu" else "orientation"
        if not keep.any():
            raise LogError(
                f"{name}: {topic} at stamp {bad[0][0]} ns: every message's {what} quaternion"
                f" has a norm off 1 by more than {lim.quaternion_tolerance:g}"
                f" (first: {bad[0][1]:.6g})"
            )
        warnings.append(
            f"{topic}: {len(bad)} of {len(msgs)} messages dropped: {what} quaternion norm off 1"
            f" by more than {lim.quaternion_tolerance:g} (first at stamp {bad[0][0]} ns:"
            f" {bad[0][1]:.6g})"
        )
        return keep

    def _quaternion_norm(
        self, role: str, topic: str, msgtype: str, raw: memoryview | bytes, t: int
    ) -> float | None:
        """The norm of a message's quaternion; None where it carries none (IMU cov[0] = −1)."""
        try:
            if rt.is_cdr_le(raw):
                if role == "imu":
                    q, cov0 = rt.imu_orientation(raw)
                    if cov0 == -1.0:
                        return None
                else:
                    q = rt.odometry_quaternion(raw)
            else:
                msg = self._decode(topic, msgtype, raw, t)
                o = msg.orientation if role == "imu" else msg.pose.pose.orientation
                if role == "imu" and float(msg.orientation_covariance[0]) == -1.0:
                    return None
                q = (o.x, o.y, o.z, o.w)
        except (struct.error, ValueError, IndexError):
            return None  # a payload too short: the decoder reports it when it gets there
        return math.sqrt(sum(v * v for v in q)) if all(math.isfinite(v) for v in q) else math.nan

    def _check_scan(
        self, topic: str, msgtype: str, raw: memoryview | bytes, t: int, stamp: int
    ) -> None:
        """angle_increment non-zero and finite; angle_max that of the last ray."""
        name, lim = str(self.path), self.limits
        try:
            if rt.is_cdr_le(raw):
                a_min, a_max, inc, n = rt.scan_geometry(raw)
            else:
                msg = self._decode(topic, msgtype, raw, t)
                a_min, a_max = float(msg.angle_min), float(msg.angle_max)
                inc, n = float(msg.angle_increment), len(msg.ranges)
        except (struct.error, ValueError, IndexError):
            return  # a payload too short: the decoder reports it when it gets there
        where = f"{name}: {topic} at stamp {stamp} ns"
        for field_name, v in (("angle_min", a_min), ("angle_max", a_max)):
            if not math.isfinite(v):
                raise LogError(f"{where}: {field_name} is {v}")
        if n < 2:
            return
        # A clockwise scanner (the RPLIDAR driver) writes a negative increment with
        # angle_max below angle_min: consistent, so fine; zero or non-finite is not.
        if not (math.isfinite(inc) and inc != 0):
            raise LogError(f"{where}: angle_increment is {inc:.6g} (must be non-zero and finite)")
        last = a_min + (n - 1) * inc
        if not abs(last - a_max) <= abs(inc) + lim.scan_angle_tolerance_rad:
            raise LogError(
                f"{where}: angle_max is {a_max:.6g} rad but angle_min + (n−1)·angle_increment"
                f" is {last:.6g} rad (n = {n}): inconsistent scan geometry"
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
        try:
            tree = rt.transforms_from_tf(tf_msgs, self.limits.quaternion_tolerance)
        except LogError as e:
            raise LogError(f"{self.path}: {self.topics.tf_static}: {e}") from None
        odom, scan = self._first("odom"), self._first("scan")
        base = (odom.child_frame_id if odom is not None else "") or "base_link"
        laser = (scan.header.frame_id if scan is not None else "") or "laser"
        try:
            mount = rt.mount_from_tf(tree, base, laser)
        except LogError as e:
            raise LogError(f"{self.path}: {e}") from None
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


# --- repair ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RepairResult:
    """What ``repair_log`` wrote: the new file, its message and channel counts, the damage."""

    path: Path
    messages: int
    channels: int
    metadata: int
    problems: tuple[str, ...]  # what was wrong with the source (empty: it was whole)


def repair_log(src: str | Path, dst: str | Path | None = None) -> RepairResult:
    """Write a complete MCAP (chunks, summary, footer) of what a damaged one still holds.

    Reads ``src`` as :class:`LogReader` does (a footer-less or cut file yields every
    complete chunk and the start of the cut one; damaged chunks are skipped and counted;
    broken framing is resynchronised) and writes every recovered schema, channel,
    message (log-time order; publish time = log time) and metadata record to ``dst``
    (default ``NAME.repaired.mcap`` beside ``src``) with the ``mcap`` writer, so any
    MCAP tool reads it — a footer-less file gives mcap's own non-seeking reader nothing.
    Written to a hidden temporary file and renamed: ``dst`` is whole or untouched.
    """
    source = Path(src)
    target = Path(dst) if dst is not None else source.with_name(f"{source.stem}.repaired.mcap")
    if not source.is_file():
        raise LogError(f"{source}: no such file (repair takes one .mcap file)")
    if target.resolve() == source.resolve():
        raise LogError(f"{source}: the repaired copy must go to another file (--out)")
    try:
        data = source.read_bytes()
    except OSError as e:
        raise LogError(f"{source}: cannot read: {e.strerror}") from None
    fc = _McapParser(str(source)).parse(data)
    problems: list[str] = []
    damage = _damage_report(fc)[0]
    if damage:
        problems.append(damage)
    if fc.truncated:
        problems.append(
            f"{source}: truncated (no MCAP footer): {fc.lost_bytes} B of an incomplete record"
            f" lost; {fc.recovered_partial} messages recovered from the cut chunk"
        )
    if fc.summary_damaged:
        problems.append(f"{source}: summary section damaged (rebuilt)")
    part = target.with_name(f".{target.name}.part")
    try:
        stream = part.open("wb")
    except OSError as e:
        raise LogError(f"{target}: cannot create: {e.strerror}") from None
    n_msgs = 0
    try:
        with stream:
            w = McapWriter(stream, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
            w.start(profile="ros2", library=_LIBRARY)
            schema_ids: dict[tuple[str, str, bytes], int] = {}
            order: list[tuple[int, int, int, memoryview | bytes]] = []
            for i, conn in enumerate(fc.conns):
                key = (conn.msgtype, conn.schema_encoding, conn.schema_data)
                if key not in schema_ids:
                    schema_ids[key] = (
                        w.register_schema(conn.msgtype, conn.schema_encoding, conn.schema_data)
                        if conn.msgtype
                        else 0
                    )
                cid = w.register_channel(conn.topic, conn.encoding, schema_ids[key])
                order += [(t, i, cid, raw) for t, raw in conn.messages]
            order.sort(key=lambda m: (m[0], m[1]))
            for t, _, cid, raw in order:
                w.add_message(cid, log_time=t, data=bytes(raw), publish_time=t)
            n_msgs = len(order)
            for name, meta in fc.metadata:
                w.add_metadata(name, meta)
            w.finish()
        part.replace(target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            part.unlink()
        raise
    for p in problems:
        log.warning("%s", p)
    return RepairResult(target, n_msgs, len(fc.conns), len(fc.metadata), tuple(problems))
