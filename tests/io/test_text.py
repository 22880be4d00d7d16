"""``io.text.format_rows`` and the files written through it: the bytes of the row-by-row
writers they replaced (``repr`` of each float, ``str`` of each integer), on both paths."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.io.test_frame_dots_writer import _row_by_row  # the writer before format_rows
from wsr_gtsam.io import text
from wsr_gtsam.io.results import TUM_HEADER, PlacedDots, format_tum, write_frame_dots
from wsr_gtsam.io.text import ZeroPadded, format_rows, format_rows_bytes

finite = st.floats(allow_nan=False, allow_infinity=False)
# magnitudes where Arrow's text and repr's part ways, and their neighbours
EDGES = [0.0, -0.0, 1.0, -2.0, 1e-4, -1e-4, 9.999999999999999e-05, 0.00010000000000000002]
EDGES += [1e6, 999999.9999999999, 1e16, 1e15 + 0.5, 5e-324, 1.7976931348623157e308, 0.1, 1 / 3]


@pytest.fixture(params=["python", "arrow"])
def path_kind(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run a test on the Python path and, with the threshold at 0, on Arrow's."""
    if request.param == "arrow":
        monkeypatch.setattr(text, "ARROW_MIN_VALUES", 0)
        monkeypatch.setattr(text, "CHUNK_ROWS", 7)  # several chunks even on small tables
    return str(request.param)


def _reference(x: np.ndarray, k: np.ndarray, pad: np.ndarray) -> str:
    return "".join(
        f"a{v!r};{int(i)}|{int(p):09d}\n"
        for v, i, p in zip(x.tolist(), k.tolist(), pad.tolist(), strict=True)
    )


def test_edge_values_and_many_magnitudes(path_kind: str) -> None:
    rng = np.random.default_rng(3)
    n = 20_000
    x = np.concatenate(
        [
            EDGES,
            rng.normal(0.0, 2.0, n),
            10.0 ** rng.uniform(-9.0, 18.0, n) * rng.choice([-1.0, 1.0], n),
            np.round(rng.normal(0.0, 100.0, 200)),  # integral floats
        ]
    )
    k = rng.integers(-(2**62), 2**62, len(x))
    pad = rng.integers(0, 10**9, len(x))
    got = format_rows(["a", x, ";", k, "|", ZeroPadded(pad, 9)])
    assert got == _reference(x, k, pad)
    raw = format_rows_bytes(["a", x, ";", k, "|", ZeroPadded(pad, 9)])
    assert raw == _reference(x, k, pad).encode("utf-8")


@settings(max_examples=40, deadline=None)
@given(xs=st.lists(finite, min_size=1, max_size=30), arrow=st.booleans())
def test_any_finite_float(xs: list[float], arrow: bool) -> None:
    x = np.array(xs)
    k = np.arange(len(x), dtype=np.int64) - 3
    pad = np.arange(len(x), dtype=np.int64) * 12345
    old = text.ARROW_MIN_VALUES
    text.ARROW_MIN_VALUES = 0 if arrow else old
    try:
        assert format_rows(["a", x, ";", k, "|", ZeroPadded(pad, 9)]) == _reference(x, k, pad)
    finally:
        text.ARROW_MIN_VALUES = old


def test_bad_columns_are_refused() -> None:
    with pytest.raises(ValueError, match="at least one array"):
        format_rows(["a", ","])
    with pytest.raises(ValueError, match="rows"):
        format_rows([np.zeros(2), ",", np.zeros(3)])
    with pytest.raises(ValueError, match="negative"):
        format_rows([ZeroPadded(np.array([1, -1]), 9)])
    assert format_rows([np.zeros(0), ","]) == ""


def _tum_row_by_row(stamps: np.ndarray, poses: np.ndarray) -> str:
    """The TUM writer before ``format_rows``, line by line."""
    lines = [TUM_HEADER]
    half = 0.5 * poses[:, 2]
    qz, qw = np.sin(half), np.cos(half)
    for k in range(len(stamps)):
        ns = int(stamps[k])
        sign = "-" if ns < 0 else ""
        s, rem = divmod(abs(ns), 1_000_000_000)
        lines.append(
            f"{sign}{s}.{rem:09d} {float(poses[k, 0])!r} {float(poses[k, 1])!r} 0.0 0.0 0.0 "
            f"{float(qz[k])!r} {float(qw[k])!r}"
        )
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("negative", [False, True])
def test_tum_bytes_equal_the_row_by_row_writer(path_kind: str, negative: bool) -> None:
    rng = np.random.default_rng(5)
    n = 3000
    stamps = 1_700_000_000_000_000_000 + np.cumsum(rng.integers(1, 10**8, n))
    stamps[:3] = [0, 5, 1_000_000_000]
    if negative:
        stamps[7] = -1_500_000_001
    poses = np.column_stack([rng.normal(0, 1, n), rng.normal(0, 1e-5, n), rng.uniform(-4, 4, n)])
    poses[:4] = [[0.0, 1.0, 0.0], [-0.0, 2.0, np.pi], [1e-9, 3.0, 1e-7], [5.0, -7.0, -np.pi]]
    assert format_tum(stamps, poses) == _tum_row_by_row(stamps, poses)


def test_frame_dots_bytes_equal_the_row_by_row_writer(path_kind: str, tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    n = 2500
    xy = rng.normal(0.0, 1.5, (n, 2))
    xy[:6] = [[0.0, -0.0], [1.0, 2e-5], [-3e-4, 1e7], [0.5, -0.25], [1e-300, 4.0], [7.0, 0.1]]
    d = PlacedDots(
        1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 33_333_333,
        np.arange(n, dtype=np.int64) // 25,
        np.where(rng.random(n) < 0.5, 1, -1).astype(np.int8),
        xy,
    )
    dots = {"measured": d, "ekf, odd": d, "optimized": PlacedDots.from_arrays(np.zeros((0, 2)))}
    write_frame_dots(tmp_path / "a.csv", dots)
    _row_by_row(tmp_path / "b.csv", dots)
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
