"""The chunk splitter of ``mcap_parse`` against the ``mcap`` package's own reader."""

from __future__ import annotations

import io
import zlib

from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from wsr_gtsam.io.log.mcap_parse import _McapParser

_COMPRESSION = {
    "none": CompressionType.NONE,
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
}


def _mcap(
    messages: list[tuple[int, int, bytes]], n_channels: int, compression: str, chunk_size: int
) -> bytes:
    buf = io.BytesIO()
    w = McapWriter(buf, chunk_size=chunk_size, compression=_COMPRESSION[compression])
    w.start()
    sid = w.register_schema("pkg/msg/T", "ros2msg", b"int32 a")
    cids = [w.register_channel(f"/t{i}", "cdr", sid) for i in range(n_channels)]
    for ch, t, data in messages:
        w.add_message(
            cids[ch % n_channels], log_time=t, data=data, publish_time=t, sequence=t % 2**32
        )
    w.finish()
    return buf.getvalue()


@settings(max_examples=40, deadline=None)
@given(
    messages=st.lists(
        st.tuples(st.integers(0, 3), st.integers(0, 2**40), st.binary(max_size=300)), max_size=60
    ),
    n_channels=st.integers(1, 4),
    compression=st.sampled_from(sorted(_COMPRESSION)),
    chunk_size=st.sampled_from([64, 1024, 1 << 20]),
)
def test_chunks_split_as_the_mcap_reader_reads_them(
    messages: list[tuple[int, int, bytes]], n_channels: int, compression: str, chunk_size: int
) -> None:
    data = _mcap(messages, n_channels, compression, chunk_size)
    want: dict[str, list[tuple[int, bytes]]] = {}
    for _, channel, msg in make_reader(io.BytesIO(data)).iter_messages(log_time_order=False):
        want.setdefault(channel.topic, []).append((msg.log_time, bytes(msg.data)))
    got = _McapParser("x.mcap").parse(data)
    have = {c.topic: [(t, bytes(raw)) for t, raw in c.messages] for c in got.conns if c.messages}
    assert have == want
    assert all(c.msgtype == "pkg/msg/T" and c.schema == "int32 a" for c in got.conns)
    assert not got.truncated and not got.losses and not got.damaged_spans


def test_a_chunk_with_a_record_past_its_end_is_skipped_whole() -> None:
    """A message claiming more bytes than its chunk holds damages the chunk: skipped and
    counted (``mcap``'s ``breakup_chunk`` would return it cut short, as if intact)."""
    msgs = [(0, t, bytes([t % 256]) * 40) for t in range(30)]
    data = bytearray(_mcap(msgs, 1, "none", 400))
    # the second chunk's first message claims a length past the chunk: that whole chunk
    # goes, its CRC recomputed so that only the framing inside it is wrong
    p = _McapParser("x.mcap")
    whole = p.parse(bytes(data))
    n_all = sum(len(c.messages) for c in whole.conns)
    first = data.find(b"\x06", 8 + 9)  # after the header record: a chunk opcode
    second = data.find(b"\x06", first + 9 + int.from_bytes(data[first + 1 : first + 9], "little"))
    assert second > first > 0
    body = second + 9
    clen = int.from_bytes(data[body + 28 : body + 32], "little")
    recs = body + 32 + clen + 8
    # skip the schema and channel records repeated at the chunk start, to its first message
    pos = recs
    while data[pos] != 0x05:
        pos += 9 + int.from_bytes(data[pos + 1 : pos + 9], "little")
    data[pos + 1 : pos + 9] = (1 << 20).to_bytes(8, "little")
    end = recs + int.from_bytes(data[recs - 8 : recs], "little")
    data[body + 24 : body + 28] = zlib.crc32(bytes(data[recs:end])).to_bytes(4, "little")
    got = _McapParser("x.mcap").parse(bytes(data))
    assert len(got.losses) == 1 and got.losses[0].count is not None
    kept = sum(len(c.messages) for c in got.conns)
    assert kept + got.losses[0].count == n_all and 0 < kept < n_all
