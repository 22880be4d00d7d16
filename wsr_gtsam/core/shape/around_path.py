"""The rectangle the robot drove inside: an outline that room walls and clutter cannot take.

The robot follows the frame on the glass (docs/design.md, "Frame dots"), so the
window's inner outline encloses its path, each edge about one follow distance
beyond it; whatever else the laser returns in the frame band lies beyond the
frame (room walls, boxes on the floor) or is scattered noise. So across each
side of the path the frame is the *innermost* line of dots that runs along that
side, within ``max_gap_m`` of the path, and all four sides lie about the same
distance beyond it. Dots farther out than the outline so found are what the far
side sees past the frame, and dots inside the path's loop are stray returns
over the glass: neither takes part in the fit nor in its checks. Dots between
the path and the outline that are not on it count against it, so a rectangle
put on a wall behind the frame (the frame's own dots inside it) or over an
L-shape (its notch inside it) is refused.
"""

from __future__ import annotations

import logging

import numpy as np
import numpy.typing as npt

from wsr_gtsam.config.schema import ShapeConfig
from wsr_gtsam.core.shape.common import WindowShape, _assign_to_edges, _prepare, _rot
from wsr_gtsam.core.shape.fit import _scale_levels
from wsr_gtsam.core.shape.rectangle import _rect_shape
from wsr_gtsam.errors import EstimationError, InputError
from wsr_gtsam.types import FloatArray

log = logging.getLogger(__package__)  # the package's logger, as fit.py

_GRID_M = 0.005  # density grid across a side (as the rectangle's own start, rectangle.py)
_MIN_HEADING_CONCENTRATION = 0.5  # |Σ l·e^{4iα}| / Σ l of a path along a rectangle's edges
# Far faces give a few dots per scan, seen at a grazing angle: an edge is covered in
# pieces of this length (a dot in every such piece along min_edge_coverage of it).
COVERAGE_PIECE_M = 0.05
_NEAR_FRACTION = 0.9  # of the dots between path and outline within gate_m of it (batch.py)


def path_heading(path_xy: FloatArray) -> float:
    """Direction (rad, modulo π/2) of a path that runs along a rectangle's edges.

    The mean of ``4α`` over the path's steps on the circle, weighted by their
    length (α: a step's direction): the runs along all four edges agree modulo
    π/2, the turns between them average out. Raises ``EstimationError`` when the
    steps do not agree (a path that follows no rectangle).
    """
    d = np.diff(path_xy, axis=0)
    length = np.hypot(d[:, 0], d[:, 1])
    total = float(length.sum())
    if total <= 0.0:
        raise EstimationError("no outline around the path: the robot did not move")
    z = np.sum(length * np.exp(4j * np.arctan2(d[:, 1], d[:, 0])))
    concentration = float(abs(z)) / total
    if concentration < _MIN_HEADING_CONCENTRATION:
        raise EstimationError(
            f"no outline around the path: its steps agree on no rectangle's directions "
            f"(concentration {concentration:.2f}, need {_MIN_HEADING_CONCENTRATION})"
        )
    return float(np.angle(z)) / 4.0


def inside_loop(xy: FloatArray, path_xy: FloatArray, chunk: int = 2048) -> npt.NDArray[np.bool_]:
    """Points ``(P, 2)`` inside the path closed end to start (non-zero winding number).

    Over several laps, each a little off the last, the winding number counts the
    laps around a point; any non-zero count is inside.
    """
    a = path_xy
    b = np.roll(path_xy, -1, axis=0)  # the last step closes the loop
    out = np.zeros(len(xy), dtype=bool)
    for s in range(0, len(xy), chunk):
        x, y = xy[s : s + chunk, 0:1], xy[s : s + chunk, 1:2]
        cross = (b[:, 0] - a[:, 0]) * (y - a[:, 1]) - (x - a[:, 0]) * (b[:, 1] - a[:, 1])
        up = (a[:, 1] <= y) & (b[:, 1] > y) & (cross > 0)
        down = (a[:, 1] > y) & (b[:, 1] <= y) & (cross < 0)
        out[s : s + chunk] = (up.sum(axis=1) - down.sum(axis=1)) != 0
    return out


def _innermost_line(
    n: FloatArray, t: FloatArray, span: tuple[float, float], config: ShapeConfig
) -> float | None:
    """Offset (m) of the innermost line of dots across one side, or None.

    ``n``: each dot's distance outward beyond the path, ``t``: its position
    along the side, ``span``: the path's extent along it. The density of ``n``
    (Gaussian bumps of σ = the loss scale) has a peak per line; the innermost
    peak whose dots (within three loss scales) reach along ``min_edge_coverage``
    of the span, in pieces of ``COVERAGE_PIECE_M``, is the frame. A stray dot
    covers one piece; a clutter box's face is short and a wall farther out.
    """
    if len(n) == 0:
        return None
    sig = config.loss_scale_m
    grid = np.arange(float(n.min()) - 3 * sig, float(n.max()) + 3 * sig + _GRID_M, _GRID_M)
    dens = np.exp(-0.5 * ((grid[:, None] - n[None, :]) / sig) ** 2).sum(axis=1)
    inner = dens[1:-1]
    peaks = np.flatnonzero((inner >= dens[:-2]) & (inner > dens[2:])) + 1
    lo, hi = span
    n_bins = max(int(np.ceil((hi - lo) / COVERAGE_PIECE_M)), 1)
    for k in peaks:  # increasing offset: innermost first
        on = np.abs(n - grid[k]) <= 3 * sig
        bins = np.unique(np.clip(((t[on] - lo) / COVERAGE_PIECE_M).astype(np.int64), 0, n_bins - 1))
        if len(bins) >= config.min_edge_coverage * n_bins:
            return float(grid[k])
    return None


_SIDES = ("−u", "+u", "−v", "+v")


def _start(
    xy: FloatArray,
    path: FloatArray,
    phi: float,
    config: ShapeConfig,
    max_gap_m: float,
    max_spread_m: float,
) -> FloatArray:
    """Rectangle parameters ``(c_x, c_y, φ, a, b)`` from the innermost line on each side."""
    R = _rot(phi)
    loc, pl = xy @ R, path @ R  # (u, v) along and across φ
    lo, hi = pl.min(axis=0), pl.max(axis=0)
    gaps = np.empty((2, 2))  # [axis, low/high side]: outward distance beyond the path
    for axis in (0, 1):
        t = loc[:, 1 - axis]
        span = (float(lo[1 - axis]), float(hi[1 - axis]))
        along = (t >= span[0]) & (t <= span[1])
        for j, sign in enumerate((-1.0, 1.0)):
            n = sign * (loc[:, axis] - (lo[axis] if sign < 0 else hi[axis]))
            cand = along & (n > -config.loss_scale_m) & (n <= max_gap_m)
            off = _innermost_line(n[cand], t[cand], span, config)
            if off is None:
                raise EstimationError(
                    f"no outline around the path: on its {_SIDES[2 * axis + j]} side no line "
                    f"of frame dots within {max_gap_m:g} m runs along "
                    f"{config.min_edge_coverage:.0%} of it"
                )
            gaps[axis, j] = off
    if float(np.ptp(gaps)) > max_spread_m:
        far = int(np.argmax(np.abs(gaps - np.median(gaps)).ravel()))
        raise EstimationError(
            "no outline around the path: its sides lie "
            + ", ".join(f"{g:.2f}" for g in gaps.ravel())
            + f" m beyond it (spread over {max_spread_m:g} m: the {_SIDES[far]} side's "
            "line is not the frame the robot followed)"
        )
    edges = np.stack([lo - gaps[:, 0], hi + gaps[:, 1]], axis=1)
    centre = R @ edges.mean(axis=1)
    half = (edges[:, 1] - edges[:, 0]) / 2
    return np.array([centre[0], centre[1], phi, half[0], half[1]])


def _outside(xy: FloatArray, p: FloatArray) -> FloatArray:
    """Distance (m) of each dot outside the rectangle ``p`` (≤ 0 inside)."""
    loc = (xy - p[:2]) @ _rot(float(p[2]))
    return np.asarray(np.maximum(np.abs(loc[:, 0]) - p[3], np.abs(loc[:, 1]) - p[4]), float)


def _params(shape: WindowShape) -> FloatArray:
    c, s = shape.center, shape.sides_m
    return np.array([c[0], c[1], shape.heading_rad, s[1] / 2, s[0] / 2])


def _fit_at(
    xy: FloatArray,
    path: FloatArray,
    phi: float,
    level: ShapeConfig,
    max_gap_m: float,
    max_spread_m: float,
    gate_m: float,
) -> tuple[WindowShape, int]:
    """The checked rectangle at one loss scale and how many dots beyond it were left out."""
    band = 3 * level.loss_scale_m
    p = _start(xy, path, phi, level, max_gap_m, max_spread_m)
    keep = _outside(xy, p) <= band
    for _ in range(5):
        shape, _rms = _rect_shape(xy[keep], p, level, COVERAGE_PIECE_M)
        p = _params(shape)
        new_keep = _outside(xy, p) <= band
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    near = _assign_to_edges(xy[keep], shape.corners)[1] <= gate_m
    frac = float(np.mean(near))
    if frac < _NEAR_FRACTION:
        raise EstimationError(
            f"no rectangle around the path: only {frac:.0%} of the {int(keep.sum())} dots "
            f"between it and the outline lie within {gate_m:g} m of it "
            f"(need {_NEAR_FRACTION:.0%}: not a rectangle)"
        )
    return shape, int((~keep).sum())


def fit_rectangle_around_path(
    dots_xy: npt.ArrayLike,
    path_xy: npt.ArrayLike,
    config: ShapeConfig,
    *,
    max_gap_m: float,
    max_spread_m: float,
    gate_m: float,
) -> WindowShape:
    """The rectangular window around the robot's path ``(N, 2)`` through dots ``(P, 2)`` (odom, m).

    Heading from the path (``path_heading``); each edge at the innermost line of
    dots beyond the path on its side, within ``max_gap_m`` of it, the four such
    distances within ``max_spread_m`` of each other; then the rectangle's Cauchy
    fit (``rectangle.py``) on the dots outside the path's loop and not beyond
    three loss scales outside the rectangle, repeated until that set settles. It
    is checked as ``fit_window``'s rectangle (inliers, corners; coverage in
    pieces of ``COVERAGE_PIECE_M``), and ≥ 90 % of those dots must lie within
    ``gate_m`` of it. As ``fit_window``, a drifted outline is tried at doubled
    loss scales. Raises ``EstimationError`` saying what is missing; never a
    made-up rectangle.
    """
    xy = _prepare(dots_xy, config, None)
    path = np.asarray(path_xy, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 2 or len(path) < 3:
        raise InputError(f"path: expected an (N ≥ 3, 2) array, got shape {path.shape}")
    if not np.all(np.isfinite(path)):
        raise InputError("path: NaN or inf coordinates")
    phi = path_heading(path)
    xy = xy[~inside_loop(xy, path)]
    if len(xy) < 20:
        raise EstimationError(f"no outline around the path: only {len(xy)} dots outside it")
    errors: list[str] = []
    for level in _scale_levels(config):
        try:
            shape, n_beyond = _fit_at(xy, path, phi, level, max_gap_m, max_spread_m, gate_m)
        except EstimationError as exc:
            errors.append(str(exc))
            continue
        log.info(
            "window around the path at loss scale %.3f m: %d of %d dots beyond it left out",
            level.loss_scale_m,
            n_beyond,
            len(xy),
        )
        return shape
    raise EstimationError(errors[0])
