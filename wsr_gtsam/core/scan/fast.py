"""The fast extraction the estimator runs: the same points as ``core.scan.reference``."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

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
    _invalid_counts,
    _is_dense,
    _learned_bead_offset,
    _learned_top,
    _lone_bias,
    _lone_ray_ok,
    _median_seq,
    _near_bead_face,
    _profile_bias,
    _ray_directions,
    _ray_offsets_ns,
    _select_heights,
    _stamp_name,
    _top_landed_to_face,
)
from wsr_gtsam.errors import EstimationError, InputError
from wsr_gtsam.records import Mount, Scan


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
    lateral: list[float], z: list[float], tol: float, margin: float, floor: float = -math.inf
) -> tuple[list[int], float, float]:
    """``_face_of_cluster`` on lists (same steps, same order of float operations)."""
    n = len(z)
    hi_cut = max(z) - margin
    z_cut = _median_seq([v for v in z if v >= hi_cut]) - margin
    lowest = [i for i in range(n) if z[i] < z_cut]
    third = max(1, n // 3)
    if not 0 < len(lowest) < third:
        lowest = sorted(range(n), key=z.__getitem__)[:third]
    lowest = [i for i in lowest if z[i] >= floor]
    if not lowest:  # all on the bead: the lowest third of the points above it
        up = [i for i in range(n) if z[i] >= floor]
        lowest = sorted(up, key=z.__getitem__)[: max(1, len(up) // 3)]
    if not lowest:
        return [], float("nan"), float("nan")
    y_face = _median_seq([lateral[i] for i in lowest])
    dev = [abs(v - y_face) for v in lateral]
    near = sorted(dev[i] for i in range(n) if dev[i] <= tol and z[i] >= floor)
    # np.quantile(near, 0.5, method="lower") is the element at floor((n − 1)/2)
    sigma = 1.4826 * near[(len(near) - 1) // 2] if near else tol
    tol = min(tol, max(3.0 * sigma, _MIN_FACE_TOL_M))
    on_face = [dev[i] <= tol and z[i] >= floor for i in range(n)]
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


def _dense_face_seq(
    lateral: list[float], z: list[float], config: ScanConfig, bead_offset_m: float = math.nan
) -> tuple[list[int], float, float, list[float]]:
    """``_dense_face`` on lists: the dense face above the glass corner's bead zone if it can."""
    tol, margin = config.face_tolerance_m, config.sparse_top_margin_m
    if min(z) < config.bead_height_m:
        face, y_face, top = _face_of_cluster_seq(lateral, z, tol, margin, config.bead_height_m)
        use, samples = _dense_above_bead(lateral, z, face, y_face, top, bead_offset_m, config)
        if use:
            return face, y_face, top, samples
        return (*_face_of_cluster_seq(lateral, z, tol, margin), samples)
    return (*_face_of_cluster_seq(lateral, z, tol, margin), [])


def frame_face_points(
    points: ScanPoints,
    config: ScanConfig,
    top_z_m: float = float("nan"),
    bead_offset_m: float = float("nan"),
    far_face_m: dict[int, float] | None = None,
) -> FacePoints:
    """Band filter on base_link z, then per side the nearest cluster's vertical face.

    Dense clusters first: their top's height tells the sparse (far) faces from
    their tops; ``top_z_m`` (m, base_link z) is used when no dense face of this
    scan shows it. ``bead_offset_m`` is the bead learned across scans
    (:class:`FrameTop`; NaN: none), what a near face is read past. Clutter far
    away in the same band (room walls) and the opposite frame on the other side
    are separate clusters in ``|y|``; a lone nearer point (fewer than
    ``config.min_cluster_points``) is skipped as noise. A far point's band and
    profile zone are read at the height its ray has at the far face
    (``far_face_m``: side → ``|y|`` learned across scans, m, :class:`FrameTop`;
    else this scan's other face points), not at its own noisy height.
    """
    xyz = points.xyz
    far = far_face_m if far_face_m is not None else {}
    band = _band_rows(points, config, far)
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
    shift: dict[int, float] = {}  # outward |y| shift of a side's points (a learned bead)
    samples: list[float] = []  # the near face's bead-zone offsets from its plain part
    dense = {s: _is_dense([band_z[m] for m in mem], config) for s, (mem, _) in clusters.items()}
    for side, (members, c_lat) in clusters.items():
        if dense[side]:
            c_z = [band_z[m] for m in members]
            face, y_face, tops[side], dense_samples = _dense_face_seq(
                c_lat, c_z, config, bead_offset_m
            )
            samples += dense_samples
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
        z_sel = _select_heights(points, rows, c_z, side, far.get(side, math.nan), config)
        face, y_face = _sparse_face_seq(c_lat, z_sel, margin, top, behind)
        if face:
            if y_face <= config.near_face_max_m:
                samples += _bead_samples(face, c_lat, c_z, top, config)
            face, y_face, shift[side] = _near_bead_face(
                face, c_lat, c_z, y_face, bead_offset_m, config
            )
            picked[side] = [rows[f] for f in face]
            face_y[side] = y_face
            z_class = [c_z[f] for f in face]
            if y_face > config.near_face_max_m:  # a far face: by its rays' heights there
                z_class = _far_class_heights(
                    points, rows, c_lat, c_z, face, side, far.get(side, math.nan), config
                )
            bias[side] = [_profile_bias(v, top, config) for v in z_class]
            if not any(v >= top - margin for v in c_z):  # no ray of this side on the top
                bias[side] = [
                    _lone_bias(
                        b,
                        _blind_bound(
                            xyz[rows[f]], points.origin_m, points.angle_step_rad, top, config
                        ),
                    )
                    for f, b in zip(face, bias[side], strict=True)
                ]
            if y_face > config.near_face_max_m:  # a far face: rays that landed on the top
                was = picked[side]
                now = _top_landed_to_face(points, was, side, config)
                if now != was:
                    picked[side] = now
                    face_y[side] = _median_seq([abs(float(xyz[r, 1])) for r in now])
                    bias[side] = [
                        b if r == w else _profile_bias(float(xyz[r, 2]), top, config)
                        for r, w, b in zip(now, was, bias[side], strict=True)
                    ]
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
    moved = [s * shift.get(s, 0.0) for s in (LEFT, RIGHT) if s in picked for _ in picked[s]]
    if any(moved):
        sel_xyz[:, 1] += np.array(moved, dtype=np.float64)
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
        bead_samples_m=tuple(samples),
    )


class FrameTop:
    """What the recent scans showed of the frame's profile: the top's height and the bead.

    A far face's few rays are told from its top by the top's height (base_link
    z, m): a scan whose own dense face shows the top uses that, any other scan
    the median of the last ``n`` scans that showed it (``value``, NaN before
    the first). ``bead_offset_m`` is where the near face's bead-zone points lie
    against the face above them (m, < 0: inward; NaN: no bead seen), learned
    from the last ``scan.bead_learn_points`` samples (``rules._learned_bead_offset``),
    refreshed every ``scan.bead_learn_min_points // 2`` new ones. ``far_face_m``
    is each side's far face (``|y|`` beyond ``scan.near_face_max_m``, m): the
    median of the last ``n_far`` scans' (about two seconds of a lap, while the
    robot keeps its standoff), what far points' rays are read at
    (``rules._far_class_heights``).
    """

    def __init__(self, config: ScanConfig | None = None, n: int = 50, n_far: int = 20) -> None:
        cfg = config if config is not None else ScanConfig()
        self._recent: deque[float] = deque(maxlen=n)
        self._value = float("nan")
        self._bead: deque[float] = deque(maxlen=max(cfg.bead_learn_points, 1))
        self._cfg = cfg
        self._bead_offset = float("nan")
        self._bead_new = 0  # samples since the learned offset was last refreshed
        self._far: dict[int, deque[float]] = {LEFT: deque(maxlen=n_far), RIGHT: deque(maxlen=n_far)}
        self._far_face: dict[int, float] = {}

    def update(self, face: FacePoints) -> None:
        """Take the top height ``face`` showed, if it showed one, and its bead samples."""
        if math.isfinite(face.top_z_m):
            self._recent.append(face.top_z_m)
            self._value = _median_seq(list(self._recent))
        for side, recent in self._far.items():
            y = face.face_y_m.get(side, math.nan)
            if math.isfinite(y) and y > self._cfg.near_face_max_m and np.any(face.side == side):
                recent.append(y)
                self._far_face[side] = _median_seq(list(recent))
        if face.bead_samples_m:
            self._bead.extend(face.bead_samples_m)
            self._bead_new += len(face.bead_samples_m)
            # refreshed every bead_learn_min_points / 2 new samples: a median of the
            # whole window each scan would cost as much as the scan's extraction
            if self._bead_new >= max(1, self._cfg.bead_learn_min_points // 2):
                self._bead_new = 0
                self._bead_offset = _learned_bead_offset(
                    np.fromiter(self._bead, dtype=np.float64, count=len(self._bead)),
                    self._cfg.bead_learn_min_points,
                )

    @property
    def value(self) -> float:
        return self._value

    @property
    def bead_offset_m(self) -> float:
        return self._bead_offset

    @property
    def far_face_m(self) -> dict[int, float]:
        return dict(self._far_face)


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
    top = FrameTop(config)
    for scan in scans:
        n_scans += 1
        pts = scan_points_base(scan, mount)
        for k, v in pts.invalid.items():
            invalid[k] += v
        fp = frame_face_points(pts, config, top.value, top.bead_offset_m, top.far_face_m)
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
