"""The window graph kept current while driving: warm-started joint refreshes.

``batch.solve_window_graph`` solves a whole log from scratch (growing stages,
association rounds, marginals). While driving, :class:`LiveWindowGraph` keeps
the previous solution (keyframes, window, calibration, gyro bias and scale)
and, per refresh, only

1. extends it: new keyframes are predicted from the last solved one by the
   calibrated odometry and the gyro, new bias segments start at the previous
   one's value (``assemble.extend_keyframes`` / ``extend_bias_segments``, as a
   batch stage does);
2. re-associates every dot with the current window in one pass (old dots at the
   final gate ``window.gate_m``, dots of new keyframes at ``initial_gate_m``)
   and sets the Cauchy IRLS weights;
3. runs Levenberg–Marquardt on the batch's factors (``assemble.build_graph``)
   for at most ``max_iterations`` iterations.

No marginals (the live display needs no σ) and no stages. The first refresh,
and any after a failure, is a batch solve of the prefix ("seed").

Sliding window (``window_keyframes``; 0: all keyframes). Once more than
``window_keyframes + slide_keyframes`` keyframes are active, every factor on
the oldest ones (cut on a multiple of ``window.factor_block_keyframes``, so no
block factor straddles it) is linearised at the refresh's solution and those
variables are eliminated (Schur complement): the exact Gaussian marginal of
the old part on the separator (first active keyframe, window, calibration,
mount, gyro scale, boundary bias), kept as one ``LinearContainerFactor``. A
marginal rather than old poses held fixed, because held poses would make the
window and calibration overconfident. When the window corners move more than
``relinearize_m`` or the calibration more than ``relinearize_calibration``
from that linearisation point, the next refresh optimises everything and
re-summarises. A late factor on a summarised variable (a loop whose start is
summarised) becomes a prior on its active end through the held start pose;
one on summarised variables only is left out and counted (``n_dropped``).

With a summary, a refresh costs the same however long the drive: it reads
the problem's dots only from the first one of an active keyframe on (those
before are frozen in ``summarised.SummarisedDots`` when their keyframes leave:
placement, edge, and what the active dots' σ and the residual RMS need of
them), the gyro samples of the active part (``gyro_for``), and keeps the held
poses in an array, not in the ``Values``. Only the returned estimate (every
keyframe and dot) is copied whole.
Timings: ``benchmarks/results/live_window_refresh.md``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np

from wsr_gtsam.config.schema import Config
from wsr_gtsam.core.geometry import compose_points
from wsr_gtsam.core.metrics import counter_clockwise
from wsr_gtsam.core.shape import WindowShape
from wsr_gtsam.core.window.assemble import (
    associate,
    build_graph,
    dot_sigmas,
    extend_bias_segments,
    fixed_factors,
    graph_dot_sigma,
    grouped_factors,
    gyro_of,
    insert_globals,
    irls_weights,
    lm_params,
    longest_edge_heading,
    odometry_terms,
    predict_pose,
    residual_rms,
    signed_to_edges,
    window_prior,
)
from wsr_gtsam.core.window.batch import solve_window_graph
from wsr_gtsam.core.window.model import (
    KEY_C,
    KEY_G,
    KEY_S,
    B,
    RectangleModel,
    WindowModel,
    X,
    copy_value,
    factor_keys,
    make_window_model,
    mount_lateral_of,
    mount_rotation_of,
)
from wsr_gtsam.core.window.problem import (
    AnchoredDots,
    GyroData,
    OdometryEdge,
    WindowProblem,
    gyro_data,
    odometry_edges,
)
from wsr_gtsam.core.window.summarised import SummarisedDots
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.types import BoolArray, FloatArray, IntArray

log = logging.getLogger(__name__)

GYRO_MARGIN_SEGMENTS = 3
"""Bias segments of gyro samples a sliding refresh reads before its first active edge."""

Signature = tuple[str, tuple[int, ...]]
"""A fixed factor's identity across refreshes: its type name and keys."""


@dataclass
class _Warm:
    """What ``LiveWindowGraph.graph_for`` built a warm refresh's graph from.

    Dot arrays cover the problem's dots from ``d0`` on: those before belong to
    summarised keyframes and are frozen (``summarised.SummarisedDots``); the
    few after ``d0`` that do too (a scan that straddles the cut) get weight 0.
    """

    values: gtsam.Values  # the previous solution's active part extended by the new keyframes
    fixed: list[tuple[gtsam.NonlinearFactor, Signature]]
    gyro: GyroData | None
    dots: AnchoredDots  # (D_t) the problem's dots from ``d0`` on (views)
    active: BoolArray  # (D_t,) of an active keyframe (the others are in the summary)
    edge_of: IntArray  # (D_t,) edge of each dot, −1: none
    weights: FloatArray  # (D_t,) IRLS weights, 0 off the active keyframes
    sigma: FloatArray  # (D_t,) σ of each dot at this association (m)
    n_old: int  # keyframes of the previous solution
    poses: FloatArray  # (N, 3) held, previous and predicted keyframes (odom)


@dataclass(frozen=True)
class LiveWindowEstimate:
    """One refresh of the frame-aware estimate (odom frame, SI)."""

    stamps_ns: IntArray  # (N,) keyframe stamps
    poses: FloatArray  # (N, 3) keyframes from the joint graph
    shape: WindowShape  # σ NaN on warm refreshes (no marginals)
    calibration: FloatArray  # (3,) s_d, s_θ, c (1/m)
    dots_xy: FloatArray  # (D, 2) dots placed by ``poses``
    dot_edge: IntArray  # (D,) edge of each dot, −1: not associated
    mode: str  # "seed" (batch solve of the prefix) or "warm"
    iterations: int  # LM iterations of this refresh
    new_keyframes: int  # keyframes added since the previous refresh
    error: float  # the graph's final cost (½ Σ whitened²)
    solve_s: float  # wall time of this refresh's math (s)
    n_variables: int = 0  # variables this refresh optimised (seed: all of the batch)
    first_active: int = 0  # first keyframe optimised; the ones before are summarised
    resummarized: bool = False  # the old part was re-linearised (a full warm refresh)

    @property
    def n_keyframes(self) -> int:
        return len(self.stamps_ns)


class LiveWindowGraph:
    """Warm-started window-graph refreshes over a growing :class:`WindowProblem` (module doc).

    Call :meth:`update` with the problem of everything received so far (the
    same keyframes as before plus new ones, dots of all of them). Not
    thread-safe: one caller at a time (``live.py`` gives it its own thread).

    ``window_keyframes`` > 0 bounds the cost (module doc, "Sliding window"):
    once more than ``window_keyframes + slide_keyframes`` keyframes are active,
    all but the newest ``window_keyframes`` are marginalised into one linear
    factor on the separator; a refresh whose window corners or calibration moved
    more than ``relinearize_m`` / ``relinearize_calibration`` from that
    factor's linearisation point makes the next refresh a full one that
    re-summarises. 0: every refresh optimises all keyframes.
    """

    def __init__(
        self,
        config: Config,
        *,
        max_iterations: int = 3,
        window_keyframes: int = 150,
        slide_keyframes: int | None = None,
        relinearize_m: float = 5e-3,
        relinearize_calibration: float = 2e-3,
    ) -> None:
        if max_iterations < 1:
            raise EstimationError(
                f"live window graph: max_iterations must be ≥ 1, got {max_iterations}"
            )
        if window_keyframes < 0 or (0 < window_keyframes < 10):
            raise EstimationError(
                f"live window graph: window_keyframes must be 0 or ≥ 10, got {window_keyframes}"
            )
        step = max(window_keyframes // 3, 1) if slide_keyframes is None else slide_keyframes
        if step < 1:
            raise EstimationError(f"live window graph: slide_keyframes must be ≥ 1, got {step}")
        if not (relinearize_m > 0 and relinearize_calibration > 0):
            raise EstimationError("live window graph: relinearisation thresholds must be > 0")
        self.config = config
        self.max_iterations = max_iterations
        self.window_keyframes = window_keyframes
        self.slide_keyframes = step
        self.relinearize_m = relinearize_m
        self.relinearize_calibration = relinearize_calibration
        self._values: gtsam.Values | None = None  # the solution's active keyframes and globals
        self._poses = np.zeros((0, 3))  # (N, 3) the solution's keyframes, held ones included
        self._model: WindowModel | None = None
        self._prior: gtsam.NonlinearFactorGraph | None = None
        self._edges: list[OdometryEdge] = []
        self._key_stamps = np.zeros(0, dtype=np.int64)
        self._n_dots = 0  # dots of the previous problem
        self._last_dot_stamp = 0  # ... and the stamp of its last one
        self.n_seeds = 0
        self.n_warm = 0
        self.n_resummaries = 0  # full refreshes forced by a moved linearisation point
        self.n_dropped = 0  # late factors on summarised variables left out (module doc)
        self._clear_summary()

    def _clear_summary(self) -> None:
        """No summary: every keyframe active again (their held poses back in the values)."""
        values = getattr(self, "_values", None)
        for k in range(getattr(self, "_k0", 0)):
            if values is not None and not values.exists(X(k)):
                values.insert(X(k), gtsam.Pose2(*self._poses[k]))
        self._k0 = 0  # keyframes < k0 are summarised
        self._nb0 = 0  # gyro bias segments < nb0 are summarised
        self._d0 = 0  # dots < d0 (those of keyframes < k0) are frozen in ``_old``
        self._old = SummarisedDots()
        self._summary: list[gtsam.NonlinearFactor] = []
        self._absorbed: set[Signature] = set()
        self._lin_corners: FloatArray | None = None
        self._lin_calibration: FloatArray | None = None
        self._relinearize = False

    @property
    def n_keyframes(self) -> int:
        """Keyframes in the current solution (0 before the first successful refresh)."""
        return len(self._key_stamps) if self._values is not None else 0

    @property
    def first_active(self) -> int:
        """First keyframe the next warm refresh optimises (the ones before are summarised)."""
        return self._k0

    def reset(self) -> None:
        """Forget the solution: the next update seeds afresh."""
        self._values = None
        self._poses = np.zeros((0, 3))
        self._model = None
        self._prior = None
        self._edges = []
        self._key_stamps = np.zeros(0, dtype=np.int64)
        self._n_dots = 0
        self._clear_summary()

    def update(self, problem: WindowProblem) -> LiveWindowEstimate:
        """Refresh the estimate over ``problem``; ``EstimationError`` when there is none yet."""
        t0 = time.perf_counter()
        ks = np.asarray(problem.key_stamps_ns, dtype=np.int64)
        n_old = len(self._key_stamps)
        if (
            self._values is not None
            and n_old <= len(ks)
            and np.array_equal(ks[:n_old], self._key_stamps)
        ):
            try:
                return self._warm(problem, t0)
            except (EstimationError, RuntimeError) as exc:
                # GTSAM raises RuntimeError on an indeterminant system
                log.warning("live window graph: warm refresh failed (%s); seeding afresh", exc)
        self.reset()
        return self._seed(problem, t0)

    # ------------------------------------------------------------------ seed

    def _seed(self, problem: WindowProblem, t0: float) -> LiveWindowEstimate:
        res = solve_window_graph(problem, self.config)
        model = make_window_model(res.shape.kind, len(res.shape.corners))
        values = gtsam.Values()
        model.insert(values, counter_clockwise(np.asarray(res.shape.corners, dtype=float)))
        for q, f in res.far_offsets.items():  # the batch's far-face offsets
            values.update(q, np.array([f]))
        self._prior = window_prior(model, values)
        insert_globals(
            values, self.config, res.calibration, res.mount_lateral_m, res.mount_rotation_rad,
            res.gyro_scale, [float(b) for b in res.gyro_bias],
        )  # fmt: skip
        for k, p in enumerate(res.poses):
            values.insert(X(k), gtsam.Pose2(*p))
        self._values, self._model = values, model
        self._poses = np.asarray(res.poses, dtype=float).copy()
        self._key_stamps = np.asarray(problem.key_stamps_ns, dtype=np.int64).copy()
        self._mark_dots(problem.dots)
        self._edges = odometry_edges(
            problem.odom_stamps_ns, problem.odom_poses, problem.key_stamps_ns
        )
        self.n_seeds += 1
        return LiveWindowEstimate(
            stamps_ns=self._key_stamps.copy(),
            poses=np.asarray(res.poses, dtype=float),
            shape=res.shape,
            calibration=np.asarray(res.calibration, dtype=float),
            dots_xy=res.dots_xy,
            dot_edge=res.dot_edge,
            mode="seed",
            iterations=int(res.stats.get("iterations", 0)),
            new_keyframes=len(res.poses),
            error=float(res.stats.get("final_error", np.nan)),
            solve_s=time.perf_counter() - t0,
            n_variables=int(values.size()),
        )

    # ------------------------------------------------------------------ warm

    def _mark_dots(self, dots: AnchoredDots) -> None:
        """Remember how many dots this problem had (the next must extend them)."""
        self._n_dots = len(dots)
        self._last_dot_stamp = int(dots.stamps_ns[-1]) if len(dots) else 0

    def _extend_edges(self, problem: WindowProblem) -> list[OdometryEdge]:
        """Odometry edges of all keyframes; only the new ones are cut from the raw odometry.

        An edge's odometry lies between its two keyframes, all of it received
        before the later one was made, so old edges never change.
        """
        ks = np.asarray(problem.key_stamps_ns, dtype=np.int64)
        n_have = len(self._edges) + 1  # keyframes covered
        if len(ks) > n_have:
            ot = np.asarray(problem.odom_stamps_ns, dtype=np.int64)
            i0 = max(int(np.searchsorted(ot, ks[n_have - 1], side="right")) - 1, 0)
            self._edges += odometry_edges(ot[i0:], problem.odom_poses[i0:], ks[n_have - 1 :])
        return self._edges

    def gyro_for(self, problem: WindowProblem) -> GyroData | None:
        """``gyro_of(problem)`` as far as the next warm refresh reads it.

        Before any slide, all of it. After one, ``gyro_data`` runs on the
        samples from ``GYRO_MARGIN_SEGMENTS`` bias segments before the first
        active edge on, its segments numbered as the whole log's
        (``segment_origin_ns``): the active edges' turns, every segment, the
        stationary priors of the active segments; the summarised edges get
        none (not read). A stationary period longer than the margin that began
        before it would be cut short (its bias prior from the part inside).
        """
        cfg, wc, k0 = self.config, self.config.window, self._k0
        if k0 == 0:
            return gyro_of(problem, cfg)
        if not wc.use_imu or problem.imu_stamps_ns is None or problem.imu_yaw_rate is None:
            return None
        it = np.asarray(problem.imu_stamps_ns, dtype=np.int64)
        ks = np.asarray(problem.key_stamps_ns, dtype=np.int64)
        # the segments exactly as gyro_data numbers them over the whole log
        tk = (ks - it[0]) * 1e-9
        raw = np.floor((tk[:-1] - tk[0]) / max(wc.bias_segment_s, 1e-9)).astype(np.int64)
        occupied, seg = np.unique(raw, return_inverse=True)
        seg = seg.astype(np.int64)
        steps = np.diff(occupied).astype(np.int64) if len(occupied) > 1 else None
        k0 = min(k0, len(raw) - 1)
        kw = min(int(np.searchsorted(raw, raw[k0] - GYRO_MARGIN_SEGMENTS, side="left")), k0)
        i0 = max(int(np.searchsorted(it, ks[kw], side="right")) - 1, 0)
        ot = np.asarray(problem.odom_stamps_ns, dtype=np.int64)
        o0 = max(int(np.searchsorted(ot, it[i0], side="right")) - 1, 0)
        part = gyro_data(
            it[i0:], problem.imu_yaw_rate[i0:], ks[kw:], ot[o0:], problem.odom_poses[o0:],
            segment_s=wc.bias_segment_s, command_stamps_ns=problem.command_stamps_ns,
            command_vw=problem.command_vw, max_gap_s=cfg.ekf.max_gap_s,
            segment_origin_ns=int(ks[0]),
        )  # fmt: skip
        n_e = len(ks) - 1
        turn, dt = np.zeros(n_e), np.zeros(n_e)
        turn[kw:], dt[kw:] = part.turn, part.dt
        blind = None
        if part.blind is not None:
            blind = np.zeros(n_e, dtype=bool)
            blind[kw:] = part.blind
        whole = np.zeros(part.n_segments, dtype=np.int64)
        whole[part.segment] = seg[kw:]  # the part's segments in the whole log's numbering
        priors = [
            (int(whole[sg]), mean, sigma)
            for sg, mean, sigma in part.stationary_bias
            if whole[sg] >= seg[k0]
        ]
        return GyroData(turn, dt, seg, len(occupied), priors, steps, blind)

    def _gone(self, key: int) -> bool:
        """Is ``key`` a summarised (marginalised) variable?"""
        sym = gtsam.Symbol(key)
        ch = chr(sym.chr())
        return (ch == "x" and sym.index() < self._k0) or (ch == "b" and sym.index() < self._nb0)

    def _fixed_active(
        self,
        problem: WindowProblem,
        edges: list[OdometryEdge],
        gyro: GyroData | None,
        n: int,
        grouped: bool,
        values: gtsam.Values,
    ) -> list[tuple[gtsam.NonlinearFactor, Signature]]:
        """``fixed_factors`` without the ones already in the summary, each with its signature.

        A factor on a summarised variable that is not in the summary arrived
        late: a loop from a summarised keyframe to an active one becomes a
        prior on the active one through the held estimate of the old one (its
        uncertainty and correlations ignored); any other is left out
        (``n_dropped``).
        """
        loops = list(problem.loops)
        if loops:
            problem = dataclasses.replace(problem, loops=())
        fixed = fixed_factors(problem, self.config, edges, gyro, n, grouped)
        out: list[tuple[gtsam.NonlinearFactor, Signature]] = []
        for i in range(fixed.size()):
            f = fixed.at(i)
            keys = factor_keys(f)
            sig: Signature = (type(f).__name__, keys)
            if not any(self._gone(q) for q in keys):
                out.append((f, sig))
            elif sig not in self._absorbed:
                self.n_dropped += 1
                log.debug("live window graph: late factor on summarised %s left out", keys)
        for lp in loops:
            if lp.e >= n or lp.s >= n:
                continue
            sig = ("loop", (X(lp.s), X(lp.e)))
            cov = gtsam.noiseModel.Gaussian.Covariance(np.asarray(lp.covariance, dtype=float))
            rel = gtsam.Pose2(*lp.relative)
            if not self._gone(X(lp.s)) and not self._gone(X(lp.e)):
                out.append((gtsam.BetweenFactorPose2(X(lp.s), X(lp.e), rel, cov), sig))
            elif sig in self._absorbed:
                continue
            elif not self._gone(X(lp.e)):
                held = gtsam.Pose2(*self._poses[lp.s])
                prior = gtsam.PriorFactorPose2(X(lp.e), held.compose(rel), cov)
                out.append((prior, sig))
            else:
                self.n_dropped += 1
        return out

    def graph_for(self, problem: WindowProblem) -> tuple[gtsam.NonlinearFactorGraph, _Warm]:
        """The graph the next warm refresh solves over ``problem``, and what it was built from.

        Needs a previous solution (``n_keyframes > 0``); changes nothing but the
        cached odometry edges and the late-factor count. Only the active part is
        read: the new keyframes, the dots of active keyframes (a tail of the
        problem's, which only grow at the end) and their factors.
        """
        if self._values is None or self._model is None or self._prior is None:
            raise EstimationError("live window graph: no solution to refresh yet")
        config, wc = self.config, self.config.window
        values, model = gtsam.Values(self._values), self._model
        ks = np.asarray(problem.key_stamps_ns, dtype=np.int64)
        N, n_old, k0 = len(ks), len(self._key_stamps), self._k0
        dots = self._active_dots(problem.dots)
        edges = self._extend_edges(problem)
        gyro = self.gyro_for(problem) if values.exists(KEY_G) else None
        extend_bias_segments(values, gyro, N)
        poses = np.empty((N, 3))
        poses[:n_old] = self._poses
        for k in range(n_old, N):  # as assemble.extend_keyframes, for the new ones only
            poses[k] = predict_pose(poses[k - 1], edges[k - 1], values, gyro, k - 1)
            values.insert(X(k), gtsam.Pose2(*poses[k]))

        xy = dots.world(poses, mount_lateral_of(values), mount_rotation_of(values))
        orig = compose_points(poses[dots.key], dots.origin)
        # the old keyframes sit near the answer already: the batch's final gate;
        # the new ones were predicted, so the wider first-round gate
        edge_of, r = associate(xy, orig, model.corners(values), max(wc.initial_gate_m, wc.gate_m))
        old = dots.key < n_old
        edge_of = np.where(old & ~(np.abs(np.nan_to_num(r, nan=np.inf)) <= wc.gate_m), -1, edge_of)
        active = dots.key >= k0
        sigma = self._sigmas(dots, active, edge_of, r, model.lines(values))
        weights = irls_weights(r, edge_of >= 0, sigma, config)
        # only the dots of active keyframes enter the graph; the others are in the summary
        weights = np.where(active, weights, 0.0)
        grouped = grouped_factors(config)
        fixed = self._fixed_active(problem, edges, gyro, N, grouped, values)
        base = gtsam.NonlinearFactorGraph()
        for f, _ in fixed:
            base.add(f)
        odo_terms = odometry_terms(config, edges, gyro, N, k0) if grouped else []
        graph = build_graph(
            base, self._prior, config, model, dots, edge_of, weights, sigma, odo_terms, N,
            k0=k0, summary=self._summary,
        )  # fmt: skip
        warm = _Warm(values, fixed, gyro, dots, active, edge_of, weights, sigma, n_old, poses)
        return graph, warm

    def _active_dots(self, dots: AnchoredDots) -> AnchoredDots:
        """The problem's dots from ``d0`` on, as views (those before are frozen).

        The problem's dots must extend the previous problem's (as
        ``problem_of_run`` and the live snapshots give them): else
        ``EstimationError``, and the caller seeds afresh.
        """
        n_prev, d0 = self._n_dots, self._d0
        if len(dots) < n_prev or (
            n_prev > 0 and int(dots.stamps_ns[n_prev - 1]) != self._last_dot_stamp
        ):
            raise EstimationError("live window graph: the dots are not the previous ones extended")
        return _tail(dots, d0)

    def _sigmas(
        self,
        dots: AnchoredDots,
        active: BoolArray,
        edge_of: IntArray,
        r: FloatArray,
        lines: tuple[FloatArray, FloatArray],
    ) -> FloatArray:
        """σ of the ``active`` dots, the frozen ones in their profile-bias groups (``dot_sigmas``).

        The others (summarised, counted among the frozen) get their own σ only.
        ``lines``: the edge lines (α, d) ``r`` is measured to.
        """
        if self._old.n_summarised == 0:
            return dot_sigmas(dots, self.config, edge_of, r)
        wc = self.config.window
        sigma = graph_dot_sigma(
            dots.range_m, dots.sigma, None, None, wc.dot_sigma_m, wc.dot_sigma_per_m
        )
        if np.any(active):
            sub = dots.select(active)
            sigma[active] = self._old.sigmas(sub, self.config, edge_of[active], r[active], lines)
        return sigma

    def _warm(self, problem: WindowProblem, t0: float) -> LiveWindowEstimate:
        assert self._model is not None
        resummarized = False
        if self._relinearize:
            # the summary's linearisation point is too far from the estimate:
            # this refresh optimises everything (as without a window) and
            # re-summarises at its result
            self._clear_summary()
            self.n_resummaries += 1
            resummarized = True
        k0, model = self._k0, self._model
        graph, w = self.graph_for(problem)
        values = w.values
        ks = np.asarray(problem.key_stamps_ns, dtype=np.int64)
        N = len(ks)
        active = gtsam.Values()
        for q in graph.keyVector():
            copy_value(active, values, int(q))
        opt = gtsam.LevenbergMarquardtOptimizer(graph, active, lm_params(self.max_iterations, 1e-5))
        solved = opt.optimize()
        values.update(solved)
        poses = w.poses
        poses[k0:] = _poses_from(values, k0, N)
        if not np.all(np.isfinite(poses[k0:])):
            raise EstimationError("live window graph: the warm solve diverged")
        error = float(graph.error(solved))
        n_variables = int(solved.size())
        xy = w.dots.world(poses, mount_lateral_of(values), mount_rotation_of(values))
        old = self._old
        shape = _quick_shape(model, values, xy, w.edge_of, w.weights, old)
        dots_xy = np.concatenate([old.xy.view(), xy]) if len(old.xy) else xy
        dot_edge = np.concatenate([old.edge.view(), w.edge_of]) if len(old.edge) else w.edge_of
        self._check_linearisation_point(values)
        self._poses = poses
        self._maybe_slide(graph, w, values, N, xy)
        self._values = values
        self._key_stamps = ks.copy()
        self._mark_dots(problem.dots)
        self.n_warm += 1
        return LiveWindowEstimate(
            stamps_ns=ks.copy(),
            poses=poses.copy(),
            shape=shape,
            calibration=np.asarray(values.atVector(KEY_C), dtype=float),
            dots_xy=dots_xy,
            dot_edge=dot_edge,
            mode="warm",
            iterations=int(opt.iterations()),
            new_keyframes=N - w.n_old,
            error=error,
            solve_s=time.perf_counter() - t0,
            n_variables=n_variables,
            first_active=k0,
            resummarized=resummarized,
        )

    def _check_linearisation_point(self, values: gtsam.Values) -> None:
        """Ask for a re-summary when the window or calibration left the summary's point."""
        if self._lin_corners is None:
            return
        assert self._lin_calibration is not None and self._model is not None
        moved = np.max(np.linalg.norm(self._model.corners(values) - self._lin_corners, axis=1))
        dcal = np.max(np.abs(values.atVector(KEY_C) - self._lin_calibration))
        self._relinearize = bool(moved > self.relinearize_m or dcal > self.relinearize_calibration)

    def _maybe_slide(
        self,
        graph: gtsam.NonlinearFactorGraph,
        w: _Warm,
        values: gtsam.Values,
        N: int,
        xy: FloatArray,
    ) -> None:
        """Summarise the oldest keyframes when more than the window plus a slide are active.

        The cut falls on a block boundary, so a block factor never straddles it;
        rounded up, so at most ``window_keyframes`` stay active. No slide when
        the next refresh re-summarises all anyway. ``xy``: the active dots
        placed by this refresh's solution.
        """
        block = max(self.config.window.factor_block_keyframes, 1)
        k0 = self._k0
        k1 = -(-(N - self.window_keyframes) // block) * block
        if k1 >= N:  # a window shorter than a block: keep more instead
            k1 -= block
        if (
            not self._relinearize
            and self.window_keyframes > 0
            and N - k0 > self.window_keyframes + self.slide_keyframes
            and k1 > k0
        ):
            self._freeze_dots(w, values, k1, xy)
            self._marginalize(graph, w.fixed, values, k1, w.gyro)

    def _freeze_dots(self, w: _Warm, values: gtsam.Values, k1: int, xy: FloatArray) -> None:
        """Freeze the dots of keyframes [k0, k1) at this refresh's solution (``SummarisedDots``).

        Associated again at the solution, as the next refresh would have done
        for them (their poses are held from now on); σ and weights as the
        active dots get them. The dots up to the first of a keyframe ≥ k1 leave
        the tail (their placement and edge frozen for the displayed estimate).
        """
        assert self._model is not None
        wc = self.config.window
        dots, edge_out = w.dots, w.edge_of.copy()
        leave = w.active & (dots.key < k1)
        if np.any(leave):
            sub = dots.select(leave)
            xy_l = xy[leave]
            orig = compose_points(self._poses[sub.key], sub.origin)
            corners = self._model.corners(values)
            edge, r = associate(xy_l, orig, corners, max(wc.initial_gate_m, wc.gate_m))
            edge = np.where(np.abs(np.nan_to_num(r, nan=np.inf)) <= wc.gate_m, edge, -1)
            lines = self._model.lines(values)
            sigma = self._sigmas(sub, np.ones(len(sub), dtype=bool), edge, r, lines)
            weights = irls_weights(r, edge >= 0, sigma, self.config)
            bias = sub.bias if wc.profile_bias else None
            self._old.add_statistics(xy_l, edge, r, bias, weights > 0.5, self._model.n_edges, lines)
            edge_out[leave] = edge
        later = np.flatnonzero(dots.key >= k1)
        cut = int(later[0]) if len(later) else len(dots)
        self._old.add_placed(xy[:cut], edge_out[:cut])
        self._d0 += cut

    # ------------------------------------------------------------------ summary

    def _marginalize(
        self,
        graph: gtsam.NonlinearFactorGraph,
        fixed: list[tuple[gtsam.NonlinearFactor, Signature]],
        values: gtsam.Values,
        k1: int,
        gyro: GyroData | None,
    ) -> None:
        """Fold keyframes [k0, k1) and the bias segments only they use into the summary.

        Every factor on a leaving variable (the previous summary among them) is
        linearised at the refresh's solution and the leaving variables are
        eliminated (Schur complement): what remains is the exact marginal of
        the linearised old part on the separator (keyframe k1, the window, the
        calibration, mount, gyro scale, the boundary bias), kept as one
        ``LinearContainerFactor``: later refreshes evaluate it at their values
        without re-linearising the old factors.
        """
        nb1 = int(gyro.segment[k1]) if gyro is not None and k1 < len(gyro.segment) else self._nb0
        leaving = {X(k) for k in range(self._k0, k1)} | {B(i) for i in range(self._nb0, nb1)}
        old = gtsam.NonlinearFactorGraph()
        for i in range(graph.size()):
            f = graph.at(i)
            if f is not None and any(q in leaving for q in factor_keys(f)):
                old.add(f)
        fixed_sigs = [sig for f, sig in fixed if any(q in leaving for q in factor_keys(f))]
        order = gtsam.Ordering()
        for q in sorted(leaving):
            order.push_back(q)
        _, rest = old.linearize(values).eliminatePartialSequential(order)
        marginal = gtsam.HessianFactor(rest)
        lin = gtsam.Values()
        for q in factor_keys(marginal):
            copy_value(lin, values, q)
        self._summary = [gtsam.LinearContainerFactor(marginal, lin)]
        self._absorbed.update(fixed_sigs)
        for k in range(self._k0, k1):  # held from now on in ``_poses``
            values.erase(X(k))
        self._k0, self._nb0 = k1, nb1
        assert self._model is not None
        self._lin_corners = self._model.corners(values)
        self._lin_calibration = np.asarray(values.atVector(KEY_C), dtype=float).copy()
        self._relinearize = False


def _tail(dots: AnchoredDots, d0: int) -> AnchoredDots:
    """The dots from index ``d0`` on, as views (no copy)."""
    if d0 == 0:
        return dots

    def cut(a: Any) -> Any:
        return None if a is None else a[d0:]

    return AnchoredDots(
        dots.key[d0:], dots.offset[d0:], dots.origin[d0:], dots.side[d0:], dots.stamps_ns[d0:],
        cut(dots.lateral), cut(dots.drop), cut(dots.sigma), cut(dots.bias),
    )  # fmt: skip


def _poses_from(values: gtsam.Values, a: int, b: int) -> FloatArray:
    """Keyframes a … b−1 as a (b−a, 3) array (odom, m, rad)."""
    out = np.empty((b - a, 3))
    for k in range(a, b):
        p = values.atPose2(X(k))
        out[k - a] = (p.x(), p.y(), p.theta())
    return out


def _quick_shape(
    model: WindowModel,
    values: gtsam.Values,
    xy: FloatArray,
    edge_of: IntArray,
    weights: FloatArray,
    old: SummarisedDots | None = None,
) -> WindowShape:
    """The solved window as a ``WindowShape`` without marginals (σ NaN), like ``_shape``.

    The residual RMS over the active dots ``xy`` and the frozen inliers ``old``.
    """
    corners = model.corners(values)
    m = len(corners)
    res = np.where(edge_of >= 0, signed_to_edges(model, values, xy, edge_of), np.nan)
    inl = (edge_of >= 0) & (weights > 0.5)
    n_old, sq_old = (
        (np.zeros(m), np.zeros(m)) if old is None else old.residual_squares(model, values)
    )
    if not np.any(n_old):
        rms, edge_rms = residual_rms(res, edge_of, inl, m)
    else:
        e = edge_of[inl]
        cnt = np.bincount(e, minlength=m)[:m] + n_old
        sq = np.bincount(e, weights=res[inl] ** 2, minlength=m)[:m] + sq_old
        rms = float(np.sqrt(sq.sum() / cnt.sum()))
        edge_rms = np.where(cnt > 0, np.sqrt(sq / np.maximum(cnt, 1)), np.nan)
    lengths = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
    sides = (
        np.sort(np.asarray(values.atVector(KEY_S), dtype=float))
        if isinstance(model, RectangleModel)
        else lengths
    )
    _, heading = longest_edge_heading(corners)
    return WindowShape(
        kind=model.kind,  # type: ignore[arg-type]
        corners=corners,
        sides_m=sides,
        center=corners.mean(axis=0),
        heading_rad=heading,
        rms_m=rms,
        edge_rms_m=edge_rms,
        sides_std_m=np.full(len(sides), np.nan),
        corners_std_m=np.full((m, 2), np.nan),
        n_dots=int(inl.sum() + n_old.sum()),
        uncertainty_method="none (live warm refresh of the window graph, no marginals)",
    )
