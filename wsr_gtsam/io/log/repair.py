"""Rewriting a damaged MCAP file as a whole one: :func:`repair_log`."""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from wsr_gtsam.errors import LogError
from wsr_gtsam.io.log.mcap_parse import _damage_report, _McapParser
from wsr_gtsam.io.log.writer import _LIBRARY

log = logging.getLogger(__package__)  # the package's one logger, "wsr_gtsam.io.log"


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
