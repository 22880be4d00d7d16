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
    """Rows of a fixed trailing shape, appended one or many at a time."""

    def __init__(
        self, tail: tuple[int, ...] = (), dtype: npt.DTypeLike = float, capacity: int = 1024
    ) -> None:
        self._buf: npt.NDArray[Any] = np.empty((max(int(capacity), 1), *tail), dtype=dtype)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def _reserve(self, n: int) -> None:
        if n > len(self._buf):
            grown = np.empty((max(n, 2 * len(self._buf)), *self._buf.shape[1:]), self._buf.dtype)
            grown[: self._n] = self._buf[: self._n]
            self._buf = grown

    def append(self, row: npt.ArrayLike) -> None:
        """One row (shape ``tail``)."""
        self._reserve(self._n + 1)
        self._buf[self._n] = row
        self._n += 1

    def extend(self, rows: npt.ArrayLike) -> None:
        """Several rows (shape ``(k, *tail)``)."""
        a = np.asarray(rows, dtype=self._buf.dtype).reshape(-1, *self._buf.shape[1:])
        self._reserve(self._n + len(a))
        self._buf[self._n : self._n + len(a)] = a
        self._n += len(a)

    def view(self) -> npt.NDArray[Any]:
        """The rows so far, read-only, sharing memory (no copy)."""
        v = self._buf[: self._n]
        v.flags.writeable = False
        return v

    def __getitem__(self, index: Any) -> Any:
        return self.view()[index]
