"""The reference extraction: plain numpy, written to read like docs/design.md, "Frame dots".

The fast path (``core.scan.fast``) must give the same points; tests hold the two equal."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from wsr_gtsam.config.schema import ScanConfig
from wsr_gtsam.core.scan.records import (
    _MIN_FACE_TOL_M,
    INVALID_REASONS,
    LEFT,
    RIGHT,
    FacePoints,
    ScanPoints,
)
from wsr_gtsam.core.scan.rules import (
    _band_rows,
    _bead_samples,
    _behind_top,
    _below_band_face,
    _blind_bound,
    _dense_above_bead,
    _dot_sigma,
    _far_class_heights,
    _is_dense,
    _learned_top,
    _lone_bias,
    _lone_ray_ok,
    _near_bead_face,
    _profile_bias,
    _select_heights,
    _stamp_name,
    _top_landed_to_face,
)
from wsr_gtsam.errors import InputError
from wsr_gtsam.records import Mount, Scan
from wsr_gtsam.types import FloatArray, IntArray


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


def _face_of_cluster(
    lateral: FloatArray, z: FloatArray, tol: float, margin: float, floor: float = -math.inf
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
    Points below ``floor`` (m, z) neither seed nor join the face (``_dense_face``).
    """
    # The lowest third, not half: far away the face has few rays and the top many.
    # Fewer points than that clearly below the top's flat run are the face alone
    # (a low face seen from near gets two or three rays, its wide top a dozen).
    high = z >= float(np.max(z)) - margin
    below = np.flatnonzero(z < float(np.median(z[high])) - margin)
    third = max(1, len(z) // 3)
    lowest = below if 0 < len(below) < third else np.argsort(z, kind="stable")[:third]
    # points below ``floor`` (a bead's zone, see ``_dense_face``) are never the face
    above = z >= floor
    lowest = lowest[above[lowest]]
    if len(lowest) == 0:  # all on the bead: the lowest third of the points above it
        up = np.flatnonzero(above)
        lowest = up[np.argsort(z[up], kind="stable")[: max(1, len(up) // 3)]]
    if len(lowest) == 0:
        return np.zeros(0, dtype=np.int64), float("nan"), float("nan")
    y_face = float(np.median(lateral[lowest]))
    dev = np.abs(lateral - y_face)
    # Shrink the tolerance to the face's own spread (MAD): on clean data a top
    # point a few mm outward of the edge must not pass as face.
    # The lower median: with two points, one face and one top, it is the face's 0.
    near = dev[(dev <= tol) & above]
    sigma = 1.4826 * float(np.quantile(near, 0.5, method="lower")) if len(near) else tol
    tol = min(tol, max(3.0 * sigma, _MIN_FACE_TOL_M))
    on_face = (dev <= tol) & above
    beyond = lateral > y_face + tol
    z_top = float("nan")
    if np.any(beyond):
        z_top = float(np.median(z[beyond]))
        on_face &= z < z_top - tol
    idx = np.flatnonzero(on_face)
    if len(idx) == 0:
        return idx, float("nan"), z_top
    return idx, float(np.median(lateral[idx])), z_top


def _dense_face(
    lateral: FloatArray, z: FloatArray, config: ScanConfig, bead_offset_m: float = math.nan
) -> tuple[IntArray, float, float, list[float]]:
    """The face of a dense cluster, taken above the glass corner's bead zone when it can.

    A gasket or sealant bead in the glass corner stands inward of the inner face
    up to its height (``scan.bead_height_m`` bounds it). The near face's lowest
    rays land on it, and a face taken from the lowest points would be read
    inward of the true one. So ``_face_of_cluster`` is run on the points above
    that zone when ``rules._dense_above_bead`` says so (a bead learned across
    scans, ``bead_offset_m``, or this scan's points below lying inward of the
    face above); a low face with fewer, or a plain face, keeps the whole
    cluster. Also returns the bead zone's offsets, samples for the learned bead.
    """
    tol, margin = config.face_tolerance_m, config.sparse_top_margin_m
    if float(np.min(z)) < config.bead_height_m:
        face, y_face, top = _face_of_cluster(lateral, z, tol, margin, config.bead_height_m)
        use, samples = _dense_above_bead(
            lateral.tolist(), z.tolist(), face.tolist(), y_face, top, bead_offset_m, config
        )
        if use:
            return face, y_face, top, samples
        return (*_face_of_cluster(lateral, z, tol, margin), samples)
    return (*_face_of_cluster(lateral, z, tol, margin), [])


def frame_face_points_reference(
    points: ScanPoints,
    config: ScanConfig,
    top_z_m: float = float("nan"),
    bead_offset_m: float = float("nan"),
    far_face_m: dict[int, float] | None = None,
) -> FacePoints:
    """Readable reference of :func:`frame_face_points` (the tests hold the fast one to it).

    Band filter on base_link z, then per side the nearest cluster's vertical face.
    Dense clusters first: their top's height tells the sparse (far) faces from
    their tops; ``top_z_m`` is used when no dense face of this scan shows it.
    A sparse near face is read past the glass corner's bead learned across scans
    (``bead_offset_m``, m, < 0; NaN: none): ``rules._near_bead_face``. A far
    point's band and profile zone are read at the height its ray has at the far
    face (``far_face_m``: side → ``|y|`` learned across scans, m; else this
    scan's other face points): ``rules._band_rows``, ``rules._far_class_heights``.

    Clutter far away in the same band (room walls) and the opposite frame on the
    other side are separate clusters in ``|y|``; a lone nearer point (fewer than
    ``config.min_cluster_points``) is skipped as noise.
    """
    z = points.xyz[:, 2]
    far = far_face_m if far_face_m is not None else {}
    band = _band_rows(points, config, far)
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
    shift: dict[int, float] = {}  # outward |y| shift of a side's points (a learned bead)
    samples: list[float] = []  # the near face's bead-zone offsets from its plain part
    dense = {s: _is_dense(z[rows].tolist(), config) for s, (rows, _) in clusters.items()}
    for side, (rows, lateral) in clusters.items():
        if dense[side]:
            face, y_face, tops[side], dense_samples = _dense_face(
                lateral, z[rows], config, bead_offset_m
            )
            samples += dense_samples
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
        z_sel = _select_heights(
            points, rows.tolist(), z[rows].tolist(), side, far.get(side, math.nan), config
        )
        face, y_face = _sparse_face(
            lateral, np.asarray(z_sel, dtype=np.float64), margin, top, behind
        )
        if len(face):
            lat_l, z_l = lateral.tolist(), z[rows].tolist()
            if y_face <= config.near_face_max_m:
                samples += _bead_samples(face.tolist(), lat_l, z_l, top, config)
            kept, y_face, shift[side] = _near_bead_face(
                face.tolist(), lat_l, z_l, y_face, bead_offset_m, config
            )
            face = np.asarray(kept, dtype=np.int64)
            picked[side], face_y[side] = rows[face], y_face
            z_class = z[rows[face]].tolist()
            if y_face > config.near_face_max_m:  # a far face: by its rays' heights there
                z_class = _far_class_heights(
                    points,
                    rows.tolist(),
                    lat_l,
                    z_l,
                    face.tolist(),
                    side,
                    far.get(side, math.nan),
                    config,
                )
            bias[side] = [_profile_bias(v, top, config) for v in z_class]
            if not np.any(z[rows] >= top - margin):  # no ray of this side on the top
                step = points.angle_step_rad
                bias[side] = [
                    _lone_bias(
                        b, _blind_bound(points.xyz[int(r)], points.origin_m, step, top, config)
                    )
                    for r, b in zip(rows[face], bias[side], strict=True)
                ]
            if y_face > config.near_face_max_m:  # a far face: rays that landed on the top
                was = picked[side].tolist()
                now = _top_landed_to_face(points, was, side, config)
                if now != was:
                    picked[side] = np.asarray(now, dtype=np.int64)
                    face_y[side] = float(np.median(np.abs(points.xyz[picked[side], 1])))
                    bias[side] = [
                        b if r == w else _profile_bias(float(points.xyz[r, 2]), top, config)
                        for r, w, b in zip(now, was, bias[side], strict=True)
                    ]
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
    moved = np.array([s * shift.get(s, 0.0) for s in side_arr.tolist()], dtype=np.float64)
    if np.any(moved != 0.0):
        xyz[:, 1] += moved  # points.xyz[sel] is a copy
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
        bead_samples_m=tuple(samples),
    )
