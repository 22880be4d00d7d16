"""The window graph's problem of a growing drive, snapshot incrementally.

``core.window.problem_of_run`` builds the problem of everything received from
scratch: every face dot is anchored to its keyframe again at every call, so a
live snapshot would grow with the drive. :class:`ProblemSnapshots` keeps what
it built and, per snapshot, anchors only the face points received since the
previous one (and appends only the new keyframes): the problem's arrays are
append-only views (``core.buffers.Rows``), safe to hand to another thread.

Why an anchored dot never changes: the estimator hands a scan to the tracker
only once odometry up to the scan's end was processed (so its dots lie within
the EKF states), and a later keyframe is always stamped after them, so a dot's
keyframe, its EKF bracket and that keyframe's EKF pose are final when it is
anchored (docs/design.md, Frame dots).
"""

from __future__ import annotations

import numpy as np

from wsr_gtsam.core.buffers import Rows
from wsr_gtsam.core.estimator import Estimator
from wsr_gtsam.core.frames import FrameTracker
from wsr_gtsam.core.window import WindowProblem
from wsr_gtsam.core.window.problem import AnchoredDots, anchor_ray_dots
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.types import IntArray


class ProblemSnapshots:
    """``problem_of_run(estimator, tracker)`` kept up to date by appending (module doc).

    Call :meth:`take` whenever a problem is needed; it equals
    ``problem_of_run`` of the same moment (to rounding). ``n_anchored`` is how
    many dots the last call anchored (only the new ones).
    """

    def __init__(self, estimator: Estimator, tracker: FrameTracker) -> None:
        self.estimator = estimator
        self.tracker = tracker
        t = tracker.mount.translation
        self._sensor = np.array([float(t[0]), float(t[1])])
        self._height = float(t[2])
        self._key_t = Rows((), np.int64)
        self._key_p = Rows((3,))
        self._key_i = Rows((), np.int64)  # EKF index of each keyframe
        self._d = {
            name: Rows(tail, dtype)
            for name, tail, dtype in (
                ("key", (), np.int64),
                ("offset", (2,), float),
                ("origin", (2,), float),
                ("side", (), np.int8),
                ("stamps_ns", (), np.int64),
                ("lateral", (2,), float),
                ("drop", (), float),
                ("sigma", (), float),
                ("bias", (), float),
            )
        }
        self._n_faces = 0  # face points looked at (anchored, or before the first EKF state)
        self._imu_checked = 0  # gyro samples known to be strictly increasing
        self.n_anchored = 0

    def take(self) -> WindowProblem:
        """The problem of everything received so far (``EstimationError``: not enough yet)."""
        est = self.estimator
        kfs = est.keyframes
        if len(kfs) < 2:
            raise EstimationError(f"window graph: need ≥ 2 keyframes, the estimator has {len(kfs)}")
        for kf in kfs[len(self._key_t) :]:
            self._key_t.append(kf.stamp_ns)
            self._key_p.append(kf.ekf)
            self._key_i.append(kf.ekf_index)
        self._anchor_new()
        if not len(self._d["key"]):
            raise EstimationError("window graph: no frame dots (no scan saw the frame's face)")
        odo = est.odometry()
        imu_t, imu_w = est.imu_samples()
        if len(imu_t) >= 2:
            imu_t, imu_w = self._increasing(imu_t, imu_w)
        has_imu = len(imu_t) >= 2
        d = {name: rows.view() for name, rows in self._d.items()}
        return WindowProblem(
            key_stamps_ns=self._key_t.view(),
            key_poses=self._key_p.view(),
            odom_stamps_ns=odo.stamps_ns,
            odom_poses=odo.poses,
            dots=AnchoredDots(**d),
            imu_stamps_ns=imu_t if has_imu else None,
            imu_yaw_rate=imu_w if has_imu else None,
        )

    def _anchor_new(self) -> None:
        """Anchor the face points received since the last call (``anchor_ray_dots``)."""
        self.n_anchored = 0
        ekf = self.estimator.ekf_states()
        fa = self.tracker.face_arrays()
        st = fa.stamps_ns
        i0 = self._n_faces
        if len(ekf.stamps_ns) < 2 or i0 >= len(st):
            return
        tail = st[i0:]
        after = np.flatnonzero(tail > ekf.stamps_ns[-1])  # not yet within the EKF states
        i1 = i0 + (int(after[0]) if len(after) else len(tail))
        self._n_faces = i1
        idx = i0 + np.flatnonzero(st[i0:i1] >= ekf.stamps_ns[0])
        if not len(idx):
            return
        ts = st[idx]
        ks = self._key_t.view()
        key = np.clip(np.searchsorted(ks, ts, side="right") - 1, 0, len(ks) - 1)
        k_lo, k_hi = int(key.min()), int(key.max())
        # the EKF states from the first keyframe used to the last new dot: all the
        # anchoring reads (its result does not depend on states outside them)
        e_lo = min(
            int(self._key_i[k_lo]),
            int(np.searchsorted(ekf.stamps_ns, ts.min(), side="right")) - 1,
        )
        e_hi = int(np.searchsorted(ekf.stamps_ns, ts.max(), side="left")) + 1
        e_hi = max(min(e_hi, len(ekf.stamps_ns)), e_lo + 2)
        e_lo = max(min(e_lo, e_hi - 2), 0)
        xyz = fa.xyz[idx]
        dots = anchor_ray_dots(
            ts, xyz[:, :2], fa.side[idx], self._sensor,
            ekf.stamps_ns[e_lo:e_hi], ekf.poses[e_lo:e_hi], ks[k_lo : k_hi + 1],
            drop_m=self._height - xyz[:, 2],
            sigma_m=None if fa.sigma_m is None else fa.sigma_m[idx],
            bias_m=None if fa.bias_m is None else fa.bias_m[idx],
        )  # fmt: skip
        self._d["key"].extend(dots.key + k_lo)
        for name in ("offset", "origin", "side", "stamps_ns", "lateral", "drop"):
            self._d[name].extend(getattr(dots, name))
        n = len(idx)
        self._d["sigma"].extend(dots.sigma if dots.sigma is not None else np.full(n, np.nan))
        self._d["bias"].extend(dots.bias if dots.bias is not None else np.zeros(n))
        self.n_anchored = n

    def _increasing(self, t: IntArray, w: np.ndarray) -> tuple[IntArray, np.ndarray]:
        """The gyro samples with repeated stamps dropped (as ``problem_from_estimator``)."""
        if np.all(np.diff(t[max(self._imu_checked - 1, 0) :]) > 0):
            self._imu_checked = len(t)
            return t, w
        keep = np.concatenate([[True], np.diff(t) > 0])
        return t[keep], w[keep]
