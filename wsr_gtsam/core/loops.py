"""Online loop detection, Algorithm 1 (eq. 15), fed one keyframe at a time.

At keyframe t, once the distance travelled since the loop start s exceeds
``d_thr``, ``V_t = Δᵀ W Δ`` with ``Δ = x_t − x_s`` (heading wrapped) is formed;
if ``V_{t−1}`` is a strict local minimum (below ``V_{t−2}`` and ``V_t``) that
passes the gate, the loop ``(s, t−1)`` is reported — one keyframe after its end,
so it runs online — and the next loop starts at ``t``. Any number of laps.

Gates:

* ``fixed`` (paper): ``V_{t−1} < V_thr``.
* ``mahalanobis`` (default): ``δᵀ (P_rel + S)⁻¹ δ < chi2_gate`` with
  ``δ = g(x_s, x_{t−1}) − r`` and ``P_rel`` the covariance of ``x_{t−1}`` given
  ``x_s``, propagated along the between edges from s
  (``P ← J_x P J_xᵀ + J_d Σ J_dᵀ``, the compounding that eq. 19 inverts).
  It scales with the drift that can have built up, where a fixed V_thr misses
  loops once the drift exceeds its ≈ 13 cm.

Every keyframe produces one ``LoopCandidate`` record when it is judged as a
possible loop end (the loop start is logged as such; the last keyframes, not yet
driven past, are still pending), so the log explains every decision. With
``loops.confirm_m > 0`` (default preset) the local minimum must hold over that
much travel either side, which delays the report accordingly (see LoopDetector).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wsr_gtsam.config.schema import AdjustConfig, LoopConfig, as_array
from wsr_gtsam.core.estimate import Loop, LoopCandidate
from wsr_gtsam.core.graph import loop_error
from wsr_gtsam.core.model import compose_jacobians, world_difference
from wsr_gtsam.types import FloatArray


@dataclass
class _Entry:
    k: int
    pose: FloatArray
    P_rel: FloatArray
    V: float
    d: float  # distance travelled from the loop start to this keyframe (m)
    edge_d: FloatArray | None = None
    edge_sigma: FloatArray | None = None


class LoopDetector:
    """Algorithm 1, causal: ``add`` each keyframe; returns a ``Loop`` when one closes.

    ``confirm_m = 0`` is Algorithm 1 exactly (a strict local minimum against its two
    neighbours, reported one keyframe later). With ``confirm_m > 0`` (default preset)
    the minimum must also hold against every keyframe within ``confirm_m`` of travel
    before and after it, and is reported once that much has been driven past it: a
    heading wiggle while approaching the start makes spurious minima of V (seen in
    simulation 25 cm before the start), which a zero-offset loop factor would then pin
    onto the start. The next loop starts at the keyframe after the end, as in the paper.
    """

    def __init__(self, config: LoopConfig, adjust: AdjustConfig) -> None:
        self.config = config
        self.W = as_array(config.W)
        self.r = np.array(adjust.r, dtype=float)
        self.S = as_array(adjust.S)
        self.loops: list[Loop] = []
        self.candidates: list[LoopCandidate] = []
        self._s: _Entry | None = None
        self._hist: list[_Entry] = []  # keyframes since the loop start s (s first)
        self._next = 0  # index in _hist of the next keyframe to judge

    def _value(self, pose: FloatArray) -> float:
        assert self._s is not None
        dlt = world_difference(self._s.pose, pose)
        return float(dlt @ self.W @ dlt)

    def add(
        self,
        k: int,
        pose: FloatArray,
        edge_d: FloatArray | None = None,
        edge_sigma: FloatArray | None = None,
    ) -> Loop | None:
        """Feed keyframe ``k`` (EKF pose) and the between edge (d, Σ) that reached it.

        Returns the loop that closed, if any (``loops`` lists them all).
        """
        pose = np.asarray(pose, dtype=float)
        if self._s is None:
            self._start(_Entry(k, pose, np.zeros((3, 3)), 0.0, 0.0, edge_d, edge_sigma))
            return None
        prev = self._hist[-1]
        d = prev.d + float(np.hypot(pose[0] - prev.pose[0], pose[1] - prev.pose[1]))
        P_rel = prev.P_rel
        if edge_d is not None and edge_sigma is not None:
            Jx, Jd = compose_jacobians(prev.pose, edge_d)
            P_rel = Jx @ P_rel @ Jx.T + Jd @ edge_sigma @ Jd.T
        self._hist.append(_Entry(k, pose, P_rel, self._value(pose), d, edge_d, edge_sigma))
        return self._judge()

    def _judge(self) -> Loop | None:
        c = self.config
        h = self._hist
        while self._next < len(h) - 1:
            i = self._next
            b, t = h[i], h[i + 1]
            if h[-1].d - b.d < c.confirm_m:
                return None  # not driven far enough past b yet
            self._next += 1
            if t.d <= c.d_thr:  # d_total at t, as in Algorithm 1
                self.candidates.append(LoopCandidate(b.k, t.d, b.V, False, "below d_thr"))
                continue
            lo, hi = i - 1, i + 1
            while lo > 0 and h[lo - 1].d >= b.d - c.confirm_m:
                lo -= 1
            while hi + 1 < len(h) and h[hi + 1].d <= b.d + c.confirm_m:
                hi += 1
            if not all(b.V < h[j].V for j in range(lo, hi + 1) if j != i):
                self.candidates.append(LoopCandidate(b.k, t.d, b.V, False, "not a local minimum"))
                continue
            ok, why, m2 = self._gate(b)
            self.candidates.append(LoopCandidate(b.k, t.d, b.V, ok, why, mahalanobis=m2))
            if not ok:
                continue
            assert self._s is not None
            loop = Loop(self._s.k, b.k, b.V, (float(self.r[0]), float(self.r[1]), float(self.r[2])))
            self.loops.append(loop)
            rest = h[i + 1 :]
            self._start(rest[0])
            for e in rest[1:]:  # re-judge what was driven past b against the new start
                self.add(e.k, e.pose, e.edge_d, e.edge_sigma)
            return loop
        return None

    def _gate(self, b: _Entry) -> tuple[bool, str, float]:
        assert self._s is not None
        c = self.config
        if c.gate == "fixed":
            if c.V_thr > b.V:
                return True, "accepted", float("nan")
            return False, "V >= V_thr", float("nan")
        dlt = loop_error(self._s.pose, b.pose, self.r)
        m2 = float(dlt @ np.linalg.solve(b.P_rel + self.S, dlt))
        if m2 < c.chi2_gate:
            return True, "accepted", m2
        return False, "mahalanobis >= chi2_gate", m2

    def _start(self, e: _Entry) -> None:
        self._s = _Entry(e.k, e.pose, np.zeros((3, 3)), 0.0, 0.0)
        self._hist = [self._s]
        self._next = 1
        self.candidates.append(LoopCandidate(e.k, 0.0, 0.0, False, "loop start"))
