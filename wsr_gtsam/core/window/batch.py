"""The window graph solved in one batch: keyframes, window, calibration, gyro bias and mount.

What the pipeline runs after the estimator (``solve_for_estimator``). Over
growing prefixes of the path (``stage_m``, at most ``stage_max_step_m`` of new
path per stage) each stage predicts its new keyframes by the calibrated
odometry and gyro, associates the dots with the window's edges and solves by
Levenberg–Marquardt; the stages before the last as a fixed-lag smoother
(``stages.py``, ``stage_window_keyframes``; 0: each prefix re-solved from
scratch). The last stage solves the whole graph from that estimate, repeating
the association ``rounds`` times with a gate shrinking from
``initial_gate_m`` to ``gate_m``. Over a whole log
the EKF drifts beyond any association gate, hence the stages. The initial
window is ``shape.fit_window`` on the near-side dots of the first lap, placed
by gyro dead reckoning. σ come from the joint marginals plus a systematic
floor. The rules shared with the live refresh are in ``assemble.py``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
import numpy.typing as npt

from wsr_gtsam.config.schema import Config
from wsr_gtsam.core.estimate import Estimate
from wsr_gtsam.core.estimator import Estimator
from wsr_gtsam.core.frames import FrameTracker
from wsr_gtsam.core.geometry import compose_points, wrap_angle
from wsr_gtsam.core.metrics import counter_clockwise
from wsr_gtsam.core.shape import WindowShape, fit_rectangle_around_path, fit_window
from wsr_gtsam.core.window.assemble import (
    AssociationStats,
    associate,
    build_graph,
    dot_sigmas,
    extend_bias_segments,
    extend_keyframes,
    far_face_classes,
    fixed_factors,
    grouped_factors,
    gyro_of,
    insert_globals,
    irls_weights,
    lm_params,
    longest_edge_heading,
    odometry_terms,
    residual_rms,
    signed_to_edges,
    window_prior,
)
from wsr_gtsam.core.window.far_face_sigma import (
    FarFaceTerms,
    far_face_tau,
    far_face_terms,
    far_members,
    profile_bias_rms,
)
from wsr_gtsam.core.window.levenberg import levenberg_marquardt
from wsr_gtsam.core.window.loops import measure_loops
from wsr_gtsam.core.window.model import (
    FAR_CLASSES,
    KEY_C,
    KEY_G,
    KEY_M,
    KEY_R,
    KEY_S,
    KEY_W,
    B,
    L,
    RectangleModel,
    WindowModel,
    X,
    far_offsets_of,
    make_window_model,
    meet,
    mount_lateral_of,
    mount_rotation_of,
    poses_of,
)
from wsr_gtsam.core.window.problem import (
    GyroData,
    LoopMeasurement,
    OdometryEdge,
    OdometryTerm,
    WindowProblem,
    odometry_edges,
    problem_of_run,
)
from wsr_gtsam.core.window.stages import FixedLagStages
from wsr_gtsam.core.window.systematic import edge_disagreement_sigma, propagate_edge_offsets
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.types import BoolArray, FloatArray, IntArray

log = logging.getLogger(__name__)


@dataclass
class WindowGraphResult:
    """The joint solve's answer (odom frame, SI)."""

    poses: FloatArray  # (N, 3) optimised keyframes
    covariances: FloatArray  # (N, 3, 3) marginals (Pose2 tangent)
    shape: WindowShape
    corners_cov: FloatArray  # (M, 2, 2)
    calibration: FloatArray  # (3,) s_d, s_θ, c (1/m)
    calibration_std: FloatArray  # (3,)
    gyro_bias: FloatArray  # (B,) rad/s, one per segment (empty without IMU)
    gyro_bias_std: FloatArray
    gyro_scale: float  # multiplier on the gyro's yaw rate (1.0 without IMU)
    mount_lateral_m: float  # scan-plane offset along base_link y at frame height (bracket roll)
    mount_lateral_std_m: float
    dots_xy: FloatArray  # (D, 2) dots placed by the optimised poses
    dot_edge: IntArray  # (D,) edge of each dot (−1: rejected)
    dot_residual: FloatArray  # (D,) signed distance to its edge (m), NaN if rejected
    association: AssociationStats
    stats: dict[str, float | int | str] = field(default_factory=dict)
    loops: list[LoopMeasurement] = field(default_factory=list)  # measured by the frame
    # the laser's mount rotation error (roll, pitch, yaw about base_link; rad), zeros if
    # not estimated (``window.calibrate_mount_rotation``)
    mount_rotation_rad: FloatArray = field(default_factory=lambda: np.zeros(3))
    mount_rotation_std_rad: FloatArray = field(default_factory=lambda: np.zeros(3))
    # the far-face offsets F_jc the solve used: key → value (m, + outward)
    far_offsets: dict[int, float] = field(default_factory=dict)


@dataclass(frozen=True)
class BatchSolve:
    """What every stage and round of one batch solve shares (``prepare_batch``)."""

    problem: WindowProblem
    config: Config
    edges: list[OdometryEdge]
    gyro: GyroData | None
    model: WindowModel
    window_prior: gtsam.NonlinearFactorGraph  # weak prior at the initial window
    grouped: bool

    def stage_factors(self, n: int) -> tuple[gtsam.NonlinearFactorGraph, list[OdometryTerm]]:
        """The fixed factors of keyframes < n and, when grouped, their odometry terms."""
        base = fixed_factors(self.problem, self.config, self.edges, self.gyro, n, self.grouped)
        odo = odometry_terms(self.config, self.edges, self.gyro, n) if self.grouped else []
        return base, odo

    def round_graph(
        self,
        base: gtsam.NonlinearFactorGraph,
        odometry: list[OdometryTerm],
        edge_of: IntArray,
        weights: FloatArray,
        sigma: FloatArray,
        n: int,
    ) -> gtsam.NonlinearFactorGraph:
        """One round's graph over keyframes < n at the association ``edge_of`` / ``weights``.

        ``sigma``: each dot's σ (m) at that association (``assemble.dot_sigmas``).
        """
        return build_graph(
            base, self.window_prior, self.config, self.model, self.problem.dots, edge_of,
            weights, sigma, odometry, n,
        )  # fmt: skip


def solve_window_graph(
    problem: WindowProblem,
    config: Config,
    *,
    initial_kind: str | None = None,
    initial_corners: npt.ArrayLike | None = None,
) -> WindowGraphResult:
    """Joint batch solve (LM) of keyframes, window, calibration and gyro bias.

    The initial window is ``initial_corners`` (+ ``initial_kind``) or, when not
    given, ``fit_window`` on the dots placed by the initial keyframes.
    Association and robust weights are refreshed between ``config.window.rounds``
    solves. Raises ``EstimationError`` when there are no usable dots.
    """
    wc = config.window
    t_start = time.perf_counter()
    run, values, poses_all = prepare_batch(problem, config, initial_kind, initial_corners)
    initial_edges = _edge_lengths(run.model.corners(values))
    N = len(problem.key_stamps_ns)
    params = lm_params(wc.max_iterations, 1e-7)
    # intermediate stages only have to bring the new keyframes near the answer
    coarse = lm_params(min(wc.max_iterations, 8), 1e-4)
    stats = AssociationStats(n_dots=len(problem.dots))
    iterations = 0
    graph = gtsam.NonlinearFactorGraph()
    edge_of = np.full(len(problem.dots), -1, dtype=np.int64)
    weights = np.zeros(len(problem.dots))
    n_done = 0
    stages = _stage_ends(run.edges, wc.stage_m, N, wc.stage_max_step_m)
    lag: FixedLagStages | None = None
    t_stages = 0.0
    if wc.stage_window_keyframes > 0 and len(stages) > 1:
        # the stages before the last as a fixed-lag smoother (stages.py): linear in the drive
        lag = FixedLagStages(run, values, poses_all, wc.stage_window_keyframes)
        for n in stages[:-1]:
            iterations += lag.advance(n, coarse, wc.initial_gate_m)
        t_stages = time.perf_counter() - t_start
        stats.rounds += lag.counts.stages
        n_done = lag.n
        stages = stages[-1:]
    for si, n in enumerate(stages):
        extend_bias_segments(values, run.gyro, n)
        extend_keyframes(values, poses_all, run.edges, run.gyro, n_done if n_done > 0 else n, n)
        final = si == len(stages) - 1
        values, graph, edge_of, weights, its = _solve_stage(
            run, values, poses_all, n, params if final else coarse, stats, si, final
        )
        iterations += its
        poses_all[:n] = poses_of(values, n)
        n_done = n
    t_solve = time.perf_counter() - t_start
    _check_drift(initial_edges, _edge_lengths(run.model.corners(values)), wc.initial_gate_m)
    result = _result(run, values, graph, edge_of, weights, stats, iterations, t_start, t_solve)
    if lag is not None:
        c = lag.counts
        result.stats.update(
            stages_s=t_stages, stage_solves=c.stages, stage_iterations=c.iterations,
            stage_rebuilt_blocks=c.rebuilt_blocks,
            stage_max_active=c.max_active, stage_marginalised=c.marginalised,
        )  # fmt: skip
    return result


def _edge_lengths(corners: npt.ArrayLike) -> FloatArray:
    """Lengths (m) of a closed outline's edges, corner i to corner i + 1."""
    c = np.asarray(corners, dtype=float)
    return np.asarray(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1), dtype=float)


def _check_drift(initial: FloatArray, final: FloatArray, gate_m: float) -> None:
    """Refuse a window whose edge grew or shrank by more than the first association gate.

    The first round associates only dots within ``gate_m`` of the initial window;
    an edge that ends farther than that from where it started rests on dots that
    were not the frame's at the start (a wall or a box taken for it as the
    association followed the solve), so its size and σ would be a confident wrong
    answer.
    """
    moved = np.abs(np.asarray(final) - np.asarray(initial))
    j = int(np.argmax(moved))
    if moved[j] > gate_m:
        raise EstimationError(
            f"window graph: edge {j} went from {initial[j]:.3f} m to {final[j]:.3f} m, more "
            f"than window.initial_gate_m = {gate_m:g} m from the initial window: its dots "
            "are not the ones first associated with it (walls or clutter taken for the "
            "frame?); no trustworthy window"
        )


def prepare_batch(
    problem: WindowProblem,
    config: Config,
    initial_kind: str | None,
    initial_corners: npt.ArrayLike | None,
) -> tuple[BatchSolve, gtsam.Values, FloatArray]:
    """Odometry edges, gyro, initial poses and window, seeded values: the solve's start."""
    dots = problem.dots
    if len(dots) == 0:
        raise EstimationError("window graph: no frame dots to place the window")
    edges = odometry_edges(problem.odom_stamps_ns, problem.odom_poses, problem.key_stamps_ns)
    gyro = gyro_of(problem, config)
    poses0 = np.asarray(problem.key_poses, dtype=float)
    if gyro is not None:
        poses0 = dead_reckoning(poses0[0], edges, gyro)
    kind: str
    if initial_corners is None:
        shape0 = initial_window(problem, config, poses0)
        kind, corners0 = shape0.kind, np.asarray(shape0.corners, dtype=float)
    else:
        corners0 = np.asarray(initial_corners, dtype=float)
        kind = initial_kind or ("rectangle" if len(corners0) == 4 else "polygon")
    corners0 = counter_clockwise(corners0)
    model = make_window_model(kind, len(corners0))
    values = gtsam.Values()
    model.insert(values, corners0)
    prior = window_prior(model, values)
    biases = [gyro.initial_bias] if gyro is not None else []
    insert_globals(values, config, np.array([1.0, 1.0, 0.0]), 0.0, np.zeros(3), 1.0, biases)
    run = BatchSolve(
        problem, config, edges, gyro, model, prior, grouped_factors(config)
    )  # fmt: skip
    return run, values, poses0.copy()


def _solve_stage(
    run: BatchSolve,
    values: gtsam.Values,
    poses_all: FloatArray,
    n: int,
    params: gtsam.LevenbergMarquardtParams,
    stats: AssociationStats,
    stage: int,
    final: bool,
) -> tuple[gtsam.Values, gtsam.NonlinearFactorGraph, IntArray, FloatArray, int]:
    """The association rounds and LM solves of keyframes < n (one round unless ``final``)."""
    wc = run.config.window
    dots = run.problem.dots
    base, odo_terms = run.stage_factors(n)
    in_stage = dots.key < n
    n_rounds = max(1, wc.rounds) if final else 1
    prev_edge: IntArray | None = None
    iterations = 0
    graph = gtsam.NonlinearFactorGraph()
    edge_of, weights = np.zeros(0, dtype=np.int64), np.zeros(0)
    for rnd in range(n_rounds):
        frac = rnd / max(n_rounds - 1, 1)
        g_lo = min(wc.gate_m, wc.initial_gate_m)
        gate = wc.initial_gate_m * (g_lo / max(wc.initial_gate_m, 1e-9)) ** frac
        edge_of, weights, sigma = _associate_stage(run, values, poses_all, n, gate, in_stage)
        graph = run.round_graph(base, odo_terms, edge_of, weights, sigma, n)
        # GTSAM's LM, driven from Python: its Python factors then see these values
        # without a copy of the whole drive per call (levenberg.py)
        step_tol = wc.lm_step_tol if final else wc.stage_lm_step_tol
        values, its = levenberg_marquardt(graph, values, params, step_tol)
        iterations += its
        changed = int(np.sum(prev_edge != edge_of)) if prev_edge is not None else len(dots)
        prev_edge = edge_of
        stats.rounds += 1
        stats.changed_last_round = changed
        stats.gate_m = gate
        log.debug(
            "window graph stage %d round %d: %d dots, %d changed",
            stage, rnd, int((edge_of >= 0).sum()), changed,
        )  # fmt: skip
    return values, graph, edge_of, weights, iterations


def _associate_stage(
    run: BatchSolve,
    values: gtsam.Values,
    poses_all: FloatArray,
    n: int,
    gate: float,
    in_stage: BoolArray,
) -> tuple[IntArray, FloatArray, FloatArray]:
    """Edge, IRLS weight and σ (m) of every dot of keyframes < n, placed by the current values."""
    dots = run.problem.dots
    full = poses_all.copy()
    full[:n] = poses_of(values, n)
    xy = dots.world(full, mount_lateral_of(values), mount_rotation_of(values))
    orig = compose_points(full[dots.key], dots.origin)
    wc = run.config.window
    edge_of, r = associate(
        xy, orig, run.model.corners(values), gate, near=dots.range_m <= wc.far_side_m,
        recentre_m=wc.recentre_m, recentre_min_dots=wc.recentre_min_dots,
    )  # fmt: skip
    edge_of = np.where(in_stage, edge_of, -1)
    sigma = dot_sigmas(dots, run.config, edge_of, r)
    return edge_of, irls_weights(r, edge_of >= 0, sigma, run.config), sigma


def _result(
    run: BatchSolve,
    values: gtsam.Values,
    graph: gtsam.NonlinearFactorGraph,
    edge_of: IntArray,
    weights: FloatArray,
    stats: AssociationStats,
    iterations: int,
    t_start: float,
    t_solve: float,
) -> WindowGraphResult:
    """The solved graph's poses, window, calibration and their marginals."""
    wc = run.config.window
    model, dots, gyro = run.model, run.problem.dots, run.gyro
    N = len(run.problem.key_stamps_ns)
    poses = poses_of(values, N)
    xy = dots.world(poses, mount_lateral_of(values), mount_rotation_of(values))
    r_final = np.where(edge_of >= 0, signed_to_edges(model, values, xy, edge_of), np.nan)
    ok = edge_of >= 0
    stats.n_assigned = int(ok.sum())
    stats.n_gated = int((~ok).sum())
    stats.n_inliers = int(np.sum(weights > 0.5))
    stats.n_far_side = int(np.sum(ok & (dots.range_m > wc.far_side_m)))
    stats.per_edge = [int(np.sum(edge_of == j)) for j in range(model.n_edges)]

    marginals = gtsam.Marginals(graph, values)
    covs = pose_covariances(marginals, N)
    # Range and mount biases do not average out over dots: a floor in quadrature
    # on every side and corner coordinate keeps the reported σ honest.
    sys2 = wc.systematic_sigma_m**2
    corners_cov = model.corner_covariances(values, marginals) + sys2 * np.eye(2)[None]
    edge_u, extra_side_var = np.zeros(model.n_edges), np.zeros(model.n_edges)
    if wc.edge_disagreement:
        # near and far faces of one edge disagreeing: an error common to one
        # group's dots, which the graph's independent dot noise cannot show
        inl = ok & (weights > 0.5)
        sigma = dot_sigmas(dots, run.config, edge_of, r_final)
        # the far dots on a far-face offset F_jc: that offset is in the marginals
        cls = far_face_classes(dots, run.config, edge_of)
        r_dis = r_final - far_offsets_of(values, edge_of, cls)
        edge_u = edge_disagreement_sigma(
            dots.range_m, r_dis, edge_of, inl, sigma, weights, wc.far_side_m, model.n_edges
        )
        alpha, d = model.lines(values)
        extra_cov, extra_side_var = propagate_edge_offsets(model.corners(values), alpha, d, edge_u)
        corners_cov = corners_cov + extra_cov
    far_terms = _far_face_terms(run, values, edge_of, weights, r_final)
    corners_cov = corners_cov + far_terms.corner_cov
    extra_side_var = extra_side_var + far_terms.side_var
    if gyro is not None:
        bias = np.array([values.atVector(B(i))[0] for i in range(gyro.n_segments)])
        bias_std = np.array(
            [np.sqrt(marginals.marginalCovariance(B(i))[0, 0]) for i in range(gyro.n_segments)]
        )
    else:
        bias, bias_std = np.zeros(0), np.zeros(0)
    mount_lat, mount_lat_std = 0.0, 0.0
    if wc.calibrate_mount:
        mount_lat = float(values.atVector(KEY_M)[0])
        mount_lat_std = float(np.sqrt(marginals.marginalCovariance(KEY_M)[0, 0]))
    mount_rot, mount_rot_std = np.zeros(3), np.zeros(3)
    if wc.calibrate_mount_rotation:
        mount_rot = np.asarray(values.atVector(KEY_R), dtype=float)
        mount_rot_std = np.sqrt(np.diag(marginals.marginalCovariance(KEY_R)))
    shape = _shape(
        model, values, marginals, corners_cov, r_final, edge_of, weights, sys2, extra_side_var,
        far_terms.heading_var,
    )  # fmt: skip
    return WindowGraphResult(
        poses=poses,
        covariances=covs,
        shape=shape,
        corners_cov=corners_cov,
        calibration=np.asarray(values.atVector(KEY_C), dtype=float),
        calibration_std=np.sqrt(np.diag(marginals.marginalCovariance(KEY_C))),
        gyro_bias=bias,
        gyro_bias_std=bias_std,
        gyro_scale=float(values.atVector(KEY_G)[0]) if gyro is not None else 1.0,
        mount_lateral_m=mount_lat,
        mount_lateral_std_m=mount_lat_std,
        mount_rotation_rad=mount_rot,
        mount_rotation_std_rad=mount_rot_std,
        far_offsets=_far_offsets_in(graph, values),
        dots_xy=xy,
        dot_edge=edge_of,
        dot_residual=r_final,
        association=stats,
        stats={
            "solve_s": t_solve,
            "total_s": time.perf_counter() - t_start,
            "iterations": iterations,
            "factors": int(graph.size()),
            "final_error": float(graph.error(values)),
            "kind": model.kind,
            "loops": len(run.problem.loops),
        },
    )


def pose_covariances(marginals: gtsam.Marginals, n: int, chunk: int = 16) -> FloatArray:
    """Marginal covariances (n, 3, 3) of keyframes 0 … n−1 (Pose2 tangent).

    Asked ``chunk`` consecutive keyframes at a time (one joint marginal each):
    a single keyframe's query walks the Bayes tree to its root, so asking each
    alone costs a walk per keyframe; the joint of neighbours shares one.
    """
    out = np.empty((n, 3, 3))
    for a in range(0, n, chunk):
        keys = [X(k) for k in range(a, min(a + chunk, n))]
        joint = marginals.jointMarginalCovariance(gtsam.KeyVector(keys))
        for i, q in enumerate(keys):
            out[a + i] = joint.at(q, q)
    return out


def _far_offsets_in(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> dict[int, float]:
    """The far-face offsets (key → m) among the graph's variables: where a warm start resumes."""
    keys = [int(q) for q in graph.keyVector() if chr(gtsam.Symbol(int(q)).chr()) == "f"]
    return {q: float(values.atVector(q)[0]) for q in keys}


def dead_reckoning(start: FloatArray, edges: list[OdometryEdge], gyro: GyroData) -> FloatArray:
    """Keyframe poses from odometry distances and gyro turns (stationary bias removed).

    The gyro's heading drifts far less than the wheels' (no 1–3 % turn-scale
    error, no curvature bias), so this is the better start for the graph and
    for the initial window fit.
    """
    b0 = gyro.initial_bias
    out = np.empty((len(edges) + 1, 3))
    out[0] = start
    cur = gtsam.Pose2(*start)
    for a, e in enumerate(edges):
        p, _, _ = e.predict(np.array([1.0, 1.0, 0.0]))
        dth = float(gyro.turn[a] - b0 * gyro.dt[a])
        cur = cur.compose(gtsam.Pose2(float(p[0]), float(p[1]), dth))
        out[a + 1] = (cur.x(), cur.y(), cur.theta())
    return out


def initial_window(
    problem: WindowProblem, config: Config, poses: FloatArray | None = None
) -> WindowShape:
    """``fit_window`` on the dots of the first lap, placed by ``poses`` (default: the EKF's).

    Over several laps the EKF's heading drift smears the outline beyond what a
    fit accepts; one lap (the first prefix whose odometry turns a full 2π) is
    consistent enough. Falls back to all dots; then, when the dots alone give no
    outline (a low laser's near frame hidden, room walls or boxes in the band),
    to the rectangle around the robot's path (``shape.fit_rectangle_around_path``:
    the first lap, then all). Raises what the fits raise, and says how few dots
    were near-side when that is why.
    """
    poses0 = np.asarray(problem.key_poses if poses is None else poses, dtype=float)
    dots = problem.dots
    # The robot follows the frame: its near-side dots trace the whole outline,
    # while far returns include clutter beyond the window (room walls) that a
    # closed-outline fit may lock onto. The graph itself uses every dot.
    near = dots.range_m <= config.window.far_side_m
    turn = np.abs(np.cumsum(wrap_angle(np.diff(poses0[:, 2]))))
    lap = np.flatnonzero(turn >= 2 * np.pi)
    # a little past the first lap so that the start edge is seen at both ends
    n_lap = min(len(poses0), int(lap[0]) + 2) if len(lap) else len(poses0)
    first = dots.key < n_lap
    every = np.ones(len(dots), dtype=bool)
    attempts: list[tuple[str, npt.NDArray[np.bool_]]] = []
    if near.sum() >= 0.3 * len(dots) and near.sum() >= 50:
        attempts += [("near dots, first lap", near & first), ("near dots", near)]
    attempts += [("first lap", first), ("all dots", every)]
    xy = dots.world(poses0)
    errors: list[str] = []
    tried: set[bytes] = set()
    for name, sel in attempts:
        if sel.sum() < 10 or sel.tobytes() in tried:
            continue
        tried.add(sel.tobytes())
        try:
            return _fit_kind(xy[sel], config)
        except EstimationError as exc:
            errors.append(f"{name}: {exc}")
    wc = config.window
    around = [("around the first lap", first, n_lap)]
    if n_lap < len(poses0):
        around.append(("around all laps", every, len(poses0)))
    for name, sel, n_path in around:
        if sel.sum() < 10:
            continue
        try:
            shape = fit_rectangle_around_path(
                xy[sel],
                poses0[:n_path, :2],
                config.shape,
                max_gap_m=wc.initial_max_follow_m,
                max_spread_m=wc.initial_follow_spread_m,
                gate_m=wc.initial_gate_m,
            )
        except EstimationError as exc:
            errors.append(f"{name}: {exc}")
            continue
        log.info("initial window: the rectangle %s (%s)", name, "; ".join(errors))
        return shape
    why = ""
    if near.sum() < 0.05 * len(dots):
        why = (
            f": only {int(near.sum())} of {len(dots)} dots within {wc.far_side_m:g} m of the "
            "laser, the near frame was hardly seen (a laser too low to see past the robot?)"
        )
    raise EstimationError(f"window graph: no initial window{why} ({'; '.join(errors)})")


def outline_distance(xy: FloatArray, corners: FloatArray) -> FloatArray:
    """Distance (m) of each point to the closed polygon outline ``corners``."""
    c = np.asarray(corners, dtype=float)
    best = np.full(len(xy), np.inf)
    for j in range(len(c)):
        a, b = c[j], c[(j + 1) % len(c)]
        e = b - a
        t = np.clip(((xy - a) @ e) / max(float(e @ e), 1e-12), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(xy - (a + t[:, None] * e), axis=1))
    return best


def _fit_kind(xy: FloatArray, config: Config) -> WindowShape:
    """The initial window: a rectangle if it explains the dots, else a polygon.

    With ``shape.kind = auto`` the rectangle is taken when ≥ 90 % of the dots lie
    within ``window.initial_gate_m`` of it (an L-shape's notch fails that); a
    four-corner polygon would lose the exact right angles the graph can keep.
    """
    if config.shape.kind != "auto":
        return fit_window(xy, config.shape)
    errors: list[str] = []
    try:
        rect = fit_window(xy, dataclasses.replace(config.shape, kind="rectangle"))
        frac = float(np.mean(outline_distance(xy, rect.corners) <= config.window.initial_gate_m))
        if frac >= 0.9:
            return rect
        errors.append(f"rectangle: only {100 * frac:.0f} % of the dots on it")
    except EstimationError as exc:
        errors.append(str(exc))
    try:
        return fit_window(xy, dataclasses.replace(config.shape, kind="polygon"))
    except EstimationError as exc:
        raise EstimationError("; ".join([*errors, str(exc)])) from None


def _stage_ends(
    edges: list[OdometryEdge], stage_m: float, n: int, max_step_m: float = np.inf
) -> list[int]:
    """Keyframe counts of growing prefixes: stage_m, 2·stage_m, ... of path, then all."""
    if stage_m <= 0:
        return [n]
    cum = np.concatenate([[0.0], np.cumsum([e.path for e in edges])])
    ends: list[int] = []
    d = stage_m
    while d < cum[-1] * 0.9:
        k = int(np.searchsorted(cum, d)) + 1
        if k >= n:
            break
        if not ends or k > ends[-1]:
            ends.append(k)
        # doubling, but never predicting more than max_step_m of new path: the
        # gyro bias walks and slips add up over a long prediction
        d = min(2.0 * d, d + max_step_m)
    return [*ends, n]


def _far_face_terms(
    run: BatchSolve,
    values: gtsam.Values,
    edge_of: IntArray,
    weights: FloatArray,
    residual: FloatArray,
) -> FarFaceTerms:
    """What a bias common to each edge's far dots adds to the window's covariance
    (``far_face_sigma``, docs/design.md "The window graph")."""
    wc, dots, model = run.config.window, run.problem.dots, run.model
    n_edges, N = model.n_edges, len(run.problem.key_stamps_ns)
    cls = far_face_classes(dots, run.config, edge_of)
    member = far_members(dots.range_m, edge_of, weights, cls, wc.far_side_m)
    sigma = dot_sigmas(dots, run.config, edge_of, residual)
    tau = far_face_tau(
        dots.range_m, residual, member, weights / sigma**2, n_edges,
        wc.far_face_bias_scale,
        profile_bias_rms(run.config.scan.top_edge_m, run.config.scan.bead_height_m),
    )  # fmt: skip
    used = np.zeros((n_edges, FAR_CLASSES), dtype=bool)
    on = (cls >= 0) & (edge_of >= 0)
    used[edge_of[on], cls[on]] = True

    def build(far: IntArray) -> gtsam.NonlinearFactorGraph:
        base, odo = run.stage_factors(N)
        g = build_graph(
            base, run.window_prior, run.config, model, dots, edge_of, weights, sigma, odo, N,
            far=np.where(cls >= 0, cls, far),
        )  # fmt: skip
        return g

    terms = far_face_terms(model, values, build, member, used, tau)
    log.debug("far-face bias τ (mm) %s, side response %s", 1e3 * terms.tau_m, terms.response)
    return terms


def _shape(
    model: WindowModel,
    values: gtsam.Values,
    marginals: gtsam.Marginals,
    corners_cov: FloatArray,
    residual: FloatArray,
    edge_of: IntArray,
    weights: FloatArray,
    systematic_var: float = 0.0,
    side_extra_var: FloatArray | None = None,
    heading_extra_var: float = 0.0,
) -> WindowShape:
    """The solved window as a ``WindowShape`` (σ from the joint marginals + a systematic floor).

    ``side_extra_var`` (m², side j from corner j to j+1) adds the edges'
    near/far disagreement (``systematic.edge_disagreement_sigma``) and the far
    faces' common biases (``far_face_sigma``); ``heading_extra_var`` (rad²) theirs.
    """
    corners = model.corners(values)
    inl = (edge_of >= 0) & (weights > 0.5)
    rms, edge_rms = residual_rms(residual, edge_of, inl, model.n_edges)
    corners_std = np.sqrt(np.stack([corners_cov[:, 0, 0], corners_cov[:, 1, 1]], axis=1))
    if isinstance(model, RectangleModel):
        w = values.atPose2(KEY_W)
        s = np.asarray(values.atVector(KEY_S), dtype=float)
        s_std = np.sqrt(np.diag(marginals.marginalCovariance(KEY_S)))
        order = np.argsort(s, kind="stable")
        extra = np.zeros(2) if side_extra_var is None else np.asarray(side_extra_var)[:2]
        sides = s[order]
        sides_std = np.sqrt(s_std[order] ** 2 + systematic_var + extra[order])
        # heading of the longer side, in (−π/2, π/2]
        heading = w.theta() + (0.0 if order[1] == 0 else np.pi / 2)
        heading = float(wrap_angle(2 * heading) / 2)
        heading_var = marginals.marginalCovariance(KEY_W)[2, 2] + heading_extra_var
        heading_std = float(np.sqrt(heading_var))
        center = np.array([w.x(), w.y()])
    else:
        sides = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
        extra = np.zeros(len(sides)) if side_extra_var is None else np.asarray(side_extra_var)
        sides_std = np.sqrt(
            _polygon_side_std(model, values, marginals) ** 2 + systematic_var + extra
        )
        center = corners.mean(axis=0)
        j, heading = longest_edge_heading(corners)
        # the longest edge's direction is its normal's α_j turned by π/2: the same σ
        heading_var = marginals.marginalCovariance(L(j))[0, 0] + heading_extra_var
        heading_std = float(np.sqrt(heading_var))
    return WindowShape(
        kind=model.kind,  # type: ignore[arg-type]
        corners=corners,
        sides_m=sides,
        center=center,
        heading_rad=heading,
        rms_m=rms,
        edge_rms_m=edge_rms,
        sides_std_m=sides_std,
        corners_std_m=corners_std,
        n_dots=int(inl.sum()),
        uncertainty_method="joint marginals of the window graph (GTSAM)",
        heading_std_rad=heading_std,
    )


def _polygon_side_std(
    model: WindowModel, values: gtsam.Values, marginals: gtsam.Marginals
) -> FloatArray:
    """σ of each polygon edge length through the three lines that bound it."""
    alpha, d = model.lines(values)
    m = len(alpha)
    out = np.empty(m)
    for j in range(m):
        idx = [(j - 1) % m, j, (j + 1) % m]
        P = marginals.jointMarginalCovariance(gtsam.KeyVector([L(i) for i in idx])).fullMatrix()
        x0 = np.concatenate([[alpha[i], d[i]] for i in idx])

        def length(x: FloatArray) -> float:
            c1 = meet(x[0], x[1], x[2], x[3])
            c2 = meet(x[2], x[3], x[4], x[5])
            return float(np.linalg.norm(c2 - c1))

        J = np.zeros(6)
        for q in range(6):
            dx = np.zeros(6)
            dx[q] = 1e-6
            J[q] = (length(x0 + dx) - length(x0 - dx)) / 2e-6
        out[j] = float(np.sqrt(J @ P @ J))
    return out


def solve_for_estimator(
    estimator: Estimator, tracker: FrameTracker, estimate: Estimate, config: Config
) -> WindowGraphResult:
    """The frame-aware batch solve after ``Estimator.finish()`` (what the pipeline calls).

    ``tracker`` is the ``core.frames.FrameTracker`` that was the estimator's scan
    handler; ``estimate`` its finished ``Estimate`` (its loops are re-measured by
    the frame when ``config.loops.verify_with_frame``).
    """
    tracker.require_faces()
    problem = problem_of_run(estimator, tracker)
    loops: list[LoopMeasurement] = []
    if config.loops.verify_with_frame:
        loops = measure_loops(problem, estimate.loops, config)
        if config.loops.frame_loop_factors:
            problem = dataclasses.replace(problem, loops=tuple(loops))
    result = solve_window_graph(problem, config)
    result.loops = loops
    return result
