"""What the window graph is solved from: frame dots tied to keyframes, odometry, gyro.

All in ``odom``, SI units, integer-ns stamps. A face dot anchored to keyframe
``k`` with offset ``o`` (keyframe frame) sits at ``t_k + R(θ_k) o`` and moves
rigidly with its keyframe (docs/design.md, Frame dots). The raw wheel odometry
between two keyframes is kept as its steps (eq. 2) so that a calibration can
be applied inside the solve; the gyro as its integral per keyframe edge plus
the stationary periods that fix its bias.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from wsr_gtsam.core.dots import interpolate_poses
from wsr_gtsam.core.estimator import Estimator
from wsr_gtsam.core.frames import FrameTracker
from wsr_gtsam.core.geometry import compose_points, to_local, wrap_angle
from wsr_gtsam.core.scan import FaceArrays, FacePoints
from wsr_gtsam.errors import EstimationError, InputError
from wsr_gtsam.types import FloatArray, IntArray, SideArray

# laser height above a frame dot when the dots do not carry it: the default 0.17 m
# mount above the middle of the frame's 0.03 m face
DEFAULT_DROP_M = 0.155


@dataclass(frozen=True)
class AnchoredDots:
    """Face dots tied to keyframes: offsets in the keyframe's frame (m).

    ``origin`` is where the laser was at the ray's instant, in the same keyframe
    frame: the ray runs from ``origin`` to ``offset``. ``side`` is +1 left, −1 right.
    """

    key: IntArray  # (D,) keyframe index
    offset: FloatArray  # (D, 2)
    origin: FloatArray  # (D, 2)
    side: SideArray  # (D,)
    stamps_ns: IntArray  # (D,)
    # base_link +y at the ray's instant, in the keyframe frame (D, 2): where a
    # lateral error of the scan plane moves the dot
    lateral: FloatArray | None = None
    # laser height above the dot (m, base_link z; D,): sets how far a roll or
    # pitch of the bracket moves the dot
    drop: FloatArray | None = None
    # lateral σ from each dot's own ray and its signed profile-bias bound (m;
    # core.scan.FacePoints): read by assemble.dot_sigmas; None: not carried
    sigma: FloatArray | None = None
    bias: FloatArray | None = None

    def __len__(self) -> int:
        return len(self.key)

    @property
    def drop_m(self) -> FloatArray:
        if self.drop is None:
            return np.full(len(self.key), DEFAULT_DROP_M)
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
        return compose_points(poses[self.key], off)

    def select(self, mask: npt.NDArray[np.bool_]) -> AnchoredDots:
        return AnchoredDots(
            self.key[mask], self.offset[mask], self.origin[mask], self.side[mask],
            self.stamps_ns[mask], self.lateral_dir[mask],
            None if self.drop is None else self.drop[mask],
            None if self.sigma is None else self.sigma[mask],
            None if self.bias is None else self.bias[mask],
        )  # fmt: skip


def anchor_ray_dots(
    dot_stamps_ns: npt.ArrayLike,
    dots_base_xy: npt.ArrayLike,
    sides: npt.ArrayLike,
    sensor_base_xy: tuple[float, float] | npt.ArrayLike,
    traj_stamps_ns: npt.ArrayLike,
    traj_poses: npt.ArrayLike,
    key_stamps_ns: npt.ArrayLike,
    *,
    drop_m: npt.ArrayLike | None = None,
    sigma_m: npt.ArrayLike | None = None,
    bias_m: npt.ArrayLike | None = None,
) -> AnchoredDots:
    """Tie base_link face dots, with their rays, to keyframes through a full-rate trajectory.

    Each dot goes to the latest keyframe at or before its ray's instant (the
    first keyframe for earlier dots), as the live estimator sees them. Its
    offset is ``X_k⁻¹ · X(t) · p_base`` with both poses interpolated on
    ``traj_poses`` (the EKF states): only the short relative motion since the
    keyframe comes from the trajectory, which is locally accurate. ``drop_m``:
    the laser's height above each dot (m), for the mount-rotation columns.

    Unlike ``core.dots.anchor_dots`` (the Figure 11 stage dots, anchored to any
    pose source's keyframe poses for the shape fit), these dots carry their ray
    (laser origin, lateral direction, drop) for the graph's mount variables.
    """
    ts = np.asarray(dot_stamps_ns, dtype=np.int64)
    pb = np.asarray(dots_base_xy, dtype=float).reshape(-1, 2)
    sd = np.asarray(sides).astype(np.int8).ravel()
    sensor = np.asarray(sensor_base_xy, dtype=float).ravel()[:2]
    tt = np.asarray(traj_stamps_ns, dtype=np.int64)
    tp = np.asarray(traj_poses, dtype=float)
    ks = np.asarray(key_stamps_ns, dtype=np.int64)
    if not (len(ts) == len(pb) == len(sd)):
        raise InputError(f"anchor_ray_dots: {len(ts)} stamps, {len(pb)} dots, {len(sd)} sides")
    if tp.ndim != 2 or tp.shape[1] != 3 or len(tp) != len(tt) or len(tt) < 2:
        raise InputError(f"anchor_ray_dots: trajectory must be (≥2, 3), got {tp.shape}")
    if len(ks) == 0 or np.any(np.diff(ks) <= 0):
        raise InputError("anchor_ray_dots: keyframe stamps must be non-empty and increasing")
    if not np.all(np.isfinite(pb)):
        raise InputError("anchor_ray_dots: dots must be finite")
    drop = None if drop_m is None else np.asarray(drop_m, dtype=float).ravel()
    if drop is not None and len(drop) != len(ts):
        raise InputError(f"anchor_ray_dots: {len(ts)} stamps, {len(drop)} heights")
    key = np.clip(np.searchsorted(ks, ts, side="right") - 1, 0, len(ks) - 1).astype(np.int64)
    at = interpolate_poses(tt, tp, ts)
    kp = interpolate_poses(tt, tp, ks)[key]
    dth = at[:, 2] - kp[:, 2]
    # the ray's pose in its keyframe's frame (θ not wrapped: only its sine and cosine are used)
    rel = np.column_stack([to_local(kp, at[:, :2]), dth])
    c, s = np.cos(dth), np.sin(dth)

    def to_key(q: FloatArray) -> FloatArray:
        return compose_points(rel, q)

    return AnchoredDots(
        key=key,
        offset=to_key(pb),
        origin=to_key(np.broadcast_to(sensor, pb.shape)),
        side=sd,
        stamps_ns=ts,
        lateral=np.stack([-s, c], axis=1),
        drop=drop,
        sigma=None if sigma_m is None else np.asarray(sigma_m, dtype=float).ravel(),
        bias=None if bias_m is None else np.asarray(bias_m, dtype=float).ravel(),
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
    # the samples strictly between keyframes a and a+1 (stamps increasing: a slice)
    lo = np.searchsorted(ot, ks, side="right")
    hi = np.searchsorted(ot, ks, side="left")
    for a in range(len(ks) - 1):
        inside = slice(lo[a], max(lo[a], hi[a + 1]))
        pts = np.vstack([at_keys[a : a + 1], op[inside], at_keys[a + 1 : a + 2]])
        dth = wrap_angle(np.diff(pts[:, 2]))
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

    @property
    def initial_bias(self) -> float:
        """Start value of every bias segment (rad/s): the mean of the stationary estimates."""
        return float(np.mean([p[1] for p in self.stationary_bias])) if self.stationary_bias else 0.0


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
    segment_origin_ns: int | None = None,
) -> GyroData:
    """Integrate the yaw rate between keyframes; bias from stationary periods.

    Bias segments are ``segment_s`` long from the first keyframe, or from
    ``segment_origin_ns`` (a later run of keyframes then gets the segments
    of the whole log, numbered from its first one).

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
    t_org = tk[0] if segment_origin_ns is None else (segment_origin_ns - t0) * 1e-9
    raw_seg = np.floor((tk[:-1] - t_org) / max(segment_s, 1e-9)).astype(np.int64)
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
    w_o = np.abs(wrap_angle(np.diff(op[:, 2]))) / dto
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
        raw = np.floor((tm - t_org) / max(segment_s, 1e-9))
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


def problem_from_estimator(
    estimator: Estimator,
    faces: Sequence[FacePoints] | FaceArrays,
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
    dots = anchor_ray_dots(
        st[inside], fa.xyz[inside, :2], fa.side[inside], sensor_base_xy, ekf.stamps_ns, ekf.poses,
        key_stamps, drop_m=drop,
        sigma_m=None if fa.sigma_m is None else fa.sigma_m[inside],
        bias_m=None if fa.bias_m is None else fa.bias_m[inside],
    )  # fmt: skip
    imu_t, imu_w = estimator.imu_samples()
    has_imu = len(imu_t) >= 2
    if has_imu and np.any(np.diff(imu_t) <= 0):
        keep = np.concatenate([[True], np.diff(imu_t) > 0])
        imu_t, imu_w = imu_t[keep], imu_w[keep]
    return WindowProblem(
        key_stamps_ns=key_stamps,
        key_poses=key_poses,
        odom_stamps_ns=odo.stamps_ns,
        odom_poses=odo.poses,
        dots=dots,
        imu_stamps_ns=imu_t if has_imu else None,
        imu_yaw_rate=imu_w if has_imu else None,
        loops=tuple(loops),
    )


def problem_of_run(estimator: Estimator, tracker: FrameTracker) -> WindowProblem:
    """The problem of everything ``estimator`` and its scan handler ``tracker`` received.

    The dots carry their ray from the laser's mount position and their drop below
    it; the batch solve and the live refresh both build their problem here.
    """
    t = tracker.mount.translation
    return problem_from_estimator(
        estimator, tracker.face_arrays(), (float(t[0]), float(t[1])), sensor_height_m=float(t[2])
    )
