"""What ``report.png`` draws of many dots and poses: even subsamples, taken before drawing
(and before sending them to the report process), without importing matplotlib."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

from wsr_gtsam.errors import ResultError

MAX_PLOTTED_DOTS = 4000  # per stage and panel: enough to see the frame, cheap to draw
MAX_PLOTTED_TRUTH = 5000  # true poses per line of Figures 12–14 (the simulator's run at 30 Hz)


def _dots_xy(d: object) -> np.ndarray:
    xy = np.asarray(getattr(d, "xy", d), dtype=float)
    if xy.size == 0:
        return np.zeros((0, 2))
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ResultError(f"report: frame dots must be (N, 2), got shape {xy.shape}")
    return xy


def _decimated(xy: np.ndarray, n_max: int = MAX_PLOTTED_DOTS) -> np.ndarray:
    """Every k-th row so that at most ``n_max`` remain (an even, deterministic subsample)."""
    return xy if len(xy) <= n_max else xy[:: -(-len(xy) // n_max)]


def plotted(
    dots_by_stage: Mapping[str, object] | None,
    truth_poses: tuple[npt.ArrayLike, npt.ArrayLike] | None,
) -> tuple[dict[str, np.ndarray], tuple[np.ndarray, np.ndarray] | None]:
    """The dots ((N, 2) per stage; arrays or objects with ``.xy``) and true poses that
    the report draws: even subsamples of at most ``MAX_PLOTTED_DOTS`` dots and
    ``MAX_PLOTTED_TRUTH`` poses (the first and last kept). Taking them again changes
    nothing, so a caller may send these to another process instead of every dot."""
    dots = {k: _decimated(_dots_xy(v)) for k, v in (dots_by_stage or {}).items()}
    if truth_poses is None:
        return dots, None
    ts = np.asarray(truth_poses[0], dtype=np.int64)
    tp = np.asarray(truth_poses[1], dtype=float)
    if len(ts) > MAX_PLOTTED_TRUTH and len(tp) == len(ts):
        k = -(-(len(ts) - 1) // (MAX_PLOTTED_TRUTH - 1))
        keep = np.r_[np.arange(0, len(ts) - 1, k), len(ts) - 1]
        ts, tp = ts[keep], tp[keep]
    return dots, (ts, tp)
