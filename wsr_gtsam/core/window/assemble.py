"""Every rule the batch solve and the live refresh share, written once.

σ of a dot, its Cauchy IRLS weight, whether odometry and dots are grouped in
block factors, the Levenberg–Marquardt settings, the gyro data, how new bias
segments and keyframes are started, how the global variables are seeded, the
priors, the fixed factors, the window factors and the order in which they
form a graph, the association of dots with edges, the residual RMS and the
heading of the longest edge. ``batch.py`` and ``live.py`` call these; neither
writes one of them itself.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
import numpy.typing as npt

from wsr_gtsam.config.schema import Config, as_array
from wsr_gtsam.core.geometry import wrap_angle
from wsr_gtsam.core.window.factors import (
    DotTerm,
    block_factor,
    bounded_offset_factor,
    dot_summary_factor,
    odometry_factor,
    summary_rows_grouped,
)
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
    far_class,
    far_key,
)
from wsr_gtsam.core.window.problem import (
    AnchoredDots,
    GyroData,
    OdometryEdge,
    OdometryTerm,
    WindowProblem,
    gyro_data,
)
from wsr_gtsam.types import BoolArray, FloatArray, IntArray

_MIN_PIN_DOTS = 10  # dots on each side of the comparison before the data may pin a bias

# --------------------------------------------------------------------------- rules


def dot_sigmas(
    dots: AnchoredDots,
    config: Config,
    edge_of: IntArray | None = None,
    residual: FloatArray | None = None,
) -> FloatArray:
    """σ of each dot's distance to its edge (m) at the association ``edge_of``.

    The dot's own σ from its ray where the extraction gave one, else a floor
    and a part growing with the range; with ``window.profile_bias`` the far
    dots' profile-bias bounds enter as one shared term per edge
    (``graph_dot_sigma``), pinned by the signed ``residual`` (m) where it can.
    """
    wc = config.window
    return graph_dot_sigma(
        dots.range_m,
        dots.sigma,
        dots.bias if wc.profile_bias else None,
        edge_of,
        wc.dot_sigma_m,
        wc.dot_sigma_per_m,
        residual,
        None if edge_of is None else far_face_classes(dots, config, edge_of) >= 0,
    )


def far_face_dots(dots: AnchoredDots, config: Config) -> BoolArray:
    """Far dots whose bias bound is a far-face offset F_jc in the graph.

    With ``window.far_face_offset``: every dot beyond ``window.far_side_m`` from
    the laser whose extraction bounds it outward by more than a bevelled top
    edge can (``scan.top_edge_m``: a lone ray that may have landed on the top at
    a blind standoff), and with ``window.far_face_offset_inward`` those bounded
    inward (a bead, the glass corner). A bevel's or bead's few millimetres
    otherwise stay a shared σ term that the data pin (``graph_dot_sigma``).
    """
    n = len(dots)
    wc = config.window
    if not wc.far_face_offset or dots.bias is None:
        return np.zeros(n, dtype=bool)
    far = np.asarray(dots.range_m > wc.far_side_m, dtype=bool)
    b = np.asarray(dots.bias, dtype=float)
    off = (b > config.scan.top_edge_m) | ((b < 0.0) & wc.far_face_offset_inward)
    return np.asarray(far & off, dtype=bool)


MIN_CLASS_DOTS = 10  # associated dots of one (edge, class) before it gets its offset


def far_face_classes(
    dots: AnchoredDots, config: Config, edge_of: IntArray | None = None
) -> IntArray:
    """Standoff class (``model.far_class``) of each ``far_face_dots`` dot; −1 for the others.

    With the association ``edge_of``, only classes of an edge with at least
    ``MIN_CLASS_DOTS`` dots: a handful (a corner's sweep) keeps its bound as a
    shared σ term instead, which weighs it as little as one dot of σ = b.
    """
    inward = None if dots.bias is None else np.asarray(dots.bias, dtype=float) < 0.0
    cls = np.where(far_face_dots(dots, config), far_class(dots.range_m, inward), -1)
    if edge_of is not None:
        e = np.asarray(edge_of, dtype=np.int64)
        on = (cls >= 0) & (e >= 0)
        code = np.where(on, e * FAR_CLASSES + cls, -1)
        keys, counts = np.unique(code[on], return_counts=True)
        few = keys[counts < MIN_CLASS_DOTS]
        cls = np.where(on & ~np.isin(code, few), cls, -1)
    return np.asarray(cls, dtype=np.int64)


def far_offset_sigmas(
    bias_m: FloatArray | None, cls: IntArray, edge_of: IntArray, n_edges: int, empty_m: float
) -> FloatArray:
    """Prior σ (m) of each far-face offset F_jc, (n_edges, FAR_CLASSES), from its dots' bounds.

    A dot bounded by b lies anywhere from the face to b off it; as a zero-mean
    prior that is RMS b/√3, over the class's dots √(mean b²/3). A class with
    none gets ``empty_m`` (its F_jc then has no data and pins nothing).
    """
    out = np.full((n_edges, FAR_CLASSES), float(empty_m))
    if bias_m is None:
        return out
    b = np.asarray(bias_m, dtype=float)
    on = (cls >= 0) & (edge_of >= 0)
    for j, c in set(zip(edge_of[on].tolist(), cls[on].tolist(), strict=True)):
        sel = on & (edge_of == j) & (cls == c)
        out[j, c] = float(np.sqrt(np.mean(b[sel] ** 2) / 3.0))
    return out


def far_offset_priors(
    model: WindowModel,
    config: Config,
    dots: AnchoredDots,
    edge_of: IntArray,
    also: Sequence[int] = (),
) -> gtsam.NonlinearFactorGraph:
    """Priors on the far-face offsets F_jc that dots (or the keys ``also``) use.

    A zero-mean Gaussian of σ from the scan geometry (``far_offset_sigmas``); with
    ``window.far_face_offset_box`` an inward class's (a bead's) is instead flat on
    the interval its dots' bounds allow (``offset_box``). An offset no associated
    dot uses is not in the graph: the solve leaves it at its value.
    """
    g = gtsam.NonlinearFactorGraph()
    empty = config.scan.top_width_max_m / math.sqrt(3.0)
    cls = far_face_classes(dots, config, edge_of)
    sig = far_offset_sigmas(dots.bias, cls, edge_of, model.n_edges, empty)
    on = (cls >= 0) & (edge_of >= 0)
    used = {far_key(int(j), int(c)) for j, c in zip(edge_of[on], cls[on], strict=True)}
    box = offset_box(dots, config, cls, edge_of) if config.window.far_face_offset_box else {}
    for j in range(model.n_edges):
        for c in range(FAR_CLASSES):
            q = far_key(j, c)
            if (j, c) in box:
                g.add(bounded_offset_factor(q, *box[j, c]))
            elif q in used or q in also:
                noise = gtsam.noiseModel.Isotropic.Sigma(1, float(sig[j, c]))
                g.add(gtsam.PriorFactorVector(q, np.zeros(1), noise))
    return g


def offset_box(
    dots: AnchoredDots, config: Config, cls: IntArray, edge_of: IntArray
) -> dict[tuple[int, int], tuple[float, float, float]]:
    """``(lo, hi, σ)`` (m) of the box prior of each used inward far-face offset, by ``(j, c)``.

    A dot bounded inward (below ``scan.bead_height_m``: on a bead in the glass
    corner, or on the face above it) cannot lie outward of the face, where the
    frame is solid at that height, and lies at most its bound b inside it. So
    its class's common offset lies in ``[−b̄, 0]`` for the class's mean bound b̄,
    with no preference inside: whether the frame has a bead, and how far it
    reaches, nothing in the class says. Beyond the interval, walls as soft as
    the class's dots place their mean (σ of the mean from the dots' own σ,
    ``dot_sigmas``, at least ``window.systematic_sigma_m``). Outward bounds (a
    top, a bevel) keep their zero-mean prior: a point at the top's height may
    also be a mixed pixel or a ray inside the face, so their sign is no bound.
    """
    out: dict[tuple[int, int], tuple[float, float, float]] = {}
    if dots.bias is None:
        return out
    b = np.asarray(dots.bias, dtype=float)
    sigma = dot_sigmas(dots, config, edge_of)
    floor = config.window.systematic_sigma_m
    on = (cls >= 0) & (edge_of >= 0) & (b < 0.0)
    for j, c in sorted(set(zip(edge_of[on].tolist(), cls[on].tolist(), strict=True))):
        sel = on & (edge_of == j) & (cls == c)
        wall = max(float(np.sum(sigma[sel] ** -2.0)) ** -0.5, floor)
        out[j, c] = (float(np.mean(b[sel])), 0.0, wall)
    return out


def graph_dot_sigma(
    range_m: FloatArray,
    sigma_m: FloatArray | None,
    bias_m: FloatArray | None,
    edge_of: IntArray | None,
    floor_m: float,
    per_m: float,
    residual_m: FloatArray | None = None,
    shared: BoolArray | None = None,
) -> FloatArray:
    """σ (m) of each dot's residual to its edge in the window graph.

    The dot's own σ (``sigma_m``: range noise along its ray, from the
    extraction; where not known, ``hypot(floor_m, per_m·range_m)``) is
    independent noise. A profile bias (``bias_m``: a far point on a bevelled top
    edge or a bead) is not: it moves every such dot of an edge the same way,
    whatever the number of dots. The ``n`` dots of one edge (``edge_of``) whose
    bias bounds have one sign therefore share it as one correlated term: each
    carries ``σ² + n·b²``, so together they pin that edge no better than one
    dot with σ = b, however many there are (the exact information of ``n``
    equal dots with a common error of σ_b is 1/(σ_b² + σ²/n)).

    ``b`` is the bias bound, unless the data pin the bias: with the dots'
    signed distances to their edges (``residual_m``), the group's median offset
    from the same edge's unbiased (dense-face) dots, m ± s, measures it, and
    ``b`` shrinks to ``hypot(m, 2 s)`` where that is smaller. Without
    ``edge_of`` (no association yet) the bias enters once per dot.

    ``shared`` dots' bias is a graph variable (the edge's far-face offset
    ``F_j``, ``far_face_dots``): their mean offset is not noise, only their
    spread about it, b/√12 of a bound b (uniform from the face to b); they are
    neither in a group nor in the unbiased reference.
    """
    base = np.asarray(np.hypot(floor_m, per_m * np.asarray(range_m, dtype=float)), dtype=float)
    if sigma_m is not None:
        own = np.asarray(sigma_m, dtype=float)
        base = np.where(np.isfinite(own), own, base)
    if bias_m is None:
        return base
    b = np.abs(np.asarray(bias_m, dtype=float))
    sign = np.sign(np.asarray(bias_m, dtype=float))
    spread: FloatArray | None = None  # σ of the shared dots (NaN for the others)
    if shared is not None and np.any(shared):
        sh = np.asarray(shared, dtype=bool)
        spread = np.where(sh, np.sqrt(base**2 + b**2 / 12.0), np.nan)
        b = np.where(sh, 0.0, b)
        sign = np.where(sh, np.nan, sign)
    if not np.any(b > 0.0):
        return base if spread is None else np.where(np.isfinite(spread), spread, base)
    n = np.ones(len(b))
    if edge_of is not None:
        e = np.asarray(edge_of, dtype=np.int64)
        r = None if residual_m is None else np.asarray(residual_m, dtype=float)
        b = b.copy()
        for j in np.unique(e[(e >= 0) & (b > 0.0)]):
            ref = np.flatnonzero((e == j) & (b == 0.0) & np.isfinite(sign))
            for sg in (-1.0, 1.0):
                grp = np.flatnonzero((e == j) & (sign == sg))
                if len(grp) == 0:
                    continue
                n[grp] = len(grp)
                if r is None or len(grp) < _MIN_PIN_DOTS or len(ref) < _MIN_PIN_DOTS:
                    continue
                rg, rr = r[grp], r[ref]
                m = float(np.median(rg) - np.median(rr))
                s = 1.4826 * math.hypot(
                    float(np.median(np.abs(rg - np.median(rg)))) / math.sqrt(len(rg)),
                    float(np.median(np.abs(rr - np.median(rr)))) / math.sqrt(len(rr)),
                )
                pinned = math.hypot(m, 2.0 * s)
                b[grp] = np.minimum(b[grp], pinned)
    out = np.sqrt(base**2 + n * b**2)
    if spread is not None:
        out = np.where(np.isfinite(spread), spread, out)
    return np.asarray(out, dtype=float)


def irls_weights(
    residual: FloatArray, associated: BoolArray, sigma: FloatArray, config: Config
) -> FloatArray:
    """Cauchy IRLS weight of each dot at its signed ``residual`` (m); 0 when not associated.

    The loss scale grows with the dot's σ (``shape.loss_scale_m`` at ``window.dot_sigma_m``).
    """
    scale = config.shape.loss_scale_m * sigma / config.window.dot_sigma_m
    return np.where(associated, 1.0 / (1.0 + (np.nan_to_num(residual) / scale) ** 2), 0.0)


def grouped_factors(config: Config) -> bool:
    """Odometry and dots in block factors (``group_by_keyframe``) unless the odometry is robust."""
    wc = config.window
    return wc.group_by_keyframe and wc.odometry_huber_k <= 0


def lm_params(max_iterations: int, relative_tol: float) -> gtsam.LevenbergMarquardtParams:
    """Levenberg–Marquardt settings (absolute error tolerance 1e-9 throughout)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_tol)
    params.setAbsoluteErrorTol(1e-9)
    return params


def gyro_of(problem: WindowProblem, config: Config) -> GyroData | None:
    """The gyro data of ``problem``'s keyframes, None without an IMU (or ``use_imu`` off)."""
    wc = config.window
    if not wc.use_imu or problem.imu_stamps_ns is None or problem.imu_yaw_rate is None:
        return None
    return gyro_data(
        problem.imu_stamps_ns,
        problem.imu_yaw_rate,
        problem.key_stamps_ns,
        problem.odom_stamps_ns,
        problem.odom_poses,
        segment_s=wc.bias_segment_s,
        command_stamps_ns=problem.command_stamps_ns,
        command_vw=problem.command_vw,
        max_gap_s=config.ekf.max_gap_s,
    )


def extend_bias_segments(values: gtsam.Values, gyro: GyroData | None, n: int) -> None:
    """Start the bias segments of keyframes < n that have no variable yet at the previous one.

    Before any prediction: a new segment's keyframes predicted with no bias at
    all would turn far off over a segment on an uncalibrated gyro.
    """
    if gyro is None:
        return
    last_seg = int(gyro.segment[: max(n - 1, 1)].max())
    for sg in range(last_seg + 1):
        if not values.exists(B(sg)):
            values.insert(B(sg), values.atVector(B(sg - 1)))


def extend_keyframes(
    values: gtsam.Values,
    poses: FloatArray,
    edges: Sequence[OdometryEdge],
    gyro: GyroData | None,
    k_from: int,
    n: int,
) -> None:
    """Predict keyframes k_from … n−1 into ``poses`` (``predict_pose``); insert any missing < n."""
    for k in range(k_from, n):
        poses[k] = predict_pose(poses[k - 1], edges[k - 1], values, gyro, k - 1)
    for k in range(n):
        if not values.exists(X(k)):
            values.insert(X(k), gtsam.Pose2(*poses[k]))


def insert_globals(
    values: gtsam.Values,
    config: Config,
    calibration: FloatArray,
    mount_lateral_m: float,
    mount_rotation_rad: FloatArray,
    gyro_scale: float,
    gyro_bias: Sequence[float],
) -> None:
    """Seed the calibration, the mount variables (when estimated) and the gyro (when any bias)."""
    wc = config.window
    values.insert(KEY_C, np.asarray(calibration, dtype=float))
    if wc.calibrate_mount:
        values.insert(KEY_M, np.array([mount_lateral_m], dtype=float))
    if wc.calibrate_mount_rotation:
        values.insert(KEY_R, np.asarray(mount_rotation_rad, dtype=float))
    if len(gyro_bias):
        values.insert(KEY_G, np.array([gyro_scale]))
        for i, b in enumerate(gyro_bias):
            values.insert(B(i), np.array([float(b)]))


def longest_edge_heading(corners: FloatArray) -> tuple[int, float]:
    """The longest edge of a closed outline and its direction, in (−π/2, π/2] (rad)."""
    m = len(corners)
    lengths = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
    j = int(np.argmax(lengths))
    e = corners[(j + 1) % m] - corners[j]
    return j, float(wrap_angle(2 * np.arctan2(e[1], e[0])) / 2)


def build_graph(
    base: gtsam.NonlinearFactorGraph,
    window_prior_graph: gtsam.NonlinearFactorGraph,
    config: Config,
    model: WindowModel,
    dots: AnchoredDots,
    edge_of: IntArray,
    weights: FloatArray,
    sigma: FloatArray,
    odometry: Sequence[OdometryTerm],
    n: int,
    *,
    k0: int = 0,
    summary: Sequence[gtsam.NonlinearFactor] = (),
    far: IntArray | None = None,
) -> gtsam.NonlinearFactorGraph:
    """One solve's graph, in this order: ``base`` (``fixed_factors``), the window prior, the
    mount-rotation prior, the live ``summary`` of the old part, the window factors of k0 ≤ k < n.

    ``far``: each dot's far class in place of ``far_face_classes`` (the priors stay
    those of the F_jc that class uses; core/window/far_face_sigma.py adds its own)."""
    graph = gtsam.NonlinearFactorGraph(base)
    graph.push_back(window_prior_graph)
    if config.window.calibrate_mount_rotation:
        graph.add(mount_rotation_prior(config))
    in_summary = {int(q) for f in summary for q in f.keys()}  # noqa: SIM118 (gtsam method)
    graph.push_back(far_offset_priors(model, config, dots, edge_of, tuple(in_summary)))
    for f in summary:
        graph.add(f)
    add_window_factors(
        graph, config, model, dots, edge_of, weights, sigma, odometry, n, grouped_factors(config),
        k0=k0, far=far,
    )  # fmt: skip
    return graph


# --------------------------------------------------------------------------- variables and priors


def predict_pose(
    prev: FloatArray, edge: OdometryEdge, values: gtsam.Values, gyro: GyroData | None, a: int
) -> FloatArray:
    """Keyframe a+1 from keyframe a by the calibrated odometry (heading from the gyro if any)."""
    calib = values.atVector(KEY_C)
    p, dth, _ = edge.predict(calib)
    if gyro is not None:
        bias = (
            values.atVector(B(int(gyro.segment[a])))[0]
            if values.exists(B(int(gyro.segment[a])))
            else 0.0
        )
        dth = float(values.atVector(KEY_G)[0] * gyro.turn[a] - bias * gyro.dt[a])
    nxt = gtsam.Pose2(*prev).compose(gtsam.Pose2(float(p[0]), float(p[1]), dth))
    return np.array([nxt.x(), nxt.y(), nxt.theta()])


def mount_rotation_prior(config: Config) -> gtsam.PriorFactorVector:
    """Prior on the bracket's rotation error R: zero, σ ``mount_rotation_prior_sigma_rad``."""
    sigma = config.window.mount_rotation_prior_sigma_rad
    return gtsam.PriorFactorVector(KEY_R, np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, sigma))


def window_prior(model: WindowModel, values: gtsam.Values) -> gtsam.NonlinearFactorGraph:
    """Weak prior (1 m, 1 rad) on the window at its initial value: keeps unseen edges well-posed."""
    g = gtsam.NonlinearFactorGraph()
    if isinstance(model, RectangleModel):
        g.add(
            gtsam.PriorFactorPose2(
                KEY_W, values.atPose2(KEY_W), gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
            )
        )
        g.add(
            gtsam.PriorFactorVector(
                KEY_S, values.atVector(KEY_S), gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
            )
        )
    else:
        for j in range(model.n_edges):
            g.add(
                gtsam.PriorFactorVector(
                    L(j), values.atVector(L(j)), gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
                )
            )
    return g


def signed_to_edges(
    model: WindowModel, values: gtsam.Values, xy: FloatArray, edge: IntArray
) -> FloatArray:
    """Signed distance (m, + outside) of each dot ``xy`` to the line of its ``edge``."""
    alpha, d = model.lines(values)
    e = np.clip(edge, 0, None)
    return np.asarray(xy[:, 0] * np.cos(alpha[e]) + xy[:, 1] * np.sin(alpha[e]) - d[e], dtype=float)


def residual_rms(
    residual: FloatArray, edge_of: IntArray, inliers: npt.NDArray[np.bool_], n_edges: int
) -> tuple[float, FloatArray]:
    """RMS (m) of the inlier dots' residuals, overall and per edge (NaN without dots)."""

    def rms(mask: npt.NDArray[np.bool_]) -> float:
        return float(np.sqrt(np.mean(residual[mask] ** 2))) if mask.any() else float("nan")

    return rms(inliers), np.array([rms(inliers & (edge_of == j)) for j in range(n_edges)])


# --------------------------------------------------------------------------- factors


BLIND_GYRO_SIGMA_RAD = 1e3  # the gyro term of an edge the gyro did not see: no information


def odometry_terms(
    config: Config, edges: Sequence[OdometryEdge], gyro: GyroData | None, n: int, k0: int = 0
) -> list[OdometryTerm]:
    """Per keyframe edge k0 ≤ a < n−1: the edge, its σ (along, lateral, θ[, gyro θ]), gyro data."""
    wc, ad = config.window, config.adjust
    out: list[OdometryTerm] = []
    for a in range(k0, min(n - 1, len(edges))):
        e = edges[a]
        s_xy = np.sqrt(wc.odometry_sigma_along_per_sqrt_m**2 * e.path + wc.odometry_floor_m**2)
        s_th = np.sqrt(
            ad.sigma_theta_per_sqrt_m**2 * e.path
            + ad.sigma_theta_per_sqrt_rad**2 * e.abs_turn
            + wc.odometry_floor_rad**2
        )
        # A wheeled base does not slide sideways: its lateral error over the edge
        # comes from the heading error only (≈ σ_θ·L/√3), much smaller than the
        # along-track error; an isotropic σ would let the heading drift freely.
        s_lat = np.sqrt((s_th * e.path / np.sqrt(3.0)) ** 2 + wc.odometry_floor_m**2)
        sig = [s_xy, s_lat, s_th]
        gy = None
        if gyro is not None:
            sig.append(np.sqrt(wc.gyro_noise_rad_per_sqrt_s**2 * gyro.dt[a] + wc.gyro_floor_rad**2))
            if gyro.blind is not None and gyro.blind[a]:
                sig[-1] = BLIND_GYRO_SIGMA_RAD
            gy = (float(gyro.turn[a]), float(gyro.dt[a]), int(gyro.segment[a]))
        out.append((e, np.array(sig), gy))
    return out


def fixed_factors(
    problem: WindowProblem,
    config: Config,
    edges: Sequence[OdometryEdge],
    gyro: GyroData | None,
    n: int,
    grouped: bool = False,
) -> gtsam.NonlinearFactorGraph:
    """Prior, odometry (unless ``grouped``), calibration, bias and loop factors on keyframes < n."""
    wc, ad = config.window, config.adjust
    g = gtsam.NonlinearFactorGraph()
    K = as_array(ad.K)
    g.add(
        gtsam.PriorFactorPose2(
            X(0), gtsam.Pose2(*problem.key_poses[0]), gtsam.noiseModel.Gaussian.Covariance(K)
        )
    )
    if not grouped:
        for a, (e, sig, gy) in enumerate(odometry_terms(config, edges, gyro, n)):
            g.add(odometry_factor(e, a, sig, gy, wc.odometry_huber_k))
    if wc.calibrate_mount:
        g.add(
            gtsam.PriorFactorVector(
                KEY_M, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, wc.mount_prior_sigma_m)
            )
        )
    # without calibration it is held at identity: the paper's uncalibrated odometry
    cal_sigma = np.array(wc.calibration_prior_sigma) if wc.calibrate_odometry else np.full(3, 1e-9)
    g.add(
        gtsam.PriorFactorVector(
            KEY_C, np.array([1.0, 1.0, 0.0]), gtsam.noiseModel.Diagonal.Sigmas(cal_sigma)
        )
    )
    n_seg = int(gyro.segment[: max(n - 1, 1)].max()) + 1 if gyro is not None else 0
    if gyro is not None:
        bias_sigma = config.ekf.gyro_bias_prior_sigma
        g.add(
            gtsam.PriorFactorVector(
                B(0), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, bias_sigma)
            )
        )
        walk = config.ekf.gyro_bias_walk * np.sqrt(wc.bias_segment_s)
        for i in range(n_seg - 1):
            # a bias variable several segments on (across a gap) walks for that long
            k = 1 if gyro.steps is None or i >= len(gyro.steps) else int(gyro.steps[i])
            g.add(
                gtsam.BetweenFactorVector(
                    B(i),
                    B(i + 1),
                    np.zeros(1),
                    gtsam.noiseModel.Isotropic.Sigma(1, walk * np.sqrt(k)),
                )
            )
        g.add(
            gtsam.PriorFactorVector(
                KEY_G, np.ones(1), gtsam.noiseModel.Isotropic.Sigma(1, wc.gyro_scale_prior_sigma)
            )
        )
        for sgi, mean, sigma in gyro.stationary_bias:
            if sgi >= n_seg:
                continue
            g.add(
                gtsam.PriorFactorVector(
                    B(sgi), np.array([mean]), gtsam.noiseModel.Isotropic.Sigma(1, sigma)
                )
            )
    for lp in problem.loops:
        if lp.e >= n or lp.s >= n:
            continue
        g.add(
            gtsam.BetweenFactorPose2(
                X(lp.s), X(lp.e), gtsam.Pose2(*lp.relative),
                gtsam.noiseModel.Gaussian.Covariance(np.asarray(lp.covariance, dtype=float)),
            )
        )  # fmt: skip
    return g


def dot_summaries(
    dots: AnchoredDots,
    edge_of: IntArray,
    info: FloatArray,
    mount: bool,
    rotation: bool,
    use: BoolArray,
    far: IntArray | None = None,
) -> list[tuple[int, int, FloatArray, int]]:
    """(keyframe, edge, rows, far) of each (keyframe, edge, far) group of the dots ``use``.

    ``info``: each dot's information (IRLS weight / σ², 1/m²); the rows are its
    exact quadratic summary (``summary_rows``), with the mount columns. Dots of a
    far class ``far`` ≥ 0 (``far_face_classes``) are summarised apart: they lie
    on ``d_j + F_jc``.
    """
    ok = np.flatnonzero((edge_of >= 0) & (info > 0) & use)
    ff = np.full(len(dots), -1, np.int64) if far is None else np.asarray(far, dtype=np.int64)
    extra = dots.mount_columns(mount, rotation) if (mount or rotation) else None
    order = np.lexsort((ff[ok], edge_of[ok], dots.key[ok]))
    idx = ok[order]
    kk, ee, fk = dots.key[idx], edge_of[idx], ff[idx]
    bounds = np.flatnonzero((np.diff(kk) != 0) | (np.diff(ee) != 0) | (np.diff(fk) != 0)) + 1
    if len(idx) == 0:
        return []
    starts = np.r_[0, bounds, len(idx)]
    lat = extra[idx] if extra is not None else None
    rows = summary_rows_grouped(dots.offset[idx], info[idx], lat, starts)
    return list(
        zip(
            kk[starts[:-1]].tolist(),
            ee[starts[:-1]].tolist(),
            rows,
            fk[starts[:-1]].tolist(),
            strict=True,
        )
    )


def add_dot_factors(
    graph: gtsam.NonlinearFactorGraph,
    model: WindowModel,
    dots: AnchoredDots,
    edge_of: IntArray,
    info: FloatArray,
    mount: bool = False,
    rotation: bool = False,
    far: IntArray | None = None,
) -> None:
    """One dot-summary factor per (keyframe, edge, far) group (the odometry elsewhere)."""
    use = np.ones(len(dots), dtype=bool)
    for k, j, rows, f in dot_summaries(dots, edge_of, info, mount, rotation, use, far):
        graph.add(dot_summary_factor(model, X(k), j, rows, None, mount, rotation, f))


def add_window_factors(
    graph: gtsam.NonlinearFactorGraph,
    config: Config,
    model: WindowModel,
    dots: AnchoredDots,
    edge_of: IntArray,
    weights: FloatArray,
    rng_sigma: FloatArray,
    odometry: Sequence[OdometryTerm],
    n: int,
    grouped: bool,
    k0: int = 0,
    far: IntArray | None = None,
) -> None:
    """The dot factors (IRLS ``weights``, σ ``rng_sigma`` per dot, m) of keyframes k0 ≤ k < n.

    ``far``: each dot's far class (default ``far_face_classes``).

    ``grouped``: with the odometry edges in block factors (``add_keyframe_factors``);
    else separate dot factors (``add_dot_factors``), the odometry being elsewhere.
    """
    wc = config.window
    info = weights / rng_sigma**2
    rotation = wc.calibrate_mount_rotation
    if far is None:
        far = far_face_classes(dots, config, edge_of)
    if grouped:
        add_keyframe_factors(
            graph, model, dots, edge_of, info, odometry, n, wc.calibrate_mount, rotation,
            k0=k0, block=wc.factor_block_keyframes, far=far,
        )  # fmt: skip
    else:
        add_dot_factors(graph, model, dots, edge_of, info, wc.calibrate_mount, rotation, far)


def add_keyframe_factors(
    graph: gtsam.NonlinearFactorGraph,
    model: WindowModel,
    dots: AnchoredDots,
    edge_of: IntArray,
    info: FloatArray,
    odometry: Sequence[OdometryTerm],
    n: int,
    mount: bool = False,
    rotation: bool = False,
    k0: int = 0,
    block: int = 1,
    far: IntArray | None = None,
) -> None:
    """``_block_factor``s over keyframes k0 ≤ k < n: their odometry edges and dot summaries.

    ``odometry[k − k0]`` is keyframe k's edge (``k0 > 0``: the live sliding
    window). Blocks end at multiples of ``block`` keyframes (absolute indices),
    so a sliding window that cuts at such a multiple never splits a factor.
    """
    use = (dots.key >= k0) & (dots.key < n)
    terms: dict[int, list[DotTerm]] = {}
    for k, j, rows, f in dot_summaries(dots, edge_of, info, mount, rotation, use, far):
        terms.setdefault(k, []).append((j, rows, f))
    block = max(int(block), 1)
    a = k0
    while a < n:
        b = min((a // block + 1) * block, n)
        items = []
        for k in range(a, b):
            odo = odometry[k - k0] if k - k0 < len(odometry) else None
            dt = terms.get(k, [])
            if odo is not None or dt:
                items.append((k, odo, dt))
        if items:
            graph.add(block_factor(model, items, mount, rotation))
        a = b


# --------------------------------------------------------------------------- association


@dataclass
class AssociationStats:
    """How the dots were tied to edges in the last round."""

    n_dots: int = 0
    n_assigned: int = 0
    n_gated: int = 0  # no edge within the gate (clutter, or a dot off every edge)
    n_inliers: int = 0  # Cauchy weight > 0.5
    n_far_side: int = 0  # assigned dots farther than far_side_m from the laser
    per_edge: list[int] = field(default_factory=list)
    rounds: int = 0
    changed_last_round: int = 0
    gate_m: float = 0.0


def associate(
    dots_xy: FloatArray,
    origins_xy: FloatArray,
    corners: FloatArray,
    gate_m: float,
    *,
    margin_m: float = 0.05,
    near: BoolArray | None = None,
    recentre_m: float = 0.0,
    recentre_min_dots: int = 30,
) -> tuple[IntArray, FloatArray]:
    """Nearest edge of each dot that faces its ray; −1 when none is within ``gate_m``.

    An edge qualifies when the ray (laser → dot) travels outward through it —
    the inner face is seen from inside the window, which also keeps a dot on
    the robot's left off an edge on its right — and the dot projects onto the
    edge (within ``margin_m`` of its ends). Among those, the smallest distance
    to the segment wins. Returns the edge index and the signed line distance
    (m, positive outside) of each dot to its edge.

    With ``near`` (the dots of the followed frame, ≈ 0.2 m from the laser) and
    ``recentre_m > gate_m``, an edge whose near dots all lie out of the gate
    at one common offset keeps them (``recentred_gates``): those dots are gated
    about that offset instead, and their returned distance is taken from it, so
    the robust weights let them pull the misplaced edge (or path) back.
    """
    m = len(corners)
    nxt = np.roll(corners, -1, axis=0)
    seg = nxt - corners
    length = np.linalg.norm(seg, axis=1)
    tan = seg / length[:, None]
    nrm = np.stack([tan[:, 1], -tan[:, 0]], axis=1)  # outward for counter-clockwise corners
    rel = dots_xy[:, None, :] - corners[None, :, :]  # (D, M, 2)
    signed = np.einsum("dmk,mk->dm", rel, nrm)
    along = np.einsum("dmk,mk->dm", rel, tan)
    over = np.maximum(0.0, np.maximum(-along, along - length[None, :]))
    dist = np.hypot(signed, over)
    ray = dots_xy - origins_xy
    facing = (ray @ nrm.T) > 0.0
    onto = facing & (over <= margin_m)
    ok = onto & (dist <= gate_m)
    shift = np.zeros((len(dots_xy), m))
    if near is not None and recentre_m > gate_m and m:
        lost = np.asarray(near, dtype=bool) & ~ok.any(axis=1)
        offset = recentred_gates(
            signed, onto & lost[:, None], gate_m, recentre_m, recentre_min_dots
        )
        moved = lost[:, None] & onto & (offset[None, :] != 0.0)
        shift = np.where(moved, offset[None, :], 0.0)
        dist = np.hypot(signed - shift, over)
        ok = ok | (moved & (dist <= gate_m))
    dist = np.where(ok, dist, np.inf)
    edge = np.argmin(dist, axis=1) if m else np.zeros(len(dots_xy), dtype=np.int64)
    best = dist[np.arange(len(dots_xy)), edge]
    edge = np.where(np.isfinite(best), edge, -1).astype(np.int64)
    rows, cols = np.arange(len(dots_xy)), np.clip(edge, 0, None)
    r = np.where(edge >= 0, signed[rows, cols] - shift[rows, cols], np.nan)
    return edge, r


def recentred_gates(
    signed: FloatArray, candidate: BoolArray, gate_m: float, reach_m: float, min_dots: int
) -> FloatArray:
    """Per edge, the common offset (m, + outside) of its ungated near dots; 0 where none.

    ``signed`` (D, M): each dot's signed distance to each edge's line;
    ``candidate`` (D, M): the dot faces the edge, projects onto it and no edge
    gated it. Among the candidates within ``reach_m`` of an edge, the densest
    interval of width ``2·gate_m`` is that edge's offset (their median) when it
    holds ``min_dots`` or more: near-face dots that miss their edge together,
    by one offset, come from an edge (or a stretch of path) that is misplaced,
    while clutter and stray returns scatter.
    """
    out = np.zeros(signed.shape[1])
    for j in range(signed.shape[1]):
        r = signed[candidate[:, j], j]
        r = np.sort(r[np.abs(r) <= reach_m])
        if len(r) < min_dots:
            continue
        end = np.searchsorted(r, r + 2.0 * gate_m, side="right")
        i = int(np.argmax(end - np.arange(len(r))))
        if end[i] - i >= min_dots:
            out[j] = float(np.median(r[i : end[i]]))
    return out
