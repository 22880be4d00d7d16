"""Errors of an estimate against ground truth (pure math, no I/O).

Everything is in the ``odom`` frame, metres and radians, stamps in integer
nanoseconds. The estimated window is any object with the attributes of
``WindowShapeLike`` (the ``WindowShape`` of ``wsr_gtsam.core.shape``), so this
module does not depend on how the shape was fitted.

Per stage (``measured``, ``ekf``, ``optimized``) the truth error is

* ``sides_m``: signed error (estimate − truth) of every entry of the shape's
  ``sides_m``, in the same order. Sides are matched through the corners: the
  estimated corners are paired with the true corners by the cyclic shift that
  minimises their RMS distance, and edge ``i`` (corner ``i`` → ``i+1``) of the
  estimate is compared with the matched true edge. For a rectangle the true
  side belonging to ``sides_m[j]`` is the mean length of the two true edges
  matched to the estimate's shorter (``j = 0``) or longer (``j = 1``) pair.
* ``corner_rms_m``: RMS distance between matched corners.
* ``trajectory_rms_m``: RMS position error of the stage's keyframe poses
  against the true pose linearly interpolated at the keyframe stamps;
  ``heading_rms_rad`` likewise for the wrapped heading error.

When the corners cannot be matched (a different number of corners than the
truth), the side and corner errors are ``None`` and ``note`` says why: never a
number computed from a made-up correspondence.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from wsr_gtsam.core.geometry import wrap_angle
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.types import FloatArray

STAGES: tuple[str, str, str] = ("measured", "ekf", "optimized")
"""The three stages of the paper's Figure 11: (a) measurement, (b) EKF, (c) loop closure."""


@runtime_checkable
class WindowShapeLike(Protocol):
    """What the metrics, result files and figures read of a fitted window (odom, m, rad)."""

    # read-only members, so frozen dataclasses satisfy the protocol
    @property
    def kind(self) -> str: ...

    @property
    def corners(self) -> FloatArray: ...  # (M, 2) counter-clockwise

    @property
    def sides_m(self) -> FloatArray: ...  # rectangle: (2,) shorter first; polygon: (M,)

    @property
    def center(self) -> FloatArray: ...  # (2,)

    @property
    def heading_rad(self) -> float: ...

    @property
    def rms_m(self) -> float: ...

    @property
    def edge_rms_m(self) -> FloatArray: ...  # (M,)

    @property
    def sides_std_m(self) -> FloatArray: ...

    @property
    def corners_std_m(self) -> FloatArray: ...  # (M, 2)

    @property
    def n_dots(self) -> int: ...

    @property
    def uncertainty_method(self) -> str: ...

    @property
    def heading_std_rad(self) -> float: ...  # σ of heading_rad; NaN when not estimated


@dataclass(frozen=True)
class StageError:
    """Errors of one stage against the truth (m, rad); ``None`` where not computable."""

    sides_m: tuple[float, ...] | None
    corner_rms_m: float | None
    trajectory_rms_m: float | None
    heading_rms_rad: float | None = None
    note: str = ""


def signed_area(corners: npt.ArrayLike) -> float:
    """Shoelace area of a polygon (m²): positive when counter-clockwise."""
    c = _as_corners(corners, "corners")
    x, y = c[:, 0], c[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def edge_lengths(corners: npt.ArrayLike) -> FloatArray:
    """Length (m) of edge ``i`` = corner ``i`` → ``i+1`` of a closed polygon."""
    c = _as_corners(corners, "corners")
    return np.asarray(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1), dtype=float)


def _as_corners(corners: npt.ArrayLike, name: str) -> FloatArray:
    c = np.asarray(corners, dtype=float)
    if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 3:
        raise EstimationError(f"{name}: expected (M ≥ 3, 2) corners, got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        raise EstimationError(f"{name}: corners must be finite")
    return c


def match_corners(estimated: npt.ArrayLike, truth: npt.ArrayLike) -> tuple[int, float]:
    """Cyclic shift ``k`` pairing estimated corner ``i`` with true corner ``(i+k) % M``.

    Both polygons are taken counter-clockwise (a clockwise truth is reversed by
    the caller, see ``corner_errors``). Returns ``(k, rms_m)``; raises
    ``EstimationError`` when the corner counts differ.
    """
    e = _as_corners(estimated, "estimated corners")
    t = _as_corners(truth, "true corners")
    if len(e) != len(t):
        raise EstimationError(f"estimated window has {len(e)} corners, the truth has {len(t)}")
    rms = [
        float(np.sqrt(np.mean(np.sum((e - np.roll(t, -k, axis=0)) ** 2, axis=1))))
        for k in range(len(t))
    ]
    k = int(np.argmin(rms))
    return k, rms[k]


def counter_clockwise(c: FloatArray) -> FloatArray:
    """Corners ``c`` (M, 2) in counter-clockwise order (reversed if clockwise)."""
    return c if signed_area(c) > 0 else c[::-1].copy()


def corner_errors(
    shape: WindowShapeLike, truth_corners: npt.ArrayLike
) -> tuple[tuple[float, ...], float]:
    """Signed side errors (in ``shape.sides_m`` order) and corner RMS (m) of one shape."""
    est = counter_clockwise(_as_corners(shape.corners, "estimated corners"))
    truth = counter_clockwise(_as_corners(truth_corners, "true corners"))
    k, rms = match_corners(est, truth)
    matched = np.roll(truth, -k, axis=0)
    true_edges = edge_lengths(matched)
    sides = np.asarray(shape.sides_m, dtype=float).ravel()
    if shape.kind == "rectangle":
        if len(est) != 4 or len(sides) != 2:
            raise EstimationError(
                f"a rectangle needs 4 corners and 2 sides, got {len(est)} and {len(sides)}"
            )
        est_edges = edge_lengths(est)
        # which opposite-edge pair of the estimate is the shorter one (sides_m[0])
        short = (0, 2) if est_edges[0] + est_edges[2] <= est_edges[1] + est_edges[3] else (1, 3)
        long_ = (1, 3) if short == (0, 2) else (0, 2)
        truth_sides = np.array([true_edges[list(short)].mean(), true_edges[list(long_)].mean()])
    else:
        if len(sides) != len(est):
            raise EstimationError(
                f"a polygon needs one side per corner, got {len(sides)} sides, {len(est)} corners"
            )
        # sides_m[i] is edge i of the shape's own corner order; if we reversed the
        # corners to make them counter-clockwise the edge order reverses too
        truth_sides = (
            true_edges if signed_area(shape.corners) > 0 else np.roll(true_edges[::-1], -1)
        )
    return tuple(float(v) for v in sides - truth_sides), rms


def interpolate_poses(
    stamps_ns: npt.ArrayLike, truth_stamps_ns: npt.ArrayLike, truth_poses: npt.ArrayLike
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """True poses (x, y, θ) linearly interpolated at ``stamps_ns``, and which stamps were inside.

    θ is interpolated on the unwrapped heading and wrapped again. Stamps outside
    the truth's time span are not extrapolated: their rows are NaN and their
    mask entry is False.
    """
    t = np.asarray(stamps_ns, dtype=np.int64)
    tt = np.asarray(truth_stamps_ns, dtype=np.int64)
    tp = np.asarray(truth_poses, dtype=float)
    if tp.ndim != 2 or tp.shape[1] != 3 or len(tp) != len(tt):
        raise EstimationError(f"true poses: expected ({len(tt)}, 3), got shape {tp.shape}")
    if len(tt) < 2:
        raise EstimationError(f"true poses: need at least 2 to interpolate, got {len(tt)}")
    if np.any(np.diff(tt) <= 0):
        raise EstimationError("true poses: stamps must be strictly increasing")
    # interpolate in float seconds relative to the first true stamp: int64 ns do
    # not fit a float64 mantissa exactly at epoch scale, offsets do
    x0 = tt[0]
    q = (t - x0).astype(float)
    qt = (tt - x0).astype(float)
    inside = (t >= tt[0]) & (t <= tt[-1])
    out = np.full((len(t), 3), np.nan)
    theta = np.unwrap(tp[:, 2])
    out[inside, 0] = np.interp(q[inside], qt, tp[:, 0])
    out[inside, 1] = np.interp(q[inside], qt, tp[:, 1])
    out[inside, 2] = wrap_angle(np.interp(q[inside], qt, theta))
    return out, inside


def trajectory_errors(
    stamps_ns: npt.ArrayLike,
    poses: npt.ArrayLike,
    truth_stamps_ns: npt.ArrayLike,
    truth_poses: npt.ArrayLike,
) -> tuple[float, float]:
    """RMS position error (m) and RMS wrapped heading error (rad) of keyframe poses."""
    p = np.asarray(poses, dtype=float)
    s = np.asarray(stamps_ns, dtype=np.int64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) != len(s):
        raise EstimationError(f"poses: expected ({len(s)}, 3), got shape {p.shape}")
    ref, inside = interpolate_poses(s, truth_stamps_ns, truth_poses)
    if not np.any(inside):
        raise EstimationError("no keyframe stamp lies within the time span of the true poses")
    d = p[inside] - ref[inside]
    pos = float(np.sqrt(np.mean(d[:, 0] ** 2 + d[:, 1] ** 2)))
    head = float(np.sqrt(np.mean(wrap_angle(d[:, 2]) ** 2)))
    return pos, head


def stage_error(
    shape: WindowShapeLike | None,
    truth_corners: npt.ArrayLike | None,
    stamps_ns: npt.ArrayLike | None = None,
    poses: npt.ArrayLike | None = None,
    truth_stamps_ns: npt.ArrayLike | None = None,
    truth_poses: npt.ArrayLike | None = None,
) -> StageError:
    """Truth error of one stage; parts without the data they need are ``None`` with a note."""
    notes: list[str] = []
    sides: tuple[float, ...] | None = None
    crms: float | None = None
    if shape is None:
        notes.append("no window shape for this stage")
    elif truth_corners is None:
        notes.append("no true window")
    else:
        try:
            sides, crms = corner_errors(shape, truth_corners)
        except EstimationError as exc:
            notes.append(str(exc))
    trms: float | None = None
    hrms: float | None = None
    if stamps_ns is None or poses is None or truth_stamps_ns is None or truth_poses is None:
        notes.append("no true trajectory")
    else:
        try:
            trms, hrms = trajectory_errors(stamps_ns, poses, truth_stamps_ns, truth_poses)
        except EstimationError as exc:
            notes.append(str(exc))
    return StageError(sides, crms, trms, hrms, "; ".join(notes))


def truth_error(
    shapes_by_stage: Mapping[str, WindowShapeLike | None],
    truth_corners: npt.ArrayLike | None,
    stamps_ns: npt.ArrayLike,
    poses_by_stage: Mapping[str, npt.ArrayLike],
    truth_stamps_ns: npt.ArrayLike | None = None,
    truth_poses: npt.ArrayLike | None = None,
    stages: Sequence[str] = STAGES,
) -> dict[str, StageError]:
    """``StageError`` of every stage in ``stages`` (missing shapes/poses give ``None`` parts)."""
    return {
        st: stage_error(
            shapes_by_stage.get(st),
            truth_corners,
            stamps_ns,
            poses_by_stage.get(st),
            truth_stamps_ns,
            truth_poses,
        )
        for st in stages
    }


def outline_residuals(
    points: npt.ArrayLike, corners: npt.ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Where each point lies along a closed outline, and how far off it (m).

    Returns ``(s, d)``: ``s`` the arc length (m) from corner 0 to the point's
    foot on its nearest edge (edge ``i`` = corner ``i`` → ``i+1``), ``d`` the
    signed distance to that edge, positive outside a counter-clockwise outline.
    What a plot of millimetre residuals along the frame needs.
    """
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    c = counter_clockwise(_as_corners(corners, "outline"))
    a, b = c, np.roll(c, -1, axis=0)
    ab = b - a  # (M, 2)
    length = np.linalg.norm(ab, axis=1)
    rel = p[:, None, :] - a[None, :, :]  # (N, M, 2)
    t = np.clip(np.einsum("nmk,mk->nm", rel, ab) / np.maximum(length**2, 1e-300), 0.0, 1.0)
    foot = a[None] + t[..., None] * ab[None]
    dist = np.linalg.norm(p[:, None, :] - foot, axis=2)
    k = np.argmin(dist, axis=1) if len(p) else np.zeros(0, dtype=np.int64)
    rows = np.arange(len(p))
    # outside of a counter-clockwise edge: the point is to its right (negative cross product)
    cross = ab[k, 0] * rel[rows, k, 1] - ab[k, 1] * rel[rows, k, 0]
    start = np.concatenate([[0.0], np.cumsum(length)[:-1]])
    s = start[k] + t[rows, k] * length[k]
    d = np.where(cross < 0, 1.0, -1.0) * dist[rows, k]
    return s.astype(float), d.astype(float)
