"""The window in the graph: joint estimation of keyframes, window and odometry calibration.

Beyond the paper (issue 5, the ``default`` preset). One GTSAM factor graph holds

* keyframe poses ``X_k`` (``Pose2``, odom frame);
* the window — a rectangle as a ``Pose2`` ``W`` (centre, heading of its first
  edge pair) plus a ``Vector2`` ``S = (a, b)`` of side lengths along W's x and y,
  so the right angles are exact; any other window as one line ``Vector2
  (α_j, d_j)`` per edge, outward normal ``n_j = (cos α_j, sin α_j)``, a point on
  the edge satisfying ``n_j·p = d_j`` (inside: ``n_j·p < d_j``);
* the odometry calibration ``C = (s_d, s_θ, c)``: distance scale, turn scale and
  curvature per metre driven, applied to the raw wheel-odometry increments;
* the gyro bias, one ``Vector1`` per ``bias_segment_s`` of time, tied by a
  random walk and anchored by the stationary periods.

A face dot anchored to keyframe ``k`` with offset ``o`` (keyframe frame) sits at
``p = t_k + R(θ_k) o``; its residual to edge ``j`` is the signed distance
``r = n_j·p − d_j = (n_j·t_k − d_j) + u·o`` with ``u = R(θ_k)ᵀ n_j``. The sum of
the weighted squares of all dots of one (keyframe, edge) pair is therefore
exactly ``zᵀ M z`` with ``z = (n_j·t_k − d_j, u)`` and the 3×3 moment matrix
``M = Σ w_i/σ_i² (1, o_i)(1, o_i)ᵀ`` — the "quadratic summary": one 3-row
factor per pair instead of one factor per dot, with no approximation. The
robust (Cauchy) loss enters as per-dot IRLS weights ``w_i``, recomputed with the
data association between solve rounds. ``benchmarks/window_factor_options.py``
measures this against per-dot robust factors and stacked per-pair residuals.

Odometry factor (one per keyframe edge, on ``X_a, X_b, C`` and the bias): the
raw wheel-odometry steps ``(Δs_i, Δθ_i)`` between the keyframes are corrected to
``Δs' = s_d Δs``, ``Δθ' = s_θ Δθ + c Δs`` and composed (mid-point rule) into the
predicted relative pose; the gyro adds a heading row ``θ_b − θ_a = ∫ω dt − b Δt``.

Choices, and the measurements behind them (``benchmarks/results/``):

* Dot factors: the exact quadratic summary — on the bundled recording (402
  keyframes, 9.5k dots) 1.2k factors and ~3 s for the whole batch on a loaded
  2-core machine, against ~4 s stacked and ~36 s per-dot (same answer to 0.03 mm).
* Grouping (``window.group_by_keyframe``): keyframe k's odometry edge (whitened
  by its σ) and all its dot summaries are one CustomFactor. Profiled
  (cProfile, bundled recording): GTSAM's Python call-out costs ~60 µs per factor
  and linearisation on top of the factor's own math, and was ~55 % of the
  solve (an LM iteration on the full graph 0.15 s, of which linearize 0.03 s
  and the sparse solve 0.004 s). Grouping takes the graph from 1232 to 417
  factors with the same cost (tested): solve 2.55 → 2.0 s (the same run, loaded
  2-core machine). Disabled automatically with a robust odometry loss.
* Blocks (``window.factor_block_keyframes``, 16): consecutive keyframes share
  one factor whose residuals and Jacobians are array operations over the block
  (``_block_factor``; the same cost as the separate factors, tested). With the
  mount rotation the per-keyframe factor's own numpy work (~150 µs a call,
  13k calls over the 9 LM solves of the bundled recording) had become most of
  the time. ``window_graph`` on the bundled recording, one run, quiet 2-core
  machine, by block size: 1 → 2.08 s, 4 → 0.79, 8 → 0.60, 16 → 0.60, 32 →
  0.95, 64 → 2.65 s (the marginals of a graph of big dense blocks dominate);
  the corners agree to 0.15 mm (the association rounds see slightly different
  LM paths).
* Measured and not kept: no growing stages with 2 rounds (bundled 2.3 s, façade
  fine, but ``harsh`` sides 5.0 → 9.7 mm: the whole-log gyro dead reckoning is too
  far off for the association); 4 m stage steps + 2 rounds (harsh corners mean
  7.3 → 8.3 mm); 5 s bias segments (as 10 s: harsh corners mean 3.24 vs 3.22
  mm); weaker odometry heading rows (``adjust`` σ_θ × 3: harsh corners worse,
  seeds 100/101/104/107/108 mean 5.1 mm); ``dot_sigma_per_m`` 0.01 / 0.02
  (the harsh laser's 1 %: sides 5.0 → 5.7 / 7.4 mm); dropping dots beyond 0.5 m
  (sides 10 mm: the far faces carry the window's size).
* Odometry: one CustomFactor per keyframe edge on (X_a, X_b, C[, bias, gyro
  scale]) rather than built-in between factors re-linearised on C in an outer
  loop: the calibration then converges inside the same LM solve. Its
  along-track σ is slip only (``window.odometry_sigma_along_per_sqrt_m``), the
  lateral σ follows from the heading σ (a wheeled base does not slide sideways).
* Gyro: a heading row in the same factor; bias per ``bias_segment_s`` (10 s)
  with a random walk, stationary periods as priors; a gyro-scale variable (the
  MPU's 0.3–1 % scale error would otherwise fight the odometry's turn scale).
  25 s segments left the harsh MPU's bias walk (1e-4 rad/s/√s) unmodelled
  within a segment: on seed 100 the first segment's bias came out 0.4–0.6
  mrad/s below the truth and the headings followed that gyro chain to +5 mrad
  by 15 s (harsh corners mean 4.1 → 3.2 mm with 10 s). An older measurement
  that shorter segments were no better was taken while a new stage predicted
  its keyframes in a not-yet-created segment with zero bias (fixed: on harsh
  seed 104 the last stage then locked onto a bias of 0.7 mrad/s, truth 10.8).
* Mount rotation (``window.calibrate_mount_rotation``, on in ``default``): the
  laser's roll, pitch and yaw error as one ``Vector3`` ``R``; a dot moves by
  ``ω × q`` (q: laser → dot, first order), i.e. ``drop·roll`` sideways,
  ``−drop·pitch`` along the track and ``yaw·J(o − origin)``, which enters the
  quadratic summary as six more columns. A yaw turns the scan about the laser:
  a far dot 1.6 m off moves 16 mm across its ray per 10 mrad, which at corner
  sweeps and under the operator's wiggle lands normal to an edge. Cost: the
  batch solve 1.73 → 2.2 s on harsh seed 101 (same run, same 21 iterations),
  with the extra summary columns folded into the rows before the products.
* Batch over growing prefixes (``stage_m``, ≤ ``stage_max_step_m`` new path per
  stage), each new stage starting from calibrated odometry + gyro: over a whole
  log the EKF drifts beyond any association gate.
* Initial window: ``shape.fit_window`` on the near-side dots of the first lap
  placed by gyro dead reckoning; a rectangle when ≥ 90 % of the dots lie on it.
* Loops measured by the frame (``frame_loops``) are reported, not added to this
  graph by default (``window.loop_factors``): the window already ties the laps,
  and the ICP offsets of EKF-placed local clouds were a few mm off.

What limits ``harsh`` (0.9 × 1.8 m, 3 laps; simulator truth; the measurements
are in ``benchmarks/results/harsh_limit.md``). The bracket's bent mount (its
−10 mrad yaw first) made most of the corner error until the rotation variable;
the far faces under 1 % range noise set the long side (−2 to −3 mm). What is
left is the window's heading about the start pose, and the graph knows it only
to σ 2.5–2.7 mrad (its own marginal of W θ): X0 is tied to the window only by
the first ~10 s (a 0.29 m straight with ±0.18 rad of operator wiggle, then a
turn), through the first gyro-bias segment and the gyro's white noise. A turn
δ moves these corners by ≈ 1.22 m·δ RMS, so 5 mm needs |δ| < 4.1 mrad ≈ 1.6σ:
about one seed in ten lands over (seed 100: +6.7 mrad, 2.7σ; the others within
±1.3σ, heading z² ≈ 1 — consistent, not biased). No setting, and no oracle
input short of a perfect gyro plus a slip model, brings it inside.

Pure math: no files, no ROS messages, no Rerun.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import gtsam
import numpy as np
import numpy.typing as npt

from wsr_gtsam.config import Config, as_array
from wsr_gtsam.core.dots import interpolate_poses
from wsr_gtsam.core.metrics import counter_clockwise
from wsr_gtsam.core.model import wrap as wrap_scalar
from wsr_gtsam.core.model import wrap_angle
from wsr_gtsam.core.scan import FaceArrays
from wsr_gtsam.errors import EstimationError, InputError

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

X = gtsam.symbol_shorthand.X
L = gtsam.symbol_shorthand.L
B = gtsam.symbol_shorthand.B
KEY_W = gtsam.symbol("w", 0)
KEY_S = gtsam.symbol("s", 0)
KEY_C = gtsam.symbol("c", 0)
KEY_G = gtsam.symbol("g", 0)  # gyro scale (multiplier on the integrated yaw rate)
KEY_M = gtsam.symbol("m", 0)  # lateral offset of the scan plane at frame height (m, base_link y)
# the laser's mount rotation error (roll, pitch, yaw about base_link x, y, z; rad)
KEY_R = gtsam.symbol("r", 0)
# laser height above a frame dot when the dots do not carry it: DESIGN.md's 0.17 m
# mount above the middle of the frame's 0.03 m face
_DEFAULT_DROP_M = 0.155

# Rectangle edges in W's frame, counter-clockwise from corner (−a/2, −b/2):
# outward normal angle and which side length (0 → a, 1 → b) sets its distance.
_RECT_NORMAL_ANGLE = np.array([-np.pi / 2, 0.0, np.pi / 2, np.pi])
_RECT_SIDE_INDEX = np.array([1, 0, 1, 0])
_RECT_CORNER_SIGN = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])

Summary = Literal["quadratic", "stacked", "per_dot"]


def wrap(a: Any) -> Any:
    """``core.model.wrap_angle`` (one convention, (−π, π], for the whole project)."""
    return wrap_angle(a)


_wrap1 = wrap_scalar  # the factors call it thousands of times: plain-float version


def _rot(theta: float) -> FloatArray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class AnchoredDots:
    """Face dots tied to keyframes: offsets in the keyframe's frame (m).

    ``origin`` is where the laser was at the ray's instant, in the same keyframe
    frame: the ray runs from ``origin`` to ``offset``. ``side`` is +1 left, −1 right.
    """

    key: IntArray  # (D,) keyframe index
    offset: FloatArray  # (D, 2)
    origin: FloatArray  # (D, 2)
    side: npt.NDArray[np.int8]  # (D,)
    stamps_ns: IntArray  # (D,)
    # base_link +y at the ray's instant, in the keyframe frame (D, 2): where a
    # lateral error of the scan plane moves the dot
    lateral: FloatArray | None = None
    # laser height above the dot (m, base_link z; D,): sets how far a roll or
    # pitch of the bracket moves the dot
    drop: FloatArray | None = None

    def __len__(self) -> int:
        return len(self.key)

    @property
    def drop_m(self) -> FloatArray:
        if self.drop is None:
            return np.full(len(self.key), _DEFAULT_DROP_M)
        return self.drop

    def mount_columns(self, lateral: bool, rotation: bool) -> FloatArray:
        """∂offset/∂(mount variables) per dot in the keyframe frame, (D, 2·Q) as (x, y) pairs.

        Columns in variable order: the lateral offset ``m`` (m), then the mount
        rotation error ``ω = (roll, pitch, yaw)`` (rad). A ray leaves the laser
        rotated by ``ω`` from its nominal direction, so the true point is the
        nominal one moved by ``ω × q`` (q: laser → dot, base_link, first order):
        horizontally ``roll·(0, drop) + pitch·(−drop, 0) + yaw·(−q_y, q_x)`` —
        a roll shifts every frame-height dot sideways, a pitch along the track,
        a yaw turns the scan about the laser (far dots move most).
        """
        cols: list[FloatArray] = []
        e = self.lateral_dir
        if lateral:
            cols.append(e)
        if rotation:
            f = np.stack([e[:, 1], -e[:, 0]], axis=1)  # base_link +x at the ray's instant
            h = self.drop_m[:, None]
            q = self.offset - self.origin
            cols += [h * e, -h * f, np.stack([-q[:, 1], q[:, 0]], axis=1)]
        return np.hstack(cols) if cols else np.zeros((len(self.key), 0))

    @property
    def lateral_dir(self) -> FloatArray:
        if self.lateral is None:
            return np.tile(np.array([0.0, 1.0]), (len(self.key), 1))
        return self.lateral

    @property
    def range_m(self) -> FloatArray:
        """Horizontal distance laser → dot (m)."""
        return np.asarray(np.linalg.norm(self.offset - self.origin, axis=1), dtype=float)

    def world(
        self, poses: FloatArray, lateral_m: float = 0.0, rotation: FloatArray | None = None
    ) -> FloatArray:
        """Dots in odom (D, 2) placed by ``poses`` (N, 3), scan plane moved by ``lateral_m``.

        ``rotation``: the mount rotation error (roll, pitch, yaw; rad) to correct for.
        """
        off = self.offset if lateral_m == 0.0 else self.offset + lateral_m * self.lateral_dir
        if rotation is not None and np.any(rotation != 0):
            g = self.mount_columns(False, True).reshape(len(self.key), 3, 2)
            off = off + np.einsum("dqk,q->dk", g, np.asarray(rotation, dtype=float))
        return place_dots(poses, self.key, off)

    def select(self, mask: npt.NDArray[np.bool_]) -> AnchoredDots:
        return AnchoredDots(
            self.key[mask], self.offset[mask], self.origin[mask], self.side[mask],
            self.stamps_ns[mask], self.lateral_dir[mask],
            None if self.drop is None else self.drop[mask],
        )  # fmt: skip


def place_dots(poses: FloatArray, key: IntArray, offset: FloatArray) -> FloatArray:
    p = poses[key]
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    return np.stack(
        [
            p[:, 0] + c * offset[:, 0] - s * offset[:, 1],
            p[:, 1] + s * offset[:, 0] + c * offset[:, 1],
        ],
        axis=1,
    )


def anchor_dots(
    dot_stamps_ns: npt.ArrayLike,
    dots_base_xy: npt.ArrayLike,
    sides: npt.ArrayLike,
    sensor_base_xy: tuple[float, float] | npt.ArrayLike,
    traj_stamps_ns: npt.ArrayLike,
    traj_poses: npt.ArrayLike,
    key_stamps_ns: npt.ArrayLike,
    *,
    drop_m: npt.ArrayLike | None = None,
) -> AnchoredDots:
    """Tie base_link face dots to keyframes through a full-rate trajectory.

    Each dot goes to the latest keyframe at or before its ray's instant (the
    first keyframe for earlier dots), as the live estimator sees them. Its
    offset is ``X_k⁻¹ · X(t) · p_base`` with both poses interpolated on
    ``traj_poses`` (the EKF states): only the short relative motion since the
    keyframe comes from the trajectory, which is locally accurate. ``drop_m``:
    the laser's height above each dot (m), for the mount-rotation columns.
    """
    ts = np.asarray(dot_stamps_ns, dtype=np.int64)
    pb = np.asarray(dots_base_xy, dtype=float).reshape(-1, 2)
    sd = np.asarray(sides).astype(np.int8).ravel()
    sensor = np.asarray(sensor_base_xy, dtype=float).ravel()[:2]
    tt = np.asarray(traj_stamps_ns, dtype=np.int64)
    tp = np.asarray(traj_poses, dtype=float)
    ks = np.asarray(key_stamps_ns, dtype=np.int64)
    if not (len(ts) == len(pb) == len(sd)):
        raise InputError(f"anchor_dots: {len(ts)} stamps, {len(pb)} dots, {len(sd)} sides")
    if tp.ndim != 2 or tp.shape[1] != 3 or len(tp) != len(tt) or len(tt) < 2:
        raise InputError(f"anchor_dots: trajectory must be (≥2, 3), got {tp.shape}")
    if len(ks) == 0 or np.any(np.diff(ks) <= 0):
        raise InputError("anchor_dots: keyframe stamps must be non-empty and increasing")
    if not np.all(np.isfinite(pb)):
        raise InputError("anchor_dots: dots must be finite")
    drop = None if drop_m is None else np.asarray(drop_m, dtype=float).ravel()
    if drop is not None and len(drop) != len(ts):
        raise InputError(f"anchor_dots: {len(ts)} stamps, {len(drop)} heights")
    key = np.clip(np.searchsorted(ks, ts, side="right") - 1, 0, len(ks) - 1).astype(np.int64)
    at = interpolate_poses(tt, tp, ts)
    kp = interpolate_poses(tt, tp, ks)[key]
    dth = at[:, 2] - kp[:, 2]
    c, s = np.cos(dth), np.sin(dth)
    ck, sk = np.cos(kp[:, 2]), np.sin(kp[:, 2])
    dx, dy = at[:, 0] - kp[:, 0], at[:, 1] - kp[:, 1]
    rel = np.stack([ck * dx + sk * dy, -sk * dx + ck * dy], axis=1)

    def to_key(q: FloatArray) -> FloatArray:
        return rel + np.stack([c * q[:, 0] - s * q[:, 1], s * q[:, 0] + c * q[:, 1]], axis=1)

    return AnchoredDots(
        key=key,
        offset=to_key(pb),
        origin=to_key(np.broadcast_to(sensor, pb.shape)),
        side=sd,
        stamps_ns=ts,
        lateral=np.stack([-s, c], axis=1),
        drop=drop,
    )


@dataclass(frozen=True)
class OdometryEdge:
    """Raw wheel-odometry steps between keyframes ``a`` and ``a+1``, in a's odometry frame."""

    ds: FloatArray  # (n,) signed distance per step (m)
    theta_mid: FloatArray  # (n,) turn accumulated up to each step's middle (rad)
    s_mid: FloatArray  # (n,) distance accumulated up to each step's middle (m)
    turn: float  # total raw turn Θ (rad)
    dist: float  # total signed raw distance S (m)
    path: float  # total |distance| (m)
    abs_turn: float  # total |turn| (rad)

    def predict(self, calib: FloatArray) -> tuple[FloatArray, float, FloatArray]:
        """Relative pose (dx, dy, dθ) from corrected steps and its 3×3 Jacobian on calib."""
        sd, st, cu = float(calib[0]), float(calib[1]), float(calib[2])
        phi = st * self.theta_mid + cu * self.s_mid
        cph, sph = np.cos(phi), np.sin(phi)
        base = np.array([np.dot(self.ds, cph), np.dot(self.ds, sph)])
        p = sd * base
        dperp = np.stack([-sph * self.ds, cph * self.ds])  # ∂p/∂φ_i / s_d
        J = np.zeros((3, 3))
        J[:2, 0] = base
        J[:2, 1] = sd * (dperp @ self.theta_mid)
        J[:2, 2] = sd * (dperp @ self.s_mid)
        J[2, 1] = self.turn
        J[2, 2] = self.dist
        return p, st * self.turn + cu * self.dist, J


OdometryTerm = tuple[OdometryEdge, FloatArray, tuple[float, float, int] | None]
"""A keyframe edge's odometry: the edge, its σ (along, lateral, θ[, gyro θ]), its gyro data."""


def odometry_edges(
    odom_stamps_ns: npt.ArrayLike, odom_poses: npt.ArrayLike, key_stamps_ns: npt.ArrayLike
) -> list[OdometryEdge]:
    """Split the raw odometry into per-keyframe-edge step lists (eq. 2 steps)."""
    ot = np.asarray(odom_stamps_ns, dtype=np.int64)
    op = np.asarray(odom_poses, dtype=float)
    ks = np.asarray(key_stamps_ns, dtype=np.int64)
    if op.ndim != 2 or op.shape[1] != 3 or len(op) != len(ot) or len(ot) < 2:
        raise InputError(f"odometry: expected (≥2, 3) poses, got {op.shape}")
    if np.any(np.diff(ot) <= 0):
        raise InputError("odometry: stamps must be strictly increasing")
    at_keys = interpolate_poses(ot, op, ks)
    edges: list[OdometryEdge] = []
    for a in range(len(ks) - 1):
        inside = (ot > ks[a]) & (ot < ks[a + 1])
        pts = np.vstack([at_keys[a : a + 1], op[inside], at_keys[a + 1 : a + 2]])
        dth = wrap(np.diff(pts[:, 2]))
        dth = np.atleast_1d(dth)
        mid = pts[:-1, 2] + 0.5 * dth
        dxy = np.diff(pts[:, :2], axis=0)
        ds = dxy[:, 0] * np.cos(mid) + dxy[:, 1] * np.sin(mid)
        cum_th = np.concatenate([[0.0], np.cumsum(dth)])
        cum_s = np.concatenate([[0.0], np.cumsum(ds)])
        edges.append(
            OdometryEdge(
                ds=ds,
                theta_mid=cum_th[:-1] + 0.5 * dth,
                s_mid=cum_s[:-1] + 0.5 * ds,
                turn=float(cum_th[-1]),
                dist=float(cum_s[-1]),
                path=float(np.abs(ds).sum()),
                abs_turn=float(np.abs(dth).sum()),
            )
        )
    return edges


_BLIND_GYRO_SIGMA_RAD = 1e3  # the gyro term of an edge the gyro did not see: no information


@dataclass(frozen=True)
class GyroData:
    """Integrated gyro per keyframe edge and the stationary bias estimate."""

    turn: FloatArray  # (N−1,) ∫ω dt between keyframes (rad)
    dt: FloatArray  # (N−1,) s
    segment: IntArray  # (N−1,) bias variable of each edge
    n_segments: int
    stationary_bias: list[tuple[int, float, float]]  # (segment, mean rad/s, σ rad/s)
    # (n_segments−1,) bias_segment_s steps from each bias variable to the next: 1 but
    # across a time gap, whose empty segments get no variable (memory does not grow
    # with a gap); None: all 1
    steps: IntArray | None = None
    # (N−1,) edges the gyro did not see (a gap in its samples): no gyro term; None: none
    blind: npt.NDArray[np.bool_] | None = None


def gyro_data(
    imu_stamps_ns: npt.ArrayLike,
    yaw_rate: npt.ArrayLike,
    key_stamps_ns: npt.ArrayLike,
    odom_stamps_ns: npt.ArrayLike,
    odom_poses: npt.ArrayLike,
    *,
    segment_s: float,
    command_stamps_ns: npt.ArrayLike | None = None,
    command_vw: npt.ArrayLike | None = None,
    still_speed: float = 1e-3,
    still_rate: float = 2e-3,
    min_still_samples: int = 20,
    max_gap_s: float = math.inf,
) -> GyroData:
    """Integrate the yaw rate between keyframes; bias from stationary periods.

    An edge that overlaps a gap of more than ``max_gap_s`` between gyro samples (data
    lost) is *blind*: its turn is taken from the wheel odometry, for the initial
    guess only, and its gyro term carries no information (``blind``).

    A sample is stationary when the wheel odometry is still (speed and turn rate
    below ``still_speed``/``still_rate``) and the last command (if given) is zero:
    there the mean yaw rate is the bias. Each run of stationary samples gives a
    prior on its segment's bias (σ from the spread of the samples).
    """
    it = np.asarray(imu_stamps_ns, dtype=np.int64)
    w = np.asarray(yaw_rate, dtype=float)
    ks = np.asarray(key_stamps_ns, dtype=np.int64)
    if len(it) < 2 or len(it) != len(w) or np.any(np.diff(it) <= 0):
        raise InputError("imu: need ≥ 2 samples with strictly increasing stamps")
    if not np.all(np.isfinite(w)):
        raise InputError("imu: yaw rate must be finite")
    t0 = it[0]
    ti = (it - t0) * 1e-9
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(ti))])
    tk = (ks - t0) * 1e-9
    ang = np.interp(tk, ti, cum)
    turn = np.diff(ang)
    dt = np.diff(tk)
    blind = None
    holes = np.flatnonzero(np.diff(it) > max_gap_s * 1e9)
    if len(holes):
        blind = np.zeros(len(turn), dtype=bool)
        for h in holes:
            blind |= (ks[:-1] < it[h + 1]) & (ks[1:] > it[h])
        o_t = np.asarray(odom_stamps_ns, dtype=np.int64)
        o_th = np.unwrap(np.asarray(odom_poses, dtype=float)[:, 2])
        turn = np.where(blind, np.diff(np.interp(ks, o_t, o_th)), turn)
    raw_seg = np.floor((tk[:-1] - tk[0]) / max(segment_s, 1e-9)).astype(np.int64)
    # one bias variable per segment that holds a keyframe edge (dense indices)
    occupied, seg = np.unique(raw_seg, return_inverse=True)
    seg = seg.astype(np.int64)
    n_seg = len(occupied) if len(raw_seg) else 1
    steps = np.diff(occupied).astype(np.int64) if len(occupied) > 1 else None
    # stationary samples
    ot = np.asarray(odom_stamps_ns, dtype=np.int64)
    op = np.asarray(odom_poses, dtype=float)
    to = (ot - t0) * 1e-9
    dto = np.maximum(np.diff(to), 1e-6)
    v_o = np.linalg.norm(np.diff(op[:, :2], axis=0), axis=1) / dto
    w_o = np.abs(wrap(np.diff(op[:, 2]))) / dto
    idx = np.clip(np.searchsorted(to, ti, side="right") - 1, 0, len(v_o) - 1)
    still = (v_o[idx] < still_speed) & (w_o[idx] < still_rate)
    still &= (ti >= to[0]) & (ti <= to[-1])
    cv = None if command_vw is None else np.asarray(command_vw, dtype=float).reshape(-1, 2)
    if command_stamps_ns is not None and cv is not None and len(cv):
        ct = (np.asarray(command_stamps_ns, dtype=np.int64) - t0) * 1e-9
        ci = np.searchsorted(ct, ti, side="right") - 1
        cmd_zero = np.where(ci >= 0, np.all(np.abs(cv[np.clip(ci, 0, None)]) < 1e-6, axis=1), True)
        still &= cmd_zero
    priors: list[tuple[int, float, float]] = []
    # runs of consecutive stationary samples
    edges_ = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(int), [0]])))
    for s0, s1 in zip(edges_[::2], edges_[1::2], strict=True):
        if s1 - s0 < min_still_samples:
            continue
        tm = 0.5 * (ti[s0] + ti[s1 - 1])
        raw = np.floor((tm - tk[0]) / max(segment_s, 1e-9))
        sg = int(np.clip(np.searchsorted(occupied, raw, side="right") - 1, 0, n_seg - 1))
        vals = w[s0:s1]
        sigma = max(float(np.std(vals)) / np.sqrt(len(vals)), 1e-5)
        priors.append((sg, float(np.mean(vals)), sigma))
    return GyroData(turn, dt, seg, n_seg, priors, steps, blind)


@dataclass(frozen=True)
class LoopMeasurement:
    """A loop measured by aligning frame dots: pose of ``e`` seen from ``s`` and its covariance."""

    s: int
    e: int
    relative: tuple[float, float, float]  # X_s⁻¹ X_e (m, m, rad)
    covariance: FloatArray  # (3, 3), Pose2 tangent at X_e


@dataclass(frozen=True)
class WindowProblem:
    """Everything the joint solve needs (all in odom, SI, integer-ns stamps)."""

    key_stamps_ns: IntArray  # (N,)
    key_poses: FloatArray  # (N, 3) initial values (EKF keyframes)
    odom_stamps_ns: IntArray  # (M,) raw wheel odometry
    odom_poses: FloatArray  # (M, 3)
    dots: AnchoredDots
    imu_stamps_ns: IntArray | None = None
    imu_yaw_rate: FloatArray | None = None
    command_stamps_ns: IntArray | None = None
    command_vw: FloatArray | None = None  # (C, 2)
    loops: Sequence[LoopMeasurement] = ()

    def __post_init__(self) -> None:
        n = len(self.key_stamps_ns)
        if n < 2:
            raise EstimationError(f"window graph: need ≥ 2 keyframes, got {n}")
        if np.shape(self.key_poses) != (n, 3) or not np.all(np.isfinite(self.key_poses)):
            raise InputError(f"window graph: keyframe poses must be finite ({n}, 3)")
        if len(self.dots) and (self.dots.key.min() < 0 or self.dots.key.max() >= n):
            raise InputError("window graph: a dot refers to a keyframe that does not exist")


# --------------------------------------------------------------------------- window models


class WindowModel:
    """Window variables in the graph; maps values → lines (n_j, d_j) and corners."""

    kind: str
    n_edges: int

    def insert(self, values: gtsam.Values, corners: FloatArray) -> None:
        raise NotImplementedError

    def lines(self, values: gtsam.Values) -> tuple[FloatArray, FloatArray]:
        """Outward normal angles α (M,) and distances d (M,) in odom."""
        raise NotImplementedError

    def corners(self, values: gtsam.Values) -> FloatArray:
        """(M, 2) counter-clockwise; corner j starts edge j."""
        alpha, d = self.lines(values)
        return _intersections(alpha, d)

    def dot_keys(self, j: int) -> list[int]:
        raise NotImplementedError

    def z_and_jacobian(
        self, values: gtsam.Values, kx: int, j: int, want_j: bool
    ) -> tuple[FloatArray, list[FloatArray]]:
        """z = (n·t − d, R(θ)ᵀn) of edge j at keyframe kx, and ∂z/∂(pose, window vars)."""
        raise NotImplementedError

    def corner_covariances(self, values: gtsam.Values, marginals: gtsam.Marginals) -> FloatArray:
        raise NotImplementedError


def _meet(a1: float, d1: float, a2: float, d2: float) -> FloatArray:
    """Intersection of the lines n(a1)·p = d1 and n(a2)·p = d2."""
    A = np.array([[np.cos(a1), np.sin(a1)], [np.cos(a2), np.sin(a2)]])
    if abs(np.linalg.det(A)) < 1e-9:
        raise EstimationError("window edges are parallel: no corner between them")
    return np.asarray(np.linalg.solve(A, np.array([d1, d2])), dtype=float)


def _intersections(alpha: FloatArray, d: FloatArray) -> FloatArray:
    m = len(alpha)
    out = np.empty((m, 2))
    for j in range(m):
        i = (j - 1) % m
        A = np.array([[np.cos(alpha[i]), np.sin(alpha[i])], [np.cos(alpha[j]), np.sin(alpha[j])]])
        det = np.linalg.det(A)
        if abs(det) < 1e-9:
            raise EstimationError(f"window edges {i} and {j} are parallel: no corner between them")
        out[j] = np.linalg.solve(A, np.array([d[i], d[j]]))
    return out


def _pose_z(pose: gtsam.Pose2, alpha: float, d: float) -> tuple[FloatArray, FloatArray]:
    """z and ∂z/∂(pose tangent) for a line (α, d)."""
    t = pose.translation()
    th = pose.theta()
    n = np.array([np.cos(alpha), np.sin(alpha)])
    ca, sa = np.cos(alpha - th), np.sin(alpha - th)
    z = np.array([n @ t - d, ca, sa])
    Jx = np.array([[ca, sa, 0.0], [0.0, 0.0, sa], [0.0, 0.0, -ca]])
    return z, Jx


class RectangleModel(WindowModel):
    """W (Pose2: centre, heading of side a) + S = (a, b): exact right angles."""

    kind = "rectangle"
    n_edges = 4

    def insert(self, values: gtsam.Values, corners: FloatArray) -> None:
        c = np.asarray(corners, dtype=float)
        if c.shape != (4, 2):
            raise EstimationError(f"rectangle: need 4 initial corners, got {c.shape}")
        e0 = c[1] - c[0]
        phi = float(np.arctan2(e0[1], e0[0]))
        a = 0.5 * (np.linalg.norm(c[1] - c[0]) + np.linalg.norm(c[2] - c[3]))
        b = 0.5 * (np.linalg.norm(c[2] - c[1]) + np.linalg.norm(c[3] - c[0]))
        ctr = c.mean(axis=0)
        values.insert(KEY_W, gtsam.Pose2(float(ctr[0]), float(ctr[1]), phi))
        values.insert(KEY_S, np.array([a, b]))

    def lines(self, values: gtsam.Values) -> tuple[FloatArray, FloatArray]:
        w = values.atPose2(KEY_W)
        s = values.atVector(KEY_S)
        ctr = w.translation()
        alpha = w.theta() + _RECT_NORMAL_ANGLE
        n = np.stack([np.cos(alpha), np.sin(alpha)], axis=1)
        d = n @ ctr + 0.5 * s[_RECT_SIDE_INDEX]
        return wrap(alpha), d

    def dot_keys(self, j: int) -> list[int]:
        return [KEY_W, KEY_S]

    def z_and_jacobian(
        self, values: gtsam.Values, kx: int, j: int, want_j: bool
    ) -> tuple[FloatArray, list[FloatArray]]:
        pose = values.atPose2(kx)
        w = values.atPose2(KEY_W)
        s = values.atVector(KEY_S)
        ctr = w.translation()
        alpha = w.theta() + _RECT_NORMAL_ANGLE[j]
        n = np.array([np.cos(alpha), np.sin(alpha)])
        d = float(n @ ctr + 0.5 * s[_RECT_SIDE_INDEX[j]])
        z, Jx = _pose_z(pose, alpha, d)
        if not want_j:
            return z, []
        th = pose.theta()
        t = pose.translation()
        nw = np.array([np.cos(_RECT_NORMAL_ANGLE[j]), np.sin(_RECT_NORMAL_ANGLE[j])])
        nperp = np.array([-n[1], n[0]])
        Jw = np.zeros((3, 3))
        Jw[0, :2] = -nw  # ∂/∂ centre in W's tangent: −nᵀR(φ)
        Jw[0, 2] = nperp @ (t - ctr)
        Jw[1, 2] = -np.sin(alpha - th)
        Jw[2, 2] = np.cos(alpha - th)
        Js = np.zeros((3, 2))
        Js[0, _RECT_SIDE_INDEX[j]] = -0.5
        return z, [Jx, Jw, Js]

    def corner_covariances(self, values: gtsam.Values, marginals: gtsam.Marginals) -> FloatArray:
        w = values.atPose2(KEY_W)
        s = values.atVector(KEY_S)
        R = _rot(w.theta())
        keys = gtsam.KeyVector([KEY_W, KEY_S])
        P = marginals.jointMarginalCovariance(keys).fullMatrix()
        out = np.empty((4, 2, 2))
        for i, sg in enumerate(_RECT_CORNER_SIGN):
            q = 0.5 * sg * s
            J = np.zeros((2, 5))
            J[:, :2] = R
            J[:, 2] = R @ np.array([-q[1], q[0]])
            J[:, 3] = R @ np.array([0.5 * sg[0], 0.0])
            J[:, 4] = R @ np.array([0.0, 0.5 * sg[1]])
            out[i] = J @ P @ J.T
        return out


class PolygonModel(WindowModel):
    """One line (α_j, d_j) per edge; corners are intersections of consecutive lines."""

    kind = "polygon"

    def __init__(self, n_edges: int) -> None:
        if n_edges < 3:
            raise EstimationError(f"polygon: need ≥ 3 edges, got {n_edges}")
        self.n_edges = n_edges

    def insert(self, values: gtsam.Values, corners: FloatArray) -> None:
        c = np.asarray(corners, dtype=float)
        for j in range(self.n_edges):
            e = c[(j + 1) % self.n_edges] - c[j]
            n = np.array([e[1], -e[0]]) / np.linalg.norm(e)  # outward for CCW corners
            values.insert(L(j), np.array([np.arctan2(n[1], n[0]), float(n @ c[j])]))

    def lines(self, values: gtsam.Values) -> tuple[FloatArray, FloatArray]:
        v = np.array([values.atVector(L(j)) for j in range(self.n_edges)])
        return wrap(v[:, 0]), v[:, 1]

    def dot_keys(self, j: int) -> list[int]:
        return [L(j)]

    def z_and_jacobian(
        self, values: gtsam.Values, kx: int, j: int, want_j: bool
    ) -> tuple[FloatArray, list[FloatArray]]:
        pose = values.atPose2(kx)
        alpha, d = values.atVector(L(j))
        z, Jx = _pose_z(pose, float(alpha), float(d))
        if not want_j:
            return z, []
        th = pose.theta()
        t = pose.translation()
        Jl = np.zeros((3, 2))
        Jl[0, 0] = -np.sin(alpha) * t[0] + np.cos(alpha) * t[1]
        Jl[0, 1] = -1.0
        Jl[1, 0] = -np.sin(alpha - th)
        Jl[2, 0] = np.cos(alpha - th)
        return z, [Jx, Jl]

    def corner_covariances(self, values: gtsam.Values, marginals: gtsam.Marginals) -> FloatArray:
        alpha, d = self.lines(values)
        m = self.n_edges
        out = np.empty((m, 2, 2))
        for j in range(m):
            i = (j - 1) % m
            keys = gtsam.KeyVector([L(i), L(j)])
            P = marginals.jointMarginalCovariance(keys).fullMatrix()
            x0 = np.array([alpha[i], d[i], alpha[j], d[j]])

            def corner(x: FloatArray) -> FloatArray:
                return _meet(x[0], x[1], x[2], x[3])

            J = np.zeros((2, 4))
            for q in range(4):
                h = 1e-6
                dx = np.zeros(4)
                dx[q] = h
                J[:, q] = (corner(x0 + dx) - corner(x0 - dx)) / (2 * h)
            out[j] = J @ P @ J.T
        return out


# --------------------------------------------------------------------------- factors


def _mount_keys(mount: bool, rotation: bool) -> list[int]:
    """Mount variables a dot factor depends on, in column order (``AnchoredDots.mount_columns``)."""
    return ([KEY_M] if mount else []) + ([KEY_R] if rotation else [])


def _dot_residual(
    model: WindowModel,
    kx: int,
    j: int,
    rows: FloatArray,
    mount: bool,
    v: gtsam.Values,
    want: bool,
    rotation: bool = False,
) -> tuple[FloatArray, list[FloatArray]]:
    """Whitened residual ``rows @ ζ`` of one (keyframe, edge) summary and its Jacobians.

    Jacobians in key order: pose, the window's variables of edge j, then the
    mount variables (lateral offset, rotation).
    """
    z, Jz = model.z_and_jacobian(v, kx, j, want)
    if not (mount or rotation):
        return rows @ z, [rows @ Jq for Jq in Jz]
    mkeys = _mount_keys(mount, rotation)
    mu = np.concatenate([v.atVector(q) for q in mkeys])
    # a dot is o + Σ μ_q g_q, so its residual z₀ + u·o + Σ μ_q u·g_q = a·ζ with
    # ζ = (z, μ_q u, …); rows·ζ folds into (rows₀ + Σ μ_q rows_q)·z (cheaper)
    rm = rows[:, 3:].reshape(len(rows), len(mu), 2)
    A = rows[:, :3].copy()
    A[:, 1:] += np.einsum("nqk,q->nk", rm, mu)
    if not want:
        return A @ z, []
    Hs = [A @ Jq for Jq in Jz]
    Jm = np.einsum("nqk,k->nq", rm, z[1:])
    c0 = 0
    for q in mkeys:
        d = _key_dim(q)
        Hs.append(Jm[:, c0 : c0 + d])
        c0 += d
    return A @ z, Hs


def _dot_summary_factor(
    model: WindowModel,
    kx: int,
    j: int,
    rows: FloatArray,
    noise: gtsam.noiseModel.Base | None = None,
    mount: bool = False,
    rotation: bool = False,
) -> gtsam.CustomFactor:
    """One factor for all dots of (keyframe, edge): residual ``rows @ ζ`` (whitened).

    ``ζ = z = (n·t − d, u)``; with the lateral scan-plane offset ``m`` (``mount``)
    a dot is ``o + m·e`` and ``ζ = (z, m·u)`` against rows ``(1, o, e)``; with the
    mount rotation ω (``rotation``) likewise ``o + Σ ω_q g_q``, ``ζ = (z, ω_q u, …)``.
    """
    keys = [kx, *model.dot_keys(j), *_mount_keys(mount, rotation)]

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: Any) -> FloatArray:
        e, Hs = _dot_residual(model, kx, j, rows, mount, v, H is not None, rotation)
        if H is not None:
            for q, Jq in enumerate(Hs):
                H[q] = Jq
        return e

    if noise is None:
        noise = gtsam.noiseModel.Unit.Create(rows.shape[0])
    return gtsam.CustomFactor(noise, keys, error)


def _summary_rows(
    offsets: FloatArray,
    info: FloatArray,
    summary: Summary,
    lateral: FloatArray | None = None,
) -> FloatArray:
    """Rows R with ‖R ζ‖² = Σ info_i (a_i·ζ)², a_i = (1, o_i[, e_i]) (exact, any form)."""
    cols = [np.ones((len(offsets), 1)), offsets] + ([lateral] if lateral is not None else [])
    A = np.hstack(cols)
    if summary == "stacked" or len(offsets) <= A.shape[1]:
        return np.sqrt(info)[:, None] * A
    M = (A * info[:, None]).T @ A
    lam, V = np.linalg.eigh(M)
    return np.sqrt(np.clip(lam, 0.0, None))[:, None] * V.T


def _odometry_residual(
    edge: OdometryEdge, a: int, gyro: tuple[float, float, int] | None, v: gtsam.Values, want: bool
) -> tuple[FloatArray, list[FloatArray]]:
    """Unwhitened odometry (+ gyro) residual of edge a → a+1 and its Jacobians.

    Jacobians in key order: X_a, X_{a+1}, C[, bias, gyro scale].
    """
    pa, pb = v.atPose2(X(a)), v.atPose2(X(a + 1))
    calib = v.atVector(KEY_C)
    tha, thb = pa.theta(), pb.theta()
    ca, sa = math.cos(tha), math.sin(tha)
    dx, dy = pb.x() - pa.x(), pb.y() - pa.y()
    h0, h1 = ca * dx + sa * dy, -sa * dx + ca * dy
    p, th_pred, Jc = edge.predict(calib)
    dth = _wrap1(thb - tha)
    n = 4 if gyro else 3
    e = np.empty(n)
    e[0], e[1] = h0 - p[0], h1 - p[1]
    e[2] = _wrap1(dth - th_pred)
    if gyro:
        g_scale = v.atVector(KEY_G)[0]
        e[3] = _wrap1(dth - g_scale * gyro[0] + v.atVector(B(gyro[2]))[0] * gyro[1])
    if not want:
        return e, []
    cd, sd = math.cos(thb - tha), math.sin(thb - tha)
    Ja = np.zeros((n, 3))
    Ja[0, 0] = Ja[1, 1] = -1.0
    Ja[0, 2], Ja[1, 2] = h1, -h0
    Ja[2, 2] = -1.0
    Jb = np.zeros((n, 3))
    Jb[0, 0], Jb[0, 1], Jb[1, 0], Jb[1, 1] = cd, -sd, sd, cd
    Jb[2, 2] = 1.0
    Jcal = np.zeros((n, 3))
    Jcal[:3] = -Jc
    if not gyro:
        return e, [Ja, Jb, Jcal]
    Ja[3, 2] = -1.0
    Jb[3, 2] = 1.0
    Jbias = np.zeros((n, 1))
    Jbias[3, 0] = gyro[1]
    Jg = np.zeros((n, 1))
    Jg[3, 0] = -gyro[0]
    return e, [Ja, Jb, Jcal, Jbias, Jg]


def _odometry_factor(
    edge: OdometryEdge,
    a: int,
    sigmas: FloatArray,
    gyro: tuple[float, float, int] | None,
    huber_k: float = 0.0,
) -> gtsam.CustomFactor:
    """Odometry (+ gyro heading) between keyframes a and a+1 with the calibration."""
    keys = [X(a), X(a + 1), KEY_C] + ([B(gyro[2]), KEY_G] if gyro else [])
    model: gtsam.noiseModel.Base = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    if huber_k > 0:
        # traction loss: the wheels report motion (or a turn) the robot did not make
        model = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber(huber_k), model)

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: Any) -> FloatArray:
        e, Hs = _odometry_residual(edge, a, gyro, v, H is not None)
        if H is not None:
            for q, Jq in enumerate(Hs):
                H[q] = Jq
        return e

    return gtsam.CustomFactor(model, keys, error)


def _block_factor(
    model: WindowModel,
    items: Sequence[tuple[int, OdometryTerm | None, Sequence[tuple[int, FloatArray]]]],
    mount: bool = False,
    rotation: bool = False,
) -> gtsam.CustomFactor:
    """Several keyframes' odometry edges (k → k+1, whitened by σ) and dot summaries in one factor.

    ``items``: (keyframe k, its odometry term or None, its (edge j, rows) dot
    summaries). The same cost as one ``_odometry_factor`` per edge plus one
    ``_dot_summary_factor`` per (keyframe, edge) — tested — but evaluated with
    array operations over the whole block: GTSAM's Python call-out costs
    ~60 µs per factor and linearisation, and the per-factor numpy work of small
    factors as much again (cProfile, module doc "Grouping").
    """
    odo = [(k, o) for k, o, _ in items if o is not None]
    terms = [(k, j, rows) for k, _, dt in items for j, rows in dt]
    n_e = len(odo)
    has_gyro = n_e > 0 and odo[0][1][2] is not None
    pose_ids = sorted({k for k, _, _ in items} | {k + 1 for k, _ in odo})
    pose_of = {k: i for i, k in enumerate(pose_ids)}
    keys: list[int] = [X(k) for k in pose_ids]
    if n_e:
        keys.append(KEY_C)
    segs: list[int] = []
    if has_gyro:
        segs = sorted({int(o[2][2]) for _, o in odo if o[2] is not None})
        keys += [B(s) for s in segs] + [KEY_G]
    edges_used = sorted({j for _, j, _ in terms})
    win_keys = list(dict.fromkeys(q for j in edges_used for q in model.dot_keys(j)))
    mkeys = _mount_keys(mount, rotation) if terms else []
    keys += win_keys + mkeys
    dims = [_key_dim(q) for q in keys]
    col0 = np.concatenate([[0], np.cumsum(dims)]).astype(np.int64)
    col = {q: int(col0[i]) for i, q in enumerate(keys)}
    n_cols = int(col0[-1])
    pose_col = col0[: len(pose_ids)]

    # --- odometry, padded to the longest edge (zero steps add nothing)
    n_o = 4 if has_gyro else 3
    n_steps = max((len(o[0].ds) for _, o in odo), default=0)
    ds, th_mid, s_mid = (np.zeros((n_e, n_steps)) for _ in range(3))
    turn, dist = np.zeros(n_e), np.zeros(n_e)
    inv_sigma = np.ones((n_e, n_o))
    g_turn, g_dt = np.zeros(n_e), np.zeros(n_e)
    g_seg = np.zeros(n_e, dtype=np.int64)
    ia = np.array([pose_of[k] for k, _ in odo], dtype=np.int64)
    ib = np.array([pose_of[k + 1] for k, _ in odo], dtype=np.int64)
    seg_index = {s: i for i, s in enumerate(segs)}
    for i, (_, (edge, sig, gy)) in enumerate(odo):
        m = len(edge.ds)
        ds[i, :m], th_mid[i, :m], s_mid[i, :m] = edge.ds, edge.theta_mid, edge.s_mid
        turn[i], dist[i] = edge.turn, edge.dist
        inv_sigma[i] = 1.0 / np.asarray(sig, dtype=float)
        if gy is not None:
            g_turn[i], g_dt[i], g_seg[i] = gy[0], gy[1], seg_index[int(gy[2])]
    o_rows = np.arange(n_e * n_o, dtype=np.int64).reshape(n_e, n_o)
    cols3 = np.arange(3)
    ja_cols = pose_col[ia][:, None] + cols3
    jb_cols = pose_col[ib][:, None] + cols3
    seg_cols = np.array([col[B(s)] for s in segs], dtype=np.int64)

    # --- dot summaries, all rows stacked
    rows_all = np.vstack([r for _, _, r in terms]) if terms else np.zeros((0, 3 + 2 * len(mkeys)))
    row_term = np.concatenate(
        [np.full(len(r), t, dtype=np.int64) for t, (_, _, r) in enumerate(terms)]
    ) if terms else np.zeros(0, dtype=np.int64)  # fmt: skip
    t_pose = np.array([pose_of[k] for k, _, _ in terms], dtype=np.int64)
    t_edge = np.array([j for _, j, _ in terms], dtype=np.int64)
    n_d = len(rows_all)
    d_rows = n_e * n_o + np.arange(n_d, dtype=np.int64)
    r_pose_cols = pose_col[t_pose[row_term]][:, None] + cols3
    r_edge = t_edge[row_term]
    n_mu = sum(_key_dim(q) for q in mkeys)  # rows: (1, o, then a pair per mount dim)
    rm = rows_all[:, 3:].reshape(n_d, n_mu, 2)
    rect = isinstance(model, RectangleModel)
    if rect and terms:
        nw = np.stack([np.cos(_RECT_NORMAL_ANGLE), np.sin(_RECT_NORMAL_ANGLE)], axis=1)[r_edge]
        s_cols = col[KEY_S] + _RECT_SIDE_INDEX[r_edge]
    elif terms:
        l_col_of = np.full(model.n_edges, -1, dtype=np.int64)
        for j in edges_used:
            l_col_of[j] = col[L(j)]
        r_l_cols = l_col_of[r_edge][:, None] + np.arange(2)
    m_col = col[mkeys[0]] if mkeys else 0
    n_rows = n_e * n_o + n_d

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: Any) -> FloatArray:
        want = H is not None
        P = np.empty((len(pose_ids), 3))
        for i, k in enumerate(pose_ids):
            p = v.atPose2(X(k))
            P[i] = p.x(), p.y(), p.theta()
        J = np.zeros((n_rows, n_cols)) if want else None
        out = np.empty(n_rows)
        if n_e:
            sd, st, cu = v.atVector(KEY_C)
            pa, pb = P[ia], P[ib]
            ca, sa = np.cos(pa[:, 2]), np.sin(pa[:, 2])
            dx, dy = pb[:, 0] - pa[:, 0], pb[:, 1] - pa[:, 1]
            h0, h1 = ca * dx + sa * dy, -sa * dx + ca * dy
            phi = st * th_mid + cu * s_mid
            cph, sph = np.cos(phi), np.sin(phi)
            b0, b1 = (ds * cph).sum(axis=1), (ds * sph).sum(axis=1)
            dth = wrap_angle(pb[:, 2] - pa[:, 2])
            e = np.empty((n_e, n_o))
            e[:, 0], e[:, 1] = h0 - sd * b0, h1 - sd * b1
            e[:, 2] = wrap_angle(dth - (st * turn + cu * dist))
            if has_gyro:
                g = v.atVector(KEY_G)[0]
                bias = np.array([v.atVector(B(s))[0] for s in segs])
                e[:, 3] = wrap_angle(dth - g * g_turn + bias[g_seg] * g_dt)
            out[: n_e * n_o] = (e * inv_sigma).ravel()
            if J is not None:
                cd, sn = np.cos(pb[:, 2] - pa[:, 2]), np.sin(pb[:, 2] - pa[:, 2])
                Ja = np.zeros((n_e, n_o, 3))
                Ja[:, 0, 0] = Ja[:, 1, 1] = Ja[:, 2, 2] = -1.0
                Ja[:, 0, 2], Ja[:, 1, 2] = h1, -h0
                Jb = np.zeros((n_e, n_o, 3))
                Jb[:, 0, 0], Jb[:, 0, 1], Jb[:, 1, 0], Jb[:, 1, 1] = cd, -sn, sn, cd
                Jb[:, 2, 2] = 1.0
                if has_gyro:
                    Ja[:, 3, 2], Jb[:, 3, 2] = -1.0, 1.0
                w = inv_sigma[:, :, None]
                J[o_rows[:, :, None], ja_cols[:, None, :]] = Ja * w
                J[o_rows[:, :, None], jb_cols[:, None, :]] = Jb * w
                # ∂p/∂calibration, as OdometryEdge.predict (minus: e = h − p)
                px, py = -sph * ds, cph * ds
                Jc = np.zeros((n_e, n_o, 3))
                Jc[:, 0, 0], Jc[:, 1, 0] = -b0, -b1
                Jc[:, 0, 1] = -sd * (px * th_mid).sum(axis=1)
                Jc[:, 1, 1] = -sd * (py * th_mid).sum(axis=1)
                Jc[:, 0, 2] = -sd * (px * s_mid).sum(axis=1)
                Jc[:, 1, 2] = -sd * (py * s_mid).sum(axis=1)
                Jc[:, 2, 1], Jc[:, 2, 2] = -turn, -dist
                c = col[KEY_C]
                J[: n_e * n_o, c : c + 3] = (Jc * w).reshape(n_e * n_o, 3)
                if has_gyro:
                    J[o_rows[:, 3], seg_cols[g_seg]] = g_dt * inv_sigma[:, 3]
                    J[o_rows[:, 3], col[KEY_G]] = -g_turn * inv_sigma[:, 3]
        if n_d:
            if rect:
                alpha, dl = model.lines(v)
            else:  # only this factor's edges: the others are not its keys
                alpha, dl = np.zeros(model.n_edges), np.zeros(model.n_edges)
                for j in edges_used:
                    alpha[j], dl[j] = v.atVector(L(j))
            tp = P[t_pose[row_term]]
            a = alpha[r_edge]
            cn, sn_ = np.cos(a), np.sin(a)
            z0 = cn * tp[:, 0] + sn_ * tp[:, 1] - dl[r_edge]
            cA, sA = np.cos(a - tp[:, 2]), np.sin(a - tp[:, 2])
            A = rows_all[:, :3].copy()
            if n_mu:
                mu = np.concatenate([v.atVector(q) for q in mkeys])
                A[:, 1:] += np.einsum("rqk,q->rk", rm, mu)
            out[n_e * n_o :] = A[:, 0] * z0 + A[:, 1] * cA + A[:, 2] * sA
            if J is not None:
                a0 = A[:, 0]
                tail = A[:, 1] * sA - A[:, 2] * cA  # ∂(u·(A1, A2))/∂θ_pose
                J[d_rows[:, None], r_pose_cols] = np.stack([a0 * cA, a0 * sA, tail], axis=1)
                if rect:
                    w_pose = v.atPose2(KEY_W)
                    rel_x, rel_y = tp[:, 0] - w_pose.x(), tp[:, 1] - w_pose.y()
                    cw = col[KEY_W]
                    J[d_rows, cw] = -a0 * nw[:, 0]
                    J[d_rows, cw + 1] = -a0 * nw[:, 1]
                    J[d_rows, cw + 2] = a0 * (-sn_ * rel_x + cn * rel_y) - tail
                    J[d_rows, s_cols] = -0.5 * a0
                else:
                    jl0 = a0 * (-sn_ * tp[:, 0] + cn * tp[:, 1]) - tail
                    J[d_rows[:, None], r_l_cols] = np.stack([jl0, -a0], axis=1)
                if n_mu:
                    zu = np.stack([cA, sA], axis=1)
                    J[d_rows, m_col : m_col + n_mu] = np.einsum("rqk,rk->rq", rm, zu)
        if J is not None:
            for i in range(len(keys)):
                H[i] = J[:, col0[i] : col0[i + 1]]
        return out

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(n_rows), keys, error)


def _key_dim(key: int) -> int:
    """Tangent dimension of a window-graph variable."""
    ch = chr(gtsam.Symbol(key).chr())
    return {"x": 3, "w": 3, "c": 3, "s": 2, "l": 2, "b": 1, "g": 1, "m": 1, "r": 3}[ch]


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
) -> tuple[IntArray, FloatArray]:
    """Nearest edge of each dot that faces its ray; −1 when none is within ``gate_m``.

    An edge qualifies when the ray (laser → dot) travels outward through it —
    the inner face is seen from inside the window, which also keeps a dot on
    the robot's left off an edge on its right — and the dot projects onto the
    edge (within ``margin_m`` of its ends). Among those, the smallest distance
    to the segment wins. Returns the edge index and the signed line distance
    (m, positive outside) of each dot to its edge.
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
    ok = facing & (over <= margin_m) & (dist <= gate_m)
    dist = np.where(ok, dist, np.inf)
    edge = np.argmin(dist, axis=1) if m else np.zeros(len(dots_xy), dtype=np.int64)
    best = dist[np.arange(len(dots_xy)), edge]
    edge = np.where(np.isfinite(best), edge, -1).astype(np.int64)
    r = np.where(edge >= 0, signed[np.arange(len(dots_xy)), np.clip(edge, 0, None)], np.nan)
    return edge, r


# --------------------------------------------------------------------------- result


@dataclass
class WindowGraphResult:
    """The joint solve's answer (odom frame, SI)."""

    poses: FloatArray  # (N, 3) optimised keyframes
    covariances: FloatArray  # (N, 3, 3) marginals (Pose2 tangent)
    shape: Any  # wsr_gtsam.core.shape.WindowShape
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


# --------------------------------------------------------------------------- solve


def make_window_model(kind: str, n_corners: int) -> WindowModel:
    if kind == "rectangle":
        if n_corners != 4:
            raise EstimationError(f"rectangle window with {n_corners} corners")
        return RectangleModel()
    return PolygonModel(n_corners)


def solve_window_graph(
    problem: WindowProblem,
    config: Config,
    *,
    initial_kind: str | None = None,
    initial_corners: npt.ArrayLike | None = None,
) -> WindowGraphResult:
    """Joint batch solve (LM) of keyframes, window, calibration and gyro bias.

    The initial window is ``initial_corners`` (+ ``initial_kind``) or, when not
    given, ``fit_window`` on the dots placed by the initial (EKF) keyframes.
    Association and robust weights are refreshed between ``config.window.rounds``
    solves. Raises ``EstimationError`` when there are no usable dots.
    """
    wc = config.window
    t_start = time.perf_counter()
    dots = problem.dots
    if len(dots) == 0:
        raise EstimationError("window graph: no frame dots to place the window")
    N = len(problem.key_stamps_ns)
    edges = odometry_edges(problem.odom_stamps_ns, problem.odom_poses, problem.key_stamps_ns)
    use_imu = wc.use_imu and problem.imu_stamps_ns is not None and problem.imu_yaw_rate is not None
    gyro: GyroData | None = None
    if use_imu:
        assert problem.imu_stamps_ns is not None and problem.imu_yaw_rate is not None
        gyro = gyro_data(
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

    poses0 = np.asarray(problem.key_poses, dtype=float)
    if gyro is not None:
        poses0 = dead_reckoning(poses0[0], edges, gyro)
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
    prior_on_window = window_prior(model, values)
    values.insert(KEY_C, np.array([1.0, 1.0, 0.0]))
    if wc.calibrate_mount:
        values.insert(KEY_M, np.zeros(1))
    rotation = wc.calibrate_mount_rotation
    if rotation:
        values.insert(KEY_R, np.zeros(3))
    if gyro is not None:
        b0 = np.mean([p[1] for p in gyro.stationary_bias]) if gyro.stationary_bias else 0.0
        values.insert(KEY_G, np.array([1.0]))
        values.insert(B(0), np.array([b0]))
    rng_sigma = np.hypot(wc.dot_sigma_m, wc.dot_sigma_per_m * dots.range_m)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(wc.max_iterations)
    params.setRelativeErrorTol(1e-7)
    params.setAbsoluteErrorTol(1e-9)
    # intermediate stages only have to bring the new keyframes near the answer
    coarse = gtsam.LevenbergMarquardtParams()
    coarse.setMaxIterations(min(wc.max_iterations, 8))
    coarse.setRelativeErrorTol(1e-4)
    coarse.setAbsoluteErrorTol(1e-9)

    stats = AssociationStats(n_dots=len(dots))
    iterations = 0
    graph = gtsam.NonlinearFactorGraph()
    edge_of = np.full(len(dots), -1, dtype=np.int64)
    weights = np.zeros(len(dots))
    poses_all = poses0.copy()
    n_done = 0
    stages = _stage_ends(edges, wc.stage_m, N, wc.stage_max_step_m)
    for si, n in enumerate(stages):
        # Growing prefixes: the drift of the initial (EKF) poses over a whole log
        # is too large for the association, so each stage starts its new
        # keyframes from the previous stage's end, calibrated odometry and gyro.
        if gyro is not None:
            # before the prediction: a new segment's keyframes predicted with no
            # bias at all turn ~0.2 rad off over a segment on an uncalibrated MPU
            # (harsh seed 104: the last stage then locked onto a bias of 0.7 mrad/s)
            last_seg = int(gyro.segment[: max(n - 1, 1)].max())
            for sg in range(last_seg + 1):
                if not values.exists(B(sg)):
                    values.insert(B(sg), values.atVector(B(sg - 1)))
        if n_done > 0:
            for k in range(n_done, n):
                poses_all[k] = predict_pose(poses_all[k - 1], edges[k - 1], values, gyro, k - 1)
        for k in range(n):
            if not values.exists(X(k)):
                values.insert(X(k), gtsam.Pose2(*poses_all[k]))
        # one factor per keyframe (odometry + its dots) unless a robust odometry loss is asked
        grouped = wc.summary == "quadratic" and wc.group_by_keyframe and wc.odometry_huber_k <= 0
        fixed = fixed_factors(problem, config, edges, gyro, n, grouped)
        odo_terms = odometry_terms(config, edges, gyro, n) if grouped else []
        fixed.push_back(prior_on_window)
        if rotation:
            fixed.add(mount_rotation_prior(config))
        in_stage = dots.key < n
        final = si == len(stages) - 1
        n_rounds = max(1, wc.rounds) if final else 1
        prev_edge: IntArray | None = None
        for rnd in range(n_rounds):
            full = poses_all.copy()
            full[:n] = poses_of(values, n)
            xy = dots.world(full, mount_lateral_of(values), mount_rotation_of(values))
            orig = place_dots(full, dots.key, dots.origin)
            frac = rnd / max(n_rounds - 1, 1)
            g_lo = min(wc.gate_m, wc.initial_gate_m)
            gate = wc.initial_gate_m * (g_lo / max(wc.initial_gate_m, 1e-9)) ** frac
            edge_of, r = associate(xy, orig, model.corners(values), gate)
            edge_of = np.where(in_stage, edge_of, -1)
            ok = edge_of >= 0
            scale = wc.loss_scale_m * rng_sigma / wc.dot_sigma_m
            weights = np.where(ok, 1.0 / (1.0 + (np.nan_to_num(r) / scale) ** 2), 0.0)
            graph = gtsam.NonlinearFactorGraph(fixed)
            add_window_factors(
                graph, config, model, dots, edge_of, weights, rng_sigma, odo_terms, n, grouped
            )
            opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params if final else coarse)
            values = opt.optimize()
            iterations += opt.iterations()
            changed = int(np.sum(prev_edge != edge_of)) if prev_edge is not None else len(dots)
            prev_edge = edge_of
            stats.rounds += 1
            stats.changed_last_round = changed
            stats.gate_m = gate
            log.debug(
                "window graph stage %d round %d: %d dots, %d changed", si, rnd, ok.sum(), changed
            )
        poses_all[:n] = poses_of(values, n)
        n_done = n

    t_solve = time.perf_counter() - t_start
    poses = poses_of(values, N)
    xy = dots.world(poses, mount_lateral_of(values), mount_rotation_of(values))
    orig = place_dots(poses, dots.key, dots.origin)
    _, r_final = associate(xy, orig, model.corners(values), np.inf)
    r_final = np.where(edge_of >= 0, signed_to_edges(model, values, xy, edge_of), np.nan)
    ok = edge_of >= 0
    stats.n_assigned = int(ok.sum())
    stats.n_gated = int((~ok).sum())
    stats.n_inliers = int(np.sum(weights > 0.5))
    stats.n_far_side = int(np.sum(ok & (dots.range_m > wc.far_side_m)))
    stats.per_edge = [int(np.sum(edge_of == j)) for j in range(model.n_edges)]

    marginals = gtsam.Marginals(graph, values)
    covs = np.array([marginals.marginalCovariance(X(k)) for k in range(N)])
    # Range and mount biases (a few tenths of a mm to ~1 mm on the simulated
    # RPLIDAR) do not average out over dots: a floor in quadrature on every side
    # and corner coordinate keeps the reported σ honest (NEES, accuracy_table).
    sys2 = wc.systematic_sigma_m**2
    corners_cov = model.corner_covariances(values, marginals) + sys2 * np.eye(2)[None]
    calib = values.atVector(KEY_C)
    calib_std = np.sqrt(np.diag(marginals.marginalCovariance(KEY_C)))
    if gyro is not None:
        bias = np.array([values.atVector(B(i))[0] for i in range(gyro.n_segments)])
        bias_std = np.array(
            [np.sqrt(marginals.marginalCovariance(B(i))[0, 0]) for i in range(gyro.n_segments)]
        )
    else:
        bias, bias_std = np.zeros(0), np.zeros(0)
    gyro_scale = float(values.atVector(KEY_G)[0]) if gyro is not None else 1.0
    if wc.calibrate_mount:
        mount_lat = float(values.atVector(KEY_M)[0])
        mount_lat_std = float(np.sqrt(marginals.marginalCovariance(KEY_M)[0, 0]))
    else:
        mount_lat, mount_lat_std = 0.0, 0.0
    mount_rot, mount_rot_std = np.zeros(3), np.zeros(3)
    if rotation:
        mount_rot = np.asarray(values.atVector(KEY_R), dtype=float)
        mount_rot_std = np.sqrt(np.diag(marginals.marginalCovariance(KEY_R)))
    shape = _shape(model, values, marginals, corners_cov, r_final, edge_of, weights, sys2)
    t_total = time.perf_counter() - t_start
    return WindowGraphResult(
        poses=poses,
        covariances=covs,
        shape=shape,
        corners_cov=corners_cov,
        calibration=np.asarray(calib, dtype=float),
        calibration_std=calib_std,
        gyro_bias=bias,
        gyro_bias_std=bias_std,
        gyro_scale=gyro_scale,
        mount_lateral_m=mount_lat,
        mount_lateral_std_m=mount_lat_std,
        mount_rotation_rad=mount_rot,
        mount_rotation_std_rad=mount_rot_std,
        dots_xy=xy,
        dot_edge=edge_of,
        dot_residual=r_final,
        association=stats,
        stats={
            "solve_s": t_solve,
            "total_s": t_total,
            "iterations": iterations,
            "factors": int(graph.size()),
            "final_error": float(graph.error(values)),
            "kind": model.kind,
            "summary": wc.summary,
            "loops": len(problem.loops),
        },
    )


def dead_reckoning(start: FloatArray, edges: list[OdometryEdge], gyro: GyroData) -> FloatArray:
    """Keyframe poses from odometry distances and gyro turns (stationary bias removed).

    The gyro's heading drifts far less than the wheels' (no 1–3 % turn-scale
    error, no curvature bias), so this is the better start for the graph and
    for the initial window fit.
    """
    b0 = np.mean([p[1] for p in gyro.stationary_bias]) if gyro.stationary_bias else 0.0
    out = np.empty((len(edges) + 1, 3))
    out[0] = start
    cur = gtsam.Pose2(*start)
    for a, e in enumerate(edges):
        p, _, _ = e.predict(np.array([1.0, 1.0, 0.0]))
        dth = float(gyro.turn[a] - b0 * gyro.dt[a])
        cur = cur.compose(gtsam.Pose2(float(p[0]), float(p[1]), dth))
        out[a + 1] = (cur.x(), cur.y(), cur.theta())
    return out


def initial_window(problem: WindowProblem, config: Config, poses: FloatArray | None = None) -> Any:
    """``fit_window`` on the dots of the first lap, placed by ``poses`` (default: the EKF's).

    Over several laps the EKF's heading drift smears the outline beyond what a
    fit accepts; one lap (the first prefix whose odometry turns a full 2π) is
    consistent enough. Falls back to all dots, and raises what the fit raises.
    """

    poses0 = np.asarray(problem.key_poses if poses is None else poses, dtype=float)
    dots = problem.dots
    # The robot follows the frame: its near-side dots trace the whole outline,
    # while far returns include clutter beyond the window (room walls) that a
    # closed-outline fit may lock onto. The graph itself uses every dot.
    near = dots.range_m <= config.window.far_side_m
    turn = np.abs(np.cumsum(wrap(np.diff(poses0[:, 2]))))
    lap = np.flatnonzero(turn >= 2 * np.pi)
    # a little past the first lap so that the start edge is seen at both ends
    n_lap = min(len(poses0), int(lap[0]) + 2) if len(lap) else len(poses0)
    first = dots.key < n_lap
    attempts: list[tuple[str, npt.NDArray[np.bool_]]] = []
    if near.sum() >= 0.3 * len(dots) and near.sum() >= 50:
        attempts += [("near dots, first lap", near & first), ("near dots", near)]
    attempts += [("first lap", first), ("all dots", np.ones(len(dots), dtype=bool))]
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
    raise EstimationError(f"window graph: no initial window ({'; '.join(errors)})")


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


def _fit_kind(xy: FloatArray, config: Config) -> Any:
    """The initial window: a rectangle if it explains the dots, else a polygon.

    With ``shape.kind = auto`` the rectangle is taken when ≥ 90 % of the dots lie
    within ``window.initial_gate_m`` of it (an L-shape's notch fails that); a
    four-corner polygon would lose the exact right angles the graph can keep.
    """
    from wsr_gtsam.core.shape import fit_window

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


def mount_lateral_of(values: gtsam.Values) -> float:
    return float(values.atVector(KEY_M)[0]) if values.exists(KEY_M) else 0.0


def mount_rotation_of(values: gtsam.Values) -> FloatArray | None:
    return np.asarray(values.atVector(KEY_R), dtype=float) if values.exists(KEY_R) else None


def poses_of(values: gtsam.Values, n: int) -> FloatArray:
    out = np.empty((n, 3))
    for k in range(n):
        p = values.atPose2(X(k))
        out[k] = (p.x(), p.y(), p.theta())
    return out


def signed_to_edges(
    model: WindowModel, values: gtsam.Values, xy: FloatArray, edge: IntArray
) -> FloatArray:
    alpha, d = model.lines(values)
    e = np.clip(edge, 0, None)
    return np.asarray(xy[:, 0] * np.cos(alpha[e]) + xy[:, 1] * np.sin(alpha[e]) - d[e], dtype=float)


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


def residual_rms(
    residual: FloatArray, edge_of: IntArray, inliers: npt.NDArray[np.bool_], n_edges: int
) -> tuple[float, FloatArray]:
    """RMS (m) of the inlier dots' residuals, overall and per edge (NaN without dots)."""

    def rms(mask: npt.NDArray[np.bool_]) -> float:
        return float(np.sqrt(np.mean(residual[mask] ** 2))) if mask.any() else float("nan")

    return rms(inliers), np.array([rms(inliers & (edge_of == j)) for j in range(n_edges)])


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


def odometry_terms(
    config: Config, edges: list[OdometryEdge], gyro: GyroData | None, n: int
) -> list[OdometryTerm]:
    """Per keyframe edge below n: the edge, its σ (along, lateral, θ[, gyro θ]) and gyro data."""
    wc, ad = config.window, config.adjust
    out: list[OdometryTerm] = []
    for a, e in enumerate(edges[: n - 1]):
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
                sig[-1] = _BLIND_GYRO_SIGMA_RAD
            gy = (float(gyro.turn[a]), float(gyro.dt[a]), int(gyro.segment[a]))
        out.append((e, np.array(sig), gy))
    return out


def fixed_factors(
    problem: WindowProblem,
    config: Config,
    edges: list[OdometryEdge],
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
            g.add(_odometry_factor(e, a, sig, gy, wc.odometry_huber_k))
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
        g.add(
            gtsam.PriorFactorVector(
                B(0), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, wc.gyro_bias_prior_sigma)
            )
        )
        walk = wc.gyro_bias_walk * np.sqrt(wc.bias_segment_s)
        for i in range(n_seg - 1):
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


def add_dot_factors(
    graph: gtsam.NonlinearFactorGraph,
    model: WindowModel,
    dots: AnchoredDots,
    edge_of: IntArray,
    info: FloatArray,
    summary: Summary,
    sigma: FloatArray,
    k_white: float,
    mount: bool = False,
    rotation: bool = False,
) -> None:
    """Dot factors per (keyframe, edge) summary, or one robust factor per dot (benchmark)."""
    ok = np.flatnonzero((edge_of >= 0) & (info > 0))
    extra = dots.mount_columns(mount, rotation) if (mount or rotation) else None
    if summary == "per_dot":
        # one factor per dot; GTSAM applies the Cauchy loss itself (no IRLS weights)
        for i in ok:
            cols = [extra[i]] if extra is not None else []
            rows = np.hstack([[1.0], dots.offset[i], *cols])[None, :]
            base = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma[i]))
            robust = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Cauchy(k_white), base
            )
            graph.add(
                _dot_summary_factor(
                    model, X(int(dots.key[i])), int(edge_of[i]), rows, robust, mount, rotation
                )
            )
        return
    order = np.lexsort((edge_of[ok], dots.key[ok]))
    idx = ok[order]
    kk, ee = dots.key[idx], edge_of[idx]
    bounds = np.flatnonzero((np.diff(kk) != 0) | (np.diff(ee) != 0)) + 1
    for grp in np.split(idx, bounds):
        if len(grp) == 0:
            continue
        lat = extra[grp] if extra is not None else None
        rows = _summary_rows(dots.offset[grp], info[grp], summary, lat)
        graph.add(
            _dot_summary_factor(
                model, X(int(dots.key[grp[0]])), int(edge_of[grp[0]]), rows, None, mount, rotation
            )
        )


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
) -> None:
    """The dot factors (IRLS ``weights``, σ ``rng_sigma`` per dot, m) of keyframes k0 ≤ k < n.

    ``grouped``: with the odometry edges in block factors (``add_keyframe_factors``);
    else separate dot factors (``add_dot_factors``), the odometry being elsewhere.
    """
    wc = config.window
    info = weights / rng_sigma**2
    rotation = wc.calibrate_mount_rotation
    if grouped:
        add_keyframe_factors(
            graph, model, dots, edge_of, info, odometry, n, wc.calibrate_mount, rotation,
            k0=k0, block=wc.factor_block_keyframes,
        )  # fmt: skip
    else:
        add_dot_factors(
            graph, model, dots, edge_of, info, wc.summary, rng_sigma,
            wc.loss_scale_m / wc.dot_sigma_m, wc.calibrate_mount, rotation,
        )  # fmt: skip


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
) -> None:
    """``_block_factor``s over keyframes k0 ≤ k < n: their odometry edges and dot summaries.

    ``odometry[k − k0]`` is keyframe k's edge (``k0 > 0``: the live sliding
    window). Blocks end at multiples of ``block`` keyframes (absolute indices),
    so a sliding window that cuts at such a multiple never splits a factor.
    """
    ok = np.flatnonzero((edge_of >= 0) & (info > 0) & (dots.key >= k0) & (dots.key < n))
    extra = dots.mount_columns(mount, rotation) if (mount or rotation) else None
    order = np.lexsort((edge_of[ok], dots.key[ok]))
    idx = ok[order]
    kk, ee = dots.key[idx], edge_of[idx]
    bounds = np.flatnonzero((np.diff(kk) != 0) | (np.diff(ee) != 0)) + 1
    terms: dict[int, list[tuple[int, FloatArray]]] = {}
    for grp in np.split(idx, bounds):
        if len(grp) == 0:
            continue
        lat = extra[grp] if extra is not None else None
        rows = _summary_rows(dots.offset[grp], info[grp], "quadratic", lat)
        terms.setdefault(int(dots.key[grp[0]]), []).append((int(edge_of[grp[0]]), rows))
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
            graph.add(_block_factor(model, items, mount, rotation))
        a = b


def _shape(
    model: WindowModel,
    values: gtsam.Values,
    marginals: gtsam.Marginals,
    corners_cov: FloatArray,
    residual: FloatArray,
    edge_of: IntArray,
    weights: FloatArray,
    systematic_var: float = 0.0,
) -> Any:
    """The solved window as a ``WindowShape`` (σ from the joint marginals + a systematic floor)."""
    from wsr_gtsam.core.shape import WindowShape

    corners = model.corners(values)
    inl = (edge_of >= 0) & (weights > 0.5)
    rms, edge_rms = residual_rms(residual, edge_of, inl, model.n_edges)
    corners_std = np.sqrt(np.stack([corners_cov[:, 0, 0], corners_cov[:, 1, 1]], axis=1))
    if isinstance(model, RectangleModel):
        w = values.atPose2(KEY_W)
        s = np.asarray(values.atVector(KEY_S), dtype=float)
        s_std = np.sqrt(np.diag(marginals.marginalCovariance(KEY_S)))
        order = np.argsort(s, kind="stable")
        sides, sides_std = s[order], np.sqrt(s_std[order] ** 2 + systematic_var)
        # heading of the longer side, in (−π/2, π/2]
        heading = w.theta() + (0.0 if order[1] == 0 else np.pi / 2)
        heading = float(wrap(2 * heading) / 2)
        heading_std = float(np.sqrt(marginals.marginalCovariance(KEY_W)[2, 2]))
        center = np.array([w.x(), w.y()])
    else:
        sides = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
        sides_std = np.sqrt(_polygon_side_std(model, values, marginals) ** 2 + systematic_var)
        center = corners.mean(axis=0)
        j = int(np.argmax(sides))
        e = corners[(j + 1) % len(corners)] - corners[j]
        heading = float(wrap(2 * np.arctan2(e[1], e[0])) / 2)
        # the longest edge's direction is its normal's α_j turned by π/2: the same σ
        heading_std = float(np.sqrt(marginals.marginalCovariance(L(j))[0, 0]))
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
            c1 = _meet(x[0], x[1], x[2], x[3])
            c2 = _meet(x[2], x[3], x[4], x[5])
            return float(np.linalg.norm(c2 - c1))

        J = np.zeros(6)
        for q in range(6):
            dx = np.zeros(6)
            dx[q] = 1e-6
            J[q] = (length(x0 + dx) - length(x0 - dx)) / 2e-6
        out[j] = float(np.sqrt(J @ P @ J))
    return out


# --------------------------------------------------------------------------- estimator glue


def problem_from_estimator(
    estimator: Any,
    faces: Sequence[Any] | FaceArrays,
    sensor_base_xy: tuple[float, float],
    loops: Sequence[LoopMeasurement] = (),
    *,
    sensor_height_m: float | None = None,
) -> WindowProblem:
    """A ``WindowProblem`` from a fed ``core.estimator.Estimator`` and its scans' face points.

    Keyframes and their initial values are the estimator's (EKF) keyframes; dots
    are anchored through the full-rate EKF states; the raw odometry and the IMU
    samples come from the estimator too. ``faces`` are ``core.scan.FacePoints``
    or, cheaper for a growing drive, ``FrameTracker.face_arrays()``; with
    ``sensor_height_m`` (the laser's base_link z) each dot carries its drop
    below the laser, else the nominal one is assumed.
    """
    kfs = estimator.keyframes
    if len(kfs) < 2:
        raise EstimationError(f"window graph: need ≥ 2 keyframes, the estimator has {len(kfs)}")
    ekf = estimator.ekf_states()
    odo = estimator.odometry()
    key_stamps = np.array([kf.stamp_ns for kf in kfs], dtype=np.int64)
    key_poses = np.array([kf.ekf for kf in kfs], dtype=float).reshape(-1, 3)
    fa = faces if isinstance(faces, FaceArrays) else FaceArrays.of(faces)
    if not len(fa):
        raise EstimationError("window graph: no frame dots (no scan saw the frame's face)")
    st = fa.stamps_ns
    inside = (st >= ekf.stamps_ns[0]) & (st <= ekf.stamps_ns[-1])
    drop = None
    if sensor_height_m is not None:
        drop = sensor_height_m - fa.xyz[inside, 2]
    dots = anchor_dots(
        st[inside], fa.xyz[inside, :2], fa.side[inside], sensor_base_xy, ekf.stamps_ns, ekf.poses,
        key_stamps, drop_m=drop,
    )  # fmt: skip
    imu_t, imu_w = estimator.imu_samples()
    if len(imu_t) < 2:
        imu_t = imu_w = None
    elif np.any(np.diff(imu_t) <= 0):
        keep = np.concatenate([[True], np.diff(imu_t) > 0])
        imu_t, imu_w = imu_t[keep], imu_w[keep]
    return WindowProblem(
        key_stamps_ns=key_stamps,
        key_poses=key_poses,
        odom_stamps_ns=odo.stamps_ns,
        odom_poses=odo.poses,
        dots=dots,
        imu_stamps_ns=imu_t,
        imu_yaw_rate=imu_w,
        loops=tuple(loops),
    )


def solve_for_estimator(
    estimator: Any, tracker: Any, estimate: Any, config: Config
) -> WindowGraphResult:
    """The frame-aware batch solve after ``Estimator.finish()`` (what the pipeline calls).

    ``tracker`` is the ``core.frames.FrameTracker`` that was the estimator's scan
    handler; ``estimate`` its finished ``Estimate`` (its loops are re-measured by
    the frame when ``config.loops.verify_with_frame``).
    """
    tracker.require_faces()
    mount = tracker.mount
    problem = problem_from_estimator(
        estimator, tracker.face_arrays(), tuple(mount.translation[:2]),
        sensor_height_m=float(mount.translation[2]),
    )  # fmt: skip
    loops: list[LoopMeasurement] = []
    if config.loops.verify_with_frame:
        from wsr_gtsam.core.frame_loops import measure_loops

        loops = measure_loops(problem, estimate.loops, config)
        if config.window.loop_factors:
            problem = dataclasses.replace(problem, loops=tuple(loops))
    result = solve_window_graph(problem, config)
    result.loops = loops
    return result
