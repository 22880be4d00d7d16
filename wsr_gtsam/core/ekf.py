"""Extended Kalman filter of eq. 6–13: input = velocity command, observation = odometry pose.

The filter runs at the odometry rate. Between two odometry stamps the input is
the command *held since its last message* (zero once it is older than
``ekf.command_timeout_s``); a command that arrives between two odometry
messages splits the prediction at its stamp, so every ``Δt`` comes from stamps,
never from a nominal rate. Note that the paper's discrete model puts the input
noise in as ``B Q Bᵀ`` with ``B ∝ Δt`` (eq. 7, 9): splitting a prediction
interval changes ``P`` slightly; that is the model as published.

Handling of awkward input (the estimator relies on these):

* No command ever received: the input is the odometry's own twist (v, ω) held
  from the previous odometry message, with one logged warning
  (``n_twist_fallback`` counts the steps).
* A command stamped before the filter's current time (late): it takes effect
  from the current time (a prediction cannot run backwards); counted.
* A gap between odometry messages longer than ``ekf.max_gap_s``: no prediction
  over the gap (with ``B ∝ Δt`` that would be a huge, meaningless covariance).
  The filter restarts at the odometry pose with ``P = P0`` and the gap is
  counted and logged.
* An odometry stamp not after the filter's time: ``InputError`` (the estimator
  drops such messages, with a counted warning, before they get here).

Gyro-aided steps (beyond the paper; ``ekf.yaw_rate_source = "gyro"``, the
``default`` preset; ``paper`` never takes this path):

* The ω input over an odometry interval ``[t0, t1]`` is the IMU yaw rate
  integrated over it (trapezoid over the samples, i.e. the exact integral of
  their linear interpolation, the last sample held up to ``t1``) divided by
  ``Δt``, minus the estimated gyro bias: the heading increment is the gyro's,
  whatever the IMU and odometry rates. The model stays eq. 6–9.
* With ``speed_source = "odometry"`` the v input is the odometry's forward
  displacement over the interval (its relative pose's x) divided by ``Δt``:
  what the encoders measured, not what was asked for.
* ``Q_gyro`` is a noise density: the per-step input covariance is
  ``Q_gyro/Δt``, so splitting an interval does not change ``P`` (for white
  rate noise of density n the heading variance grows by n²Δt; eq. 7's
  ``B Q Bᵀ`` with ``B ∝ Δt`` then adds exactly that).
* Stationary intervals predict with ``u = 0`` (the robot does not move,
  whatever the gyro reads): the command has been zero (or there are none) for
  ``still_settle_s`` since the robot last moved, and the odometry stayed within
  ``still_tolerance_*`` (a few encoder ticks) of where it came to rest. A log
  starts at rest. The settling matters: after a zero command the wheels'
  velocity loop keeps the body turning by a few mrad/s for a few tenths of a
  second, under one encoder tick per odometry interval, which taken for
  stillness would go into the bias.
* Gyro bias: a scalar Kalman filter (prior ``gyro_bias_prior_sigma``, random
  walk ``gyro_bias_walk``) read at every *stop*, a stretch of zero command of
  at least ``stop_min_s``, settled or not (one reading per stop, or per
  ``stop_window_s`` of a long one): ``z = (∫ω_gyro − Δθ_odometry) / T``. While
  the command is zero both sensors see the same small rotation, and the
  odometry's errors scale with it (turn scale, curvature) or are its encoder
  quantisation at the two ends, so its part of the variance is
  ``(σ_q² + (σ_s·turn)² + (σ_κ·dist)²) / T²``, next to the gyro's ``n²/T``.
  Reading the difference rather than the gyro alone uses the corner pauses,
  which never settle on this robot, and not only the holds at start and end.
  A stretch that moved more than ``stop_max_*`` (coasting, pushed) is no stop,
  and a reading beyond ``stop_gate_sigma`` of the prediction is dropped; both
  count in ``n_stops_rejected``. The bias is not learnt while driving: there
  the odometry's heading rate carries its curvature error (≈ 1.2 mrad/s at
  0.1 m/s for ``paper``, as large as the bias itself).
* No gyro sample within ``imu_timeout_s`` of the odometry stamp (no /imu, or
  it stopped): the step falls back to the command path with ``Q`` and ``R``,
  with one logged note; counted in ``n_gyro_fallback``. The fallback step is
  the paper's (command v and ω, ``Q``, ``R``), whatever ``speed_source``. Gyro samples stamped
  before the filter time (late) count in ``n_late_imu``; the newest one still
  anchors the interpolation.
"""

from __future__ import annotations

import logging
import math
from bisect import bisect_right
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from wsr_gtsam.config.schema import EkfConfig, as_array
from wsr_gtsam.core.model import jacobian_A, jacobian_B, unicycle_step, wrap
from wsr_gtsam.errors import InputError
from wsr_gtsam.types import FloatArray, IntArray

log = logging.getLogger(__name__)

_C = np.eye(3)  # eq. 13: the observation is the pose itself


def ekf_predict(
    x: FloatArray, P: FloatArray, u: FloatArray, dt: float, Q: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Prediction step, eq. 6–7 (with A, B of eq. 8–9 at the previous estimate)."""
    A = jacobian_A(x, u, dt)
    B = jacobian_B(x, u, dt)
    return unicycle_step(x, u, dt), A @ P @ A.T + B @ Q @ B.T


def ekf_update(
    x: FloatArray, P: FloatArray, y: FloatArray, R: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Update step, eq. 10–13 with ``C = I``; the heading innovation is wrapped.

    ``P`` is symmetrised after eq. 11, whose product form drifts from symmetry
    in floating point.
    """
    G = P @ _C.T @ np.linalg.inv(_C @ P @ _C.T + R)  # eq. 12
    innov = np.asarray(y, dtype=float) - x
    innov[2] = wrap(float(innov[2]))
    xn = x + G @ innov  # eq. 10
    xn[2] = wrap(float(xn[2]))
    Pn = (np.eye(3) - G @ _C) @ P  # eq. 11
    return xn, 0.5 * (Pn + Pn.T)


def ekf_step(
    x: FloatArray,
    P: FloatArray,
    u: FloatArray,
    dt: float,
    y: FloatArray,
    Q: FloatArray,
    R: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """One full EKF step: predict with ``u`` over ``dt`` s, then update with odometry ``y``."""
    xp, Pp = ekf_predict(x, P, u, dt, Q)
    return ekf_update(xp, Pp, y, R)


def integrate_rate(stamps_ns: IntArray, rates: FloatArray, t0_ns: int, t1_ns: int) -> float:
    """∫ of the linearly interpolated samples over ``[t0, t1]`` (rad for rad/s samples).

    Outside the samples' span the nearest sample is held. Exact for a
    piecewise-linear signal (the trapezoid rule on the sample stamps).
    """
    if t1_ns <= t0_ns:
        return 0.0
    if len(stamps_ns) == 0:
        raise InputError("gyro: no samples to integrate")
    inner = stamps_ns[(stamps_ns > t0_ns) & (stamps_ns < t1_ns)]
    # seconds relative to t0: epoch ns do not fit a float64 mantissa, offsets do
    knots = np.concatenate([[0], inner - t0_ns, [t1_ns - t0_ns]]).astype(float) * 1e-9
    vals = np.interp(knots, (stamps_ns - t0_ns).astype(float) * 1e-9, rates)
    return float(np.sum(0.5 * (vals[1:] + vals[:-1]) * np.diff(knots)))


def bias_update(b: float, p: float, z: float, r: float) -> tuple[float, float]:
    """Scalar Kalman update of the gyro bias ``b`` (var ``p``) by a reading ``z`` (var ``r``)."""
    k = p / (p + r)
    return b + k * (z - b), (1.0 - k) * p


@dataclass
class EkfStats:
    """Counters of the special cases listed in the module docstring."""

    n_updates: int = 0
    n_predictions: int = 0
    n_twist_fallback: int = 0
    n_late_commands: int = 0
    n_gap_resets: int = 0
    n_gyro_steps: int = 0  # odometry intervals predicted with the gyro
    n_gyro_fallback: int = 0  # ... that fell back to the command (no gyro sample)
    n_still_steps: int = 0  # stationary intervals (u = 0)
    n_bias_updates: int = 0  # bias readings taken (one per stop or stop window)
    n_stops_rejected: int = 0  # zero-command stretches that moved too much or failed the gate
    n_late_imu: int = 0


# --------------------------------------------------------------------------- fast path
# The filter runs once per odometry message (30 Hz) on 3×3 matrices, where numpy's
# per-call overhead is most of the cost. These are eq. 6–13 hand-expanded on plain
# floats (row-major flat lists), equal to ekf_predict / ekf_update — the readable
# reference — to rounding (tests/core/test_ekf.py asserts it).

_TWO_PI = 2.0 * math.pi


def _wrap_f(a: float) -> float:
    """``model.wrap`` on a Python float (same formula, no numpy scalar round trip)."""
    return a - _TWO_PI * math.ceil((a - math.pi) / _TWO_PI)


def predict_flat(
    x: Sequence[float], P: Sequence[float], v: float, w: float, dt: float, Q: Sequence[float]
) -> tuple[list[float], list[float]]:
    """Eq. 6–7 on flat lists: ``x`` (3,), ``P`` (9,) and ``Q`` (4,) row-major; = ``ekf_predict``.

    With ``A = I + [0 0 a; 0 0 b; 0 0 0]`` (eq. 8, ``a = −vΔt sinθ``, ``b = vΔt cosθ``)
    and ``B = [Δt cosθ 0; Δt sinθ 0; 0 Δt]`` (eq. 9) the products expand to a few terms.
    """
    th = x[2]
    c, s = math.cos(th), math.sin(th)
    vdt = v * dt
    a, b = -vdt * s, vdt * c
    p00, p01, p02, p10, p11, p12, p20, p21, p22 = P
    # A P: rows 0 and 1 gain a·(row 2), b·(row 2)
    m00, m01, m02 = p00 + a * p20, p01 + a * p21, p02 + a * p22
    m10, m11, m12 = p10 + b * p20, p11 + b * p21, p12 + b * p22
    # (A P) Aᵀ: columns 0 and 1 gain a·(column 2), b·(column 2)
    # B Q Bᵀ with B = dt·[c 0; s 0; 0 1]
    q00, q01, q10, q11 = Q
    dc, ds = dt * c, dt * s
    n00, n01 = dc * q00, dc * q01  # rows of B Q
    n10, n11 = ds * q00, ds * q01
    n20, n21 = dt * q10, dt * q11
    Pn = [
        m00 + a * m02 + n00 * dc,
        m01 + b * m02 + n00 * ds,
        m02 + n01 * dt,
        m10 + a * m12 + n10 * dc,
        m11 + b * m12 + n10 * ds,
        m12 + n11 * dt,
        p20 + a * p22 + n20 * dc,
        p21 + b * p22 + n20 * ds,
        p22 + n21 * dt,
    ]
    xn = [x[0] + vdt * c, x[1] + vdt * s, _wrap_f(th + w * dt)]
    return xn, Pn


def update_flat(
    x: Sequence[float], P: Sequence[float], y: Sequence[float], R: Sequence[float]
) -> tuple[list[float], list[float]] | None:
    """Eq. 10–13 (``C = I``) on flat lists; = ``ekf_update``. None if ``P + R`` is singular.

    ``(P + R)⁻¹`` is the adjugate over the determinant (3×3 cofactors).
    """
    p00, p01, p02, p10, p11, p12, p20, p21, p22 = P
    s00, s01, s02 = p00 + R[0], p01 + R[1], p02 + R[2]
    s10, s11, s12 = p10 + R[3], p11 + R[4], p12 + R[5]
    s20, s21, s22 = p20 + R[6], p21 + R[7], p22 + R[8]
    c00 = s11 * s22 - s12 * s21
    c01 = s12 * s20 - s10 * s22
    c02 = s10 * s21 - s11 * s20
    det = s00 * c00 + s01 * c01 + s02 * c02
    if not (math.isfinite(det) and det != 0.0):
        return None
    k = 1.0 / det
    i00, i01, i02 = c00 * k, (s02 * s21 - s01 * s22) * k, (s01 * s12 - s02 * s11) * k
    i10, i11, i12 = c01 * k, (s00 * s22 - s02 * s20) * k, (s02 * s10 - s00 * s12) * k
    i20, i21, i22 = c02 * k, (s01 * s20 - s00 * s21) * k, (s00 * s11 - s01 * s10) * k
    # eq. 12: G = P (P + R)⁻¹
    g00 = p00 * i00 + p01 * i10 + p02 * i20
    g01 = p00 * i01 + p01 * i11 + p02 * i21
    g02 = p00 * i02 + p01 * i12 + p02 * i22
    g10 = p10 * i00 + p11 * i10 + p12 * i20
    g11 = p10 * i01 + p11 * i11 + p12 * i21
    g12 = p10 * i02 + p11 * i12 + p12 * i22
    g20 = p20 * i00 + p21 * i10 + p22 * i20
    g21 = p20 * i01 + p21 * i11 + p22 * i21
    g22 = p20 * i02 + p21 * i12 + p22 * i22
    e0, e1, e2 = y[0] - x[0], y[1] - x[1], _wrap_f(y[2] - x[2])
    # eq. 10
    xn = [
        x[0] + (g00 * e0 + g01 * e1 + g02 * e2),
        x[1] + (g10 * e0 + g11 * e1 + g12 * e2),
        _wrap_f(x[2] + (g20 * e0 + g21 * e1 + g22 * e2)),
    ]
    # eq. 11: (I − G) P, then symmetrised as in ekf_update
    h00, h01, h02 = 1.0 - g00, -g01, -g02
    h10, h11, h12 = -g10, 1.0 - g11, -g12
    h20, h21, h22 = -g20, -g21, 1.0 - g22
    n00 = h00 * p00 + h01 * p10 + h02 * p20
    n01 = h00 * p01 + h01 * p11 + h02 * p21
    n02 = h00 * p02 + h01 * p12 + h02 * p22
    n10 = h10 * p00 + h11 * p10 + h12 * p20
    n11 = h10 * p01 + h11 * p11 + h12 * p21
    n12 = h10 * p02 + h11 * p12 + h12 * p22
    n20 = h20 * p00 + h21 * p10 + h22 * p20
    n21 = h20 * p01 + h21 * p11 + h22 * p21
    n22 = h20 * p02 + h21 * p12 + h22 * p22
    o01, o02, o12 = 0.5 * (n01 + n10), 0.5 * (n02 + n20), 0.5 * (n12 + n21)
    return xn, [n00, o01, o02, o01, n11, o12, o02, o12, n22]


def integrate_rate_seq(
    stamps_ns: Sequence[int], rates: Sequence[float], t0_ns: int, t1_ns: int
) -> float:
    """``integrate_rate`` on short Python sequences (the filter's few buffered samples).

    One pass: the trapezoids from the value at ``t0`` over the samples inside
    ``(t0, t1)`` to the value at ``t1``, summed in that order.
    """
    if t1_ns <= t0_ns:
        return 0.0
    n = len(stamps_ns)
    if n == 0:
        raise InputError("gyro: no samples to integrate")
    xp = [(s - t0_ns) * 1e-9 for s in stamps_ns]
    k1 = (t1_ns - t0_ns) * 1e-9
    total = 0.0
    k_prev, v_prev = 0.0, _interp(0.0, xp, rates)
    for i in range(n):
        s = stamps_ns[i]
        if t0_ns < s < t1_ns:
            k, v = xp[i], float(rates[i])
            total += 0.5 * (v + v_prev) * (k - k_prev)
            k_prev, v_prev = k, v
    return total + 0.5 * (_interp(k1, xp, rates) + v_prev) * (k1 - k_prev)


def _interp(t: float, xp: Sequence[float], fp: Sequence[float]) -> float:
    """``np.interp`` at one point of increasing ``xp``: ends held, linear in between."""
    if t <= xp[0]:
        return float(fp[0])
    if t >= xp[-1]:
        return float(fp[-1])
    j = bisect_right(xp, t) - 1
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    return float(slope * (t - xp[j]) + fp[j])


def _relative_pose_f(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    """``model.relative_pose`` on floats: pose of b seen from a, θ wrapped."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return c * dx + s * dy, -s * dx + c * dy, _wrap_f(b[2] - a[2])


@dataclass
class _Stop:
    """A stretch of zero command: what gyro and odometry saw over it (bias reading)."""

    t0_ns: int
    theta0: float  # odometry heading at the start (rad)
    t1_ns: int = 0
    theta1: float = 0.0  # ... at the end so far
    gyro: float = 0.0  # ∫ raw yaw rate (rad)
    turn: float = 0.0  # Σ |Δθ| of odometry (rad): its path of rotation
    dist: float = 0.0  # Σ |Δs| of odometry (m)


@dataclass
class _Held:
    stamp_ns: int
    u: tuple[float, float]  # (v m/s, ω rad/s)


_ZERO_U = (0.0, 0.0)


def _flat(m: FloatArray) -> list[float]:
    flat: list[float] = np.asarray(m, dtype=float).reshape(-1).tolist()
    return flat


def _frozen(m: FloatArray) -> tuple[FloatArray, list[float]]:
    """A read-only float copy of matrix ``m`` and its row-major flat list."""
    a = np.array(m, dtype=float)
    a.flags.writeable = False
    return a, _flat(a)


@dataclass
class Ekf:
    """The incremental filter: feed commands, IMU samples and odometry in stamp order.

    The state is kept as plain floats (``x`` (3,), ``P`` (9,) row-major) and
    stepped by :func:`predict_flat` / :func:`update_flat`; the ``x`` and ``P``
    attributes are numpy views of it made on access. ``Q``, ``R``, ``Q_gyro``,
    ``R_gyro`` may be replaced after construction (the tests do).
    """

    config: EkfConfig
    stats: EkfStats = field(default_factory=EkfStats)

    def __post_init__(self) -> None:
        c = self.config
        self.P0 = as_array(c.P0)
        # the noise matrices, each with its row-major flat list for the float steps
        self.Q = as_array(c.Q)
        self.R = as_array(c.R)
        self.Q_gyro = as_array(c.Q_gyro)
        self.R_gyro = as_array(c.R_gyro)
        self.timeout_ns = round(c.command_timeout_s * 1e9)
        self.max_gap_ns = round(c.max_gap_s * 1e9)
        self.imu_timeout_ns = round(c.imu_timeout_s * 1e9)
        self.use_gyro = c.yaw_rate_source == "gyro"
        self.odometry_speed = c.speed_source == "odometry"
        self.t_ns: int | None = None
        self._x: list[float] = [0.0, 0.0, 0.0]
        self._P: list[float] = _flat(self.P0)
        self._pending: deque[_Held] = deque()
        self._active: _Held | None = None
        self._any_command = False
        self._twist: tuple[float, float] = _ZERO_U  # previous odometry twist, the fallback input
        self._warned_fallback = False
        self._y_prev: list[float] | None = None  # previous odometry pose (speed_source)
        # gyro: samples (stamp ns, yaw rate rad/s), the newest one before t_ns kept as anchor
        self._imu_t: list[int] = []
        self._imu_w: list[float] = []
        self.gyro_bias = 0.0  # rad/s
        self.gyro_bias_var = c.gyro_bias_prior_sigma**2
        self._bias_t_ns: int | None = None
        self.settle_ns = round(c.still_settle_s * 1e9)
        # stillness: quiet (zero command, odometry within tolerance of _anchor) since this stamp
        self._quiet_since: int | None = None
        self._anchor: list[float] | None = None
        self._stop: _Stop | None = None  # the zero-command stretch being read for the bias
        self.stop_window_ns = round(c.stop_window_s * 1e9)
        self._warned_gyro = False
        self._any_imu = False  # a gyro sample arrived at some point

    # Q, R, Q_gyro, R_gyro: numpy matrices (read-only), replaceable as a whole; each
    # keeps the flat list the float steps use, so a step converts nothing.
    @property
    def Q(self) -> FloatArray:  # noqa: N802 - paper symbol
        """Input covariance of the command path (2×2, eq. 7)."""
        return self._Q

    @Q.setter
    def Q(self, value: FloatArray) -> None:  # noqa: N802 - paper symbol
        self._Q, self._q = _frozen(value)

    @property
    def R(self) -> FloatArray:  # noqa: N802 - paper symbol
        """Odometry observation covariance of the command path (3×3, eq. 12)."""
        return self._R

    @R.setter
    def R(self, value: FloatArray) -> None:  # noqa: N802 - paper symbol
        self._R, self._r = _frozen(value)

    @property
    def Q_gyro(self) -> FloatArray:  # noqa: N802 - paper symbol
        """Input noise density of the gyro path (2×2; per step ``Q_gyro/Δt``)."""
        return self._Q_gyro

    @Q_gyro.setter
    def Q_gyro(self, value: FloatArray) -> None:  # noqa: N802 - paper symbol
        self._Q_gyro, self._q_gyro = _frozen(value)

    @property
    def R_gyro(self) -> FloatArray:  # noqa: N802 - paper symbol
        """Odometry observation covariance of the gyro path (3×3)."""
        return self._R_gyro

    @R_gyro.setter
    def R_gyro(self, value: FloatArray) -> None:  # noqa: N802 - paper symbol
        self._R_gyro, self._r_gyro = _frozen(value)

    @property
    def x(self) -> FloatArray:
        """Current estimate x̂ (3,) in odom (a copy)."""
        return np.array(self._x)

    @x.setter
    def x(self, value: FloatArray) -> None:
        self._x = _flat(value)

    @property
    def P(self) -> FloatArray:  # noqa: N802 - paper symbol
        """Current covariance P (3×3, a copy)."""
        return np.array(self._P).reshape(3, 3)

    @P.setter
    def P(self, value: FloatArray) -> None:  # noqa: N802 - paper symbol
        self._P = _flat(value)

    def add_command(self, stamp_ns: int, v: float, omega: float) -> None:
        """Queue a velocity command (m/s, rad/s); it acts from its stamp on."""
        self._any_command = True
        if self.t_ns is not None and stamp_ns < self.t_ns:
            self.stats.n_late_commands += 1
            stamp_ns = self.t_ns
        self._pending.append(_Held(stamp_ns, (float(v), float(omega))))

    def add_imu(self, stamp_ns: int, yaw_rate: float) -> None:
        """Queue a gyro sample (rad/s about base_link z); ignored unless gyro-aided."""
        if not self.use_gyro:
            return
        if self._imu_t and stamp_ns <= self._imu_t[-1]:
            return  # not after the newest: nothing new to interpolate
        if self.t_ns is not None and stamp_ns < self.t_ns:
            self.stats.n_late_imu += 1
        self._any_imu = True
        self._imu_t.append(int(stamp_ns))
        self._imu_w.append(float(yaw_rate))

    def add_odometry(
        self, stamp_ns: int, pose: FloatArray, twist: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Predict to the odometry stamp, update with its pose; returns (x̂, P) copies."""
        y = _flat(pose)
        if len(y) != 3:
            raise InputError(f"odometry at stamp {stamp_ns} ns: pose must have 3 values")
        tw = _ZERO_U if twist is None else (float(twist[0]), float(twist[1]))
        self.step(stamp_ns, y, tw)
        return self.x, self.P

    def step(self, stamp_ns: int, y: list[float], tw: tuple[float, float]) -> None:
        """``add_odometry`` on floats: pose ``y`` = [x, y, θ] (a list the filter keeps),
        twist ``tw`` = (v, ω); the new state is ``flat_state()``."""
        if self.t_ns is None:
            # §6.2: x̂0 = x0 (the first measured pose), P = P0
            self._restart(stamp_ns, y, tw, at_rest=True)
            self._drop_stale_commands()
            return
        if stamp_ns <= self.t_ns:
            raise InputError(
                f"odometry stamp {stamp_ns} ns is not after the EKF time {self.t_ns} ns"
            )
        if stamp_ns - self.t_ns > self.max_gap_ns:
            gap = (stamp_ns - self.t_ns) * 1e-9
            log.warning("odometry gap of %.3f s before stamp %d ns: EKF restarted", gap, stamp_ns)
            self.stats.n_gap_resets += 1
            self._advance_commands_only(stamp_ns)
            self._restart(stamp_ns, y, tw, at_rest=False)
            return
        R = self._r
        if self.use_gyro and self._gyro_covers(stamp_ns):
            self._advance_gyro(stamp_ns, y, self._odometry_speed(stamp_ns, y))
            R = self._r_gyro
        else:
            if self.use_gyro:
                self.stats.n_gyro_fallback += 1
                if not self._warned_gyro:
                    # without any gyro sample the log reader says so once, for the whole log
                    (log.warning if self._any_imu else log.info)(
                        "no gyro sample within %.3f s of odometry stamp %d ns: "
                        "EKF yaw rate from the command",
                        self.config.imu_timeout_s,
                        stamp_ns,
                    )
                    self._warned_gyro = True
            self._quiet_since, self._stop = None, None
            self._advance(stamp_ns)  # the paper's step: command (v, ω), Q, R
        self._update(y, R)
        self.stats.n_updates += 1
        self._twist = tw
        self._y_prev = y
        self._prune_imu()

    def flat_state(self) -> tuple[list[float], list[float]]:
        """(x̂ (3,), P (9,) row-major) as the filter's own lists: every step makes new
        ones, so they stay valid; do not modify them."""
        return self._x, self._P

    # ------------------------------------------------------------------ internals

    def _update(self, y: list[float], R: list[float]) -> None:
        out = update_flat(self._x, self._P, y, R)
        if out is None:  # singular P + R: the reference raises numpy's LinAlgError
            Rm = np.array(R).reshape(3, 3)
            xn, Pn = ekf_update(self.x, self.P, np.array(y), Rm)
            self._x, self._P = _flat(xn), _flat(Pn)
            return
        self._x, self._P = out

    def _restart(
        self, stamp_ns: int, y: list[float], tw: tuple[float, float], *, at_rest: bool
    ) -> None:
        """Start over at odometry pose ``y``; ``at_rest``: a log starts with the robot settled.

        After a gap nothing is known of the motion, so the stop must settle anew.
        """
        self.t_ns, self._P = stamp_ns, _flat(self.P0)
        self._x = [y[0], y[1], _wrap_f(y[2])]
        self._twist = tw
        self._y_prev = list(y)
        self._quiet_since = stamp_ns - self.settle_ns if at_rest else None
        self._anchor = list(y)
        self._stop = None
        self._prune_imu()

    def _odometry_speed(self, t1: int, y: list[float]) -> float | None:
        """Forward speed (m/s) of the odometry over ``[t_ns, t1]``, or None (command speed)."""
        if not self.odometry_speed or self._y_prev is None:
            return None
        assert self.t_ns is not None
        return _relative_pose_f(self._y_prev, y)[0] / ((t1 - self.t_ns) * 1e-9)

    def _gyro_covers(self, t1: int) -> bool:
        return bool(self._imu_t) and t1 - self._imu_t[-1] <= self.imu_timeout_ns

    def _prune_imu(self) -> None:
        """Drop samples before the newest one at or before the filter time (the anchor)."""
        if self.t_ns is None or len(self._imu_t) < 2:
            return
        i = bisect_right(self._imu_t, self.t_ns) - 1
        if i > 0:
            del self._imu_t[:i]
            del self._imu_w[:i]

    def _still(self, t1: int, y: list[float], cmds_zero: bool) -> bool:
        """Stationary over ``[t_ns, t1]`` (module docstring): settled, zero command, no motion.

        A stop counts only once the command has been zero for ``still_settle_s``:
        the wheels' velocity loop keeps the body wiggling by a few mrad/s for a
        few tenths of a second after a zero command, under one encoder tick per
        odometry interval, so odometry alone cannot tell. Motion is judged
        against the pose where the robot came to rest, not per interval, so a
        tick of jitter does not count as moving but a slow creep does.
        """
        assert self.t_ns is not None
        if not cmds_zero or self._y_prev is None:
            self._quiet_since = None
            return False
        if self._quiet_since is None or self._anchor is None:
            self._quiet_since, self._anchor = self.t_ns, list(self._y_prev)
        d = _relative_pose_f(self._anchor, y)
        c = self.config
        if math.hypot(d[0], d[1]) > c.still_tolerance_m or abs(d[2]) > c.still_tolerance_rad:
            self._quiet_since, self._anchor = t1, list(y)  # still moving: settle from here
            return False
        return self.t_ns - self._quiet_since >= self.settle_ns

    def _advance_gyro(self, t1: int, y: list[float], v_odo: float | None) -> None:
        """Gyro-aided prediction to ``t1`` (module docstring), split at command stamps."""
        assert self.t_ns is not None
        t0 = self.t_ns
        # the held input over each sub-interval (command speed; "zero" for stillness)
        pieces: list[tuple[int, tuple[float, float]]] = []  # (end stamp, held command or zeros)
        while self._pending and self._pending[0].stamp_ns <= t1:
            c = self._pending.popleft()
            pieces.append((max(c.stamp_ns, t0), self._held_input(max(c.stamp_ns, t0))))
            self._active = c
        pieces.append((t1, self._held_input(t1)))
        eps = 1e-9
        cmds_zero = True
        if self._any_command:
            for _, u in pieces:
                if not (abs(u[0]) <= eps and abs(u[1]) <= eps):
                    cmds_zero = False
                    break
        still = self._still(t1, y, cmds_zero)
        ts, ws = self._imu_t, self._imu_w
        self.stats.n_gyro_steps += 1
        whole = integrate_rate_seq(ts, ws, t0, t1)
        self._read_stop(t1, y, cmds_zero, whole)
        if still:
            self.stats.n_still_steps += 1
            self._predict_density(t1, _ZERO_U)
            return
        for end, u_cmd in pieces:
            a = self.t_ns
            if end <= a:
                continue
            dt = (end - a) * 1e-9
            v = u_cmd[0] if v_odo is None else v_odo
            # the one piece of an interval without a command stamp: its integral is done
            turn = whole if (a == t0 and end == t1) else integrate_rate_seq(ts, ws, a, end)
            w = turn / dt - self.gyro_bias
            self._predict_density(end, (v, w))

    def _held_input(self, t_end: int) -> tuple[float, float]:
        """The command held over the stretch ending at ``t_end`` (zeros once it expired).

        A command that expires inside the stretch counts as held for all of it:
        for the gyro path only its v (command speed) and stillness depend on it.
        """
        assert self.t_ns is not None
        if self._active is None or self._active.stamp_ns + self.timeout_ns <= self.t_ns:
            return _ZERO_U
        return self._active.u

    def _read_stop(self, t1: int, y: list[float], cmds_zero: bool, gyro: float) -> None:
        """Accumulate a zero-command stretch; at its end (or every ``stop_window_s``) read the bias.

        ``gyro`` is the raw ∫ω (rad) over ``[t_ns, t1]``, ``y`` the odometry pose at ``t1``.
        """
        assert self.t_ns is not None and self._y_prev is not None
        if not cmds_zero:
            if self._stop is not None:
                self._flush_stop(self._stop)
            self._stop = None
            return
        st = self._stop
        if st is None:
            st = self._stop = _Stop(self.t_ns, self._y_prev[2])
        d = _relative_pose_f(self._y_prev, y)
        st.gyro += gyro
        st.turn += abs(d[2])
        st.dist += math.hypot(d[0], d[1])
        st.t1_ns, st.theta1 = t1, y[2]
        if t1 - st.t0_ns >= self.stop_window_ns:
            self._flush_stop(st)
            self._stop = None  # the next interval opens the next window

    def _flush_stop(self, st: _Stop) -> None:
        """One bias reading from a stop: (∫ω_gyro − Δθ_odometry) / T (module docstring)."""
        c = self.config
        T = (st.t1_ns - st.t0_ns) * 1e-9
        if c.stop_min_s > T:
            return  # a command passing through zero: quantisation would swamp the reading
        if st.turn > c.stop_max_turn_rad or st.dist > c.stop_max_dist_m:
            self.stats.n_stops_rejected += 1  # coasting or pushed: not a stop
            return
        z = (st.gyro - _wrap_f(st.theta1 - st.theta0)) / T
        odo_var = (
            c.stop_heading_sigma_rad**2
            + (c.stop_turn_scale_sigma * st.turn) ** 2
            + (c.stop_curvature_sigma_radpm * st.dist) ** 2
        )
        r = c.gyro_noise_density**2 / T + odo_var / T**2
        self._update_bias(st.t1_ns, z, r)

    def _update_bias(self, t1: int, z: float, r: float) -> None:
        """Scalar KF of the gyro bias: random-walk growth since the last reading, gate, update.

        ``z`` is a bias reading (rad/s) of variance ``r``; one beyond ``stop_gate_sigma`` of
        the prediction is dropped (the robot was handled, or slipped, during the stop).
        """
        c = self.config
        var = self.gyro_bias_var
        if self._bias_t_ns is not None:
            var += c.gyro_bias_walk**2 * (t1 - self._bias_t_ns) * 1e-9
        self._bias_t_ns = t1
        self.gyro_bias_var = var
        if (z - self.gyro_bias) ** 2 > c.stop_gate_sigma**2 * (var + r):
            self.stats.n_stops_rejected += 1
            return
        self.gyro_bias, self.gyro_bias_var = bias_update(self.gyro_bias, var, z, r)
        self.stats.n_bias_updates += 1

    def _predict_density(self, t_end: int, u: tuple[float, float]) -> None:
        """Eq. 6–7 with the input covariance ``Q_gyro/Δt`` (a density, module docstring)."""
        assert self.t_ns is not None
        dt = (t_end - self.t_ns) * 1e-9
        if dt > 0:
            Q = [q / dt for q in self._q_gyro]
            self._x, self._P = predict_flat(self._x, self._P, u[0], u[1], dt, Q)
            self.stats.n_predictions += 1
        self.t_ns = t_end

    def _drop_stale_commands(self) -> None:
        """Commands queued before the first odometry: keep only the latest as the held one."""
        assert self.t_ns is not None
        while self._pending and self._pending[0].stamp_ns <= self.t_ns:
            self._active = self._pending.popleft()

    def _advance_commands_only(self, t1: int) -> None:
        while self._pending and self._pending[0].stamp_ns <= t1:
            self._active = self._pending.popleft()

    def _advance(self, t1: int) -> None:
        assert self.t_ns is not None
        while self._pending and self._pending[0].stamp_ns <= t1:
            c = self._pending.popleft()
            self._predict_held(max(c.stamp_ns, self.t_ns))
            self._active = c
        self._predict_held(t1)

    def _predict(self, t_end: int, u: tuple[float, float]) -> None:
        assert self.t_ns is not None
        dt = (t_end - self.t_ns) * 1e-9
        if dt > 0:
            self._x, self._P = predict_flat(self._x, self._P, u[0], u[1], dt, self._q)
            self.stats.n_predictions += 1
        self.t_ns = t_end

    def _predict_held(self, t_end: int) -> None:
        """Predict from the filter time to ``t_end`` with the held input (see module doc)."""
        assert self.t_ns is not None
        if t_end <= self.t_ns:
            return
        if not self._any_command:
            if not self._warned_fallback:
                log.warning("no /cmd_vel received: using the odometry twist as the EKF input")
                self._warned_fallback = True
            self.stats.n_twist_fallback += 1
            self._predict(t_end, self._twist)
            return
        if self._active is None:
            self._predict(t_end, _ZERO_U)
            return
        expiry = self._active.stamp_ns + self.timeout_ns
        if expiry <= self.t_ns:
            self._predict(t_end, _ZERO_U)
        elif expiry < t_end:
            self._predict(expiry, self._active.u)
            self._predict(t_end, _ZERO_U)
        else:
            self._predict(t_end, self._active.u)


@dataclass(frozen=True)
class EkfRun:
    """Full-rate EKF output: one posterior per odometry message."""

    stamps_ns: IntArray  # (M,)
    poses: FloatArray  # (M, 3) x̂ in odom
    covariances: FloatArray  # (M, 3, 3) P
    stats: EkfStats


def run_ekf(
    config: EkfConfig,
    odom_stamps_ns: npt.ArrayLike,
    odom_poses: npt.ArrayLike,
    cmd_stamps_ns: npt.ArrayLike | None = None,
    cmd_inputs: npt.ArrayLike | None = None,
    odom_twists: npt.ArrayLike | None = None,
    imu_stamps_ns: npt.ArrayLike | None = None,
    imu_yaw_rates: npt.ArrayLike | None = None,
) -> EkfRun:
    """Run the filter over arrays (stamps in ns, poses (M,3), commands (K,2) = (v, ω)).

    A command or gyro sample (yaw rate, rad/s) stamped at or before an odometry
    stamp is applied before that odometry update. Stamps must increase
    strictly on each stream.
    """
    ts = np.asarray(odom_stamps_ns, dtype=np.int64)
    ys = np.asarray(odom_poses, dtype=float).reshape(-1, 3)
    if len(ts) != len(ys):
        raise InputError(f"odometry: {len(ts)} stamps but {len(ys)} poses")
    if not np.all(np.isfinite(ys)):
        raise InputError("odometry: poses contain NaN or inf")
    if np.any(np.diff(ts) <= 0):
        raise InputError("odometry: stamps must increase strictly")
    cs = np.zeros(0, np.int64) if cmd_stamps_ns is None else np.asarray(cmd_stamps_ns, np.int64)
    us = np.zeros((0, 2)) if cmd_inputs is None else np.asarray(cmd_inputs, float).reshape(-1, 2)
    if len(cs) != len(us):
        raise InputError(f"cmd_vel: {len(cs)} stamps but {len(us)} inputs")
    if not np.all(np.isfinite(us)):
        raise InputError("cmd_vel: inputs contain NaN or inf")
    tw = None if odom_twists is None else np.asarray(odom_twists, float).reshape(-1, 2)
    gs = np.zeros(0, np.int64) if imu_stamps_ns is None else np.asarray(imu_stamps_ns, np.int64)
    gw = np.zeros(0) if imu_yaw_rates is None else np.asarray(imu_yaw_rates, float).reshape(-1)
    if len(gs) != len(gw):
        raise InputError(f"imu: {len(gs)} stamps but {len(gw)} yaw rates")
    if not np.all(np.isfinite(gw)):
        raise InputError("imu: yaw rates contain NaN or inf")
    if np.any(np.diff(gs) <= 0):
        raise InputError("imu: stamps must increase strictly")
    ekf = Ekf(config)
    xs = np.zeros((len(ts), 3))
    Ps = np.zeros((len(ts), 3, 3))
    j = k = 0
    for i, t in enumerate(ts):
        while j < len(cs) and cs[j] <= t:
            ekf.add_command(int(cs[j]), float(us[j, 0]), float(us[j, 1]))
            j += 1
        while k < len(gs) and gs[k] <= t:
            ekf.add_imu(int(gs[k]), float(gw[k]))
            k += 1
        xs[i], Ps[i] = ekf.add_odometry(int(t), ys[i], None if tw is None else tw[i])
    return EkfRun(ts, xs, Ps, ekf.stats)
