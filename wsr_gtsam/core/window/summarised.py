"""What a sliding live refresh keeps of the dots of its summarised keyframes.

Once keyframes are marginalised (``live.LiveWindowGraph``), their poses are
held and their dot factors live on in the linear summary. Their dots still
count in two places, and both would make every refresh cost grow with the
drive if recomputed from all dots:

* the σ of the active dots (``assemble.graph_dot_sigma``): the dots of one
  edge whose profile-bias bounds share a sign form one correlated group, and
  the group's size and the medians that pin its bias span the whole drive;
* the displayed estimate: every dot placed, its edge, the residual RMS.

:class:`SummarisedDots` freezes those dots when their keyframes leave the
window — placement, association and residual at that refresh's solution —
and keeps, per edge, the sorted residuals of each group (so the medians of
old ∪ active dots are found by bisection in O(log) of the old part) and the
sums of the inliers' coordinates (so their residual RMS at any later window
is exact: the residual is linear in the dot).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from wsr_gtsam.config.schema import Config
from wsr_gtsam.core.buffers import Rows
from wsr_gtsam.core.window.assemble import _MIN_PIN_DOTS, graph_dot_sigma
from wsr_gtsam.core.window.model import WindowModel
from wsr_gtsam.core.window.problem import AnchoredDots
from wsr_gtsam.types import BoolArray, FloatArray, IntArray

_EMPTY = np.zeros(0)


class SummarisedDots:
    """The frozen dots of summarised keyframes and their per-edge statistics (module doc)."""

    def __init__(self) -> None:
        self._n = 0
        self.xy = Rows((2,))  # odom (m), placed by the held poses
        self.edge = Rows((), np.int64)  # −1: not associated
        self.groups: dict[tuple[int, float], FloatArray] = {}  # (edge, sign) → sorted residuals
        self.refs: dict[int, FloatArray] = {}  # edge → sorted residuals of unbiased dots
        # the edge lines (α, d) the kept residuals are measured to (those of the first
        # freeze), and per edge the mean of the frozen dots on it: at a later window
        # the residuals move by how far that line moved at that point (module doc)
        self._lines: tuple[FloatArray, FloatArray] | None = None
        self._at = np.zeros((0, 3))  # per edge: n, Σx, Σy of the grouped dots
        self._origin: FloatArray | None = None  # the sums' reference point (odom, m)
        self._sums = np.zeros((0, 6))  # per edge: n, Σx, Σy, Σx², Σxy, Σy² of the inliers

    @property
    def n_summarised(self) -> int:
        """Dots in the statistics (those of summarised keyframes)."""
        return self._n

    def add_placed(self, xy: FloatArray, edge: IntArray) -> None:
        """The next dots of the problem in its order, placed (odom, m) and associated, frozen."""
        self.xy.extend(xy)
        self.edge.extend(edge)

    def add_statistics(
        self,
        xy: FloatArray,
        edge: IntArray,
        residual: FloatArray,
        bias: FloatArray | None,
        inlier: BoolArray,
        n_edges: int,
        lines: tuple[FloatArray, FloatArray] | None = None,
    ) -> None:
        """Count dots of newly summarised keyframes in the statistics.

        ``xy``: placed (odom, m), ``edge``: associated (−1: none), ``residual``:
        signed distance to it (m), ``bias``: profile-bias bounds (m; None: not
        used), ``inlier``: counted in the residual RMS. ``lines``: the edge lines
        (α rad, d m) the residuals were measured to; the kept ones are then
        measured to the first freeze's lines, and ``sigmas`` moves them to its
        own (None: taken as they are).
        """
        self._n += len(xy)
        if lines is not None:
            if self._lines is None:
                self._lines = (np.array(lines[0], dtype=float), np.array(lines[1], dtype=float))
            a0, d0 = self._lines
            e = np.clip(edge, 0, None)
            residual = np.where(
                edge >= 0, xy[:, 0] * np.cos(a0[e]) + xy[:, 1] * np.sin(a0[e]) - d0[e], np.nan
            )
        if len(self._at) < n_edges:
            self._at = np.vstack([self._at, np.zeros((n_edges - len(self._at), 3))])
        on_edge = edge >= 0
        for c, v in enumerate((np.ones(int(on_edge.sum())), xy[on_edge, 0], xy[on_edge, 1])):
            self._at[:, c] += np.bincount(edge[on_edge], weights=v, minlength=n_edges)[
                : len(self._at)
            ]
        if bias is not None:
            b = np.asarray(bias, dtype=float)
            sign = np.sign(b)
            for j in np.unique(edge[edge >= 0]):
                on = edge == j
                ref = residual[on & (np.abs(b) == 0.0)]
                if len(ref):
                    self.refs[int(j)] = _merged(self.refs.get(int(j), _EMPTY), ref)
                for sg in (-1.0, 1.0):
                    grp = residual[on & (sign == sg)]
                    if len(grp):
                        key = (int(j), sg)
                        self.groups[key] = _merged(self.groups.get(key, _EMPTY), grp)
        if len(self._sums) < n_edges:
            self._sums = np.vstack([self._sums, np.zeros((n_edges - len(self._sums), 6))])
        use = inlier & (edge >= 0)
        if not np.any(use):
            return
        if self._origin is None:
            self._origin = xy[use].mean(axis=0)
        p = xy[use] - self._origin
        e = edge[use]
        x, y = p[:, 0], p[:, 1]
        for c, v in enumerate((np.ones(len(e)), x, y, x * x, x * y, y * y)):
            self._sums[:, c] += np.bincount(e, weights=v, minlength=n_edges)[: len(self._sums)]

    def shift(self, lines: tuple[FloatArray, FloatArray] | None) -> FloatArray:
        """Per edge: how far the kept residuals move to ``lines`` (m; first order, module doc)."""
        m = len(self._at)
        if lines is None or self._lines is None or m == 0:
            return np.zeros(m)
        a0, d0 = self._lines
        a1, d1 = np.asarray(lines[0], dtype=float)[:m], np.asarray(lines[1], dtype=float)[:m]
        n = np.maximum(self._at[:, 0], 1.0)
        x, y = self._at[:, 1] / n, self._at[:, 2] / n
        return np.asarray(
            x * (np.cos(a1) - np.cos(a0[:m])) + y * (np.sin(a1) - np.sin(a0[:m])) - (d1 - d0[:m]),
            dtype=float,
        )

    def sigmas(
        self,
        dots: AnchoredDots,
        config: Config,
        edge_of: IntArray,
        residual: FloatArray,
        lines: tuple[FloatArray, FloatArray] | None = None,
    ) -> FloatArray:
        """``assemble.dot_sigmas`` of the active ``dots`` with the frozen ones in their groups.

        Equals ``graph_dot_sigma`` over the frozen and the active dots together
        (the frozen at their frozen association, their residuals moved to the
        current edge ``lines`` when given), read from the active dots and the
        kept sorted residuals only.
        """
        shift = self.shift(lines)
        wc = config.window
        base = graph_dot_sigma(
            dots.range_m, dots.sigma, None, None, wc.dot_sigma_m, wc.dot_sigma_per_m
        )
        if not wc.profile_bias or dots.bias is None:
            return base
        bias = np.asarray(dots.bias, dtype=float)
        b, sign = np.abs(bias), np.sign(bias)
        if not np.any(b > 0.0):
            return base
        e = np.asarray(edge_of, dtype=np.int64)
        r = np.asarray(residual, dtype=float)
        n = np.ones(len(b))
        b = b.copy()
        for j in np.unique(e[(e >= 0) & (b > 0.0)]):
            sj = float(shift[j]) if j < len(shift) else 0.0
            ref_old = self.refs.get(int(j), _EMPTY)
            ref_new = np.sort(r[(e == j) & (b == 0.0)])
            n_ref = len(ref_old) + len(ref_new)
            ref_stats: tuple[float, float] | None = None
            for sg in (-1.0, 1.0):
                grp = np.flatnonzero((e == j) & (sign == sg))
                if len(grp) == 0:
                    continue
                g_old = self.groups.get((int(j), sg), _EMPTY)
                n_g = len(g_old) + len(grp)
                n[grp] = n_g
                if n_g < _MIN_PIN_DOTS or n_ref < _MIN_PIN_DOTS:
                    continue
                # the kept residuals move by sj: the statistics of (old + sj) ∪ new
                # are those of old ∪ (new − sj), moved by sj (the MAD not at all)
                if ref_stats is None:
                    rn = ref_new - sj
                    mr = union_median(ref_old, rn)
                    ref_stats = (mr + sj, union_mad(ref_old, rn, mr))
                rg = np.sort(r[grp]) - sj
                mg = union_median(g_old, rg)
                m = mg + sj - ref_stats[0]
                s = 1.4826 * math.hypot(
                    union_mad(g_old, rg, mg) / math.sqrt(n_g), ref_stats[1] / math.sqrt(n_ref)
                )
                b[grp] = np.minimum(b[grp], math.hypot(m, 2.0 * s))
        return np.asarray(np.sqrt(base**2 + n * b**2), dtype=float)

    def residual_squares(
        self, model: WindowModel, values: gtsam.Values
    ) -> tuple[FloatArray, FloatArray]:
        """Per edge: the frozen inliers' count and Σ residual² (m²) to ``values``' edge lines."""
        m = model.n_edges
        sums = np.zeros((m, 6))
        sums[: min(m, len(self._sums))] = self._sums[:m]
        if self._origin is None:
            return sums[:, 0], np.zeros(m)
        alpha, d = model.lines(values)
        c, s = np.cos(alpha), np.sin(alpha)
        d0 = d - (c * self._origin[0] + s * self._origin[1])
        n, sx, sy, sxx, sxy, syy = sums.T
        sq = c * c * sxx + 2 * c * s * sxy + s * s * syy - 2 * d0 * (c * sx + s * sy) + n * d0**2
        return n, np.maximum(sq, 0.0)


def _merged(old: FloatArray, new: FloatArray) -> FloatArray:
    """``old`` (sorted) with ``new`` inserted, sorted."""
    new = np.sort(np.asarray(new, dtype=float))
    return np.insert(old, np.searchsorted(old, new), new) if len(old) else new


def union_kth(a: FloatArray, b: FloatArray, k: int) -> float:
    """The k-th smallest (0-based) of two sorted arrays together, in O(log)."""
    lo, hi = max(0, k + 1 - len(b)), min(k + 1, len(a))
    while lo < hi:  # i from a and k+1−i from b: the smallest i with a[i] ≥ b[k−i]
        i = (lo + hi) // 2
        if a[i] < b[k - i]:
            lo = i + 1
        else:
            hi = i
    j = k + 1 - lo
    return float(max(a[lo - 1] if lo > 0 else -np.inf, b[j - 1] if j > 0 else -np.inf))


def union_median(a: FloatArray, b: FloatArray) -> float:
    """``np.median`` of two sorted arrays together."""
    n = len(a) + len(b)
    if n % 2:
        return union_kth(a, b, n // 2)
    return 0.5 * (union_kth(a, b, n // 2 - 1) + union_kth(a, b, n // 2))


def union_mad(a: FloatArray, b: FloatArray, center: float) -> float:
    """``np.median(|x − center|)`` over a long sorted ``a`` and a short ``b`` together."""
    n = len(a) + len(b)
    db = np.sort(np.abs(np.asarray(b, dtype=float) - center))
    if n % 2:
        return _kth_deviation(a, db, center, n // 2)
    return 0.5 * (_kth_deviation(a, db, center, n // 2 - 1) + _kth_deviation(a, db, center, n // 2))


def _kth_deviation(a: FloatArray, db: FloatArray, c: float, k: int) -> float:
    """The k-th smallest (0-based) of |a − c| (``a`` sorted) and ``db`` (sorted) together.

    The value range is narrowed by counting (binary searches in ``a``) until
    few candidates are left, which are then sorted.
    """

    def count(t: FloatArray) -> IntArray:
        return (  # type: ignore[no-any-return]
            np.searchsorted(a, c + t, side="right")
            - np.searchsorted(a, c - t, side="left")
            + np.searchsorted(db, t, side="right")
        )

    top = max(
        abs(float(a[0]) - c) if len(a) else 0.0,
        abs(float(a[-1]) - c) if len(a) else 0.0,
        float(db[-1]) if len(db) else 0.0,
    )
    lo, hi = 0.0, 2.0 * top + 1e-300  # hi beyond the largest, whatever the rounding of c ± t
    n_lo, n_hi = count(np.array([lo, hi]))
    if n_lo >= k + 1:
        return 0.0
    for _ in range(64):
        if n_hi - n_lo <= 256 or hi - lo <= 1e-15 * hi:
            break
        ts = np.linspace(lo, hi, 66)[1:-1]
        cnt = count(ts)
        i = int(np.searchsorted(cnt, k + 1, side="left"))  # first with count ≥ k+1
        if i > 0:
            lo, n_lo = float(ts[i - 1]), int(cnt[i - 1])
        if i < len(ts):
            hi, n_hi = float(ts[i]), int(cnt[i])
    r0, r1 = np.searchsorted(a, [c + lo, c + hi], side="right")
    l0, l1 = np.searchsorted(a, [c - hi, c - lo], side="left")
    b0, b1 = np.searchsorted(db, [lo, hi], side="right")
    devs = np.concatenate([a[r0:r1] - c, c - a[l0:l1], db[b0:b1]])
    return float(np.sort(devs)[k - int(n_lo)])
