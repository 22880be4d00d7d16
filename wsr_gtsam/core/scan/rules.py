"""Ray-geometry rules both extraction paths share (package-private to ``core.scan``)."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from wsr_gtsam.config.schema import ScanConfig
from wsr_gtsam.core.scan.records import (
    _GLASS_TOL_M,
    _MIN_FACE_TOL_M,
    INVALID_REASONS,
    LEFT,
    RIGHT,
    ScanPoints,
)
from wsr_gtsam.records import Mount, Scan
from wsr_gtsam.types import FloatArray, IntArray


def _stamp_name(scan: Scan) -> str:
    return f"scan at stamp {scan.stamp_ns} ns"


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


def _blind_bound(
    xyz: FloatArray, origin: FloatArray | None, step_rad: float, top: float, config: ScanConfig
) -> float:
    """Outward bound (m) of a far face's lone point that may lie on the frame's top; 0: it cannot.

    Consecutive rays meet a vertical face at ``Δz ≈ r²·δ/D`` apart (range r,
    lateral D from the laser, angular step δ). The face's part in the band,
    from ``frame_band_m[0]`` up to the ``top`` learned from the near side, is
    seen shifted by up to ``blind_tilt_rad``·D (bracket and floor tilt) at that
    range. Where Δz exceeds what remains of it, no ray need land on the in-band
    face: a face point of a scan whose side shows no ray on the top may be the
    ray that cleared the top edge and landed on the top (seen lower by the
    tilt), up to a frame top width (``top_width_max_m``) outward. Then its
    bound is that width, else 0 (a ray must have hit the face). The callers
    apply it only where the side has no point at the top: one ray lit the top
    there, and only one can (on the top, rays land ``Δz·D/h`` apart, far wider
    than a frame), so the face point is another.
    """
    if origin is None or not (math.isfinite(step_rad) and step_rad > 0.0 and math.isfinite(top)):
        return 0.0
    d = xyz - origin
    lat = abs(float(d[1]))
    if lat <= 0.0:
        return 0.0
    r2 = float(d[0]) ** 2 + float(d[1]) ** 2 + float(d[2]) ** 2
    spacing = r2 * step_rad / lat
    in_band = top - config.frame_band_m[0] - config.blind_tilt_rad * lat
    return config.top_width_max_m if spacing > in_band else 0.0


def _lone_bias(profile: float, blind: float) -> float:
    """A lone far point's signed bias bound: the blind-standoff bound where it is the larger."""
    return blind if blind > abs(profile) else profile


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


def _top_landed_to_face(
    points: ScanPoints, rows: list[int], side: int, config: ScanConfig
) -> list[int]:
    """A far face's rows, each that landed on the frame's top replaced by the face below it.

    A far ray that clears the top edge lands on the top, up to a frame width
    outward, at a height the near side cannot vouch for (a bracket's roll moves
    a far face's heights by its lateral distance times the roll, more than a low
    face is high). Its steeper neighbour passes the face lower: where that one
    returned just below the band (above the glass plane) and nearer by more than
    ``top_landed_sigmas`` σ of the two rays' lateral noise, but within a frame
    width, the two are not on one vertical face: the band point is on the top
    and the neighbour on the face. The neighbour is then taken instead. Within
    the noise the band point stays: the two agree on the face.
    """
    if points.origin_m is None or not math.isfinite(config.top_landed_sigmas):
        return rows
    xyz = points.xyz
    lo = config.frame_band_m[0]
    out: list[int] = []
    for row in rows:
        nb = _steeper_neighbour(xyz, points.ray_index, points.origin_m, row, side)
        swap = False
        if nb >= 0 and -_GLASS_TOL_M <= float(xyz[nb, 2]) < lo:
            lat, lat_nb = side * float(xyz[row, 1]), side * float(xyz[nb, 1])
            sig = _dot_sigma(xyz[[row, nb]], points.origin_m, config)
            tol = config.top_landed_sigmas * float(np.hypot(sig[0], sig[1]))
            swap = lat_nb > 0.0 and tol < lat - lat_nb <= config.top_width_max_m + tol
        out.append(nb if swap else row)
    return out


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


def _above_bead(
    face: list[int], lateral: list[float], z: list[float], y_face: float, config: ScanConfig
) -> tuple[list[int], float]:
    """A sparse near face's points above the glass corner's bead zone, and their median ``|y|``.

    A bead in the glass corner stands inward of the face up to its height
    (``bead_height_m`` bounds it): a near face (``y_face`` within
    ``near_face_max_m``) with too few rays for the dense rule (a dark frame's
    dropouts) is read inward when its lowest rays land on the bead. With at
    least ``near_face_min_points`` of the face above that zone those alone are
    the face; else ``face`` and ``y_face`` as they are (its bead-zone points carry
    their bias bound). ``face`` indexes ``lateral`` and ``z`` (m).
    """
    if not y_face <= config.near_face_max_m:
        return face, y_face
    up = [i for i in face if z[i] >= config.bead_height_m]
    if len(up) == len(face) or len(up) < config.near_face_min_points:
        return face, y_face
    return up, _median_seq([lateral[i] for i in up])


def _bead_reference(z: float, top: float, config: ScanConfig) -> bool:
    """Is a near face's point at height ``z`` on its plain vertical part (the reference)?

    Above the bead zone (``bead_height_m``) and ``near_edge_guard_m`` below the
    frame's ``top`` (m, base_link z; NaN: unknown, never): there it is neither
    on a bead in the glass corner nor on a rounded or bevelled top edge.
    """
    return config.bead_height_m <= z < top - config.near_edge_guard_m


def _bead_samples(
    face: list[int], lateral: list[float], z: list[float], top: float, config: ScanConfig
) -> list[float]:
    """Offsets (m, + outward) of a sparse near face's bead-zone points from its plain part.

    ``face`` indexes ``lateral`` and ``z`` (m). A face with points both below
    ``bead_height_m`` and on its plain part (:func:`_bead_reference`, under
    the ``top``) gives, for each low point, its ``|y|`` less the median ``|y|``
    of the plain part: samples of where a ray landing low in the glass corner
    lies against the face. One scan of a dark or low near face gives one or
    two rays, too few to tell a bead from noise; the samples of many scans
    (:class:`~wsr_gtsam.core.scan.FrameTop`) can.
    """
    up = [lateral[i] for i in face if _bead_reference(z[i], top, config)]
    if not up:
        return []
    y_up = _median_seq(up)
    return [lateral[i] - y_up for i in face if z[i] < config.bead_height_m]


def _near_bead_face(
    face: list[int],
    lateral: list[float],
    z: list[float],
    y_face: float,
    bead_offset_m: float,
    config: ScanConfig,
) -> tuple[list[int], float, float]:
    """A sparse near face read past the glass corner's bead: its points, ``|y|`` and a shift (m).

    Without a learned bead (``bead_offset_m`` NaN) as :func:`_above_bead`, shift 0.
    With one (the median offset of the bead zone's points from the face above,
    learned across scans, < 0: inward), the points above ``bead_height_m`` alone
    are the face when there is any; a face of bead-zone points only is moved
    outward by the learned offset (the returned shift, to add to ``|y|``): a
    dark frame's single rays land on the bead as often as on the face above,
    and dropping those scans would leave whole stretches of an edge without
    dots.
    """
    if not (y_face <= config.near_face_max_m and math.isfinite(bead_offset_m)):
        kept, y = _above_bead(face, lateral, z, y_face, config)
        return kept, y, 0.0
    up = [i for i in face if z[i] >= config.bead_height_m]
    if up:
        return up, _median_seq([lateral[i] for i in up]), 0.0
    return face, y_face - bead_offset_m, -bead_offset_m


def _learned_bead_offset(samples: FloatArray, min_samples: int) -> float:
    """The bead zone's offset from the face (m, < 0) the samples show; NaN: no bead seen.

    ``samples`` are the offsets of recent scans (:func:`_bead_samples`,
    :func:`_dense_above_bead`). A bead is seen when there are at least
    ``min_samples`` and their median lies inward of the face by more than
    twice its standard error (1.25 × robust σ over the root of the count); on
    a plain face the low points are face points and their median is 0.
    """
    n = len(samples)
    if n < max(min_samples, 1):
        return float("nan")
    med = float(np.median(samples))
    spread = 1.4826 * float(np.median(np.abs(samples - med)))
    se = 1.2533 * spread / math.sqrt(n)
    return med if med < -max(2.0 * se, _MIN_FACE_TOL_M) else float("nan")


def _bead_seen(
    lateral: list[float], z: list[float], face: list[int], y_face: float, config: ScanConfig
) -> bool:
    """Do a dense cluster's points below the bead zone lie inward of its face above it?

    ``face`` (indices into ``lateral``/``z``, m) is the face taken above
    ``bead_height_m`` at ``|y|`` = ``y_face``. The cluster's points below that
    height within ``bead_height_m`` inward of it (a gasket or sealant bead in
    the glass corner) are a bead when their median lies inward of the face by
    more than twice the face's own spread over their count's root: on a plain
    face they are face points, and dropping them only loses data.
    """
    low = [lateral[i] - y_face for i in _bead_zone(lateral, z, y_face, config)]
    if not low:
        return False
    spread = 1.4826 * _median_seq([abs(lateral[i] - y_face) for i in face])
    return _median_seq(low) < -max(2.0 * spread / math.sqrt(len(low)), _MIN_FACE_TOL_M)


def _bead_zone(
    lateral: list[float], z: list[float], y_face: float, config: ScanConfig
) -> list[int]:
    """Indices of a cluster's points in the bead zone of a face at ``|y|`` = ``y_face`` (m).

    The points below ``bead_height_m`` within ``bead_height_m`` inward of the
    face (and ``face_tolerance_m`` outward): where a bead in the glass corner
    would put them.
    """
    return [
        i
        for i in range(len(z))
        if z[i] < config.bead_height_m
        and -config.bead_height_m - config.face_tolerance_m <= lateral[i] - y_face
        and lateral[i] - y_face <= config.face_tolerance_m
    ]


def _dense_above_bead(
    lateral: list[float],
    z: list[float],
    face: list[int],
    y_face: float,
    top: float,
    bead_offset_m: float,
    config: ScanConfig,
) -> tuple[bool, list[float]]:
    """Is a dense face taken above the bead zone? And its bead samples for the learned state.

    ``face`` (indices, ``|y|`` = ``y_face``) is the face found above
    ``bead_height_m``. With a bead learned across scans (``bead_offset_m``
    finite) one point there suffices, unless the cluster's low points all lie
    beyond a bead's reach of it (:func:`_bead_zone` empty: those are the face,
    and the points above it the top's); without, ``near_face_min_points`` and
    this scan's own evidence (:func:`_bead_seen`). The samples are the bead
    zone's offsets from the face's plain part (:func:`_bead_reference` under
    the ``top``, m), of a near face (``near_face_max_m``) only.
    """
    if not face:
        return False, []
    near = y_face <= config.near_face_max_m
    ref = [lateral[i] for i in face if _bead_reference(z[i], top, config)]
    samples: list[float] = []
    if near and ref:
        y_ref = _median_seq(ref)
        samples = [lateral[i] - y_ref for i in _bead_zone(lateral, z, y_ref, config)]
    if near and math.isfinite(bead_offset_m):
        # a bead stands within its height inward of the face: low points of the
        # cluster none of which lies there are a face farther in, not a bead
        low = any(v < config.bead_height_m for v in z)
        return (not low or bool(_bead_zone(lateral, z, y_face, config))), samples
    use = len(face) >= config.near_face_min_points and _bead_seen(lateral, z, face, y_face, config)
    return use, samples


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


def _median_seq(values: list[float]) -> float:
    """``np.median`` of a non-empty list of finite floats (the mean of the middle two)."""
    s = sorted(values)
    m = len(s) // 2
    return s[m] if len(s) % 2 else (s[m - 1] + s[m]) / 2


# ----------------------------------------------------------- far points by the ray's height
# A far return's range noise moves it along its ray, which descends at φ: laterally by
# δr·cos φ, in height by −δr·sin φ. A height threshold on the noisy point slices a ray's
# cloud by its range noise (above the cut δr < 0, inward; below, outward), and at a
# constant standoff the same ray meets the face at the same height every scan: the
# classes' dots are biased, not noisy. So far points are classified by the height their
# ray has at the face's lateral distance, which their own noise does not move
# (docs/design.md, Frame dots).


def _ray_height_at(xyz: FloatArray, origin: FloatArray, side: int, d_face: float) -> float:
    """Height (m, base_link z) the ray of point ``xyz`` has at the face's ``|y|`` = ``d_face``.

    The ray runs from the laser ``origin`` through the point; its height at the
    lateral distance ``d_face`` (m, from base_link's x axis on ``side``) is
    ``z_o + (z − z_o)·L_face/L_point``, lateral distances from the laser.
    """
    oy, oz = float(origin[1]), float(origin[2])
    lat_p = side * (float(xyz[1]) - oy)
    lat_f = d_face - side * oy
    z = float(xyz[2])
    if lat_p <= 0.0 or lat_f <= 0.0:
        return z
    return oz + (z - oz) * (lat_f / lat_p)


def _far_face_ref(lateral: list[float], face: list[int], k: int, prior: float, tol: float) -> float:
    """The far face's ``|y|`` (m) that point ``face[k]``'s ray height is taken at; NaN: none.

    The face learned from the recent scans (``prior``, NaN: none) where it agrees
    with this scan's face (its median ``|y|`` within ``tol``); else the median of
    this scan's other face points: either is independent of this point's own range
    noise. A lone point without a prior has none (its own height is used).
    """
    others = [lateral[i] for j, i in enumerate(face) if j != k]
    here = _median_seq([lateral[i] for i in face])
    if math.isfinite(prior) and abs(here - prior) <= tol:
        return prior
    return _median_seq(others) if others else float("nan")


def _far_class_heights(
    points: ScanPoints,
    rows: list[int],
    lateral: list[float],
    z: list[float],
    face: list[int],
    side: int,
    prior: float,
    config: ScanConfig,
) -> list[float]:
    """Per point of a far face (``face`` indexes ``rows``/``lateral``/``z``): its class height.

    The height (m) its ray has at the face (:func:`_ray_height_at` at
    :func:`_far_face_ref`), what the profile-bias zones and the band's floor read
    for a far point; its own ``z`` without the laser's position or a face to
    project on. ``prior`` (m, NaN: none) is the far face learned across scans.
    """
    if points.origin_m is None:
        return [z[i] for i in face]
    sig = _dot_sigma(points.xyz[[rows[i] for i in face]], points.origin_m, config)
    tol = 3.0 * float(np.max(sig)) if len(sig) else 0.0
    out: list[float] = []
    for k, i in enumerate(face):
        d = _far_face_ref(lateral, face, k, prior, tol)
        if math.isfinite(d):
            out.append(_ray_height_at(points.xyz[rows[i]], points.origin_m, side, d))
        else:
            out.append(z[i])
    return out


def _band_rows(points: ScanPoints, config: ScanConfig, far_face: dict[int, float]) -> IntArray:
    """Rows of ``points`` in the frame band: by z, and a far face's points by their ray's height.

    A point below the band's floor within a far face's reach (``|y|`` within 3 σ
    of its lateral noise plus a bead's and a top edge's size of the face learned
    across scans, ``far_face``: side → ``|y|``, m) is in the band when its ray's
    height at that face (:func:`_ray_height_at`) is: the floor would otherwise
    cut the cloud of a ray landing just above it along the range noise, keeping
    its inward part. Only added, never removed: a face learned a few mm off
    would drop a whole ray's returns every scan, and with them what corrects it.
    """
    lo, hi = config.frame_band_m
    xyz = points.xyz
    z = xyz[:, 2]
    inside = (z >= lo) & (z <= hi)
    if points.origin_m is None or not far_face:
        return np.flatnonzero(inside)
    sig = _dot_sigma(xyz, points.origin_m, config)
    reach = 3.0 * sig + config.bead_height_m + config.top_edge_m
    for side, d in far_face.items():
        if not (math.isfinite(d) and d > config.near_face_max_m):
            continue
        near_d = (side * xyz[:, 1] > 0.0) & (np.abs(np.abs(xyz[:, 1]) - d) <= reach)
        # below the floor by a few mm at most: the range noise moves a far point by σ·sin φ
        near_d &= (z >= lo - 0.01) & (z < lo)
        for row in np.flatnonzero(near_d).tolist():
            h = _ray_height_at(xyz[row], points.origin_m, side, d)
            inside[row] = lo <= h <= hi
    return np.flatnonzero(inside)


def _select_heights(
    points: ScanPoints, rows: list[int], z: list[float], side: int, prior: float, config: ScanConfig
) -> list[float]:
    """Heights (m) a sparse cluster's points are told from the frame's top by.

    Within a far face's reach of the face learned across scans (``prior``,
    ``|y|`` m beyond ``near_face_max_m``; as :func:`_band_rows`), the height of
    the point's ray at that face (:func:`_ray_height_at`): a cut below the top on
    the noisy height would keep the outward part of a ray landing just under
    it. A point on the top lies beyond the face, so its ray is higher still
    there. Every other point by its own ``z``.
    """
    if points.origin_m is None or not (math.isfinite(prior) and prior > config.near_face_max_m):
        return list(z)
    xyz = points.xyz
    sig = _dot_sigma(xyz[rows], points.origin_m, config)
    reach = 3.0 * sig + config.bead_height_m + config.top_edge_m
    out: list[float] = []
    for k, row in enumerate(rows):
        if abs(abs(float(xyz[row, 1])) - prior) <= float(reach[k]):
            out.append(_ray_height_at(xyz[row], points.origin_m, side, prior))
        else:
            out.append(z[k])
    return out
