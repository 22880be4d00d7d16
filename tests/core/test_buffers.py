"""Append-only arrays: the same rows as a list would hold; views are stable snapshots."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wsr_gtsam.core.buffers import Rows


@settings(max_examples=40, deadline=None)
@given(
    chunks=st.lists(st.integers(0, 40), min_size=1, max_size=30),
    capacity=st.integers(1, 8),
)
def test_rows_hold_what_was_appended_and_views_do_not_change(
    chunks: list[int], capacity: int
) -> None:
    rng = np.random.default_rng(len(chunks))
    rows = Rows((3,), capacity=capacity)
    kept: list[np.ndarray] = []
    views: list[tuple[np.ndarray, np.ndarray]] = []
    for n in chunks:
        new = rng.normal(size=(n, 3))
        if n == 1:
            rows.append(new[0])
        else:
            rows.extend(new)
        kept.extend(new)
        v = rows.view()
        views.append((v, v.copy()))
    want = np.array(kept).reshape(-1, 3)
    assert len(rows) == len(want)
    np.testing.assert_array_equal(rows.view(), want)
    # every snapshot still shows exactly the rows it had, across reallocations
    for v, at_the_time in views:
        np.testing.assert_array_equal(v, at_the_time)
    if len(want):
        np.testing.assert_array_equal(rows[-1], want[-1])


def test_a_view_is_read_only_and_scalars_keep_their_dtype() -> None:
    stamps = Rows((), np.int64, capacity=2)
    for t in (10, 20, 30):
        stamps.append(t)
    v = stamps.view()
    assert v.dtype == np.int64 and v.tolist() == [10, 20, 30]
    with pytest.raises(ValueError, match="read-only"):
        v[0] = 1
    stamps.append(40)  # still appendable after handing out a read-only view
    assert stamps.view().tolist() == [10, 20, 30, 40]
