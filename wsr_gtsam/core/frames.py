"""The estimator's scan handler: face points of every scan, turned into frame dots per stage.

``FrameTracker`` is installed on the :class:`~wsr_gtsam.core.estimator.Estimator`
(``set_scan_handler``); the estimator hands it each scan once the EKF has a
state after the scan's last ray, so every ray can be placed by interpolation
(never extrapolation). ``stage_dots`` then builds the three stages of the
paper's Figure 11 from one set of face points:

* ``measured`` — anchored to and placed by the raw odometry;
* ``ekf`` — anchored to and placed by the EKF states;
* ``optimized`` — the EKF anchoring, placed by the optimised keyframes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wsr_gtsam.config.schema import ScanConfig
from wsr_gtsam.core.buffers import Rows
from wsr_gtsam.core.dots import FrameDots, anchor_dots, place
from wsr_gtsam.core.scan import (
    INVALID_REASONS,
    LEFT,
    RIGHT,
    ExtractionStats,
    FaceArrays,
    FacePoints,
    FrameTop,
    face_bias,
    face_sigma,
    frame_face_points,
    scan_points_base,
)
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.records import Mount, Scan
from wsr_gtsam.types import FloatArray, IntArray

STAGES: tuple[str, ...] = ("measured", "ekf", "optimized")


@dataclass(frozen=True)
class StageDots:
    """The frame dots of one stage: anchoring (keyframe + offset) and placed positions (odom, m)."""

    dots: FrameDots
    xy: FloatArray  # (P, 2)


class FrameTracker:
    """Extracts the frame's inner-face points from each scan (base_link, per ray instant)."""

    def __init__(self, mount: Mount, config: ScanConfig) -> None:
        self.mount = mount
        self.config = config
        self.faces: list[FacePoints] = []
        # the same points concatenated, up to scan _n_concatenated of ``faces``: a snapshot
        # (face_arrays) costs the scans since the last one
        self._n_concatenated = 0
        self._face_t = Rows((), np.int64)
        self._face_xyz = Rows((3,))
        self._face_side = Rows((), np.int8)
        self._face_sigma = Rows(())
        self._face_bias = Rows(())
        self.top = FrameTop(config)  # the frame's top height and bead, learned across scans
        self.n_scans = 0
        self.invalid: dict[str, int] = dict.fromkeys(INVALID_REASONS, 0)
        self._version = 0

    def __call__(self, scan: Scan) -> None:
        """Handle one scan (the Estimator's scan-handler signature)."""
        self.n_scans += 1
        points = scan_points_base(scan, self.mount)
        for reason, count in points.invalid.items():
            self.invalid[reason] = self.invalid.get(reason, 0) + count
        faces = frame_face_points(
            points, self.config, self.top.value, self.top.bead_offset_m, self.top.far_face_m
        )
        self.top.update(faces)
        if len(faces):
            self.faces.append(faces)
            self._version += 1

    def face_arrays(self) -> FaceArrays:
        """All face points so far, concatenated (read-only views, no copy)."""
        new = self.faces[self._n_concatenated :]
        if new:  # one concatenation per call for the scans since the last one
            self._n_concatenated = len(self.faces)
            self._face_t.extend(np.concatenate([f.stamps_ns for f in new]))
            self._face_xyz.extend(np.concatenate([f.xyz for f in new]))
            self._face_side.extend(np.concatenate([f.side for f in new]))
            self._face_sigma.extend(np.concatenate([face_sigma(f) for f in new]))
            self._face_bias.extend(np.concatenate([face_bias(f) for f in new]))
        return FaceArrays(
            self._face_t.view(), self._face_xyz.view(), self._face_side.view(),
            self._face_sigma.view(), self._face_bias.view(),
        )  # fmt: skip

    @property
    def version(self) -> int:
        """Grows with every scan that contributed face points (for cheap change checks)."""
        return self._version

    def stats(self) -> ExtractionStats:
        """Counts of scans, face points per side and invalid rays by reason."""
        n_left = sum(int(np.sum(f.side == LEFT)) for f in self.faces)
        n_right = sum(int(np.sum(f.side == RIGHT)) for f in self.faces)
        return ExtractionStats(
            n_scans=self.n_scans,
            n_scans_with_face=len(self.faces),
            n_face_points=n_left + n_right,
            n_left=n_left,
            n_right=n_right,
            invalid=dict(self.invalid),
        )

    def require_faces(self) -> None:
        """Raise ``EstimationError`` saying what is missing when no scan saw the frame."""
        if self.faces:
            return
        lo, hi = self.config.frame_band_m
        if self.n_scans == 0:
            raise EstimationError("no frame dots: the log has no scans")
        raise EstimationError(
            f"no frame dots: 0 of {self.n_scans} scans saw the frame band [{lo:g}, {hi:g}] m "
            f"(invalid rays: {sum(self.invalid.values())})"
        )

    def anchor(
        self,
        source_stamps_ns: IntArray,
        source_poses: FloatArray,
        keyframe_stamps_ns: IntArray,
        keyframe_poses: FloatArray,
    ) -> FrameDots:
        """Frame dots placed by a full-rate pose source, anchored to its keyframe poses."""
        self.require_faces()
        return anchor_dots(
            self.faces, source_stamps_ns, source_poses, keyframe_stamps_ns, keyframe_poses
        )


def stage_dots(
    tracker: FrameTracker,
    *,
    odometry_stamps_ns: IntArray,
    odometry_poses: FloatArray,
    ekf_stamps_ns: IntArray,
    ekf_poses: FloatArray,
    keyframe_stamps_ns: IntArray,
    measured: FloatArray,
    ekf: FloatArray,
    optimized: FloatArray,
) -> dict[str, StageDots]:
    """The frame dots of the three stages of Figure 11 (a), (b), (c)."""
    meas = tracker.anchor(odometry_stamps_ns, odometry_poses, keyframe_stamps_ns, measured)
    est = tracker.anchor(ekf_stamps_ns, ekf_poses, keyframe_stamps_ns, ekf)
    return {
        "measured": StageDots(meas, place(meas, measured)),
        "ekf": StageDots(est, place(est, ekf)),
        "optimized": StageDots(est, place(est, optimized)),
    }
