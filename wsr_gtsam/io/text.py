"""Numbers as text, a column at a time: the bytes Python's ``str``/``repr`` would write.

The result files hold every float as ``repr`` writes it (the shortest text that
reads back to the same float) and every integer as ``str`` does. Formatting a
large file value by value in Python costs about a microsecond per value; Arrow's
cast of a column to strings does it in C. Both produce the shortest round-trip
digits, but they lay them out differently in places: Arrow writes integral floats
without ``.0`` (``1`` for ``1.0``) and switches to exponent form at other
magnitudes than ``repr`` (which is positional for 1e-4 ≤ |x| < 1e16). So Arrow's
text is used only where the two agree — non-integral floats with 1e-4 ≤ |x| <
1e6, and all integers — and every other value is formatted by ``repr`` itself.

Below ``ARROW_MIN_VALUES`` values a table is formatted in Python: importing
pyarrow costs more than it saves on a small file, and the bytes are the same.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    import pyarrow as pa

ARROW_MIN_VALUES = 100_000
"""Values (rows × array columns) from which a table is formatted by Arrow."""
CHUNK_ROWS = 262_144
"""Rows formatted at once (bounds the memory of the text and Arrow's 32-bit offsets)."""
_SAFE_LO, _SAFE_HI = 1e-4, 1e6  # |x| where Arrow's float text is repr's (non-integral x)


@dataclass(frozen=True)
class ZeroPadded:
    """Non-negative integers written with at least ``width`` digits (``f"{v:0{width}d}"``)."""

    values: npt.NDArray[np.integer[Any]]
    width: int

    def __len__(self) -> int:
        return len(self.values)


Column = npt.NDArray[Any] | ZeroPadded | str
"""One column of a table: an integer or float array (one value per row), zero-padded
integers, or a text written as it is on every row (separators are such columns)."""


def _py_text(col: Column, lo: int, hi: int) -> list[str] | str:
    if isinstance(col, str):
        return col
    if isinstance(col, ZeroPadded):
        w = col.width
        return [f"{v:0{w}d}" for v in np.asarray(col.values[lo:hi], dtype=np.int64).tolist()]
    a = col[lo:hi]
    if np.issubdtype(a.dtype, np.floating):
        return list(map(float.__repr__, a.astype(float).tolist()))
    return list(map(str, a.astype(np.int64).tolist()))


def _python_rows(columns: Sequence[Column], n: int) -> str:
    texts = [_py_text(c, 0, n) for c in columns]
    cols = [[t] * n if isinstance(t, str) else t for t in texts]
    return "".join("".join(r) + "\n" for r in zip(*cols, strict=True))


def _arrow_floats(a: npt.NDArray[Any]) -> pa.Array:
    import pyarrow as pa
    import pyarrow.compute as pc

    x = np.ascontiguousarray(a, dtype=float)
    mag = np.abs(x)
    odd = ~((mag >= _SAFE_LO) & (mag < _SAFE_HI) & (x != np.trunc(x)))
    text = pc.cast(pa.array(x), pa.string())
    if odd.any():
        fixed = pa.array(list(map(float.__repr__, x[odd].tolist())), type=pa.string())
        text = pc.replace_with_mask(text, pa.array(odd), fixed)
    return text


def _arrow_rows(columns: Sequence[Column], lo: int, hi: int) -> bytes:
    import pyarrow as pa
    import pyarrow.compute as pc

    parts: list[Any] = []
    for c in columns:
        if isinstance(c, str):
            parts.append(c)
        elif isinstance(c, ZeroPadded):
            v = pa.array(np.asarray(c.values[lo:hi], dtype=np.int64))
            parts.append(pc.utf8_lpad(pc.cast(v, pa.string()), c.width, "0"))
        elif np.issubdtype(c.dtype, np.floating):
            parts.append(_arrow_floats(c[lo:hi]))
        else:
            parts.append(pc.cast(pa.array(np.asarray(c[lo:hi], dtype=np.int64)), pa.string()))
    line = pc.binary_join_element_wise(*parts, "\n", "")  # each row ends with a newline
    line = pa.concat_arrays([line])  # a fresh array: offset 0, its text from byte 0
    end = int(np.frombuffer(line.buffers()[1], dtype=np.int32)[len(line)])
    text: bytes = line.buffers()[2].slice(0, end).to_pybytes()
    return text


def format_rows(columns: Sequence[Column]) -> str:
    """One line per row: the columns' texts one after the other, each float as ``repr``
    and each integer as ``str`` would write it, every line ended by a newline.

    Array columns must have one entry per row (a float or integer dtype); put the
    separators in as ``str`` columns. Negative ``ZeroPadded`` values are not supported."""
    text = _format(columns)
    return text if isinstance(text, str) else text.decode("utf-8")


def format_rows_bytes(columns: Sequence[Column]) -> bytes:
    """``format_rows(columns)`` encoded as UTF-8, without the text in between (a large
    file's bytes go from Arrow's buffer to the file)."""
    text = _format(columns)
    return text.encode("utf-8") if isinstance(text, str) else text


def _format(columns: Sequence[Column]) -> str | bytes:
    arrays = [c for c in columns if not isinstance(c, str)]
    if not arrays:
        raise ValueError("format_rows: at least one array column is needed")
    n = len(arrays[0])
    if any(len(c) != n for c in arrays):
        raise ValueError(f"format_rows: columns of {[len(c) for c in arrays]} rows")
    for c in arrays:
        if isinstance(c, ZeroPadded) and n and int(np.min(c.values)) < 0:
            raise ValueError("format_rows: a zero-padded column has a negative value")
    if n * len(arrays) < ARROW_MIN_VALUES:
        return _python_rows(columns, n)
    return b"".join(
        _arrow_rows(columns, lo, min(n, lo + CHUNK_ROWS)) for lo in range(0, n, CHUNK_ROWS)
    )
