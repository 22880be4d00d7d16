"""Hostile logs at the reader: malformed rosbag2 metadata, damaged chunks, framing, summary."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.io.test_log import _chunk_spans, _messages_in, make_records, write_log
from wsr_gtsam.errors import LogError
from wsr_gtsam.io.log import LogReader

TOP = "rosbag2_bagfile_information"


@pytest.mark.parametrize(
    ("text", "field"),
    [
        (f"{TOP}: hello\n", TOP),
        (f"{TOP}: [1, 2]\n", TOP),
        (f"{TOP}:\n", TOP),
        ("- a\n- list\n", TOP),
        ("42\n", TOP),
        (f"{TOP}:\n  relative_file_paths: 42\n", f"{TOP}.relative_file_paths"),
        (f"{TOP}:\n  relative_file_paths: [null]\n", f"{TOP}.relative_file_paths[0]"),
        (f"{TOP}:\n  relative_file_paths: [a.mcap, {{x: 1}}]\n", f"{TOP}.relative_file_paths[1]"),
        (f"{TOP}:\n  relative_file_paths: [../../x.mcap]\n", f"{TOP}.relative_file_paths[0]"),
        (f"{TOP}:\n  storage_identifier: [mcap]\n", f"{TOP}.storage_identifier"),
        (f"{TOP}:\n  compression_mode: {{x: 1}}\n", f"{TOP}.compression_mode"),
        (f"{TOP}: {{storage_identifier: mcap", "not a rosbag2 metadata file (YAML"),
    ],
)
def test_malformed_metadata_names_the_first_wrong_field(
    tmp_path: Path, text: str, field: str
) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    write_log(bag / "bag_0.mcap", make_records(5))
    (bag / "metadata.yaml").write_text(text)
    with pytest.raises(LogError) as e:
        LogReader(bag)
    msg = str(e.value)
    assert msg.startswith(f"{bag / 'metadata.yaml'}: {field}") and "\n" not in msg


def test_zeroed_summary_costs_nothing(tmp_path: Path) -> None:
    """The summary is never needed: zeroing it loses no message and warns of no loss."""
    recs = make_records(30)
    p = write_log(tmp_path / "ok.mcap", recs, chunk_size=3000)
    data = bytearray(p.read_bytes())
    start = int.from_bytes(data[-28:-20], "little")
    data[start : len(data) - 37] = bytes(len(data) - 37 - start)
    q = tmp_path / "zeroed.mcap"
    q.write_bytes(bytes(data))
    rd = LogReader(q)
    assert len(list(rd.records())) == len(recs)
    s = rd.summary()
    assert not s.truncated and s.damaged_chunks == 0 and s.lost_messages_damaged == 0


def test_broken_framing_is_resynchronised(tmp_path: Path) -> None:
    """A deleted span breaks the record framing: a linear scan finds the next chunk."""
    recs = make_records(40)
    p = write_log(tmp_path / "ok.mcap", recs, chunk_size=3000)
    data = p.read_bytes()
    spans = _chunk_spans(p)
    a, b = spans[3]
    cut = data[: a + 5] + data[a + 200 :]  # the fourth chunk loses its header and some data
    q = tmp_path / "cut.mcap"
    q.write_bytes(cut)
    rd = LogReader(q)
    got = list(rd.records())
    lost = _messages_in(data, a, b - a)
    assert len(got) == len(recs) - lost
    s = rd.summary()
    assert s.damaged_bytes > 0 and not s.truncated
    assert "linear scan" in s.warnings[0] and s.warnings[0].startswith(str(q))


def test_channel_definitions_lost_with_a_chunk_come_from_the_summary(tmp_path: Path) -> None:
    """The first chunk defines the channels; when it is lost the summary's copies serve."""
    recs = make_records(40)
    p = write_log(tmp_path / "ok.mcap", recs, chunk_size=3000)
    data = bytearray(p.read_bytes())
    a, b = _chunk_spans(p)[0]
    data[(a + b) // 2] ^= 0x55
    q = tmp_path / "first.mcap"
    q.write_bytes(bytes(data))
    rd = LogReader(q)
    lost = _messages_in(p.read_bytes(), a, b - a)
    # the tf_static message of the first chunk is no record; the rest are
    assert len(list(rd.records())) == len(recs) - (lost - 1)
    assert rd.summary().damaged_chunks == 1


def test_nothing_left_is_a_one_line_error(tmp_path: Path) -> None:
    """When every chunk is damaged the error says so, naming the file."""
    p = write_log(tmp_path / "ok.mcap", make_records(20), chunk_size=3000)
    data = bytearray(p.read_bytes())
    for a, b in _chunk_spans(p):
        data[(a + b) // 2] ^= 0xFF
    q = tmp_path / "all.mcap"
    q.write_bytes(bytes(data))
    with pytest.raises(LogError) as e:
        LogReader(q)
    msg = str(e.value)
    assert msg.startswith(f"{q}: no messages on /odom") and "damaged" in msg and "\n" not in msg
