"""``wsr repair``: a damaged or footer-less MCAP becomes a whole one any MCAP tool reads."""

from __future__ import annotations

from io import BytesIO
from pathlib import Path

import pytest
from mcap.reader import NonSeekingReader, make_reader
from typer.testing import CliRunner

from tests.io.test_log import TRUTH, _chunk_spans, make_records, write_log
from wsr_gtsam.cli import app
from wsr_gtsam.errors import LogError
from wsr_gtsam.io.log import LogReader, LogWriter, repair_log
from wsr_gtsam.records import Odometry

MS = 1_000_000


def _footerless(tmp_path: Path) -> tuple[Path, list[Odometry]]:
    """A recorder killed mid-recording: flushed chunks, no summary, no footer."""
    p = tmp_path / "crash.mcap"
    w = LogWriter(p, atomic=False, chunk_size=1 << 20)
    w.write_window_truth(TRUTH)
    odo = [Odometry(i * MS, float(i), 0.0, 0.0) for i in range(40)]
    for o in odo:
        w.write(o)
    w.flush()
    w._stream.close()  # the process dies here: never finished
    return p, odo


def test_footerless_recording_is_made_whole(tmp_path: Path) -> None:
    p, odo = _footerless(tmp_path)
    # mcap's own non-seeking reader gives nothing from it: it fails at the cut
    with p.open("rb") as f, pytest.raises(Exception):  # noqa: B017 - whatever it raises
        list(NonSeekingReader(f).iter_messages())
    r = repair_log(p)
    assert r.path == tmp_path / "crash.repaired.mcap" and r.messages == 40
    assert r.problems and "truncated" in r.problems[0]
    with r.path.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        assert len(list(reader.iter_messages())) == 40
    with r.path.open("rb") as f:
        assert len(list(NonSeekingReader(BytesIO(f.read())).iter_messages())) == 40
    rd = LogReader(r.path)
    assert list(rd.records()) == odo and not rd.summary().truncated
    assert rd.window_truth == TRUTH


def test_damaged_chunk_is_left_out_and_reported(tmp_path: Path) -> None:
    recs = make_records(30)
    p = write_log(tmp_path / "ok.mcap", recs, chunk_size=3000)
    data = bytearray(p.read_bytes())
    a, b = _chunk_spans(p)[2]
    data[(a + b) // 2] ^= 0xFF
    q = tmp_path / "bad.mcap"
    q.write_bytes(bytes(data))
    r = repair_log(q, tmp_path / "fixed.mcap")
    assert "1 damaged chunk skipped" in r.problems[0]
    fixed = LogReader(r.path)
    assert fixed.summary().damaged_chunks == 0
    assert len(list(fixed.records())) == len(list(LogReader(q).records()))


def test_repair_refuses_to_overwrite_its_source(tmp_path: Path) -> None:
    p, _ = _footerless(tmp_path)
    with pytest.raises(LogError, match="must go to another file"):
        repair_log(p, p)


def test_cli_repair(tmp_path: Path) -> None:
    p, _ = _footerless(tmp_path)
    out = tmp_path / "fixed.mcap"
    res = CliRunner().invoke(app, ["repair", str(p), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert f"wrote {out}: 40 messages" in res.output
    res = CliRunner().invoke(app, ["repair", str(tmp_path / "nope.mcap")])
    assert res.exit_code == 1 and "nope.mcap" in res.output
