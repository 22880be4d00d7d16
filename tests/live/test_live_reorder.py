"""The reorder buffer: jittered records released in stamp order, late ones dropped and counted."""

from __future__ import annotations

import logging

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wsr_gtsam.live.reorder import ReorderBuffer
from wsr_gtsam.records import Command, Imu, Odometry, Record


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.integers(0, 10_000), min_size=1, max_size=60),
    st.lists(st.integers(0, 150), min_size=60, max_size=60),
)
def test_reorder_buffer_releases_jittered_records_in_stamp_order(
    base: list[int], jitter: list[int]
) -> None:
    """Arrival jitter within the window: every record released, sorted as the log reader sorts."""
    stamps = sorted(base)
    recs: list[Record] = []
    for i, s in enumerate(stamps):
        recs.append(Odometry(s * 1000, 0, 0, 0) if i % 2 else Command(s * 1000, 0.0, 0.0))
    arrival = sorted(range(len(recs)), key=lambda i: recs[i].stamp_ns + jitter[i] * 1000)
    buf = ReorderBuffer(200_000)
    out: list[Record] = []
    for i in arrival:
        out += [r for r, _ in buf.push(recs[i], 0.0)]
    out += [r for r, _ in buf.flush()]
    assert buf.dropped == {}
    key = [(r.stamp_ns, 0 if isinstance(r, Command) else 1) for r in out]
    assert key == sorted(key) and len(out) == len(recs)


def test_reorder_buffer_drops_what_comes_after_the_window(caplog: pytest.LogCaptureFixture) -> None:
    buf = ReorderBuffer(200_000_000)
    out = []
    for s in (0, 100, 300, 500):
        out += buf.push(Odometry(s * 1_000_000, 0, 0, 0), 0.0)
    assert [r.stamp_ns for r, _ in out] == [0, 100_000_000, 300_000_000]
    with caplog.at_level(logging.WARNING):
        assert buf.push(Imu(200_000_000, (0, 0, 0)), 0.0) == []  # before 300 ms, already out
    assert buf.dropped == {"/imu": 1} and "dropped" in caplog.text
    assert [r.stamp_ns for r, _ in buf.push(Odometry(400_000_000, 0, 0, 0), 0.0)] == []
    assert [r.stamp_ns for r, _ in buf.flush()] == [400_000_000, 500_000_000]
