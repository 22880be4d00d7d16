"""What the shape fits share: :class:`WindowShape`, dot preparation, local directions,
robust-fit helpers and the inlier, coverage and corner-support checks.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from wsr_gtsam.config.schema import ShapeConfig
from wsr_gtsam.errors import EstimationError, InputError
from wsr_gtsam.types import FloatArray

_MIN_DOTS = 20
_MAX_SEGMENT_RADIUS_M = 0.2  # keeps 0.6 m edges (an L's notch) resolvable
_MIN_LINEARITY = 0.8  # (λ1 − λ2)/(λ1 + λ2) of a neighbourhood that is an edge


@dataclass(frozen=True)
class WindowShape:
    """A fitted window outline in ``odom`` (m, rad)."""

    kind: Literal["rectangle", "polygon"]
    corners: FloatArray  # (M, 2) counter-clockwise
    sides_m: FloatArray  # rectangle: (2,) shorter first; polygon: (M,) edge i = corner i → i+1
    center: FloatArray  # (2,)
    heading_rad: float  # rectangle: direction of the longer side, in (−π/2, π/2]
    rms_m: float  # RMS distance of inlier dots to their edges
    edge_rms_m: FloatArray  # (M,) per edge i = corner i → i+1
    sides_std_m: FloatArray  # same shape as sides_m
    corners_std_m: FloatArray  # (M, 2)
    n_dots: int
    uncertainty_method: str
    loss_scale_m: float = 0.0  # robust scale the fit settled at (> nominal: twisted outline)
    heading_std_rad: float = float("nan")  # σ of heading_rad (the window graph's marginal)


# --------------------------------------------------------------------------- helpers


def _prepare(
    dots_xy: npt.ArrayLike, config: ShapeConfig, order: npt.ArrayLike | None
) -> FloatArray:
    xy = np.asarray(dots_xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise InputError(f"frame dots: expected an (P, 2) array, got shape {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise InputError("frame dots: NaN or inf coordinates")
    if order is not None:
        key = np.asarray(order)
        if key.shape != (len(xy),):
            raise InputError(f"frame dots: order must be ({len(xy)},), got {key.shape}")
        xy = xy[np.argsort(key, kind="stable")]
    if len(xy) < _MIN_DOTS:
        raise EstimationError(f"no outline: only {len(xy)} frame dots (need {_MIN_DOTS})")
    if len(xy) > config.max_fit_dots:
        # Evenly along the trajectory order: keeps every edge's share of the dots.
        idx = np.linspace(0, len(xy) - 1, config.max_fit_dots).round().astype(np.int64)
        xy = xy[idx]
    return xy


def _voxel(xy: FloatArray, cell: float) -> FloatArray:
    """Mean of the dots in each grid cell (deterministic thinning for segmentation)."""
    keys = np.floor(xy / cell).astype(np.int64)
    keys -= keys.min(axis=0)
    # one integer per cell, ordered as the (column, row) pairs are: np.unique's cells
    _, inv = np.unique(keys[:, 0] * (int(keys[:, 1].max()) + 1) + keys[:, 1], return_inverse=True)
    inv = inv.ravel()
    cnt = np.bincount(inv)
    return np.stack([np.bincount(inv, xy[:, 0]) / cnt, np.bincount(inv, xy[:, 1]) / cnt], axis=1)


def _local_directions(pts: FloatArray, radius: float) -> tuple[FloatArray, FloatArray]:
    """Per point: direction angle (mod π) and linearity in [0, 1] of its neighbourhood."""
    tree = cKDTree(pts)
    k = int(min(32, len(pts)))
    dist, nb = tree.query(pts, k=k)
    w = (dist <= radius).astype(np.float64)
    nbp = pts[nb]  # (n, k, 2)
    cnt = np.maximum(w.sum(axis=1), 1.0)
    mean = (nbp * w[..., None]).sum(axis=1) / cnt[:, None]
    d = (nbp - mean[:, None, :]) * w[..., None]
    cxx = (d[..., 0] ** 2).sum(axis=1)
    cyy = (d[..., 1] ** 2).sum(axis=1)
    cxy = (d[..., 0] * d[..., 1]).sum(axis=1)
    alpha = 0.5 * np.arctan2(2 * cxy, cxx - cyy)
    root = np.sqrt((cxx - cyy) ** 2 + 4 * cxy**2)
    tr = cxx + cyy
    lin = np.where(tr > 0, root / np.maximum(tr, 1e-300), 0.0)
    lin = np.where(w.sum(axis=1) >= 3, lin, 0.0)
    return alpha, lin


_THINNED: dict[tuple[bytes, float, float], tuple[FloatArray, FloatArray, FloatArray]] = {}
_THINNED_LOCK = threading.Lock()


def _thinned_directions(
    xy: FloatArray, cell: float, radius: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``_voxel(xy, cell)`` and its ``_local_directions(·, radius)``, kept (read-only) for
    the last few inputs: the rectangle's start and both polygon searches of one scale
    ask for the same."""
    digest = hashlib.blake2b(np.ascontiguousarray(xy).tobytes(), digest_size=16).digest()
    key = (digest, cell, radius)
    with _THINNED_LOCK:
        hit = _THINNED.get(key)
    if hit is not None:
        return hit
    pts = _voxel(xy, cell)
    alpha, lin = _local_directions(pts, radius)
    for a in (pts, alpha, lin):
        a.setflags(write=False)
    with _THINNED_LOCK:
        if len(_THINNED) >= 8:
            _THINNED.pop(next(iter(_THINNED)))
        _THINNED[key] = (pts, alpha, lin)
    return pts, alpha, lin


def _rot(phi: float) -> FloatArray:
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, -s], [s, c]])


def _clipped_rms(r: FloatArray, scale: float) -> float:
    return float(np.sqrt(np.mean(np.minimum(r**2, (3 * scale) ** 2))))


def _numeric_jacobian(
    f: Callable[[FloatArray], FloatArray], x: FloatArray, eps: float = 1e-7
) -> FloatArray:
    """Central-difference Jacobian of f at x (for propagating σ to sides and corners)."""
    y0 = np.asarray(f(x))
    J = np.empty((len(y0), len(x)))
    for i in range(len(x)):
        dx = np.zeros_like(x)
        dx[i] = eps
        J[:, i] = (np.asarray(f(x + dx)) - np.asarray(f(x - dx))) / (2 * eps)
    return J


def _param_cov(jac: FloatArray, r_in: FloatArray, n_params: int) -> FloatArray:
    dof = max(len(r_in) - n_params, 1)
    s2 = float(np.sum(r_in**2) / dof)
    # A floor on s² keeps σ meaningful on noise-free data (float32 ranges, ~µm).
    s2 = max(s2, 1e-12)
    try:
        return np.asarray(s2 * np.linalg.pinv(jac.T @ jac), dtype=np.float64)
    except np.linalg.LinAlgError:  # pragma: no cover - pinv rarely fails
        return np.full((n_params, n_params), np.nan)


def _edge_coverage(xy: FloatArray, a: FloatArray, b: FloatArray, bin_m: float = 0.01) -> float:
    """Fraction of segment a→b that has dots (projected onto it, in bins of ``bin_m``)."""
    ab = b - a
    length = float(np.linalg.norm(ab))
    if length <= 0 or len(xy) == 0:
        return 0.0
    s = ((xy - a) @ ab) / length
    s = s[(s >= 0) & (s <= length)]
    n_bins = max(int(np.ceil(length / bin_m)), 1)
    hit = np.unique(np.minimum((s / bin_m).astype(np.int64), n_bins - 1))
    return float(len(hit) / n_bins)


def _assign_to_edges(
    xy: FloatArray, corners: FloatArray
) -> tuple[npt.NDArray[np.int64], FloatArray]:
    """Nearest edge segment of every dot and the distance to it."""
    a = np.asarray(corners, dtype=np.float64)
    ab = np.roll(a, -1, axis=0) - a  # (M, 2) edge i: corner i → i+1
    x, y = xy[:, :1], xy[:, 1:]  # (P, 1): all edges at once, (P, M)
    t = (x - a[:, 0]) * ab[:, 0] + (y - a[:, 1]) * ab[:, 1]
    t /= np.maximum(ab[:, 0] ** 2 + ab[:, 1] ** 2, 1e-300)
    np.clip(t, 0.0, 1.0, out=t)
    ex = x - (a[:, 0] + t * ab[:, 0])
    ey = y - (a[:, 1] + t * ab[:, 1])
    dist = np.sqrt(ex * ex + ey * ey)
    best = dist.min(axis=1)
    # A dot beyond a corner is equally far from both of its edges; rounding (a + 1·ab
    # against b) must not decide, so near-equal distances go to the lower edge index.
    k = np.argmax(dist <= best[:, None] + 1e-12, axis=1)
    return k, dist[np.arange(len(xy)), k]


def _check_inliers(inlier: npt.NDArray[np.bool_], config: ShapeConfig, kind: str) -> None:
    frac = float(np.mean(inlier))
    if frac < config.min_inlier_fraction:
        raise EstimationError(
            f"no {kind} outline: only {frac:.0%} of {len(inlier)} frame dots lie within "
            f"{3 * config.loss_scale_m:g} m of the fitted {kind} "
            f"(need {config.min_inlier_fraction:.0%})"
        )


def _check_coverage(
    xy: FloatArray,
    corners: FloatArray,
    inlier: npt.NDArray[np.bool_],
    edge_of: npt.NDArray[np.int64],
    config: ShapeConfig,
    kind: str,
    bin_m: float = 0.01,
) -> None:
    """Each edge has inlier dots along ``min_edge_coverage`` of its length (bins of ``bin_m``)."""
    m = len(corners)
    pieces = "" if bin_m == 0.01 else f" in {100 * bin_m:g} cm pieces"
    for i in range(m):
        a, b = corners[i], corners[(i + 1) % m]
        cov = _edge_coverage(xy[inlier & (edge_of == i)], a, b, bin_m)
        if cov < config.min_edge_coverage:
            raise EstimationError(
                f"no closed outline: {kind} edge {i} (corner {i} → {(i + 1) % m}) has frame "
                f"dots along {cov:.0%} of its length{pieces} (need {config.min_edge_coverage:.0%})"
            )


_CORNER_SUPPORT_M = 0.35  # robot half-length + follow distance, with margin


def _check_corner_support(xy_in: FloatArray, corners: FloatArray, kind: str) -> None:
    """Every corner must have inlier dots near it: a rectangle over an L has one in the air.

    The face dots of an edge stop about the follow distance (0.2 m) short of a
    corner where the robot turns, so "near" is ``_CORNER_SUPPORT_M``.
    """
    if len(xy_in) == 0:
        return
    d = cKDTree(xy_in).query(corners)[0]
    worst = int(np.argmax(d))
    if d[worst] > _CORNER_SUPPORT_M:
        raise EstimationError(
            f"no {kind} outline: corner {worst} is {d[worst]:.2f} m from the nearest frame dot "
            f"(a window's corners are within {_CORNER_SUPPORT_M} m)"
        )
