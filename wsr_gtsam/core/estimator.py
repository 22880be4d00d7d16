"""The one incremental estimator: time-ordered records in, ``Estimate`` out.

Per odometry message: EKF step (eq. 6–13) → keyframe? → between edge (eq. 19 or
the odometry error model) → loop detector (Algorithm 1) → loop factor →
iSAM2 update with just the new factors. Batch mode is this same estimator over
a whole log followed by ``finish()`` (LM from the EKF estimates, or the plain
solver); there is no second pipeline.

Bad input, and what happens (never a silent wrong answer):

* NaN/inf in any numeric field of a Command/Odometry/Imu/TruePose (or in a
  Scan's angle/time fields; NaN *ranges* are ordinary invalid returns):
  ``InputError`` naming the topic and the stamp.
* A stamp that is not an integer: ``InputError``.
* A stamp going backwards on a topic (odometry: not strictly after the last):
  the message is dropped, with a logged warning and a count in
  ``stats["dropped_<topic>"]``.
* Physically impossible motion — a twist, command or gyro rate, or the pose step
  from the last accepted odometry over Δt, beyond ``input.max_speed_mps`` or
  ``input.max_yaw_rate_radps``: the message is dropped, with a logged warning and
  a count in ``stats["rejected_<topic>"]``; more than
  ``input.max_rejected_in_a_row`` odometry messages in a row: ``InputError``.
* A gap between odometry messages over ``ekf.max_gap_s``: the EKF restarts at
  the odometry pose instead of predicting over the gap (see ``ekf.py``);
  counted in ``stats["ekf_gap_resets"]``.
* No motion: one keyframe, a valid single-pose estimate.
* No odometry at all: ``EstimationError`` from ``estimate()``/``finish()``.
* Headings are wrapped everywhere and compared as wrapped differences, so any
  number of turns is fine.

Scans are buffered until the EKF has a state at or after the scan's last ray,
then handed to the handler set with ``set_scan_handler`` (kept buffered while
there is none). IMU samples are kept (``imu``, for the window graph) and fed to
the EKF, which uses their yaw rate when ``ekf.yaw_rate_source = "gyro"``.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from math import isfinite
from typing import Any

import numpy as np

from wsr_gtsam.config.schema import Config, as_array
from wsr_gtsam.core.buffers import Rows
from wsr_gtsam.core.ekf import Ekf
from wsr_gtsam.core.estimate import Estimate
from wsr_gtsam.core.graph import (
    BetweenEdge,
    LoopEdge,
    PoseGraph,
    eq19_covariance,
    odometry_model_covariance,
    pose_values,
    to_gtsam,
)
from wsr_gtsam.core.keyframes import Keyframe, KeyframeSelector
from wsr_gtsam.core.loops import LoopDetector
from wsr_gtsam.core.model import relative_pose
from wsr_gtsam.core.plain import solve_plain
from wsr_gtsam.core.solvers import IncrementalSolver, Solution, solve_lm
from wsr_gtsam.errors import ConfigError, EstimationError, InputError
from wsr_gtsam.records import Command, Imu, Mount, Odometry, Record, Scan, TruePose
from wsr_gtsam.types import FloatArray, IntArray

log = logging.getLogger(__name__)

ScanHandler = Callable[[Scan], None]


@dataclass(frozen=True)
class EkfStates:
    """Full-rate EKF posteriors, one per accepted odometry message."""

    stamps_ns: IntArray  # (M,)
    poses: FloatArray  # (M, 3) odom
    covariances: FloatArray  # (M, 3, 3)


@dataclass(frozen=True)
class OdometryTrack:
    """Raw odometry at full rate (the accepted messages, same indexing as ``EkfStates``)."""

    stamps_ns: IntArray  # (M,)
    poses: FloatArray  # (M, 3) odom
    twists: FloatArray  # (M, 2) (v m/s, ω rad/s)


def _finite(topic: str, stamp: int, **fields: float) -> None:
    for name, v in fields.items():
        if not math.isfinite(v):
            raise InputError(f"{topic} message at stamp {stamp} ns: {name} is {v}")


class Estimator:
    """One incremental estimator for live and batch use (see module docstring)."""

    def __init__(self, config: Config, mount: Mount | None = None) -> None:
        self.config = config
        self.mount = mount
        self.ekf = Ekf(config.ekf)
        self.selector = KeyframeSelector(config.keyframes)
        self.detector = LoopDetector(config.loops, config.adjust)
        self.graph = PoseGraph(prior_cov=as_array(config.adjust.K))
        self.solver = IncrementalSolver(qr=config.adjust.isam2_qr)
        self.keyframes: list[Keyframe] = []
        self.imu: list[Imu] = []
        self.truth: list[TruePose] = []
        self._S = as_array(config.adjust.S)
        self._r = np.array(config.adjust.r, dtype=float)
        # full-rate streams as append-only arrays: snapshots cost O(1) (core.buffers)
        self._t = Rows((), np.int64)
        self._x = Rows((3,))
        self._P = Rows((3, 3))
        self._y = Rows((3,))
        self._tw = Rows((2,))
        self._imu_t = Rows((), np.int64)
        self._imu_w = Rows(())
        self._last_stamp: dict[str, int] = {}
        self._dropped: dict[str, int] = {}
        self._rejected: dict[str, int] = {}  # physically impossible messages (input limits)
        self._last_odom: Odometry | None = None
        self._in_a_row = 0
        self._counts = {"cmd_vel": 0, "odom": 0, "imu": 0, "scan": 0, "ground_truth": 0}
        self._scans: deque[Scan] = deque()
        self._handler: ScanHandler | None = None
        self._last_odom_t: int | None = None  # stamp of the newest EKF state
        self._max_yaw_rate = config.input.max_yaw_rate_radps
        self._imu_speed_ok = abs(0.0) <= config.input.max_speed_mps  # a gyro has no speed
        self._by_type: dict[type, Callable[[Any], None]] = {
            Odometry: self._add_odom_record,
            Command: self._add_command_record,
            Imu: self._add_imu_record,
            Scan: self._add_scan_record,
            TruePose: self._add_truth_record,
        }

    # ------------------------------------------------------------------ input

    def add(self, record: Record) -> None:
        """Consume one time-ordered record (Command, Odometry, Imu, Scan, TruePose)."""
        handle = self._by_type.get(type(record))
        if handle is None:
            handle = self._handler_of(record)
        handle(record)

    def _handler_of(self, record: Record) -> Callable[[Any], None]:
        """The handler of a record whose type is a subclass of a record type."""
        for cls, handle in self._by_type.items():
            if isinstance(record, cls):
                return handle
        raise InputError(f"unsupported record type {type(record).__name__}")

    # One handler per record type. Each checks the fields in one expression and only on
    # a failure goes through ``_finite``, which names the first bad field; this runs once
    # per message, the inner loop of a batch run.

    def _add_odom_record(self, o: Odometry) -> None:
        topic = self.config.topics.odom
        stamp = o.stamp_ns
        if type(stamp) is not int:
            stamp = self._stamp(topic, stamp)
        if not (
            isfinite(o.x) and isfinite(o.y) and isfinite(o.theta)
            and isfinite(o.v) and isfinite(o.omega)
        ):  # fmt: skip
            _finite(topic, stamp, x=o.x, y=o.y, theta=o.theta)
            _finite(topic, stamp, v=o.v, omega=o.omega)
        if self._possible_odometry(topic, stamp, o) and self._accept(
            "odom", topic, stamp, strict=True
        ):
            self._last_odom = o
            self._add_odometry(stamp, o)

    def _add_command_record(self, c: Command) -> None:
        topic = self.config.topics.cmd_vel
        stamp = c.stamp_ns
        if type(stamp) is not int:
            stamp = self._stamp(topic, stamp)
        v, w = c.v, c.omega
        if not (isfinite(v) and isfinite(w)):
            _finite(topic, stamp, v=v, omega=w)
        if self._possible("cmd_vel", topic, stamp, v, w) and (
            self._accept("cmd_vel", topic, stamp, strict=False)
        ):
            self.ekf.add_command(stamp, v, w)

    def _add_imu_record(self, r: Imu) -> None:
        topic = self.config.topics.imu
        stamp = r.stamp_ns
        if type(stamp) is not int:
            stamp = self._stamp(topic, stamp)
        g, a = r.gyro, r.accel
        wz = g[2]
        if not (
            isfinite(g[0]) and isfinite(g[1]) and isfinite(wz)
            and isfinite(a[0]) and isfinite(a[1]) and isfinite(a[2])
        ):  # fmt: skip
            _finite(topic, stamp, gyro_x=g[0], gyro_y=g[1], gyro_z=wz)
            _finite(topic, stamp, accel_x=a[0], accel_y=a[1], accel_z=a[2])
        last = self._last_stamp.get("imu")
        usual = last is not None and stamp >= last and self._imu_speed_ok
        if usual and abs(wz) <= self._max_yaw_rate:
            # what _possible and _accept decide for an in-order sample, without their calls
            self._last_stamp["imu"] = stamp
            self._counts["imu"] += 1
        elif not (
            self._possible("imu", topic, stamp, 0.0, wz)
            and self._accept("imu", topic, stamp, strict=False)
        ):
            return
        self.imu.append(r)
        self._imu_t.append(stamp)
        self._imu_w.append(wz)
        self.ekf.add_imu(stamp, wz)  # gyro-aided EKF (default preset)

    def _add_scan_record(self, r: Scan) -> None:
        topic = self.config.topics.scan
        stamp = r.stamp_ns
        if type(stamp) is not int:
            stamp = self._stamp(topic, stamp)
        if not (
            isfinite(r.angle_min) and isfinite(r.angle_increment) and isfinite(r.time_increment)
        ):
            _finite(topic, stamp, angle_min=r.angle_min)
            _finite(topic, stamp, angle_increment=r.angle_increment)
            _finite(topic, stamp, time_increment=r.time_increment)
        if self._accept("scan", topic, stamp, strict=False):
            self._scans.append(r)
            self._flush_scans()

    def _add_truth_record(self, r: TruePose) -> None:
        topic = self.config.topics.ground_truth
        stamp = r.stamp_ns
        if type(stamp) is not int:
            stamp = self._stamp(topic, stamp)
        if not (isfinite(r.x) and isfinite(r.y) and isfinite(r.theta)):
            _finite(topic, stamp, x=r.x, y=r.y, theta=r.theta)
        if self._accept("ground_truth", topic, stamp, strict=True):
            self.truth.append(r)

    def set_scan_handler(self, handler: ScanHandler | None) -> None:
        """Scans go to ``handler(scan)`` once the EKF covers them; buffered ones flush now."""
        self._handler = handler
        self._flush_scans()

    @property
    def pending_scans(self) -> int:
        return len(self._scans)

    def rebuild_solver(self, solver: IncrementalSolver) -> None:
        """Continue on a fresh ``solver`` after the current one failed (e.g. an iSAM2 update).

        The whole pose graph is re-solved by batch LM and ``solver`` started from
        that solution.
        Raises ``EstimationError`` when the fresh solver cannot take the graph either.
        """
        sol = solve_lm(self.graph, covariances=False)
        g, _ = to_gtsam(self.graph)
        solver.add_factors(g, pose_values(sol.poses))
        solver.n = self.graph.n
        try:
            solver.update()
        except Exception as again:
            k = len(self.keyframes) - 1
            raise EstimationError(
                f"iSAM2 could not be rebuilt after a failure at keyframe {k}: {again}"
            ) from None
        self.solver = solver

    def _stamp(self, topic: str, stamp: object) -> int:
        if isinstance(stamp, bool) or not isinstance(stamp, int | np.integer):
            raise InputError(f"{topic} message: stamp {stamp!r} is not integer nanoseconds")
        return int(stamp)

    def _possible(self, key: str, topic: str, stamp: int, v: float, omega: float) -> bool:
        """Speed and yaw rate within ``input`` limits; else the message is dropped, counted."""
        lim = self.config.input
        if abs(v) <= lim.max_speed_mps and abs(omega) <= lim.max_yaw_rate_radps:
            return True
        self._reject(key, topic, stamp, f"v {v:.6g} m/s, ω {omega:.6g} rad/s")
        return False

    def _possible_odometry(self, topic: str, stamp: int, o: Odometry) -> bool:
        """The twist and the pose step from the last accepted odometry within the limits."""
        lim = self.config.input
        if not self._possible("odom", topic, stamp, o.v, o.omega):
            return self._rejected_in_a_row(topic, stamp)
        last = self._last_odom
        if last is None or stamp <= last.stamp_ns:
            return True  # the first, or a stamp _accept drops
        dt = (stamp - last.stamp_ns) * 1e-9
        speed = math.hypot(o.x - last.x, o.y - last.y) / dt
        turn = abs(math.remainder(o.theta - last.theta, 2 * math.pi)) / dt
        if speed <= lim.max_speed_mps and turn <= lim.max_yaw_rate_radps:
            self._in_a_row = 0
            return True
        self._reject("odom", topic, stamp, f"pose step {speed:.6g} m/s, {turn:.6g} rad/s")
        return self._rejected_in_a_row(topic, stamp)

    def _rejected_in_a_row(self, topic: str, stamp: int) -> bool:
        self._in_a_row += 1
        if self._in_a_row > self.config.input.max_rejected_in_a_row:
            raise InputError(
                f"{topic} message at stamp {stamp} ns: {self._in_a_row} odometry messages in a"
                " row imply impossible motion (a reset or a jump of the odometry frame):"
                " cannot continue"
            )
        return False

    def _reject(self, key: str, topic: str, stamp: int, what: str) -> None:
        n = self._rejected.get(key, 0) + 1
        self._rejected[key] = n
        lim = self.config.input
        if n <= 5 or n % 1000 == 0:
            log.warning(
                "%s message at stamp %d ns: physically impossible (%s; limits %g m/s, %g rad/s):"
                " dropped (%d so far)",
                topic, stamp, what, lim.max_speed_mps, lim.max_yaw_rate_radps, n,
            )  # fmt: skip

    def _accept(self, key: str, topic: str, stamp: int, *, strict: bool) -> bool:
        last = self._last_stamp.get(key)
        if last is not None and (stamp < last or (strict and stamp == last)):
            n = self._dropped.get(key, 0) + 1
            self._dropped[key] = n
            if n <= 5 or n % 1000 == 0:
                log.warning(
                    "%s message at stamp %d ns is not after %d ns: dropped (%d so far)",
                    topic,
                    stamp,
                    last,
                    n,
                )
            return False
        self._last_stamp[key] = stamp
        self._counts[key] += 1
        return True

    # ------------------------------------------------------------------ pipeline

    def _add_odometry(self, stamp: int, o: Odometry) -> None:
        y = [o.x, o.y, o.theta]
        tw = (o.v, o.omega)
        ekf = self.ekf
        ekf.step(stamp, y, tw)
        x, P = ekf.flat_state()
        idx = len(self._t)
        self._t.append(stamp)
        self._x.append(x)
        self._P.append(P)
        self._y.append(y)
        self._tw.append(tw)
        self._last_odom_t = stamp
        if self.selector.offer(stamp, x):
            kf = Keyframe(
                len(self.keyframes), stamp, idx, np.array(y), np.array(x),
                np.array(P).reshape(3, 3),
            )  # fmt: skip
            self._add_keyframe(kf)
        if self._scans:
            self._flush_scans()

    def _add_keyframe(self, kf: Keyframe) -> None:
        adj = self.config.adjust
        self.graph.initial.append(kf.ekf)
        if kf.k == 0:
            self.graph.prior_mean = kf.ekf.copy()
            self.solver.add_prior(self.graph)
            self.detector.add(0, kf.ekf)
            self.keyframes.append(kf)
            self.solver.update()
            return
        a = self.keyframes[-1]
        if adj.between == "eq19":
            d, sigma, floored = eq19_covariance(a.ekf, kf.ekf, a.P, kf.P, adj.eigen_floor)
        else:
            d = relative_pose(a.ekf, kf.ekf)
            sigma, floored = odometry_model_covariance(d, adj), False
        edge = BetweenEdge(a.k, kf.k, d, sigma, floored)
        self.graph.between.append(edge)
        self.keyframes.append(kf)
        # no initial guess: the solver takes the current estimate of a carried forward by
        # the edge, read only if it needs one (a held-back leaf enters at its anchor's value)
        self.solver.add_between(edge)
        n_loops = len(self.detector.loops)
        self.detector.add(kf.k, kf.ekf, d, sigma)
        new_loops = self.detector.loops[n_loops:]
        for loop in new_loops:
            le = LoopEdge(loop.s, loop.e, np.array(loop.offset), self._S, adj.loop_factor)
            self.graph.loops.append(le)
            self.solver.add_loop(le)
            log.info("loop (%d, %d) closed, V = %.4f", loop.s, loop.e, loop.V)
        self.solver.update()

    def _flush_scans(self) -> None:
        now = self._last_odom_t
        if self._handler is None or now is None:
            return
        while self._scans:
            s = self._scans[0]
            end = s.stamp_ns + round(max(len(s.ranges) - 1, 0) * s.time_increment * 1e9)
            if end > now:
                break
            self._handler(self._scans.popleft())

    # ------------------------------------------------------------------ accessors

    def ekf_states(self) -> EkfStates:
        """Full-rate EKF states: stamps (M,), poses (M, 3), covariances (M, 3, 3)."""
        return EkfStates(self._t.view(), self._x.view(), self._P.view())

    def odometry(self) -> OdometryTrack:
        """Raw odometry at full rate (indexing as ``ekf_states``)."""
        return OdometryTrack(self._t.view(), self._y.view(), self._tw.view())

    def imu_samples(self) -> tuple[IntArray, FloatArray]:
        """Accepted gyro samples: stamps (ns) and yaw rates about base_link z (rad/s)."""
        return self._imu_t.view(), self._imu_w.view()

    def stats(self) -> dict[str, float | int | str]:
        """Counters: messages, drops, EKF special cases, graph size, eq. 19 floors, loops."""
        e = self.ekf.stats
        out: dict[str, float | int | str] = {f"n_{k}": v for k, v in self._counts.items()}
        out.update({f"dropped_{k}": v for k, v in self._dropped.items()})
        out.update({f"rejected_{k}": v for k, v in self._rejected.items()})
        out.update(
            ekf_twist_fallback_steps=e.n_twist_fallback,
            ekf_gap_resets=e.n_gap_resets,
            ekf_late_commands=e.n_late_commands,
            ekf_gyro_steps=e.n_gyro_steps,
            ekf_gyro_fallback_steps=e.n_gyro_fallback,
            ekf_still_steps=e.n_still_steps,
            ekf_gyro_bias_updates=e.n_bias_updates,
            ekf_gyro_stops_rejected=e.n_stops_rejected,
            ekf_gyro_bias_radps=self.ekf.gyro_bias,
            ekf_late_imu=e.n_late_imu,
            n_keyframes=len(self.keyframes),
            n_between=len(self.graph.between),
            n_eq19_floored=self.graph.n_floored,
            n_loops=len(self.graph.loops),
            n_candidates=len(self.detector.candidates),
            between_model=self.config.adjust.between,
            loop_gate=self.config.loops.gate,
            preset=self.config.preset,
        )
        return out

    # ------------------------------------------------------------------ results

    def _require_odometry(self) -> None:
        if not self.keyframes:
            raise EstimationError(
                f"no odometry received on {self.config.topics.odom}: nothing to estimate"
            )

    def _make_estimate(self, sol: Solution) -> Estimate:
        idx = [kf.ekf_index for kf in self.keyframes]
        stats = self.stats()
        stats.update(solver=sol.solver, solver_iterations=sol.iterations, solver_error=sol.error)
        return Estimate(
            stamps_ns=np.array([kf.stamp_ns for kf in self.keyframes], dtype=np.int64),
            measured=self._y.view()[np.asarray(idx, dtype=np.int64)].reshape(-1, 3),
            ekf=np.array([kf.ekf for kf in self.keyframes]).reshape(-1, 3),
            optimized=sol.poses,
            covariances=sol.covariances,
            loops=list(self.detector.loops),
            candidates=list(self.detector.candidates),
            stats=stats,
            ekf_covariances=np.array([kf.P for kf in self.keyframes]).reshape(-1, 3, 3),
            solver=sol.solver,
        )

    def estimate(self, *, covariances: bool = True) -> Estimate:
        """Current iSAM2 estimate (marginals on demand: ``covariances=False`` skips them)."""
        self._require_odometry()
        self.solver.update()
        poses = self.solver.poses()
        n = len(poses)
        covs = self.solver.marginals() if covariances else np.full((n, 3, 3), np.nan)
        err = float(self.solver.isam.getFactorsUnsafe().error(self.solver.isam.calculateEstimate()))
        return self._make_estimate(Solution(poses, covs, self.solver.n_updates, err, "isam2"))

    def finish(self, solver: str | None = None) -> Estimate:
        """Batch: flush scans, then a final pass — ``isam2`` (relinearize to convergence),
        ``lm`` (Levenberg–Marquardt from the EKF estimates) or ``plain`` (dense GN)."""
        self._require_odometry()
        self._flush_remaining_scans()
        name = solver or self.config.adjust.solver
        if name == "isam2":
            it = self.solver.converge()
            poses = self.solver.poses()
            covs = self.solver.marginals()
            isam = self.solver.isam
            err = float(isam.getFactorsUnsafe().error(isam.calculateEstimate()))
            sol = Solution(poses, covs, it, err, "isam2")
        elif name == "lm":
            sol = solve_lm(self.graph)
        elif name == "plain":
            p = solve_plain(self.graph)
            sol = Solution(p.poses, p.covariances, p.iterations, 0.5 * p.cost, "plain")
        else:
            raise ConfigError(f"adjust.solver: unknown solver {name!r}; use isam2, lm or plain")
        return self._make_estimate(sol)

    def _flush_remaining_scans(self) -> None:
        if self._handler is None:
            return
        while self._scans:
            self._handler(self._scans.popleft())
