"""A non-seeking MCAP parser that recovers what a damaged or cut-off file still holds.

Chunks are decompressed, CRC-checked and split into records here (as the ``mcap``
package's ``breakup_chunk`` does, at a fraction of its cost per record, and keeping the
messages as slices of the decompressed bytes); a damaged one is skipped and its
messages counted as lost, broken framing is crossed by a linear scan for the
next intact chunk, and a file cut off mid-chunk yields the complete messages at the
start of the cut chunk (as ``mcap recover`` does). Internal to :mod:`wsr_gtsam.io.log`.

:meth:`_McapParser.parse` is one loop of about 90 lines on purpose: it is a single state
machine over the record framing, and its break/continue decisions read best together.
"""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass, field

from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import MessageIndex

from wsr_gtsam.errors import LogError

_MAGIC = b"\x89MCAP0\r\n"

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
    summary section is never needed, so its damage costs nothing. Chunks are split by
    ``_chunk_records`` (CRC checked as ``mcap``'s ``breakup_chunk`` checks it), message
    indexes read with ``mcap``'s ``MessageIndex.read``; channels whose definition was
    lost with a damaged chunk are taken from the summary section when it is intact.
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

    def _read_chunk(self, b: memoryview, offset: int) -> tuple[_ChunkHead, int]:
        """The chunk record's fields and its length as those fields give it."""
        if len(b) < _CHUNK.size + 4 + 8:
            raise _CorruptError(f"chunk at byte {offset} is shorter than its header")
        t0, t1, size, crc = _CHUNK.unpack_from(b, 0)
        (clen,) = _U32.unpack_from(b, _CHUNK.size)
        if clen > 16:
            raise _CorruptError(f"chunk at byte {offset} names no known compression")
        at = _CHUNK.size + 4 + clen
        (dlen,) = _U64.unpack_from(b, at)
        own = at + 8 + dlen
        if own > len(b):
            raise _CorruptError(f"chunk at byte {offset} is shorter than its length")
        try:
            comp = str(b[_CHUNK.size + 4 : at], "utf-8")
        except UnicodeDecodeError:
            raise _CorruptError(f"chunk at byte {offset}: its compression is no text") from None
        return _ChunkHead(t0, t1, size, crc, comp, b[at + 8 : own]), own

    def _chunk(self, b: memoryview, offset: int) -> int:
        """Read one chunk's records (CRC checked); returns the chunk's own length."""
        chunk, own = self._read_chunk(b, offset)
        if chunk.compression not in ("", "zstd", "lz4"):
            raise _CorruptError(
                f"chunk at byte {offset} uses unsupported compression {chunk.compression!r}"
            )
        # A size beyond any compression ratio is a damaged field, not a chunk to allocate.
        if chunk.uncompressed_size > max(1 << 20, 4096 * len(chunk.data)):
            raise _CorruptError(f"chunk at byte {offset} claims {chunk.uncompressed_size} B")
        try:
            data = _chunk_data(chunk)
        except Exception as e:
            why = "fails its CRC check" if "crc" in str(e).lower() else f"is unreadable ({e})"
            raise _CorruptError(f"chunk at byte {offset} {why}") from None
        staged: list[tuple[_Conn, int, memoryview]] = []
        schemas, channels = dict(self.schemas), dict(self.channels)
        try:
            self._chunk_records(memoryview(data), offset, staged)
        except (_CorruptError, struct.error, UnicodeDecodeError) as e:
            self.schemas, self.channels = schemas, channels
            if isinstance(e, _CorruptError):
                raise
            raise _CorruptError(f"chunk at byte {offset} is unreadable ({e})") from None
        for conn, t, raw in staged:
            conn.messages.append((t, raw))
            self.msg_bytes += len(raw) + _MSG.size
        if staged:
            self.last_log_time = staged[-1][1]
            self.msg_count += len(staged)
        self.chunk_bytes += len(b)
        if self._span is not None:
            self._span.after_ns = chunk.message_start_time
            self._span = None
        return own

    def _chunk_records(
        self, b: memoryview, offset: int, staged: list[tuple[_Conn, int, memoryview]]
    ) -> None:
        """The schema, channel and message records of a chunk's decompressed bytes: the
        messages go to ``staged`` (slices of ``b``, no copy), the definitions to the parser.

        Every record is framed by its own length; one that runs past the chunk, or a
        message shorter than its header, makes the whole chunk damaged.
        """
        pos, n = 0, len(b)
        rec, msg, conns = _REC.unpack_from, _MSG.unpack_from, self.channels
        head = _MSG.size
        last_cid, last_conn = -1, None
        while pos < n:
            if pos + 9 > n:
                raise _CorruptError(f"chunk at byte {offset} ends inside a record header")
            op, length = rec(b, pos)
            start, end = pos + 9, pos + 9 + length
            if end > n:
                raise _CorruptError(f"chunk at byte {offset}: a record runs past its end")
            if op == _OP_MESSAGE:
                if length < head:
                    raise _CorruptError(f"chunk at byte {offset}: a message shorter than 22 B")
                cid, _seq, log_time, _pub = msg(b, start)
                if cid != last_cid:
                    last_cid, last_conn = cid, (conns.get(cid) or self._conn(cid))
                if last_conn is None:
                    self.out.orphans += 1
                else:
                    staged.append((last_conn, log_time, b[start + head : end]))
            elif op == _OP_SCHEMA:
                self._schema(b[start:end])
                last_cid = -1
            elif op == _OP_CHANNEL:
                cid, sid = struct.unpack_from("<HH", b, start)
                if cid not in conns:
                    topic, p = _string(b[start:end], 4)
                    enc, p = _string(b[start:end], p)
                    self._add_channel(cid, sid, topic, enc)
                last_cid = -1
            pos = end

    def _skip_chunk(self, b: memoryview | None, offset: int, why: str) -> None:
        """Count a damaged chunk as lost; its message indexes, read next, give the count."""
        t0 = t1 = None
        if b is not None and len(b) >= _CHUNK.size:
            t0, t1, _size, _crc = _CHUNK.unpack_from(b, 0)
        self._loss = _Loss(offset, why, t0, t1)
        self.out.losses.append(self._loss)

    def _message_index(self, b: memoryview) -> None:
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
                    _chunk_data(chunk)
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


@dataclass(frozen=True, slots=True)
class _ChunkHead:
    """A chunk record's fields; ``data`` is the (compressed) records, a slice of the file."""

    message_start_time: int
    message_end_time: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    data: memoryview


def _chunk_data(chunk: _ChunkHead) -> bytes | memoryview:
    """A chunk's records decompressed and CRC-checked (as ``mcap``'s ``breakup_chunk``)."""
    data: bytes | memoryview
    if chunk.compression == "zstd":
        import zstandard  # (imported with mcap already: a dictionary look-up per chunk)

        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = bytes(lz4.frame.decompress(chunk.data))
    else:
        data = chunk.data
    if chunk.uncompressed_crc != 0:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise ValueError(
                f"crc validation failed: expected {chunk.uncompressed_crc}, calculated {crc}"
            )
    return data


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
        import zstandard  # lazy: only a cut-off zstd chunk needs the streaming decoder

        return zstandard.ZstdDecompressor().decompressobj().decompress(bytes(data))
    if comp == "lz4":
        import lz4.frame  # lazy: only a cut-off lz4 chunk needs the streaming decoder

        return bytes(lz4.frame.LZ4FrameDecompressor().decompress(bytes(data)))
    return b""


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
