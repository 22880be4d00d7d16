"""Vertical scans → frame-face points in base_link (docs/design.md, "Frame dots").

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

A far face gets a handful of rays. Its few in-band points are taken as face
only where the ray geometry says they are: below the frame's top (its height
learned from the near side's dense cluster), and not behind a top that the
neighbouring steeper ray hit nearer (a mixed pixel at the frame's outer edge,
or something beyond the frame). When the rays see only the top, the face was
missed between two rays; the steeper neighbour's return just below the band,
within a frame width inward, is then the face. Every kept point carries a σ
from its own ray (range noise projected on the lateral direction) and a
profile bias bound: how far from the face a far point can lie on a bevelled top
edge or a bead in the glass corner (docs/design.md, Frame dots).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import numpy.typing as npt

from wsr_gtsam.config.schema import ScanConfig
from wsr_gtsam.errors import EstimationError, InputError
from wsr_gtsam.records import Mount, Scan
from wsr_gtsam.types import FloatArray, IntArray

INVALID_REASONS: tuple[str, ...] = ("nan", "inf", "nonpositive", "below_min", "above_max")
"""Why a ray is dropped, in the order the tests are applied (a ray counts once)."""

LEFT, RIGHT = 1, -1
_MIN_FACE_TOL_M = 2e-4  # floor of the adaptive face tolerance (float32 ranges, ray timing)
# A return farther than this below the glass plane went through the glass: its
# range is lengthened and bent by the pane, so it is not the face above it.
_GLASS_TOL_M = 0.002


@dataclass(frozen=True)
class ScanPoints:
    """The valid rays of one scan as base_link 3D points (m) with their instants (ns)."""

    xyz: FloatArray  # (N, 3) base_link
    stamps_ns: IntArray  # (N,) instant of each ray
    ray_index: IntArray  # (N,) index of the ray in the scan
    scan_stamp_ns: int
    n_rays: int
    invalid: dict[str, int] = field(default_factory=dict)  # reason → count
    # the laser's position in base_link (m) and its angular ray step (rad); None/NaN:
    # unknown (no ray geometry)
    origin_m: FloatArray | None = None
    angle_step_rad: float = float("nan")

    @property
    def n_valid(self) -> int:
        return len(self.xyz)


@dataclass(frozen=True)
class FacePoints:
    """Points of the frame's inner face seen in one scan, in base_link (m).

    ``side`` is +1 for the left (base_link +y) and −1 for the right. ``face_y_m``
    gives, per side, the lateral distance ``|y|`` of the face (NaN if not seen).
    ``sigma_m`` is each point's lateral σ from its own ray (range noise), and
    ``bias_m`` the bound of its profile bias: a far point up to ``bias_m``
    outward (> 0, a bevelled top edge) or ``|bias_m|`` inward (< 0, a bead in
    the glass corner) of the face; 0 where the dense face resolves the profile.
    ``top_z_m`` is the frame's top height this scan's dense face showed (NaN if none).
    """

    xyz: FloatArray  # (K, 3) base_link
    side: npt.NDArray[np.int8]  # (K,)
    stamps_ns: IntArray  # (K,)
    ray_index: IntArray  # (K,)
    scan_stamp_ns: int
    n_band: int  # valid points inside the frame band (both sides)
    face_y_m: dict[int, float] = field(default_factory=dict)
    sigma_m: FloatArray | None = None  # (K,) m; None: not known (graph's default)
    bias_m: FloatArray | None = None  # (K,) m, signed
    top_z_m: float = float("nan")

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
    sigma_m: FloatArray | None = None  # (K,) lateral σ of each point (NaN: not known)
    bias_m: FloatArray | None = None  # (K,) signed profile-bias bound (FacePoints.bias_m)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @classmethod
    def of(cls, faces: Iterable[FacePoints]) -> FaceArrays:
        faces = [f for f in faces if len(f)]
        if not faces:
            return cls(
                np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int8),
                np.zeros(0), np.zeros(0),
            )  # fmt: skip
        return cls(
            np.concatenate([f.stamps_ns for f in faces]).astype(np.int64),
            np.concatenate([f.xyz for f in faces]),
            np.concatenate([f.side for f in faces]).astype(np.int8),
            np.concatenate([face_sigma(f) for f in faces]),
            np.concatenate([face_bias(f) for f in faces]),
        )


def face_sigma(face: FacePoints) -> FloatArray:
    """``face.sigma_m``, NaN for each point when the face carries none."""
    return np.full(len(face), np.nan) if face.sigma_m is None else face.sigma_m


def face_bias(face: FacePoints) -> FloatArray:
    """``face.bias_m``, zeros when the face carries none."""
    return np.zeros(len(face)) if face.bias_m is None else face.bias_m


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
        origin_m=np.asarray(mount.translation, dtype=np.float64),
        angle_step_rad=abs(float(scan.angle_increment)),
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


def _sparse_top(z: FloatArray, margin: float, z_top: float) -> float:
    """Height (m) of the frame's top for a sparse cluster; NaN when it cannot be told.

    ``z_top`` is the top learned from a dense face (this scan's or earlier ones).
    Without it the top is the cluster's highest part: the median of its points
    within ``margin`` of the highest one. A lone point without a learned top may
    be a face point or a top point (a far ray that cleared the edge and landed
    up to a frame width outward): it cannot be told, so NaN.
    """
    if math.isfinite(z_top):
        return z_top
    if len(z) < 2:
        return float("nan")
    high = z >= float(np.max(z)) - margin
    return float(np.median(z[high]))


def _sparse_face(
    lateral: FloatArray, z: FloatArray, margin: float, top: float, behind_top: npt.NDArray[np.bool_]
) -> tuple[IntArray, float]:
    """Face of a cluster of a few points (a far face): selected by height, not by ``|y|``.

    A far face gets a handful of rays with range noise of a centimetre; choosing
    among them by ``|y|`` keeps a lopsided subset (the far-face bias). The face is
    every point more than ``margin`` below the frame's ``top`` (``_sparse_top``)
    that is not ``behind_top`` (its steeper neighbour ray hit the top nearer: a
    mixed pixel or a return from beyond the frame), trimmed at 3 robust σ about
    its median: a selection symmetric in the range noise.

    The frame's top seen without its face (the body hides the near face on the
    straights of the drivers' lap test: 0.15 m from the frame, 1.8° rays) is a
    flat run of points: no face. Measured below the *highest* point, one of its
    points 4–8 mm under a top scattered ±4 mm passed as face, and so did the
    lowest one when none did: dots 1–5 cm outward of the edge.
    """
    if not math.isfinite(top):
        return np.empty(0, dtype=np.int64), float("nan")
    low = (z < top - margin) & ~behind_top
    cand = np.flatnonzero(low)
    if len(cand) == 0:
        return cand, float("nan")
    y0 = float(np.median(lateral[cand]))
    t = max(3.0 * 1.4826 * float(np.median(np.abs(lateral[cand] - y0))), _MIN_FACE_TOL_M)
    idx = np.flatnonzero(low & (np.abs(lateral - y0) <= t))
    return idx, float(np.median(lateral[idx]))


def _steeper_neighbour(
    xyz: FloatArray, ray_index: IntArray, origin: FloatArray, row: int, side: int
) -> int:
    """Row of the adjacent ray (index ±1) that dips steeper from the laser on ``side``; −1: none.

    Steeper: larger ``(z_laser − z)/lateral`` from the laser, so on a far face it
    hits lower, or nearer. Both paths call this one function (equal by construction).
    """
    oy, oz = float(origin[1]), float(origin[2])

    def dip(k: int) -> float:
        lat = side * (float(xyz[k, 1]) - oy)
        return (oz - float(xyz[k, 2])) / lat if lat > 0.0 else -math.inf

    best, best_dip = -1, dip(row)
    r0 = int(ray_index[row])
    for k in (row - 1, row + 1):
        if 0 <= k < len(ray_index) and abs(int(ray_index[k]) - r0) == 1:
            d = dip(k)
            if d > best_dip:
                best, best_dip = k, d
    return best


def _profile_bias(z: float, top: float, config: ScanConfig) -> float:
    """Signed bound (m) of how far from the face a far point at height ``z`` may lie.

    Within ``top_edge_m`` below the ``top`` it may be on a bevelled or rounded
    top edge, outward by up to ``top_edge_m`` − depth (a 45° chamfer of that size
    bounds a rounded edge too); below ``bead_height_m`` it may be on a bead in
    the glass corner, inward by up to the bead's height. Where both apply, the
    larger; 0 in between.
    """
    out = config.top_edge_m - (top - z) if math.isfinite(top) else 0.0
    out = max(out, 0.0)
    inward = config.bead_height_m if z < config.bead_height_m else 0.0
    if inward > out:
        return -inward
    return out


def _below_band_face(
    points: ScanPoints, row_top: int, side: int, lateral_top: float, config: ScanConfig
) -> int:
    """The face a far scan missed between two rays, from the top's steeper neighbour; −1 if none.

    A far ray that cleared the top edge landed on the top (``row_top``, lateral
    ``lateral_top``); the next steeper ray passes the face lower. A return of it
    just below the band (above the glass plane), within a frame width inward of
    the top point, is on the face (or on a bead at its foot).
    """
    if points.origin_m is None:
        return -1
    xyz = points.xyz
    nb = _steeper_neighbour(xyz, points.ray_index, points.origin_m, row_top, side)
    if nb < 0:
        return -1
    z = float(xyz[nb, 2])
    lat = side * float(xyz[nb, 1])
    lo = config.frame_band_m[0]
    if not (-_GLASS_TOL_M <= z < lo) or lat <= 0.0:
        return -1
    if not (lateral_top - config.top_width_max_m <= lat <= lateral_top + config.cluster_gap_m):
        return -1
    return nb


def _lone_ray_ok(points: ScanPoints, row: int, side: int, config: ScanConfig) -> bool:
    """Is a lone band point a far frame's, by its steeper neighbour ray? (else: noise).

    A far frame may give the band a single ray. Its steeper neighbour then meets
    the same frame lower: at the same lateral distance (the face below the band)
    or, when the lone ray is on the top, up to a frame width inward (the face
    under the top's edge) — within 3 σ of the two rays' range noise; or it gives
    no return because it reaches the glass before the face (one angular step
    steeper, from the lone point's own dip).
    """
    if points.origin_m is None:
        return False
    xyz = points.xyz
    nb = _steeper_neighbour(xyz, points.ray_index, points.origin_m, row, side)
    if nb < 0:
        # no return of it: consistent only if it reaches the glass before this face
        step = points.angle_step_rad
        oy, oz = float(points.origin_m[1]), float(points.origin_m[2])
        lat_l = side * (float(xyz[row, 1]) - oy)
        if not (math.isfinite(step) and 0.0 < step < 0.5 and lat_l > 0.0):
            return False
        dip = math.atan2(oz - float(xyz[row, 2]), lat_l)
        return dip + step < 0.5 * math.pi and oz - lat_l * math.tan(dip + step) < -_GLASS_TOL_M
    lat, lat_nb = side * float(xyz[row, 1]), side * float(xyz[nb, 1])
    if lat_nb <= 0.0 or not (-_GLASS_TOL_M <= float(xyz[nb, 2]) < float(xyz[row, 2])):
        return False
    sig = _dot_sigma(xyz[[row, nb]], points.origin_m, config)
    tol = 3.0 * float(np.hypot(sig[0], sig[1]))
    return lat - config.top_width_max_m - tol <= lat_nb <= lat + tol


def _behind_top(
    points: ScanPoints, rows: IntArray | list[int], side: int, top: float, margin: float
) -> list[bool]:
    """Per row: does its steeper neighbour ray hit the frame's top at a nearer lateral distance?

    A point on the inner face cannot: the steeper ray passes the window's inside
    (nothing at frame height) and meets the face lower. A point whose steeper
    neighbour lit the top nearer lies beyond the inner face — a mixed pixel at
    the top's outer edge, or a surface past the frame.
    """
    if points.origin_m is None or not math.isfinite(top):
        return [False] * len(rows)
    xyz = points.xyz
    out: list[bool] = []
    for row in rows:
        nb = _steeper_neighbour(xyz, points.ray_index, points.origin_m, int(row), side)
        out.append(
            nb >= 0
            and side * float(xyz[nb, 1]) < side * float(xyz[int(row), 1])
            and float(xyz[nb, 2]) >= top - margin
        )
    return out


def _face_of_cluster(
    lateral: FloatArray, z: FloatArray, tol: float, margin: float
) -> tuple[IntArray, float, float]:
    """Indices of the vertical-face points of one cluster, the face's ``|y|`` and the top's z.

    The lowest points of the cluster lie on the face (the top of the frame is its
    highest part), so the face's lateral distance is the median ``|y|`` of the
    lowest third by height; the face is what lies within ``tol`` of it, ``tol``
    shrunk to three robust standard deviations of the face's own spread. If the
    cluster also holds the frame's top (points beyond the face), points as high
    as that top are dropped: near the edge the top is within ``tol`` of the face
    but lies outward of it. The top's height is the median z of those points
    beyond (NaN without any): what far faces are told apart from their top by.
    """
    # The lowest third, not half: far away the face has few rays and the top many.
    # Fewer points than that clearly below the top's flat run are the face alone
    # (a low face seen from near gets two or three rays, its wide top a dozen).
    high = z >= float(np.max(z)) - margin
    below = np.flatnonzero(z < float(np.median(z[high])) - margin)
    third = max(1, len(z) // 3)
    lowest = below if 0 < len(below) < third else np.argsort(z, kind="stable")[:third]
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
    z_top = float("nan")
    if np.any(beyond):
        z_top = float(np.median(z[beyond]))
        on_face &= z < z_top - tol
    idx = np.flatnonzero(on_face)
    if len(idx) == 0:
        return idx, float("nan"), z_top
    return idx, float(np.median(lateral[idx])), z_top


def _dot_sigma(xyz: FloatArray, origin: FloatArray | None, config: ScanConfig) -> FloatArray:
    """Lateral σ (m) of each face point from its own ray: range noise along the ray, on ``|y|``.

    σ_r = hypot(range_sigma_m, range_sigma_per_m·r) along a ray of range r; a
    ray dipping below the horizontal moves the point laterally by cos φ of it
    (on a vertical face: lateral / range). Without the laser's position the
    range is taken as ``|y|`` and the ray as horizontal.
    """
    if origin is None:
        r = np.abs(xyz[:, 1])
        return np.asarray(np.hypot(config.range_sigma_m, config.range_sigma_per_m * r), float)
    d = xyz - origin
    r = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    lat = np.abs(d[:, 1])
    return np.asarray(np.hypot(config.range_sigma_m, config.range_sigma_per_m * r) * lat / r, float)


def _is_dense(z: list[float], config: ScanConfig) -> bool:
    """Is a cluster (its heights, m) a dense face: many points, some clearly below its top?

    A cluster of the top's flat run alone (a low face seen from near: its face
    rays below the band, the wide top lit by a dozen) has none below; it goes the
    sparse way, where the face is looked for under the top's edge.
    """
    if len(z) < config.sparse_face_points:
        return False
    margin = config.sparse_top_margin_m
    hi_cut = max(z) - margin
    z_cut = _median_seq([v for v in z if v >= hi_cut]) - margin
    return any(v < z_cut for v in z)


def _learned_top(tops: dict[int, float], faces_y: dict[int, float], top_z_m: float) -> float:
    """The top height for this scan's sparse faces: the nearer dense face's, else ``top_z_m``."""
    seen = [
        (faces_y[s], tops[s])
        for s in (LEFT, RIGHT)
        if math.isfinite(tops.get(s, math.nan)) and math.isfinite(faces_y[s])
    ]
    if seen:
        return min(seen)[1]
    return top_z_m


def frame_face_points_reference(
    points: ScanPoints, config: ScanConfig, top_z_m: float = float("nan")
) -> FacePoints:
    """Readable reference of :func:`frame_face_points` (the tests hold the fast one to it).

    Band filter on base_link z, then per side the nearest cluster's vertical face.
    Dense clusters first: their top's height tells the sparse (far) faces from
    their tops; ``top_z_m`` is used when no dense face of this scan shows it.

    Clutter far away in the same band (room walls) and the opposite frame on the
    other side are separate clusters in ``|y|``; a lone nearer point (fewer than
    ``config.min_cluster_points``) is skipped as noise.
    """
    lo, hi = config.frame_band_m
    z = points.xyz[:, 2]
    band = np.flatnonzero((z >= lo) & (z <= hi))
    clusters: dict[int, tuple[IntArray, FloatArray]] = {}
    for side in (LEFT, RIGHT):
        on_side = band[side * points.xyz[band, 1] > 0.0]
        if len(on_side) == 0:
            continue
        lateral = np.abs(points.xyz[on_side, 1])
        gap, per_m = config.cluster_gap_m, config.cluster_gap_per_m
        cluster = _nearest_cluster(lateral, gap, per_m, 1)
        lone_ok = len(cluster) == 1 and _lone_ray_ok(points, int(on_side[cluster[0]]), side, config)
        if len(cluster) < config.min_cluster_points and not lone_ok:
            cluster = _nearest_cluster(lateral, gap, per_m, config.min_cluster_points)
        if len(cluster):
            clusters[side] = (on_side[cluster], lateral[cluster])
    picked: dict[int, IntArray] = {}
    bias: dict[int, list[float]] = {}
    face_y: dict[int, float] = {LEFT: float("nan"), RIGHT: float("nan")}
    tops: dict[int, float] = {}
    dense = {s: _is_dense(z[rows].tolist(), config) for s, (rows, _) in clusters.items()}
    for side, (rows, lateral) in clusters.items():
        if dense[side]:
            face, y_face, tops[side] = _face_of_cluster(
                lateral, z[rows], config.face_tolerance_m, config.sparse_top_margin_m
            )
            if len(face):
                picked[side], face_y[side] = rows[face], y_face
                bias[side] = [0.0] * len(face)
    scan_top = _learned_top(tops, face_y, float("nan"))
    top_learned = scan_top if math.isfinite(scan_top) else top_z_m
    # the nearer sparse face first: a flat top above its face serves the farther one
    sparse = [s for s in (LEFT, RIGHT) if s in clusters and not dense[s]]
    sparse.sort(key=lambda s: float(np.min(clusters[s][1])))
    for side in sparse:
        rows, lateral = clusters[side]
        margin = config.sparse_top_margin_m
        top = _sparse_top(z[rows], margin, top_learned)
        behind = np.array(_behind_top(points, rows, side, top, margin), dtype=bool)
        face, y_face = _sparse_face(lateral, z[rows], margin, top, behind)
        if len(face):
            picked[side], face_y[side] = rows[face], y_face
            bias[side] = [_profile_bias(float(v), top, config) for v in z[rows[face]]]
            if not math.isfinite(top_learned) and np.sum(z[rows] >= top - margin) >= 2:
                scan_top = top_learned = top  # a flat run of top above a face: the top
            continue
        if not math.isfinite(top):
            continue
        at_top = np.flatnonzero(z[rows] >= top - margin)
        if len(at_top) == 0:
            continue
        t = int(at_top[np.argmin(lateral[at_top])])
        nb = _below_band_face(points, int(rows[t]), side, float(lateral[t]), config)
        if nb >= 0:
            picked[side] = np.array([nb], dtype=np.int64)
            face_y[side] = abs(float(points.xyz[nb, 1]))
            bias[side] = [_profile_bias(float(z[nb]), top, config)]
    order = [s for s in (LEFT, RIGHT) if s in picked]
    if order:
        sel = np.concatenate([picked[s] for s in order])
        side_arr = np.concatenate([np.full(len(picked[s]), s, dtype=np.int8) for s in order])
        bias_arr = np.array([b for s in order for b in bias[s]], dtype=np.float64)
    else:
        sel = np.empty(0, dtype=np.int64)
        side_arr = np.empty(0, dtype=np.int8)
        bias_arr = np.empty(0, dtype=np.float64)
    xyz = points.xyz[sel]
    return FacePoints(
        xyz=xyz,
        side=side_arr,
        stamps_ns=points.stamps_ns[sel],
        ray_index=points.ray_index[sel],
        scan_stamp_ns=points.scan_stamp_ns,
        n_band=len(band),
        face_y_m=face_y,
        sigma_m=_dot_sigma(xyz, points.origin_m, config),
        bias_m=bias_arr,
        top_z_m=scan_top,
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
        origin_m=np.asarray(mount.translation, dtype=np.float64),
        angle_step_rad=abs(float(scan.angle_increment)),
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


def _sparse_top_seq(z: list[float], margin: float, z_top: float) -> float:
    """``_sparse_top`` on a list."""
    if math.isfinite(z_top):
        return z_top
    if len(z) < 2:
        return float("nan")
    cut = max(z) - margin
    return _median_seq([v for v in z if v >= cut])


def _sparse_face_seq(
    lateral: list[float], z: list[float], margin: float, top: float, behind_top: list[bool]
) -> tuple[list[int], float]:
    """``_sparse_face`` on lists (same steps, same order of float operations)."""
    if not math.isfinite(top):
        return [], float("nan")
    n = len(z)
    z_cut = top - margin
    low = [z[i] < z_cut and not behind_top[i] for i in range(n)]
    cand = [i for i in range(n) if low[i]]
    if not cand:
        return [], float("nan")
    y0 = _median_seq([lateral[i] for i in cand])
    t = max(3.0 * 1.4826 * _median_seq([abs(lateral[i] - y0) for i in cand]), _MIN_FACE_TOL_M)
    idx = [i for i in range(n) if low[i] and abs(lateral[i] - y0) <= t]
    return idx, _median_seq([lateral[i] for i in idx])


def _face_of_cluster_seq(
    lateral: list[float], z: list[float], tol: float, margin: float
) -> tuple[list[int], float, float]:
    """``_face_of_cluster`` on lists (same steps, same order of float operations)."""
    n = len(z)
    hi_cut = max(z) - margin
    z_cut = _median_seq([v for v in z if v >= hi_cut]) - margin
    lowest = [i for i in range(n) if z[i] < z_cut]
    third = max(1, n // 3)
    if not 0 < len(lowest) < third:
        lowest = sorted(range(n), key=z.__getitem__)[:third]
    y_face = _median_seq([lateral[i] for i in lowest])
    dev = [abs(v - y_face) for v in lateral]
    near = sorted(d for d in dev if d <= tol)
    # np.quantile(near, 0.5, method="lower") is the element at floor((n − 1)/2)
    sigma = 1.4826 * near[(len(near) - 1) // 2] if near else tol
    tol = min(tol, max(3.0 * sigma, _MIN_FACE_TOL_M))
    on_face = [d <= tol for d in dev]
    beyond = [z[i] for i in range(n) if lateral[i] > y_face + tol]
    z_top = float("nan")
    if beyond:
        z_top = _median_seq(beyond)
        z_cut = z_top - tol
        on_face = [f and z[i] < z_cut for i, f in enumerate(on_face)]
    idx = [i for i in range(n) if on_face[i]]
    if not idx:
        return idx, float("nan"), z_top
    return idx, _median_seq([lateral[i] for i in idx]), z_top


def frame_face_points(
    points: ScanPoints, config: ScanConfig, top_z_m: float = float("nan")
) -> FacePoints:
    """Band filter on base_link z, then per side the nearest cluster's vertical face.

    Dense clusters first: their top's height tells the sparse (far) faces from
    their tops; ``top_z_m`` (m, base_link z) is used when no dense face of this
    scan shows it. Clutter far away in the same band (room walls) and the
    opposite frame on the other side are separate clusters in ``|y|``; a lone
    nearer point (fewer than ``config.min_cluster_points``) is skipped as noise.
    """
    lo, hi = config.frame_band_m
    xyz = points.xyz
    z = xyz[:, 2]
    band = np.flatnonzero((z >= lo) & (z <= hi))
    band_i: list[int] = band.tolist()
    band_y: list[float] = xyz[band, 1].tolist()
    band_z: list[float] = xyz[band, 2].tolist()
    clusters: dict[int, tuple[list[int], list[float]]] = {}
    for side in (LEFT, RIGHT):
        on_side = [k for k, y in enumerate(band_y) if side * y > 0.0]
        if not on_side:
            continue
        lateral = [abs(band_y[k]) for k in on_side]
        gap, per_m = config.cluster_gap_m, config.cluster_gap_per_m
        cluster = _nearest_cluster_seq(lateral, gap, per_m, 1)
        lone_ok = len(cluster) == 1 and _lone_ray_ok(
            points, band_i[on_side[cluster[0]]], side, config
        )
        if len(cluster) < config.min_cluster_points and not lone_ok:
            cluster = _nearest_cluster_seq(lateral, gap, per_m, config.min_cluster_points)
        if cluster:
            clusters[side] = ([on_side[c] for c in cluster], [lateral[c] for c in cluster])
    picked: dict[int, list[int]] = {}  # rows of points.xyz
    bias: dict[int, list[float]] = {}
    face_y: dict[int, float] = {LEFT: float("nan"), RIGHT: float("nan")}
    tops: dict[int, float] = {}
    dense = {s: _is_dense([band_z[m] for m in mem], config) for s, (mem, _) in clusters.items()}
    for side, (members, c_lat) in clusters.items():
        if dense[side]:
            c_z = [band_z[m] for m in members]
            face, y_face, tops[side] = _face_of_cluster_seq(
                c_lat, c_z, config.face_tolerance_m, config.sparse_top_margin_m
            )
            if face:
                picked[side] = [band_i[members[f]] for f in face]
                face_y[side] = y_face
                bias[side] = [0.0] * len(face)
    scan_top = _learned_top(tops, face_y, float("nan"))
    top_learned = scan_top if math.isfinite(scan_top) else top_z_m
    margin = config.sparse_top_margin_m
    sparse = [s for s in (LEFT, RIGHT) if s in clusters and not dense[s]]
    sparse.sort(key=lambda s: min(clusters[s][1]))
    for side in sparse:
        members, c_lat = clusters[side]
        c_z = [band_z[m] for m in members]
        rows = [band_i[m] for m in members]
        top = _sparse_top_seq(c_z, margin, top_learned)
        behind = _behind_top(points, rows, side, top, margin)
        face, y_face = _sparse_face_seq(c_lat, c_z, margin, top, behind)
        if face:
            picked[side] = [rows[f] for f in face]
            face_y[side] = y_face
            bias[side] = [_profile_bias(c_z[f], top, config) for f in face]
            if not math.isfinite(top_learned) and sum(v >= top - margin for v in c_z) >= 2:
                scan_top = top_learned = top
            continue
        if not math.isfinite(top):
            continue
        cut = top - margin
        at_top = [i for i in range(len(c_z)) if c_z[i] >= cut]
        if not at_top:
            continue
        t = min(at_top, key=c_lat.__getitem__)  # the first of the nearest, as np.argmin
        nb = _below_band_face(points, rows[t], side, c_lat[t], config)
        if nb >= 0:
            picked[side] = [nb]
            face_y[side] = abs(float(xyz[nb, 1]))
            bias[side] = [_profile_bias(float(xyz[nb, 2]), top, config)]
    chosen = [r for s in (LEFT, RIGHT) if s in picked for r in picked[s]]
    sides = [s for s in (LEFT, RIGHT) if s in picked for _ in picked[s]]
    sel = np.array(chosen, dtype=np.int64)
    sel_xyz = xyz[sel]
    return FacePoints(
        xyz=sel_xyz,
        side=np.array(sides, dtype=np.int8),
        stamps_ns=points.stamps_ns[sel],
        ray_index=points.ray_index[sel],
        scan_stamp_ns=points.scan_stamp_ns,
        n_band=len(band),
        face_y_m=face_y,
        sigma_m=_dot_sigma(sel_xyz, points.origin_m, config),
        bias_m=np.array(
            [b for s in (LEFT, RIGHT) if s in picked for b in bias[s]], dtype=np.float64
        ),
        top_z_m=scan_top,
    )


class FrameTop:
    """The frame's top height (base_link z, m) the recent dense faces showed: for far faces.

    A far face's few rays are told from its top by this height; a scan whose
    own dense face shows the top uses that, any other scan the median of the
    last ``n`` scans that showed it (NaN before the first).
    """

    def __init__(self, n: int = 50) -> None:
        self._recent: deque[float] = deque(maxlen=n)
        self._value = float("nan")

    def update(self, face: FacePoints) -> None:
        """Take the top height ``face`` showed, if it showed one."""
        if math.isfinite(face.top_z_m):
            self._recent.append(face.top_z_m)
            self._value = _median_seq(list(self._recent))

    @property
    def value(self) -> float:
        return self._value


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
    top = FrameTop()
    for scan in scans:
        n_scans += 1
        pts = scan_points_base(scan, mount)
        for k, v in pts.invalid.items():
            invalid[k] += v
        fp = frame_face_points(pts, config, top.value)
        top.update(fp)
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
