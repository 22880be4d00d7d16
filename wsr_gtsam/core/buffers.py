"""Append-only arrays for the streams an estimator keeps (states, odometry, gyro, face dots).

A live run snapshots everything received so far about once a second for the
window refresh; rebuilding arrays from Python lists of small arrays would make
that snapshot grow with the drive. ``Rows`` appends in amortised O(1) and
hands out its filled part as a read-only view, with no copy. A view stays valid
and unchanged while more rows are appended: rows are only ever written past
the end of every view handed out, and a reallocation leaves the old buffer to
the views that still hold it. So a snapshot may go to another thread.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt


class Rows:
    """Rows of a fixed trailing shape, appended one or many at a time.

    Single rows (``append``) are collected in a Python list and written into the
    array in one conversion when the rows are next read (``view``, indexing,
    ``extend``): a per-row numpy assignment costs more than the estimator's whole
    per-message work. So a row given to ``append`` must not change until then
    (the estimator passes fresh floats, tuples and lists).
    """

    def __init__(
        self, tail: tuple[int, ...] = (), dtype: npt.DTypeLike = float, capacity: int = 1024
    ) -> None:
        self._buf: npt.NDArray[Any] = np.empty((max(int(capacity), 1), *tail), dtype=dtype)
        self._n = 0
        self._pending: list[Any] = []  # appended rows not yet in _buf

    def __len__(self) -> int:
        return self._n + len(self._pending)

    def _reserve(self, n: int) -> None:
        if n > len(self._buf):
            grown = np.empty((max(n, 2 * len(self._buf)), *self._buf.shape[1:]), self._buf.dtype)
            grown[: self._n] = self._buf[: self._n]
            self._buf = grown

    def _write(self, a: npt.NDArray[Any]) -> None:
        self._reserve(self._n + len(a))
        self._buf[self._n : self._n + len(a)] = a
        self._n += len(a)

    def _settle(self) -> None:
        """Write the pending single rows into the array (one conversion for all)."""
        if self._pending:
            rows, self._pending = self._pending, []
            self._write(np.asarray(rows, dtype=self._buf.dtype).reshape(-1, *self._buf.shape[1:]))

    def append(self, row: npt.ArrayLike) -> None:
        """One row (shape ``tail``, or its values row-major); read at the next view."""
        self._pending.append(row)

    def extend(self, rows: npt.ArrayLike) -> None:
        """Several rows (shape ``(k, *tail)``)."""
        self._settle()
        self._write(np.asarray(rows, dtype=self._buf.dtype).reshape(-1, *self._buf.shape[1:]))

    def view(self) -> npt.NDArray[Any]:
        """The rows so far, read-only, sharing memory (no copy)."""
        self._settle()
        v = self._buf[: self._n]
        v.flags.writeable = False
        return v

    def __getitem__(self, index: Any) -> Any:
        return self.view()[index]
