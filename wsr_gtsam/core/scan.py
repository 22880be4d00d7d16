"""Vertical scans → frame-face points in base_link (DESIGN.md "Frames and units").

A scan's valid rays are moved from the ``laser`` frame into ``base_link`` in 3D
through the :class:`~wsr_gtsam.records.Mount`; ray ``i`` carries its own instant
``stamp + i·time_increment`` because a revolution takes ~0.1 s while the robot
moves. Points whose base_link height ``z`` lies in the frame band are frame
candidates; on each side of the robot (+y left, −y right) the nearest cluster in
``|y|`` holds the frame. The frame's inner face is vertical and the scan plane is
vertical, so the face shows up in the cluster as a vertical line (one ``|y|``,
many ``z``) — unlike the frame's top (one ``z``, many ``|y|``) that follows it in
the same cluster. Only the face points are kept: they are what the window's inner
outline is made of.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import numpy.typing as npt

from wsr_gtsam.config.schema import ScanConfig
from wsr_gtsam.errors import EstimationError, InputError
from wsr_gtsam.records import Mount, Scan

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

INVALID_REASONS: tuple[str, ...] = ("nan", "inf", "nonpositive", "below_min", "above_max")
"""Why a ray is dropped, in the order the tests are applied (a ray counts once)."""

LEFT, RIGHT = 1, -1
_MIN_FACE_TOL_M = 2e-4  # floor of the adaptive face tolerance (float32 ranges, ray timing)


@dataclass(frozen=True)
class ScanPoints:
    """The valid rays of one scan as base_link 3D points (m) with their instants (ns)."""

    xyz: FloatArray  # (N, 3) base_link
    stamps_ns: IntArray  # (N,) instant of each ray
    ray_index: IntArray  # (N,) index of the ray in the scan
    scan_stamp_ns: int
    n_rays: int
    invalid: dict[str, int] = field(default_factory=dict)  # reason → count

    @property
    def n_valid(self) -> int:
        return len(self.xyz)


@dataclass(frozen=True)
class FacePoints:
    """Points of the frame's inner face seen in one scan, in base_link (m).

    ``side`` is +1 for the left (base_link +y) and −1 for the right. ``face_y_m``
    gives, per side, the lateral distance ``|y|`` of the face (NaN if not seen).
    """

    xyz: FloatArray  # (K, 3) base_link
    side: npt.NDArray[np.int8]  # (K,)
    stamps_ns: IntArray  # (K,)
    ray_index: IntArray  # (K,)
    scan_stamp_ns: int
    n_band: int  # valid points inside the frame band (both sides)
    face_y_m: dict[int, float] = field(default_factory=dict)

    @property
    def y(self) -> FloatArray:
        return self.xyz[:, 1]

    @property
    def z(self) -> FloatArray:
        return self.xyz[:, 2]

    @property
    def xy(self) -> FloatArray:
        """Position in the base_link x–y plane (the glass), m."""
        return self.xyz[:, :2]

    def __len__(self) -> int:
        return len(self.xyz)


@dataclass(frozen=True)
class FaceArrays:
    """The face points of many scans, concatenated in arrival order (base_link, m)."""

    stamps_ns: IntArray  # (K,) ray instants
    xyz: FloatArray  # (K, 3)
    side: npt.NDArray[np.int8]  # (K,) +1 left, −1 right

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @classmethod
    def of(cls, faces: Iterable[FacePoints]) -> FaceArrays:
        faces = [f for f in faces if len(f)]
        if not faces:
            return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int8))
        return cls(
            np.concatenate([f.stamps_ns for f in faces]).astype(np.int64),
            np.concatenate([f.xyz for f in faces]),
            np.concatenate([f.side for f in faces]).astype(np.int8),
        )


def _stamp_name(scan: Scan) -> str:
    return f"scan at stamp {scan.stamp_ns} ns"


def scan_points_base_reference(scan: Scan, mount: Mount) -> ScanPoints:
    """Readable reference of :func:`scan_points_base` (the tests hold the fast one to it).

    Valid rays of ``scan`` → base_link 3D points through ``mount``.

    A ray at angle ``a`` with range ``r`` is the laser point ``(r cos a, r sin a, 0)``
    (ROS LaserScan), mapped by ``R @ p + t``. Invalid ranges (NaN, ±inf, ≤ 0,
    outside ``[range_min, range_max]``) are dropped and counted by reason.
    """
    ranges = np.asarray(scan.ranges, dtype=np.float64)
    if ranges.ndim != 1:
        raise InputError(f"{_stamp_name(scan)}: ranges must be 1-D, got shape {ranges.shape}")
    for name in ("angle_min", "angle_increment", "time_increment", "range_min", "range_max"):
        if not np.isfinite(getattr(scan, name)):
            raise InputError(f"{_stamp_name(scan)}: {name} is not finite")
    n = len(ranges)
    invalid: dict[str, int] = {}
    bad = np.zeros(n, dtype=bool)
    with np.errstate(invalid="ignore"):
        tests = (
            np.isnan(ranges),
            np.isinf(ranges),
            ranges <= 0.0,
            ranges < scan.range_min,
            ranges > scan.range_max,
        )
    for reason, hit in zip(INVALID_REASONS, tests, strict=True):
        new = hit & ~bad
        invalid[reason] = int(new.sum())
        bad |= new
    idx = np.flatnonzero(~bad).astype(np.int64)
    r = ranges[idx]
    a = scan.angle_min + scan.angle_increment * idx
    p_laser = np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(r)], axis=1)
    xyz = p_laser @ mount.matrix().T + np.asarray(mount.translation, dtype=np.float64)
    stamps = scan.stamp_ns + np.round(idx * (scan.time_increment * 1e9)).astype(np.int64)
    return ScanPoints(
        xyz=xyz,
        stamps_ns=stamps,
        ray_index=idx,
        scan_stamp_ns=int(scan.stamp_ns),
        n_rays=n,
        invalid=invalid,
    )


def _nearest_cluster(
    lateral: FloatArray, gap: float, gap_per_m: float, min_points: int
) -> IntArray:
    """Indices (into ``lateral``) of the nearest cluster of at least ``min_points``.

    Neighbours split where their ``|y|`` gap exceeds ``gap + gap_per_m·|y|`` (m),
    ``|y|`` of the nearer one: range noise grows with range.
    """
    order = np.argsort(lateral, kind="stable")
    sorted_lat = lateral[order]
    breaks = np.flatnonzero(np.diff(sorted_lat) > gap + gap_per_m * sorted_lat[:-1]) + 1
    starts = np.concatenate([[0], breaks])
    ends = np.concatenate([breaks, [len(sorted_lat)]])
    for s, e in zip(starts, ends, strict=True):
        if e - s >= min_points:
            return order[s:e]
    return np.empty(0, dtype=np.int64)


def _sparse_face(lateral: FloatArray, z: FloatArray, margin: float) -> tuple[IntArray, float]:
    """Face of a cluster of a few points (a far face): selected by height, not by ``|y|``.

    A far face gets a handful of rays with range noise of a centimetre; choosing
    among them by ``|y|`` keeps a lopsided subset (the far-face bias). The top of
    the frame is the cluster's highest part: its points within ``margin`` (m) of
    the highest one. The face is every point more than ``margin`` below the top's
    median height, trimmed at 3 robust σ about its median: a selection symmetric
    in the range noise. (A cluster without a top loses its highest point; keeping
    high points "when no top is seen" biased far faces outward by ~1 mm, as the
    top's inward-scattered rays then passed as face.)

    The frame's top seen without its face (the body hides the near face on the
    straights of the drivers' lap test: 0.15 m from the frame, 1.8° rays) is a
    flat run of points: no face. Measured below the *highest* point, one of its
    points 4–8 mm under a top scattered ±4 mm passed as face, and so did the
    lowest one when none did: dots 1–5 cm outward of the edge that made that
    window 1–1.5 cm too long. Below the top's median, and with no fallback but a
    lone point (it may be all a far face gives), the lap's sides come within
    2.5 mm; on the simulator's windows the corners move by < 0.1 mm.
    """
    high = z >= float(np.max(z)) - margin
    low = z < float(np.median(z[high])) - margin
    cand = np.flatnonzero(low)
    if len(cand) == 0:
        if len(z) > 1:  # a flat run: the frame's top, its face unseen
            return cand, float("nan")
        cand = np.zeros(1, dtype=np.int64)
        low = np.ones(1, dtype=bool)
    y0 = float(np.median(lateral[cand]))
    t = max(3.0 * 1.4826 * float(np.median(np.abs(lateral[cand] - y0))), _MIN_FACE_TOL_M)
    idx = np.flatnonzero(low & (np.abs(lateral - y0) <= t))
    return idx, float(np.median(lateral[idx]))


def _face_of_cluster(lateral: FloatArray, z: FloatArray, tol: float) -> tuple[IntArray, float]:
    """Indices of the vertical-face points of one cluster, and the face's ``|y|``.

    The lowest points of the cluster lie on the face (the top of the frame is its
    highest part), so the face's lateral distance is the median ``|y|`` of the
    lowest third by height; the face is what lies within ``tol`` of it, ``tol``
    shrunk to three robust standard deviations of the face's own spread. If the
    cluster also holds the frame's top (points beyond the face), points as high
    as that top are dropped: near the edge the top is within ``tol`` of the face
    but lies outward of it.
    """
    # The lowest third, not half: far away the face has few rays and the top many.
    lowest = np.argsort(z, kind="stable")[: max(1, len(z) // 3)]
    y_face = float(np.median(lateral[lowest]))
    dev = np.abs(lateral - y_face)
    # Shrink the tolerance to the face's own spread (MAD): on clean data a top
    # point a few mm outward of the edge must not pass as face.
    # The lower median: with two points, one face and one top, it is the face's 0.
    near = dev[dev <= tol]
    sigma = 1.4826 * float(np.quantile(near, 0.5, method="lower")) if len(near) else tol
    tol = min(tol, max(3.0 * sigma, _MIN_FACE_TOL_M))
    on_face = dev <= tol
    beyond = lateral > y_face + tol
    if np.any(beyond):
        z_top = float(np.median(z[beyond]))
        on_face &= z < z_top - tol
    idx = np.flatnonzero(on_face)
    if len(idx) == 0:
        return idx, float("nan")
    return idx, float(np.median(lateral[idx]))


def frame_face_points_reference(points: ScanPoints, config: ScanConfig) -> FacePoints:
    """Readable reference of :func:`frame_face_points` (the tests hold the fast one to it).

    Band filter on base_link z, then per side the nearest cluster's vertical face.

    Clutter far away in the same band (room walls) and the opposite frame on the
    other side are separate clusters in ``|y|``; a lone nearer point (fewer than
    ``config.min_cluster_points``) is skipped as noise.
    """
    lo, hi = config.frame_band_m
    z = points.xyz[:, 2]
    band = np.flatnonzero((z >= lo) & (z <= hi))
    chosen: list[IntArray] = []
    sides: list[npt.NDArray[np.int8]] = []
    face_y: dict[int, float] = {LEFT: float("nan"), RIGHT: float("nan")}
    for side in (LEFT, RIGHT):
        on_side = band[side * points.xyz[band, 1] > 0.0]
        if len(on_side) == 0:
            continue
        lateral = np.abs(points.xyz[on_side, 1])
        cluster = _nearest_cluster(
            lateral, config.cluster_gap_m, config.cluster_gap_per_m, config.min_cluster_points
        )
        if len(cluster) == 0:
            continue
        if len(cluster) < config.sparse_face_points:
            face, y_face = _sparse_face(
                lateral[cluster], points.xyz[on_side[cluster], 2], config.sparse_top_margin_m
            )
        else:
            face, y_face = _face_of_cluster(
                lateral[cluster], points.xyz[on_side[cluster], 2], config.face_tolerance_m
            )
        if len(face) == 0:
            continue
        picked = on_side[cluster[face]]
        chosen.append(picked)
        sides.append(np.full(len(picked), side, dtype=np.int8))
        face_y[side] = y_face
    if chosen:
        sel = np.concatenate(chosen)
        side_arr = np.concatenate(sides)
    else:
        sel = np.empty(0, dtype=np.int64)
        side_arr = np.empty(0, dtype=np.int8)
    return FacePoints(
        xyz=points.xyz[sel],
        side=side_arr,
        stamps_ns=points.stamps_ns[sel],
        ray_index=points.ray_index[sel],
        scan_stamp_ns=points.scan_stamp_ns,
        n_band=len(band),
        face_y_m=face_y,
    )


# --------------------------------------------------------------------------- fast path
# A scan is ~400 rays and its frame band ~20 points: numpy's per-call overhead, not
# arithmetic, was the cost. The fast path hoists the per-geometry work (ray
# directions through the mount, ray time offsets) into caches keyed by the scan
# geometry, and runs the clustering of the few band points on plain floats. It
# equals the reference above: exactly for the face selection, to rounding for the
# point coordinates (tests/core/test_scan.py).


@lru_cache(maxsize=64)
def _ray_directions(
    n: int, angle_min: float, angle_increment: float, rotation: tuple[float, float, float, float]
) -> FloatArray:
    """(n, 3) base_link direction of every ray: ``R @ (cos a, sin a, 0)``, read-only."""
    a = angle_min + angle_increment * np.arange(n, dtype=np.int64)
    R = Mount(rotation=rotation).matrix()
    table = np.cos(a)[:, None] * R[:, 0] + np.sin(a)[:, None] * R[:, 1]
    table.setflags(write=False)
    return table


@lru_cache(maxsize=64)
def _ray_offsets_ns(n: int, time_increment: float) -> IntArray:
    """(n,) instant of every ray after the scan stamp (ns), rounded as the reference does."""
    offs = np.round(np.arange(n, dtype=np.int64) * (time_increment * 1e9)).astype(np.int64)
    offs.setflags(write=False)
    return offs


def _invalid_counts(bad: FloatArray, range_min: float) -> dict[str, int]:
    """Reasons of the rejected ranges, each counted once in INVALID_REASONS order."""
    n_nan = int(np.count_nonzero(np.isnan(bad)))
    n_inf = int(np.count_nonzero(np.isinf(bad)))
    n_le0 = int(np.count_nonzero(bad <= 0.0))  # NaN never compares; −inf does
    n_neg_inf = int(np.count_nonzero(bad == -np.inf))
    # below range_min but positive: (r < range_min) minus (r ≤ 0), both counting −inf
    below = max(0, int(np.count_nonzero(bad < range_min)) - n_le0)
    nonpositive = n_le0 - n_neg_inf
    # a finite, positive range ≥ range_min that was rejected lies above range_max
    above = len(bad) - n_nan - n_inf - nonpositive - below
    counts = (n_nan, n_inf, nonpositive, below, above)
    return dict(zip(INVALID_REASONS, counts, strict=True))


def scan_points_base(scan: Scan, mount: Mount) -> ScanPoints:
    """Valid rays of ``scan`` → base_link 3D points through ``mount``.

    A ray at angle ``a`` with range ``r`` is the laser point ``(r cos a, r sin a, 0)``
    (ROS LaserScan), mapped by ``R @ p + t``. Invalid ranges (NaN, ±inf, ≤ 0,
    outside ``[range_min, range_max]``) are dropped and counted by reason.
    """
    ranges = np.asarray(scan.ranges, dtype=np.float64)
    if ranges.ndim != 1:
        raise InputError(f"{_stamp_name(scan)}: ranges must be 1-D, got shape {ranges.shape}")
    for name in ("angle_min", "angle_increment", "time_increment", "range_min", "range_max"):
        if not math.isfinite(getattr(scan, name)):
            raise InputError(f"{_stamp_name(scan)}: {name} is not finite")
    n = len(ranges)
    # NaN fails every comparison, ±inf one of the bounds: one mask keeps the valid rays
    ok = (ranges >= scan.range_min) & (ranges <= scan.range_max) & (ranges > 0.0)
    idx = np.flatnonzero(ok).astype(np.int64, copy=False)
    if len(idx) == n:
        invalid = dict.fromkeys(INVALID_REASONS, 0)
    else:
        invalid = _invalid_counts(ranges[~ok], float(scan.range_min))
    directions = _ray_directions(
        n, float(scan.angle_min), float(scan.angle_increment), tuple(mount.rotation)
    )
    # np.take and in-place arithmetic: half the time of fancy indexing into temporaries
    xyz = np.take(directions, idx, axis=0)
    xyz *= ranges[idx, None]
    xyz += np.asarray(mount.translation, dtype=np.float64)
    stamps = scan.stamp_ns + np.take(_ray_offsets_ns(n, float(scan.time_increment)), idx)
    return ScanPoints(
        xyz=xyz,
        stamps_ns=stamps,
        ray_index=idx,
        scan_stamp_ns=int(scan.stamp_ns),
        n_rays=n,
        invalid=invalid,
    )


def _median_seq(values: list[float]) -> float:
    """``np.median`` of a non-empty list of finite floats (the mean of the middle two)."""
    s = sorted(values)
    m = len(s) // 2
    return s[m] if len(s) % 2 else (s[m - 1] + s[m]) / 2


def _nearest_cluster_seq(
    lateral: list[float], gap: float, gap_per_m: float, min_points: int
) -> list[int]:
    """``_nearest_cluster`` on a list: indices of the nearest cluster of ≥ ``min_points``."""
    order = sorted(range(len(lateral)), key=lateral.__getitem__)  # stable, like argsort
    start = 0
    for k in range(1, len(order) + 1):
        if k == len(order) or (
            lateral[order[k]] - lateral[order[k - 1]] > gap + gap_per_m * lateral[order[k - 1]]
        ):
            if k - start >= min_points:
                return order[start:k]
            start = k
    return []


def _sparse_face_seq(
    lateral: list[float], z: list[float], margin: float
) -> tuple[list[int], float]:
    """``_sparse_face`` on lists (same steps, same order of float operations)."""
    n = len(z)
    z_top = max(z) - margin
    z_cut = _median_seq([v for v in z if v >= z_top]) - margin
    low = [v < z_cut for v in z]
    cand = [i for i in range(n) if low[i]]
    if not cand:
        if n > 1:  # a flat run: the frame's top, its face unseen
            return [], float("nan")
        cand, low = [0], [True]
    y0 = _median_seq([lateral[i] for i in cand])
    t = max(3.0 * 1.4826 * _median_seq([abs(lateral[i] - y0) for i in cand]), _MIN_FACE_TOL_M)
    idx = [i for i in range(n) if low[i] and abs(lateral[i] - y0) <= t]
    return idx, _median_seq([lateral[i] for i in idx])


def _face_of_cluster_seq(
    lateral: list[float], z: list[float], tol: float
) -> tuple[list[int], float]:
    """``_face_of_cluster`` on lists (same steps, same order of float operations)."""
    n = len(z)
    lowest = sorted(range(n), key=z.__getitem__)[: max(1, n // 3)]
    y_face = _median_seq([lateral[i] for i in lowest])
    dev = [abs(v - y_face) for v in lateral]
    near = sorted(d for d in dev if d <= tol)
    # np.quantile(near, 0.5, method="lower") is the element at floor((n − 1)/2)
    sigma = 1.4826 * near[(len(near) - 1) // 2] if near else tol
    tol = min(tol, max(3.0 * sigma, _MIN_FACE_TOL_M))
    on_face = [d <= tol for d in dev]
    beyond = [z[i] for i in range(n) if lateral[i] > y_face + tol]
    if beyond:
        z_cut = _median_seq(beyond) - tol
        on_face = [f and z[i] < z_cut for i, f in enumerate(on_face)]
    idx = [i for i in range(n) if on_face[i]]
    if not idx:
        return idx, float("nan")
    return idx, _median_seq([lateral[i] for i in idx])


def frame_face_points(points: ScanPoints, config: ScanConfig) -> FacePoints:
    """Band filter on base_link z, then per side the nearest cluster's vertical face.

    Clutter far away in the same band (room walls) and the opposite frame on the
    other side are separate clusters in ``|y|``; a lone nearer point (fewer than
    ``config.min_cluster_points``) is skipped as noise.
    """
    lo, hi = config.frame_band_m
    xyz = points.xyz
    z = xyz[:, 2]
    band = np.flatnonzero((z >= lo) & (z <= hi))
    band_i: list[int] = band.tolist()
    band_y: list[float] = xyz[band, 1].tolist()
    band_z: list[float] = xyz[band, 2].tolist()
    chosen: list[int] = []
    sides: list[int] = []
    face_y: dict[int, float] = {LEFT: float("nan"), RIGHT: float("nan")}
    for side in (LEFT, RIGHT):
        on_side = [k for k, y in enumerate(band_y) if side * y > 0.0]
        if not on_side:
            continue
        lateral = [abs(band_y[k]) for k in on_side]
        cluster = _nearest_cluster_seq(
            lateral, config.cluster_gap_m, config.cluster_gap_per_m, config.min_cluster_points
        )
        if not cluster:
            continue
        c_lat = [lateral[c] for c in cluster]
        c_z = [band_z[on_side[c]] for c in cluster]
        if len(cluster) < config.sparse_face_points:
            face, y_face = _sparse_face_seq(c_lat, c_z, config.sparse_top_margin_m)
        else:
            face, y_face = _face_of_cluster_seq(c_lat, c_z, config.face_tolerance_m)
        if not face:
            continue
        chosen.extend(band_i[on_side[cluster[f]]] for f in face)
        sides.extend([side] * len(face))
        face_y[side] = y_face
    sel = np.array(chosen, dtype=np.int64)
    return FacePoints(
        xyz=xyz[sel],
        side=np.array(sides, dtype=np.int8),
        stamps_ns=points.stamps_ns[sel],
        ray_index=points.ray_index[sel],
        scan_stamp_ns=points.scan_stamp_ns,
        n_band=len(band),
        face_y_m=face_y,
    )


@dataclass(frozen=True)
class ExtractionStats:
    """What the extraction of a whole log found (for reports and error messages)."""

    n_scans: int
    n_scans_with_face: int
    n_face_points: int
    n_left: int
    n_right: int
    invalid: dict[str, int]


def extract_faces(
    scans: Iterable[Scan], mount: Mount, config: ScanConfig
) -> tuple[list[FacePoints], ExtractionStats]:
    """Face points of every scan; raises ``EstimationError`` when no scan saw the frame."""
    faces: list[FacePoints] = []
    invalid = dict.fromkeys(INVALID_REASONS, 0)
    n_scans = 0
    for scan in scans:
        n_scans += 1
        pts = scan_points_base(scan, mount)
        for k, v in pts.invalid.items():
            invalid[k] += v
        fp = frame_face_points(pts, config)
        if len(fp):
            faces.append(fp)
    n_left = sum(int(np.sum(f.side == LEFT)) for f in faces)
    n_right = sum(int(np.sum(f.side == RIGHT)) for f in faces)
    stats = ExtractionStats(
        n_scans=n_scans,
        n_scans_with_face=len(faces),
        n_face_points=n_left + n_right,
        n_left=n_left,
        n_right=n_right,
        invalid=invalid,
    )
    if not faces:
        lo, hi = config.frame_band_m
        raise EstimationError(
            f"no frame dots: 0 of {n_scans} scans saw the frame band "
            f"[{lo:g}, {hi:g}] m (invalid rays: {sum(invalid.values())})"
        )
    return faces, stats
