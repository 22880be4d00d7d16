"""``write_frame_dots`` writes exactly what a row-by-row ``csv.writer`` wrote."""

from __future__ import annotations

import csv
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from wsr_gtsam.io.results import DOTS_HEADER, PlacedDots, write_frame_dots

finite = st.floats(allow_nan=False, allow_infinity=False)


def _row_by_row(path: Path, dots: dict[str, PlacedDots]) -> None:
    with path.open("w", encoding="utf-8", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(DOTS_HEADER)
        for stage, d in dots.items():
            for i in range(len(d.xy)):
                w.writerow((stage, int(d.stamps_ns[i]), int(d.keyframe[i]), int(d.side[i]),
                            repr(float(d.xy[i, 0])), repr(float(d.xy[i, 1]))))  # fmt: skip


@settings(max_examples=30, deadline=None)
@given(
    xs=st.lists(st.tuples(finite, finite, st.sampled_from([-0.0, 0.0, 1e-300, -2.5])), max_size=40),
    stamp=st.integers(0, 2**62),
)
def test_bytes_equal_the_row_by_row_writer(
    xs: list[tuple[float, float, float]], stamp: int
) -> None:
    xy = np.array([(a, b if i % 3 else c) for i, (a, b, c) in enumerate(xs)]).reshape(-1, 2)
    n = len(xy)
    d = PlacedDots(
        np.arange(stamp, stamp + n, dtype=np.int64),
        np.arange(n, dtype=np.int64) // 3,
        np.where(np.arange(n) % 2 == 0, 1, -1).astype(np.int8),
        xy,
    )
    dots = {"measured": d, "odd,stage": d, "optimized": d}
    with tempfile.TemporaryDirectory() as tmp:
        a, b = Path(tmp) / "a.csv", Path(tmp) / "b.csv"
        write_frame_dots(a, dots)
        _row_by_row(b, dots)
        assert a.read_bytes() == b.read_bytes()
