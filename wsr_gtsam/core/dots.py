"""Frame dots: face points placed in the window plane (``odom``), anchored to keyframes.

Each face point is placed through the pose of its own ray instant, interpolated
from a full-rate pose source (stamps (M,) + poses (M, 3)). It is then stored as
a fixed offset in the frame of its keyframe (the nearest keyframe at or before
the ray instant): ``world = keyframe_pose ⊕ offset``. When the graph moves the
keyframe, the dot moves rigidly with it — the paper's Figure 11 (c).

The three stages of Figure 11 are the same code with different poses:

* (a) measured: source = odometry, keyframe poses = odometry at the keyframes;
* (b) EKF: source = EKF states, keyframe poses = EKF at the keyframes;
* (c) optimised: anchored with the EKF as in (b), placed with the optimised
  keyframe poses (``place(dots, estimate.optimized)``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from wsr_gtsam.core.geometry import compose_points, to_local
from wsr_gtsam.core.scan import FacePoints
from wsr_gtsam.errors import EstimationError, InputError
from wsr_gtsam.types import FloatArray, IntArray


@dataclass(frozen=True)
class FrameDots:
    """Frame dots anchored to keyframes. Offsets are in the keyframe's body frame (m)."""

    keyframe: IntArray  # (P,) keyframe index
    offset: FloatArray  # (P, 2) x, y in the keyframe frame
    side: npt.NDArray[np.int8]  # (P,) +1 left, −1 right of the robot
    stamps_ns: IntArray  # (P,) instant of the ray
    ray_index: IntArray  # (P,) index of the ray in its scan
    lateral_m: FloatArray  # (P,) |y| of the face in base_link: range across the scan plane

    def __len__(self) -> int:
        return len(self.keyframe)

    @classmethod
    def concatenate(cls, parts: Sequence[FrameDots]) -> FrameDots:
        """The dots of ``parts`` in order (e.g. anchored scan by scan)."""
        return FrameDots(
            keyframe=np.concatenate([d.keyframe for d in parts]),
            offset=np.concatenate([d.offset for d in parts]),
            side=np.concatenate([d.side for d in parts]),
            stamps_ns=np.concatenate([d.stamps_ns for d in parts]),
            ray_index=np.concatenate([d.ray_index for d in parts]),
            lateral_m=np.concatenate([d.lateral_m for d in parts]),
        )

    def subset(self, mask: npt.NDArray[np.bool_] | IntArray) -> FrameDots:
        """The dots selected by a boolean mask or an index array."""
        return FrameDots(
            keyframe=self.keyframe[mask],
            offset=self.offset[mask],
            side=self.side[mask],
            stamps_ns=self.stamps_ns[mask],
            ray_index=self.ray_index[mask],
            lateral_m=self.lateral_m[mask],
        )


def _check_poses(
    stamps_ns: npt.ArrayLike, poses: npt.ArrayLike, what: str
) -> tuple[IntArray, FloatArray]:
    st = np.asarray(stamps_ns, dtype=np.int64)
    ps = np.asarray(poses, dtype=np.float64)
    if st.ndim != 1 or ps.shape != (len(st), 3):
        raise InputError(
            f"{what}: expected stamps (M,) and poses (M, 3), got {st.shape} and {ps.shape}"
        )
    if len(st) == 0:
        raise EstimationError(f"{what}: no poses")
    if np.any(np.diff(st) < 0):
        i = int(np.flatnonzero(np.diff(st) < 0)[0]) + 1
        raise InputError(f"{what}: stamp {st[i]} ns goes backwards")
    if not np.all(np.isfinite(ps)):
        raise InputError(f"{what}: poses hold NaN or inf")
    return st, ps


def interpolate_poses(
    stamps_ns: npt.ArrayLike, poses: npt.ArrayLike, query_ns: npt.ArrayLike
) -> FloatArray:
    """Poses (Q, 3) at ``query_ns``: linear in x, y and in the unwrapped heading.

    Queries outside ``[stamps[0], stamps[-1]]`` are clamped to the end poses;
    callers that must not extrapolate drop them first (``anchor_dots`` does).
    """
    st, ps = _check_poses(stamps_ns, poses, "pose source")
    q = np.asarray(query_ns, dtype=np.int64)
    # Interpolate relative to the first stamp in float: ns since epoch lose precision.
    t = (st - st[0]).astype(np.float64)
    tq = (q - st[0]).astype(np.float64)
    theta = np.unwrap(ps[:, 2])
    out = np.empty((len(q), 3))
    out[:, 0] = np.interp(tq, t, ps[:, 0])
    out[:, 1] = np.interp(tq, t, ps[:, 1])
    out[:, 2] = np.angle(np.exp(1j * np.interp(tq, t, theta)))
    return out


def anchor_dots(
    faces: Sequence[FacePoints],
    source_stamps_ns: npt.ArrayLike,
    source_poses: npt.ArrayLike,
    keyframe_stamps_ns: npt.ArrayLike,
    keyframe_poses: npt.ArrayLike | None = None,
) -> FrameDots:
    """Place every face point through the pose at its ray instant; anchor it to its keyframe.

    ``keyframe_poses`` are the poses of the same source at the keyframes (default:
    interpolated from the source at the keyframe stamps). Rays outside the pose
    source's time span are dropped (never extrapolated). Raises
    ``EstimationError`` when nothing is left.
    """
    st, ps = _check_poses(source_stamps_ns, source_poses, "pose source")
    kst = np.asarray(keyframe_stamps_ns, dtype=np.int64)
    if kst.ndim != 1 or len(kst) == 0:
        raise EstimationError("no keyframes to anchor frame dots to")
    if np.any(np.diff(kst) < 0):
        raise InputError("keyframe stamps go backwards")
    kps = (
        interpolate_poses(st, ps, kst)
        if keyframe_poses is None
        else np.asarray(keyframe_poses, float)
    )
    if kps.shape != (len(kst), 3):
        raise InputError(f"keyframe poses: expected ({len(kst)}, 3), got {kps.shape}")
    if not faces or sum(len(f) for f in faces) == 0:
        raise EstimationError("no frame dots: no scan has face points")
    xy_b = np.concatenate([f.xy for f in faces])
    side = np.concatenate([f.side for f in faces])
    stamps = np.concatenate([f.stamps_ns for f in faces])
    rays = np.concatenate([f.ray_index for f in faces])
    lateral = np.abs(np.concatenate([f.y for f in faces]))
    inside = (stamps >= st[0]) & (stamps <= st[-1])
    if not np.any(inside):
        raise EstimationError(
            f"no frame dots: all {len(stamps)} face points lie outside the poses' time span "
            f"[{st[0]}, {st[-1]}] ns"
        )
    xy_b, side, stamps, rays, lateral = (a[inside] for a in (xy_b, side, stamps, rays, lateral))
    world = compose_points(interpolate_poses(st, ps, stamps), xy_b)
    k = np.searchsorted(kst, stamps, side="right") - 1
    k = np.clip(k, 0, len(kst) - 1)  # rays before the first keyframe hang on keyframe 0
    offset = to_local(kps[k], world)
    return FrameDots(
        keyframe=k.astype(np.int64),
        offset=offset,
        side=side.astype(np.int8),
        stamps_ns=stamps,
        ray_index=rays.astype(np.int64),
        lateral_m=lateral,
    )


def place(frame_dots: FrameDots, keyframe_poses: npt.ArrayLike) -> FloatArray:
    """World positions (P, 2) of the dots: ``keyframe_pose ⊕ offset``."""
    kps = np.asarray(keyframe_poses, dtype=np.float64)
    if kps.ndim != 2 or kps.shape[1] != 3:
        raise InputError(f"keyframe poses: expected (N, 3), got {kps.shape}")
    if len(frame_dots) and int(frame_dots.keyframe.max()) >= len(kps):
        raise InputError(
            f"frame dots refer to keyframe {int(frame_dots.keyframe.max())} "
            f"but only {len(kps)} keyframe poses were given"
        )
    return compose_points(kps[frame_dots.keyframe], frame_dots.offset)


def near_side_mask(frame_dots: FrameDots) -> npt.NDArray[np.bool_]:
    """Dots on the side where the frame is followed (the side with the nearer face).

    The frame the robot follows is close on one side; the opposite frame, seen
    across the window, is far on the other. Decided per keyframe by the smaller
    mean lateral distance, so laps in either direction work.
    """
    if len(frame_dots) == 0:
        return np.zeros(0, dtype=bool)
    n_k = int(frame_dots.keyframe.max()) + 1
    mean_lat: dict[int, FloatArray] = {}
    for side in (1, -1):
        on = frame_dots.side == side
        cnt = np.bincount(frame_dots.keyframe[on], minlength=n_k)
        tot = np.bincount(frame_dots.keyframe[on], weights=frame_dots.lateral_m[on], minlength=n_k)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_lat[side] = np.where(cnt > 0, tot / np.maximum(cnt, 1), np.inf)
    near = np.where(mean_lat[1] <= mean_lat[-1], 1, -1)
    return np.asarray(frame_dots.side == near[frame_dots.keyframe], dtype=bool)
