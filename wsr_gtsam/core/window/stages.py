"""The batch solve's growing stages as a fixed-lag smoother: cost linear in the drive.

``batch.solve_window_graph`` solves the window graph over growing prefixes of
the path (stages) so that the prediction of new keyframes never runs beyond
an association gate. Re-solving each prefix from scratch costs the whole
prefix per stage, quadratic in the drive. :class:`FixedLagStages` keeps one
smoother over the stages instead:

* every keyframe's factors are built when it enters (its dot summaries, at the
  association of its dots with the current window, and its odometry edges),
  in blocks of ``window.factor_block_keyframes`` keyframes;
* a block is re-associated and rebuilt only when what places its dots moved by
  more than ``window.stage_reassociate_m`` since it was built (its keyframes,
  the window's corners, the mount variables); the dots associated in one pass
  share each edge's profile-bias term among themselves (``assemble.dot_sigmas``);
* once more than ``window.stage_window_keyframes`` plus a third of it are
  active, the factors on the oldest blocks are linearised at the current
  solution and their keyframes and bias segments eliminated (Schur
  complement): the exact Gaussian marginal of the linearised old part on the
  separator (first active keyframe, window, calibration, mount, gyro scale,
  boundary bias), kept as one ``LinearContainerFactor``, as the live sliding
  window does (``live.py``). Each stage's Levenberg–Marquardt solve then works
  on a bounded graph.

A loop whose one end is already eliminated becomes a prior on its other end
through the held pose. What comes out are initial values for the last stage,
which ``batch`` solves over the whole drive as before (every factor rebuilt,
the association rounds); so the answer is that of the full graph, started
from this smoother's estimate.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import gtsam
import numpy as np

from wsr_gtsam.core.geometry import compose_points, wrap_angle
from wsr_gtsam.core.window.assemble import (
    associate,
    dot_sigmas,
    dot_summaries,
    extend_bias_segments,
    far_face_classes,
    fixed_factors,
    irls_weights,
    mount_rotation_prior,
    odometry_terms,
    predict_pose,
)
from wsr_gtsam.core.window.factors import block_factor, dot_summary_factor, odometry_factor
from wsr_gtsam.core.window.levenberg import levenberg_marquardt
from wsr_gtsam.core.window.model import (
    B,
    X,
    copy_value,
    factor_keys,
    mount_lateral_of,
    mount_rotation_of,
)
from wsr_gtsam.core.window.problem import AnchoredDots
from wsr_gtsam.types import FloatArray, IntArray

if TYPE_CHECKING:
    from wsr_gtsam.core.window.batch import BatchSolve

log = logging.getLogger(__name__)

Signature = tuple[str, tuple[int, ...], int]
"""A fixed factor's identity across stages: type name, keys, occurrence among equals."""


@dataclass
class _Block:
    """Keyframes a ≤ k < b: their dot factors and internal odometry, and where they were built."""

    a: int
    b: int
    dots: IntArray  # indices of the dots anchored to these keyframes
    lever_m: float  # farthest dot from its keyframe (m): how far a turn moves a dot
    factors: list[gtsam.NonlinearFactor]
    poses: FloatArray  # (b − a, 3) keyframes at the association
    corners: FloatArray  # window corners at the association
    mount: FloatArray  # lateral offset (m) and rotation (rad) at the association
    last_edge: bool  # the odometry edge b−1 → b is in the block (keyframe b existed at its start)


@dataclass
class StageCounts:
    """What the smoother did over the stages (tests and stats)."""

    builds: IntArray  # (N,) times each keyframe's factors were built
    stages: int = 0
    rebuilt_blocks: int = 0  # blocks re-associated because their placement moved
    marginalised: int = 0  # keyframes folded into the summary
    iterations: int = 0
    max_active: int = 0  # most keyframes in one stage's solve
    late_loops: int = 0  # loops with one end eliminated: priors through the held pose
    dropped_loops: int = 0  # loops with both ends eliminated on arrival (left out)


def _take(dots: AnchoredDots, idx: IntArray) -> AnchoredDots:
    """The dots ``idx`` (indices) of ``dots``, every per-dot array taken alike."""
    parts = {f.name: getattr(dots, f.name) for f in dataclasses.fields(dots)}
    return AnchoredDots(**{k: None if v is None else v[idx] for k, v in parts.items()})  # type: ignore[arg-type]


class FixedLagStages:
    """The growing stages of one batch solve as a fixed-lag smoother (module doc).

    ``values`` and ``poses`` (all keyframes, odom) are the solve's start as
    ``batch.prepare_batch`` makes it; :meth:`advance` solves each stage in turn
    and updates both in place.
    """

    def __init__(
        self, run: BatchSolve, values: gtsam.Values, poses: FloatArray, window_keyframes: int
    ) -> None:
        self.run = run
        self.values = values
        self.poses = poses
        self.window = max(int(window_keyframes), 1)
        self.slide = max(self.window // 3, 1)
        cfg = run.config.window
        self.block = max(int(cfg.factor_block_keyframes), 1)
        self.tol_m = float(cfg.stage_reassociate_m)
        self.step_tol = float(cfg.stage_lm_step_tol)
        self.mount = cfg.calibrate_mount
        self.rotation = cfg.calibrate_mount_rotation
        N = len(run.problem.key_stamps_ns)
        dots = run.problem.dots
        self._order = np.argsort(dots.key, kind="stable")
        self._starts = np.searchsorted(dots.key[self._order], np.arange(N + 1))
        self._lever = np.linalg.norm(dots.offset, axis=1)  # turning a keyframe moves its dots
        self.counts = StageCounts(builds=np.zeros(N, dtype=np.int64))
        self.n = 0  # keyframes entered
        self.k0 = 0  # keyframes < k0 are in the summary
        self.nb0 = 0  # bias segments < nb0 are in the summary
        self.blocks: list[_Block] = []
        self.links: list[gtsam.NonlinearFactor] = []  # odometry edges between blocks
        self.fixed: list[gtsam.NonlinearFactor] = []  # priors, bias walks, loops
        self.summary: list[gtsam.NonlinearFactor] = []
        self._seen: set[Signature] = set()  # loops added
        self._schedule = self._fixed_schedule()
        self._next_fixed = 0

    # ------------------------------------------------------------------ stages

    def advance(self, n: int, params: gtsam.LevenbergMarquardtParams, gate_m: float) -> int:
        """Enter keyframes up to n, re-associate what moved, solve the active part; LM iterations.

        New keyframes are predicted from the last solved one by the calibrated
        odometry and gyro (``assemble.predict_pose``), their dots associated
        within ``gate_m`` (m).
        """
        run, values = self.run, self.values
        n_old = self.n
        extend_bias_segments(values, run.gyro, n)
        for k in range(n_old, n):
            if k > 0 and n_old > 0:
                self.poses[k] = predict_pose(
                    self.poses[k - 1], run.edges[k - 1], values, run.gyro, k - 1
                )
            values.insert(X(k), gtsam.Pose2(*self.poses[k]))
        self._add_fixed(n)
        if n_old > 0:
            self.links.append(self._odometry(n_old - 1))
        corners, mount = self.run.model.corners(values), self._mount_state()
        moved = [i for i, blk in enumerate(self.blocks) if self._moved(blk, corners, mount)]
        fresh = self._new_blocks(n_old, n)
        self._associate(moved, fresh, gate_m)
        self.blocks += fresh
        self.n = n
        graph = self._graph()
        active = gtsam.Values()
        for q in graph.keyVector():
            copy_value(active, values, int(q))
        solved, its = levenberg_marquardt(graph, active, params, self.step_tol)
        values.update(solved)
        for k in range(self.k0, n):
            p = values.atPose2(X(k))
            self.poses[k] = (p.x(), p.y(), p.theta())
        c = self.counts
        c.stages += 1
        c.rebuilt_blocks += len(moved)
        c.iterations += its
        c.max_active = max(c.max_active, n - self.k0)
        self._maybe_slide(graph)
        return its

    # ------------------------------------------------------------------ factors

    def _new_blocks(self, n_old: int, n: int) -> list[_Block]:
        """Empty blocks over keyframes n_old … n−1, cut at multiples of the block size."""
        out: list[_Block] = []
        a = n_old
        while a < n:
            b = min((a // self.block + 1) * self.block, n)
            idx = self._order[self._starts[a] : self._starts[b]]
            lever = float(self._lever[idx].max()) if len(idx) else 0.0
            empty = np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0)
            out.append(_Block(a, b, idx, lever, [], *empty, last_edge=b < n))
            a = b
        return out

    def _mount_state(self) -> FloatArray:
        rot = mount_rotation_of(self.values)
        return np.concatenate(
            [[mount_lateral_of(self.values)], np.zeros(3) if rot is None else rot]
        )

    def _moved(self, blk: _Block, corners: FloatArray, mount: FloatArray) -> bool:
        """Has what places this block's dots moved beyond the tolerance since it was built?

        ``corners`` and ``mount`` (``_mount_state``): the window and the mount now.
        """
        if blk.a < self.k0:
            return False
        p = self.poses[blk.a : blk.b]
        turn = np.abs(wrap_angle(p[:, 2] - blk.poses[:, 2]))
        dp = np.max(np.hypot(*(p[:, :2] - blk.poses[:, :2]).T) + blk.lever_m * turn)
        dc = np.max(np.linalg.norm(corners - blk.corners, axis=1))
        dm = np.max(np.abs(mount - blk.mount) * np.r_[1.0, np.full(3, blk.lever_m)])
        return bool(max(dp, dc, dm) > self.tol_m)

    def _associate(self, moved: list[int], fresh: list[_Block], gate_m: float) -> None:
        """Associate the dots of the moved and the new blocks and (re)build their factors."""
        blocks = [self.blocks[i] for i in moved] + fresh
        if not blocks:
            return
        run, values = self.run, self.values
        dots = run.problem.dots
        idx = np.concatenate([blk.dots for blk in blocks])
        sub = _take(dots, idx)
        lat, rot = mount_lateral_of(values), mount_rotation_of(values)
        xy = sub.world(self.poses, lat, rot)
        orig = compose_points(self.poses[sub.key], sub.origin)
        corners = run.model.corners(values)
        edge_of, r = associate(xy, orig, corners, gate_m)
        sigma = dot_sigmas(sub, run.config, edge_of, r)
        info = irls_weights(r, edge_of >= 0, sigma, run.config) / sigma**2
        terms: dict[int, list[tuple[int, FloatArray]]] = {}
        # Far dots that lie on an edge's far-face offset F_jc (``far_face_classes``) are
        # left to the last stage, which holds those offsets: here they would pull the
        # edge by their bias.
        use = far_face_classes(sub, run.config, edge_of) < 0
        for k, j, rows, _ in dot_summaries(sub, edge_of, info, self.mount, self.rotation, use):
            terms.setdefault(k, []).append((j, rows))
        mount = self._mount_state()
        for blk in blocks:
            blk.factors = self._block_factors(blk, terms)
            blk.poses = self.poses[blk.a : blk.b].copy()
            blk.corners = corners
            blk.mount = mount
            self.counts.builds[blk.a : blk.b] += 1

    def _odometry(self, a: int) -> gtsam.NonlinearFactor:
        """The odometry (+ gyro) factor of keyframe edge a → a+1."""
        e, sig, gy = odometry_terms(self.run.config, self.run.edges, self.run.gyro, a + 2, a)[0]
        return odometry_factor(e, a, sig, gy, self.run.config.window.odometry_huber_k)

    def _block_factors(
        self, blk: _Block, terms: dict[int, list[tuple[int, FloatArray]]]
    ) -> list[gtsam.NonlinearFactor]:
        """The block's dot summaries and its odometry edges k → k+1 (a ≤ k < b, ``last_edge``)."""
        run = self.run
        model, cfg = run.model, run.config
        n_odo = blk.b - blk.a - (0 if blk.last_edge else 1)
        if run.grouped:
            odo = odometry_terms(cfg, run.edges, run.gyro, blk.a + n_odo + 1, blk.a)
            items = [
                (k, odo[k - blk.a] if k - blk.a < n_odo else None, terms.get(k, []))
                for k in range(blk.a, blk.b)
            ]
            items = [it for it in items if it[1] is not None or it[2]]
            return [block_factor(model, items, self.mount, self.rotation)] if items else []
        out = [self._odometry(a) for a in range(blk.a, blk.a + n_odo)]
        for k in range(blk.a, blk.b):
            for j, rows in terms.get(k, []):
                out.append(
                    dot_summary_factor(model, X(k), j, rows, None, self.mount, self.rotation)
                )
        return out

    def _fixed_schedule(self) -> list[tuple[int, gtsam.NonlinearFactor]]:
        """Every prior and bias walk of the whole drive with the stage it enters, in order.

        ``assemble.fixed_factors`` of a prefix is a prefix-closed subset of the
        whole drive's: a factor enters once all its keyframes and bias segments
        exist (a segment exists from the stage after its first edge's keyframe).
        """
        run = self.run
        N = len(run.problem.key_stamps_ns)
        problem = dataclasses.replace(run.problem, loops=())
        g = fixed_factors(problem, run.config, run.edges, run.gyro, N, grouped=True)
        g.push_back(run.window_prior)
        if run.config.window.calibrate_mount_rotation:
            g.add(mount_rotation_prior(run.config))
        seg_entry: dict[int, int] = {}
        if run.gyro is not None and len(run.gyro.segment):
            top = np.maximum.accumulate(np.asarray(run.gyro.segment, dtype=np.int64))
            for i in range(int(top[-1]) + 1):
                a = int(np.searchsorted(top, i))
                seg_entry[i] = 1 if a == 0 else a + 2

        def entry(key: int) -> int:
            sym = gtsam.Symbol(key)
            ch = chr(sym.chr())
            if ch == "x":
                return int(sym.index()) + 1
            return seg_entry.get(int(sym.index()), 1) if ch == "b" else 1

        out = [(max(entry(q) for q in factor_keys(g.at(i))), g.at(i)) for i in range(g.size())]
        return sorted(out, key=lambda t: t[0])  # stable: the order of fixed_factors

    def _add_fixed(self, n: int) -> None:
        """The priors, bias walks and loops of keyframes < n not added before."""
        run = self.run
        while self._next_fixed < len(self._schedule) and self._schedule[self._next_fixed][0] <= n:
            self.fixed.append(self._schedule[self._next_fixed][1])
            self._next_fixed += 1
        for li, lp in enumerate(run.problem.loops):
            sig = ("loop", (lp.s, lp.e), li)
            if lp.s >= n or lp.e >= n or sig in self._seen:
                continue
            self._seen.add(sig)
            rel = gtsam.Pose2(*lp.relative)
            cov = gtsam.noiseModel.Gaussian.Covariance(np.asarray(lp.covariance, dtype=float))
            gone_s, gone_e = lp.s < self.k0, lp.e < self.k0
            if not (gone_s or gone_e):
                self.fixed.append(gtsam.BetweenFactorPose2(X(lp.s), X(lp.e), rel, cov))
            elif gone_s and not gone_e:
                held = self.values.atPose2(X(lp.s)).compose(rel)
                self.fixed.append(gtsam.PriorFactorPose2(X(lp.e), held, cov))
                self.counts.late_loops += 1
            elif gone_e and not gone_s:
                held = self.values.atPose2(X(lp.e)).compose(rel.inverse())
                self.fixed.append(gtsam.PriorFactorPose2(X(lp.s), held, cov))
                self.counts.late_loops += 1
            else:
                self.counts.dropped_loops += 1

    def _graph(self) -> gtsam.NonlinearFactorGraph:
        """The active graph: fixed factors, the summary, the links and the blocks' factors."""
        g = gtsam.NonlinearFactorGraph()
        for f in self.fixed + self.summary + self.links:
            g.add(f)
        for blk in self.blocks:
            for f in blk.factors:
                g.add(f)
        return g

    # ------------------------------------------------------------------ summary

    def _maybe_slide(self, graph: gtsam.NonlinearFactorGraph) -> None:
        """Fold the oldest blocks into the summary when more than window + slide are active.

        The cut falls on a block's start, so no block straddles it.
        """
        if self.n - self.k0 <= self.window + self.slide:
            return
        starts = [blk.a for blk in self.blocks if self.k0 < blk.a <= self.n - self.window]
        if not starts:
            return
        self._marginalise(graph, max(starts))

    def _marginalise(self, graph: gtsam.NonlinearFactorGraph, k1: int) -> None:
        """Eliminate keyframes [k0, k1) and the bias segments only they use (module doc)."""
        gyro = self.run.gyro
        # the segments of edges before k1 only (edge k1 → k1+1 stays active)
        nb1 = int(gyro.segment[k1]) if gyro is not None and k1 < len(gyro.segment) else self.nb0
        leaving = {X(k) for k in range(self.k0, k1)} | {B(i) for i in range(self.nb0, nb1)}
        old = gtsam.NonlinearFactorGraph()
        for i in range(graph.size()):
            f = graph.at(i)
            if any(q in leaving for q in factor_keys(f)):
                old.add(f)
        order = gtsam.Ordering()
        for q in sorted(leaving):
            order.push_back(q)
        _, rest = old.linearize(self.values).eliminatePartialSequential(order)
        marginal = gtsam.HessianFactor(rest)
        lin = gtsam.Values()
        for q in factor_keys(marginal):
            copy_value(lin, self.values, q)
        self.summary = [gtsam.LinearContainerFactor(marginal, lin)]

        def keeps(f: gtsam.NonlinearFactor) -> bool:
            return not any(q in leaving for q in factor_keys(f))

        self.fixed = [f for f in self.fixed if keeps(f)]
        self.links = [f for f in self.links if keeps(f)]
        self.blocks = [blk for blk in self.blocks if blk.a >= k1]
        self.counts.marginalised += k1 - self.k0
        self.k0, self.nb0 = k1, nb1
