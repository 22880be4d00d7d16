"""The window's shape from its frame dots (pure geometry, odom frame, metres).

Two models, both fitted under a robust loss (Cauchy, scale ``ShapeConfig.loss_scale_m``)
so that isolated dots and clutter do not pull them — the rectangle by Levenberg–Marquardt
with its analytic Jacobian (``_cauchy_lm``), the polygon's lines by closed-form IRLS:

* **rectangle** — centre, heading, two side lengths (5 parameters). Each dot is
  assigned to its nearest edge; its residual is its signed distance to that
  edge's line. Assignment and fit alternate until the assignment settles.
* **polygon** — any simple straight-edged outline. Edges are found by growing
  regions of dots whose local direction (PCA of neighbours) agrees and which lie
  on one line; pieces on one line are merged; edges are linked into a cycle by
  matching each edge end with the neighbouring edge whose line meets it nearest
  (this needs no trajectory order, so dots of the opposite frame seen across the
  window, which break that order, do no harm); corners are the intersections of
  neighbouring lines. Then all lines (angle φ, offset ρ: ``n(φ)·p = ρ``) are
  refined together on the dots assigned to them.

Robustness: the rectangle starts from the two heaviest peaks
of the dots' density across each axis (room walls 4 m away do not move it); a
drifted, twisted outline that fails at ``loss_scale_m`` is refitted at doubled
scales up to ``max_loss_scale_m``, where region growing gives way to consensus
bands (``_extract_lines``); inliers count by distance to the edge *segments*
and every rectangle corner must have dots near it, so no rectangle is made up
over an L.

``kind="auto"`` fits both and keeps the rectangle unless the polygon explains the
dots clearly better (clipped RMS residual, see ``_choose``).

Uncertainty (``uncertainty_method`` says which was used):

* ``"fit"`` — the parameter covariance of the robust fit, ``s²·(JᵀJ)⁻¹`` with the
  Jacobian at the solution and ``s²`` the inlier residual variance, propagated
  linearly to the sides and corners. It treats dots as independent, so it only
  measures how well the dots pin the outline, not pose error.
* ``"fit+monte_carlo(N)"`` (``fit_window_mc``) — in addition, N draws of every
  keyframe pose from its marginal covariance (independently per keyframe, in the
  Pose2 tangent space), the dots re-placed rigidly with their keyframes and the
  shape refitted; the sample variance of each side/corner is added to the fit's.
  Drawing keyframes independently ignores their correlation, so slow drift is
  under-represented.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from wsr_gtsam.config.schema import ShapeConfig
from wsr_gtsam.core.dots import FrameDots, place
from wsr_gtsam.errors import EstimationError, InputError
from wsr_gtsam.types import FloatArray, IntArray

log = logging.getLogger(__name__)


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
    _, inv = np.unique(keys, axis=0, return_inverse=True)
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
    m = len(corners)
    dist = np.empty((len(xy), m))
    for i in range(m):
        a, b = corners[i], corners[(i + 1) % m]
        ab = b - a
        t = np.clip(((xy - a) @ ab) / max(float(ab @ ab), 1e-300), 0.0, 1.0)
        dist[:, i] = np.linalg.norm(xy - (a + t[:, None] * ab), axis=1)
    k = np.argmin(dist, axis=1)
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
) -> None:
    m = len(corners)
    for i in range(m):
        cov = _edge_coverage(xy[inlier & (edge_of == i)], corners[i], corners[(i + 1) % m])
        if cov < config.min_edge_coverage:
            raise EstimationError(
                f"no closed outline: {kind} edge {i} (corner {i} → {(i + 1) % m}) has frame "
                f"dots along {cov:.0%} of its length (need {config.min_edge_coverage:.0%})"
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


# --------------------------------------------------------------------------- rectangle


def _rect_corners(p: FloatArray) -> FloatArray:
    cx, cy, phi, a, b = p
    local = np.array([[-a, -b], [a, -b], [a, b], [-a, b]])
    return local @ _rot(phi).T + np.array([cx, cy])


def _rect_outputs(p: FloatArray) -> FloatArray:
    """Sides (shorter first) then corners, flattened: what σ is propagated to."""
    a, b = abs(p[3]), abs(p[4])
    return np.concatenate([[2 * min(a, b), 2 * max(a, b)], _rect_corners(p).ravel()])


def _rect_residuals(p: FloatArray, xy: FloatArray, edge: npt.NDArray[np.int64]) -> FloatArray:
    cx, cy, phi, a, b = p
    c, s = np.cos(phi), np.sin(phi)
    dx, dy = xy[:, 0] - cx, xy[:, 1] - cy
    u = c * dx + s * dy
    v = -s * dx + c * dy
    # edge 0: v = −b, 1: u = +a, 2: v = +b, 3: u = −a (corner order of _rect_corners)
    return np.select([edge == 0, edge == 1, edge == 2], [-v - b, u - a, v - b], -u - a)


class _RectModel:
    """Residuals of ``_rect_residuals`` and their analytic Jacobian for one edge assignment.

    With σ = ±1 the edge's side of the centre, a dot on edge 1 or 3 has
    ``r = σ u − a`` and one on edge 0 or 2 ``r = σ v − b``, where
    ``u = c Δx + s Δy``, ``v = −s Δx + c Δy`` (c, s of φ; Δ from the centre). So
    ``∂r/∂(c_x, c_y, φ, a, b)`` is ``(−σc, −σs, σv, −1, 0)`` on edges 1, 3 and
    ``(σs, −σc, −σu, 0, −1)`` on edges 0, 2 (∂u/∂φ = v, ∂v/∂φ = −u). Every residual
    depends on all five parameters but a or b, so the Jacobian is dense (P, 5).
    """

    def __init__(self, xy: FloatArray, edge: npt.NDArray[np.int64]) -> None:
        self.x, self.y = xy[:, 0], xy[:, 1]
        self.on_u = (edge == 1) | (edge == 3)
        self.sign = np.where((edge == 1) | (edge == 2), 1.0, -1.0)
        self.J = np.empty((len(xy), 5))
        self.J[:, 3] = np.where(self.on_u, -1.0, 0.0)
        self.J[:, 4] = np.where(self.on_u, 0.0, -1.0)

    def _uv(self, p: FloatArray) -> tuple[float, float, FloatArray, FloatArray]:
        c, s = np.cos(p[2]), np.sin(p[2])
        dx, dy = self.x - p[0], self.y - p[1]
        return c, s, c * dx + s * dy, -s * dx + c * dy

    def residuals(self, p: FloatArray) -> FloatArray:
        """Equal to ``_rect_residuals(p, xy, edge)``, value for value."""
        _c, _s, u, v = self._uv(p)
        return np.where(self.on_u, self.sign * u - p[3], self.sign * v - p[4])

    def jacobian(self, p: FloatArray) -> FloatArray:
        c, s, u, v = self._uv(p)
        sg, on_u, J = self.sign, self.on_u, self.J
        J[:, 0] = np.where(on_u, -sg * c, sg * s)
        J[:, 1] = np.where(on_u, -sg * s, -sg * c)
        J[:, 2] = np.where(on_u, sg * v, -sg * u)
        return J.copy()


def _peak_pair(pos: FloatArray, weight: FloatArray, min_sep: float) -> tuple[float, float]:
    """The two heaviest peaks (≥ ``min_sep`` apart) of a weighted 1-D density, sorted.

    The density is a sum of Gaussian bumps (σ = 1 cm) evaluated on a 5 mm grid:
    unlike a histogram it moves continuously with the dots. An edge across the
    axis piles its dots into one peak, so the window's two opposite edges are the
    two heaviest peaks; far clutter (room walls, seen by single rays) is lighter.
    """
    lo, hi = float(pos.min()) - 0.05, float(pos.max()) + 0.05
    grid = np.arange(lo, hi + 0.005, 0.005)
    sig = 0.01
    dens = np.zeros(len(grid))
    # Accumulate on the grid through sorted positions: O(P·w) with a ±4σ window.
    idx = np.searchsorted(grid, pos)
    span = int(np.ceil(4 * sig / 0.005))
    for off in range(-span, span + 1):
        j = np.clip(idx + off, 0, len(grid) - 1)
        dens += np.bincount(
            j, weights=weight * np.exp(-0.5 * ((grid[j] - pos) / sig) ** 2), minlength=len(grid)
        )
    first = int(np.argmax(dens))
    far = np.abs(grid - grid[first]) >= min_sep
    if not np.any(far):
        raise EstimationError("no outline: the frame dots span less than the shortest edge")
    second = int(np.flatnonzero(far)[np.argmax(dens[far])])
    a, b = sorted((float(grid[first]), float(grid[second])))
    return a, b


def _rect_init(xy: FloatArray, config: ShapeConfig) -> FloatArray:
    pts, alpha, lin = _thinned_directions(xy, config.loss_scale_m / 2, config.segment_radius_m)
    w = np.where(lin > _MIN_LINEARITY, lin, 0.0)
    if w.sum() == 0:
        raise EstimationError("no outline: the frame dots form no straight edges")
    # Edge directions of a rectangle agree modulo π/2: average 4α on the circle.
    phi = float(np.angle(np.sum(w * np.exp(4j * alpha)))) / 4
    loc = pts @ _rot(phi)  # (u, v) in the rectangle's axes
    # Dots on edges along v (α ≈ φ ± π/2) locate the edges u = ±a; and vice versa.
    along_u = np.cos(alpha - phi) ** 2
    lo_u, hi_u = _peak_pair(loc[:, 0], w * (1 - along_u), config.min_edge_m)
    lo_v, hi_v = _peak_pair(loc[:, 1], w * along_u, config.min_edge_m)
    centre = _rot(phi) @ np.array([(lo_u + hi_u) / 2, (lo_v + hi_v) / 2])
    return np.array([centre[0], centre[1], phi, (hi_u - lo_u) / 2, (hi_v - lo_v) / 2])


def _rect_refine(
    xy: FloatArray, p0: FloatArray, config: ShapeConfig
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int64], FloatArray]:
    p = p0.copy()
    edge = np.zeros(len(xy), dtype=np.int64)
    res = None
    for _ in range(10):
        new_edge, _d = _assign_to_edges(xy, _rect_corners(p))
        if res is not None and np.array_equal(new_edge, edge):
            break
        edge = new_edge
        model = _RectModel(xy, edge)
        res = _cauchy_lm(model, p, config.loss_scale_m)
        p = res[0]
    assert res is not None
    r = _rect_residuals(p, xy, edge)
    return p, r, edge, res[1]


def _cauchy_lm(
    model: _RectModel, p0: FloatArray, scale: float, max_iterations: int = 200
) -> tuple[FloatArray, FloatArray]:
    """Minimise ``C(p) = ½ Σ s² ln(1 + r_i²/s²)`` (Cauchy loss of scale s; the cost
    ``least_squares(loss="cauchy", f_scale=s)`` minimises) by Levenberg–Marquardt on the
    normal equations: with ``z_i = r_i²/s²`` the gradient is ``Σ r_i J_i/(1 + z_i)`` and
    ``Σ h_i J_iᵀJ_i``, ``h_i = max((1 − z_i)/(1 + z_i)², ε)`` (the loss's own curvature,
    floored positive as ``least_squares`` does), stands in for the Hessian (5×5).
    Stops when no parameter moves 1e-12 (m or rad) in an accepted step.

    Returns ``(p, J_mod)``: ``J_mod`` is ``least_squares``' "modified Jacobian" at p,
    rows scaled by ``√max(ρ' + 2ρ''·r², ε) = √max((1 − z)/(1 + z)², ε)`` (z = r²/s²),
    whose ``J_modᵀ J_mod`` the parameter covariance uses as that fit did.
    """
    p = p0.copy()
    s2 = scale * scale

    def cost(r: FloatArray) -> float:
        return float(0.5 * s2 * np.sum(np.log1p(r * r / s2)))

    r = model.residuals(p)
    c = cost(r)
    lam = 1e-3
    for _ in range(max_iterations):
        J = model.jacobian(p)
        z = r * r / s2
        w = 1.0 / (1.0 + z)
        g = J.T @ (w * r)
        # Gauss–Newton with the loss's curvature ρ' + 2ρ''r² (negative beyond r = s):
        # nearly Newton's step, quadratic near the minimum; damped by the floored one
        h = (1.0 - z) * w * w
        H = (J * h[:, None]).T @ J
        D = np.diag((J * np.maximum(h, np.finfo(float).eps)[:, None]).T @ J)
        moved = False
        while lam < 1e12:
            A = H + lam * np.diag(D)
            try:
                np.linalg.cholesky(A)  # positive definite, or damp more
                step = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam = max(lam, 1e-6) * 10.0
                continue
            r_new = model.residuals(p + step)
            c_new = cost(r_new)
            if c_new <= c:
                p, r, c = p + step, r_new, c_new
                lam = max(lam / 10.0, 1e-12)
                moved = True
                break
            lam *= 10.0
        if not moved or float(np.max(np.abs(step))) < 1e-12:
            break
    z = r * r / s2
    scale_rows = np.sqrt(np.maximum((1.0 - z) / (1.0 + z) ** 2, np.finfo(float).eps))
    return p, model.jacobian(p) * scale_rows[:, None]


def _canonical_rect(p: FloatArray) -> FloatArray:
    """a ≥ b > 0 (a along the heading), heading in (−π/2, π/2]."""
    cx, cy, phi, a, b = p
    a, b = abs(a), abs(b)
    if b > a:
        a, b, phi = b, a, phi + np.pi / 2
    phi = float(np.angle(np.exp(1j * phi)))
    if phi <= -np.pi / 2:
        phi += np.pi
    elif phi > np.pi / 2:
        phi -= np.pi
    return np.array([cx, cy, phi, a, b])


def _rect_shape(xy: FloatArray, p: FloatArray, config: ShapeConfig) -> tuple[WindowShape, float]:
    p, r, edge, jac = _rect_refine(xy, p, config)
    pc = _canonical_rect(p)
    if not np.allclose(pc, p):  # re-express residuals/edges in the canonical corner order
        p, r, edge, jac = _rect_refine(xy, pc, config)
        p = _canonical_rect(p)
    corners = _rect_corners(p)
    # Inliers by distance to the edge *segments*: the L's foot lies on the line of
    # a rectangle over its arm, but off its edges.
    inlier = _assign_to_edges(xy, corners)[1] < 3 * config.loss_scale_m
    if min(p[3], p[4]) * 2 < config.min_edge_m:
        raise EstimationError(
            f"no closed outline: fitted rectangle side {2 * min(p[3], p[4]):.3f} m "
            f"is below {config.min_edge_m} m"
        )
    _check_inliers(inlier, config, "rectangle")
    _check_coverage(xy, corners, inlier, edge, config, "rectangle")
    _check_corner_support(xy[inlier], corners, "rectangle")
    cov = _param_cov(jac[inlier], r[inlier], 5)
    G = _numeric_jacobian(_rect_outputs, p)
    out_cov = G @ cov @ G.T
    std = np.sqrt(np.maximum(np.diag(out_cov), 0.0))
    edge_rms = np.array(
        [
            float(np.sqrt(np.mean(r[inlier & (edge == i)] ** 2)))
            if np.any(inlier & (edge == i))
            else np.nan
            for i in range(4)
        ]
    )
    shape = WindowShape(
        kind="rectangle",
        corners=corners,
        sides_m=np.array([2 * p[4], 2 * p[3]]),
        center=p[:2].copy(),
        heading_rad=float(p[2]),
        rms_m=float(np.sqrt(np.mean(r[inlier] ** 2))) if np.any(inlier) else np.inf,
        edge_rms_m=edge_rms,
        sides_std_m=std[:2],
        corners_std_m=std[2:].reshape(4, 2),
        n_dots=len(xy),
        uncertainty_method="fit",
        loss_scale_m=config.loss_scale_m,
    )
    return shape, _clipped_rms(r, config.loss_scale_m)


# --------------------------------------------------------------------------- polygon


def _line_fit(pts: FloatArray) -> tuple[float, float, float, float]:
    """TLS line through pts: normal angle φ, offset ρ, extent (s_min, s_max) along it."""
    mean = pts.mean(axis=0)
    d = pts - mean
    cxx, cyy, cxy = (d[:, 0] ** 2).sum(), (d[:, 1] ** 2).sum(), (d[:, 0] * d[:, 1]).sum()
    alpha = 0.5 * np.arctan2(2 * cxy, cxx - cyy)  # direction
    phi = alpha + np.pi / 2  # normal
    n = np.array([np.cos(phi), np.sin(phi)])
    t = np.array([np.cos(alpha), np.sin(alpha)])
    s = pts @ t
    return float(phi), float(n @ mean), float(s.min()), float(s.max())


def _intersect(l1: tuple[float, float], l2: tuple[float, float]) -> FloatArray | None:
    (p1, r1), (p2, r2) = l1, l2
    A = np.array([[np.cos(p1), np.sin(p1)], [np.cos(p2), np.sin(p2)]])
    if abs(np.linalg.det(A)) < np.sin(np.radians(15)):
        return None
    return np.linalg.solve(A, np.array([r1, r2]))


@dataclass
class _Edge:
    phi: float
    rho: float
    ends: FloatArray  # (2, 2) end points along the line
    n_pts: int


def _segment_edges(xy: FloatArray, config: ShapeConfig) -> list[_Edge]:
    pts, alpha, lin = _thinned_directions(xy, config.loss_scale_m / 2, config.segment_radius_m)
    tree = cKDTree(pts)
    pairs = tree.query_pairs(config.segment_radius_m * 0.7, output_type="ndarray")
    if len(pairs) == 0:
        raise EstimationError("no outline: the frame dots are too sparse to form edges")
    i, j = pairs[:, 0], pairs[:, 1]
    dang = np.abs(np.angle(np.exp(2j * (alpha[i] - alpha[j])))) / 2
    nrm = np.stack([-np.sin(alpha[i]), np.cos(alpha[i])], axis=1)
    perp = np.abs(np.sum(nrm * (pts[j] - pts[i]), axis=1))
    ok = (lin[i] > _MIN_LINEARITY) & (lin[j] > _MIN_LINEARITY) & (dang < np.radians(10))
    ok &= perp < config.loss_scale_m
    n = len(pts)
    graph = coo_matrix((np.ones(int(ok.sum())), (i[ok], j[ok])), shape=(n, n))
    n_comp, labels = connected_components(graph, directed=False)
    pieces: list[_Edge] = []
    # Points of each component in their original order (a stable sort by label), at once.
    by_label = np.argsort(labels, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(np.bincount(labels, minlength=n_comp))])
    for c in np.flatnonzero(np.diff(bounds) >= 3):
        sel = pts[by_label[bounds[c] : bounds[c + 1]]]
        phi, rho, s0, s1 = _line_fit(sel)
        if s1 - s0 < 0.3 * config.min_edge_m:
            continue
        pieces.append(_make_edge(phi, rho, s0, s1, len(sel)))
    # Merge pieces of one line (an edge split by a gap in the dots).
    merged = True
    while merged:
        merged = False
        for a in range(len(pieces)):
            for b in range(a + 1, len(pieces)):
                if _same_line(pieces[a], pieces[b], config):
                    phi, rho, s0, s1 = _merge_line(pieces[a], pieces[b])
                    pieces[a] = _make_edge(phi, rho, s0, s1, pieces[a].n_pts + pieces[b].n_pts)
                    del pieces[b]
                    merged = True
                    break
            if merged:
                break
    return [e for e in pieces if np.linalg.norm(e.ends[1] - e.ends[0]) >= config.min_edge_m]


def _make_edge(phi: float, rho: float, s0: float, s1: float, n_pts: int) -> _Edge:
    return _Edge(phi, rho, _ends(phi, rho, s0, s1), n_pts)


def _ends(phi: float, rho: float, s0: float, s1: float) -> FloatArray:
    """End points of the line n(φ)·p = ρ at positions s0, s1 along its direction φ − π/2."""
    alpha = phi - np.pi / 2
    t = np.array([np.cos(alpha), np.sin(alpha)])
    n = np.array([np.cos(phi), np.sin(phi)])
    return np.array([rho * n + s0 * t, rho * n + s1 * t])


def _same_line(e1: _Edge, e2: _Edge, config: ShapeConfig) -> bool:
    dang = abs(np.angle(np.exp(2j * (e1.phi - e2.phi)))) / 2
    if dang > np.radians(3):
        return False
    n = np.array([np.cos(e1.phi), np.sin(e1.phi)])
    off = np.abs(e2.ends @ n - e1.rho)
    if np.max(off) > 2 * config.loss_scale_m:
        return False
    t = np.array([-n[1], n[0]])
    s1, s2 = np.sort(e1.ends @ t), np.sort(e2.ends @ t)
    gap = max(s2[0] - s1[1], s1[0] - s2[1])
    return bool(gap < 3 * config.min_edge_m)


def _merge_line(e1: _Edge, e2: _Edge) -> tuple[float, float, float, float]:
    w1, w2 = e1.n_pts, e2.n_pts
    # Weighted average of the two lines in a common orientation, extents unioned.
    phi2 = e2.phi
    rho2 = e2.rho
    if np.cos(phi2 - e1.phi) < 0:
        phi2, rho2 = phi2 + np.pi, -rho2
    phi = (w1 * e1.phi + w2 * phi2) / (w1 + w2)
    rho = (w1 * e1.rho + w2 * rho2) / (w1 + w2)
    alpha = phi - np.pi / 2
    t = np.array([np.cos(alpha), np.sin(alpha)])
    s = np.concatenate([e1.ends @ t, e2.ends @ t])
    return float(phi), float(rho), float(s.min()), float(s.max())


def _link_cycle(edges: list[_Edge], config: ShapeConfig) -> list[int]:
    """Order edges into a cycle by matching edge ends to the neighbour line that meets them."""
    m = len(edges)
    max_gap = max(0.5, 4 * config.min_edge_m)
    cand: list[tuple[float, int, int, int, int]] = []
    for i in range(m):
        for j in range(i + 1, m):
            x = _intersect((edges[i].phi, edges[i].rho), (edges[j].phi, edges[j].rho))
            if x is None:
                continue
            di = np.linalg.norm(edges[i].ends - x, axis=1)
            dj = np.linalg.norm(edges[j].ends - x, axis=1)
            ei, ej = int(np.argmin(di)), int(np.argmin(dj))
            # The corner must lie off the far part of each edge (beyond or near an end).
            if di[ei] > max_gap or dj[ej] > max_gap:
                continue
            cand.append((float(di[ei] + dj[ej]), i, ei, j, ej))
    cand.sort()
    partner: dict[tuple[int, int], tuple[int, int]] = {}
    for _cost, i, ei, j, ej in cand:
        if (i, ei) in partner or (j, ej) in partner:
            continue
        partner[(i, ei)] = (j, ej)
        partner[(j, ej)] = (i, ei)
    cycle = [0]
    end = (0, 1)
    while True:
        nxt = partner.get(end)
        if nxt is None:
            raise EstimationError(
                f"no closed outline: straight edge {end[0]} of {m} has no neighbour at one end"
            )
        j, ej = nxt
        if j == 0:
            break
        if j in cycle:
            raise EstimationError("no closed outline: the straight edges do not form one cycle")
        cycle.append(j)
        end = (j, 1 - ej)
    if len(cycle) < 3:
        raise EstimationError(f"no closed outline: only {len(cycle)} linked edges")
    if len(cycle) < m:
        log.info("polygon: %d of %d straight edges are not part of the outline", m - len(cycle), m)
    return cycle


def _poly_corners(lines: FloatArray) -> FloatArray:
    """Corner i = intersection of line i−1 and line i; lines (M, 2) of (φ, ρ)."""
    m = len(lines)
    out = np.empty((m, 2))
    for i in range(m):
        p1, r1 = lines[i - 1]
        p2, r2 = lines[i]
        A = np.array([[np.cos(p1), np.sin(p1)], [np.cos(p2), np.sin(p2)]])
        out[i] = np.linalg.solve(A, np.array([r1, r2]))
    return out


def _poly_outputs(flat: FloatArray) -> FloatArray:
    c = _poly_corners(flat.reshape(-1, 2))
    sides = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    return np.concatenate([sides, c.ravel()])


def _poly_residuals(flat: FloatArray, xy: FloatArray, line_of: npt.NDArray[np.int64]) -> FloatArray:
    lines = flat.reshape(-1, 2)
    phi, rho = lines[line_of, 0], lines[line_of, 1]
    return xy[:, 0] * np.cos(phi) + xy[:, 1] * np.sin(phi) - rho


def _cross(u: FloatArray, v: FloatArray) -> float:
    return float(u[0] * v[1] - u[1] * v[0])


def _is_simple(c: FloatArray) -> bool:
    m = len(c)
    for i in range(m):
        a, b = c[i], c[(i + 1) % m]
        for j in range(i + 2, m):
            if i == 0 and j == m - 1:
                continue
            p, q = c[j], c[(j + 1) % m]
            d1 = _cross(b - a, p - a)
            d2 = _cross(b - a, q - a)
            d3 = _cross(q - p, a - p)
            d4 = _cross(q - p, b - p)
            if d1 * d2 < 0 and d3 * d4 < 0:
                return False
    return True


def _irls_lines(
    xy: FloatArray, line_of: npt.NDArray[np.int64], lines: FloatArray, scale: float
) -> FloatArray:
    """Each line refitted to its dots: Cauchy M-estimate by IRLS of weighted TLS fits.

    With the association fixed the lines are independent, and a weighted TLS line
    is closed-form — exact, deterministic and far cheaper than a joint solver.
    """
    out = lines.copy()
    for i in range(len(lines)):
        pts = xy[line_of == i]
        if len(pts) < 2:
            continue
        phi, rho = out[i]
        for _ in range(20):
            n = np.array([np.cos(phi), np.sin(phi)])
            w = 1.0 / (1.0 + ((pts @ n - rho) / scale) ** 2)  # Cauchy IRLS weight
            mean = (w @ pts) / w.sum()
            d = pts - mean
            c = (d * w[:, None]).T @ d
            evecs = np.linalg.eigh(c)[1]
            nn = evecs[:, 0]  # normal: least-spread direction
            if nn @ n < 0:  # keep the orientation (and so the sign of ρ) of the start
                nn = -nn
            new_phi, new_rho = float(np.arctan2(nn[1], nn[0])), float(nn @ mean)
            done = abs(new_rho - rho) < 1e-12 and abs(np.sin(new_phi - phi)) < 1e-12
            phi, rho = new_phi, new_rho
            if done:
                break
        out[i] = (phi, rho)
    return out


def _poly_jacobian(lines: FloatArray, xy: FloatArray, line_of: npt.NDArray[np.int64]) -> FloatArray:
    """∂r/∂(φ, ρ) of ``_poly_residuals`` (P, 2M): r = x cos φ + y sin φ − ρ."""
    J = np.zeros((len(xy), 2 * len(lines)))
    phi = lines[line_of, 0]
    rows = np.arange(len(xy))
    J[rows, 2 * line_of] = -xy[:, 0] * np.sin(phi) + xy[:, 1] * np.cos(phi)
    J[rows, 2 * line_of + 1] = -1.0
    return J


def _poly_shape(
    xy: FloatArray, lines0: FloatArray, config: ShapeConfig
) -> tuple[WindowShape, float]:
    lines = lines0.copy()
    m = len(lines)
    line_of = np.full(len(xy), -1, dtype=np.int64)
    for _ in range(10):
        corners = _poly_corners(lines)
        # Edge i runs corner i → i+1 and lies on line i.
        new, _d = _assign_to_edges(xy, corners)
        if np.array_equal(new, line_of):
            break
        line_of = new
        lines = _irls_lines(xy, line_of, lines, config.loss_scale_m)
    corners = _poly_corners(lines)
    if _signed_area(corners) < 0:
        raise EstimationError("no closed outline: the fitted polygon turned inside out")
    if not _is_simple(corners):
        raise EstimationError("no closed outline: the fitted polygon crosses itself")
    r = _poly_residuals(lines.ravel(), xy, line_of)
    inlier = _assign_to_edges(xy, corners)[1] < 3 * config.loss_scale_m
    sides = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
    if np.min(sides) < config.min_edge_m:
        raise EstimationError(
            f"no closed outline: a fitted polygon edge is only {np.min(sides):.3f} m long"
        )
    _check_inliers(inlier, config, "polygon")
    _check_coverage(xy, corners, inlier, line_of, config, "polygon")
    cov = _param_cov(_poly_jacobian(lines, xy, line_of)[inlier], r[inlier], 2 * m)
    G = _numeric_jacobian(_poly_outputs, lines.ravel())
    std = np.sqrt(np.maximum(np.diag(G @ cov @ G.T), 0.0))
    edge_rms = np.array(
        [
            float(np.sqrt(np.mean(r[inlier & (line_of == i)] ** 2)))
            if np.any(inlier & (line_of == i))
            else np.nan
            for i in range(m)
        ]
    )
    longest = int(np.argmax(sides))
    d = corners[(longest + 1) % m] - corners[longest]
    heading = float(np.arctan2(d[1], d[0]))
    shape = WindowShape(
        kind="polygon",
        corners=corners,
        sides_m=sides,
        center=_centroid(corners),
        heading_rad=heading,
        rms_m=float(np.sqrt(np.mean(r[inlier] ** 2))) if np.any(inlier) else np.inf,
        edge_rms_m=edge_rms,
        sides_std_m=std[:m],
        corners_std_m=std[m:].reshape(m, 2),
        n_dots=len(xy),
        uncertainty_method="fit",
        loss_scale_m=config.loss_scale_m,
    )
    return shape, _clipped_rms(r, config.loss_scale_m)


def _signed_area(c: FloatArray) -> float:
    x, y = c[:, 0], c[:, 1]
    return float(0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _centroid(c: FloatArray) -> FloatArray:
    x, y = c[:, 0], c[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    a = np.sum(cross) / 2
    if abs(a) < 1e-12:
        return c.mean(axis=0)
    return np.array(
        [np.sum((x + np.roll(x, -1)) * cross), np.sum((y + np.roll(y, -1)) * cross)]
    ) / (6 * a)


def _extract_lines(xy: FloatArray, config: ShapeConfig) -> list[_Edge]:
    """Straight edges by greedy consensus: the line with most dots in its band, repeatedly.

    Candidates are the local lines of the thinned dots (each point and its
    neighbourhood's direction) — a fixed set, so the result is deterministic. A
    candidate's support is the number of thinned dots within ``3·loss_scale`` of it
    in the longest run along it without a gap over ``min_edge_m``: thinning
    makes that proportional to the length of frame it explains, and a band
    absorbs a twisted (drifted) edge that region growing would break apart.
    Each winner's band dots are removed before the next round.
    """
    pts, alpha, lin = _thinned_directions(xy, config.loss_scale_m / 2, config.segment_radius_m)
    band = 3 * config.loss_scale_m
    cell = config.loss_scale_m / 2
    # A doubled (drifted) edge is less linear locally than a clean one: a laxer bar.
    cand = np.flatnonzero(lin > 0.5)
    cand = cand[np.argsort(-lin[cand], kind="stable")]
    if len(cand) > 300:  # the most linear 300 keep the search O(300·P)
        cand = cand[:300]
    alive = np.ones(len(pts), dtype=bool)
    edges: list[_Edge] = []
    min_support = max(int(config.min_edge_m / cell * 0.5), 5)
    for _ in range(24):
        idx = np.flatnonzero(alive)
        if len(idx) < min_support or len(cand) == 0:
            break
        best: tuple[int, int, IntArray] | None = None
        # Band counts of all candidates at once; run lengths only for the top few.
        t_all = np.stack([np.cos(alpha[cand]), np.sin(alpha[cand])], axis=1)
        # Distance across each candidate's line: (p − c) × t = Δx·t_y − Δy·t_x.
        dx = pts[idx, 0][None, :] - pts[cand, 0][:, None]
        dy = pts[idx, 1][None, :] - pts[cand, 1][:, None]
        on_all = np.abs(dx * t_all[:, 1:2] - dy * t_all[:, 0:1]) <= band
        counts = on_all.sum(axis=1)
        for ci in np.argsort(-counts, kind="stable")[:8]:
            if counts[ci] < min_support:
                break
            c, t, on = cand[ci], t_all[ci], on_all[ci]
            sel = idx[on]
            s_on = (pts[sel] - pts[c]) @ t
            srt = np.sort(s_on)
            cuts = np.flatnonzero(np.diff(srt) > config.min_edge_m)
            starts = np.concatenate([[0], cuts + 1])
            ends = np.concatenate([cuts, [len(srt) - 1]])
            k = int(np.argmax(ends - starts))
            n_run = int(ends[k] - starts[k] + 1)
            if best is None or n_run > best[1]:
                run = sel[(s_on >= srt[starts[k]]) & (s_on <= srt[ends[k]])]
                best = (int(c), n_run, run)
        if best is None or best[1] < min_support:
            break
        run = best[2]
        phi, rho, s0, s1 = _line_fit(pts[run])
        alive[run] = False
        cand = cand[alive[cand]]
        if s1 - s0 >= config.min_edge_m:
            edges.append(_make_edge(phi, rho, s0, s1, len(run)))
    return edges


def _lines_from_edges(edges: list[_Edge], config: ShapeConfig) -> FloatArray:
    if len(edges) < 3:
        raise EstimationError(
            f"no closed outline: the frame dots form {len(edges)} straight edge(s), need 3 or more"
        )
    cycle = _link_cycle(edges, config)
    lines = np.array([[edges[i].phi, edges[i].rho] for i in cycle])
    if _signed_area(_poly_corners(lines)) < 0:
        lines = lines[::-1]
    return lines


def _poly_init(xy: FloatArray, config: ShapeConfig) -> FloatArray:
    try:
        return _lines_from_edges(_segment_edges(xy, config), config)
    except EstimationError as first:
        # Region growing breaks a twisted edge into pieces; consensus bands do not.
        try:
            return _lines_from_edges(_extract_lines(xy, config), config)
        except EstimationError:
            raise first from None


# --------------------------------------------------------------------------- public


def _choose(
    rect: tuple[WindowShape, float] | None, poly: tuple[WindowShape, float] | None
) -> WindowShape:
    """Keep the rectangle unless the polygon's clipped RMS is clearly lower."""
    if rect is None and poly is None:  # pragma: no cover - callers raise earlier
        raise EstimationError("no outline")
    if poly is None:
        assert rect is not None
        return rect[0]
    if rect is None:
        return poly[0]
    if rect[1] <= 1.5 * poly[1] + 2e-4:
        return rect[0]
    return poly[0]


def _scale_levels(config: ShapeConfig) -> list[ShapeConfig]:
    """The configuration at each loss scale tried: ``loss_scale_m`` doubling up to the max.

    A drifted stage's outline is twisted: each lap lies a few cm off the last,
    edges are bands, not lines. At the nominal scale those bands fail the fit
    (most dots beyond 3 loss scales, an edge broken into parallel pieces); at the
    band's own width they are straight edges again. Scales grow with the
    segmentation neighbourhood and the thinning grid (half a loss scale).
    """
    levels = [config]
    k = 1.0
    while config.loss_scale_m * k * 2 <= config.max_loss_scale_m * (1 + 1e-9):
        k *= 2
        levels.append(
            replace(
                config,
                loss_scale_m=config.loss_scale_m * k,
                segment_radius_m=min(config.segment_radius_m * k, _MAX_SEGMENT_RADIUS_M),
            )
        )
    return levels


def _fit_at(xy: FloatArray, config: ShapeConfig, errors: list[str]) -> WindowShape | None:
    """The fit of ``config.kind`` (or the automatic choice) at one loss scale, or None."""
    rect = poly = None
    if config.kind in ("auto", "rectangle"):
        try:
            rect = _rect_shape(xy, _rect_init(xy, config), config)
        except EstimationError as exc:
            errors.append(f"rectangle: {exc}")
    if config.kind in ("auto", "polygon"):
        try:
            poly = _poly_shape(xy, _poly_init(xy, config), config)
        except EstimationError as exc:
            errors.append(f"polygon: {exc}")
    if rect is None and poly is None:
        return None
    return _choose(rect, poly)


def fit_window(
    dots_xy: npt.ArrayLike, config: ShapeConfig, *, order: npt.ArrayLike | None = None
) -> WindowShape:
    """The window outline through the frame dots ``(P, 2)`` (odom, m).

    ``order`` is an optional per-dot key along the trajectory (e.g. ray stamps);
    dots are sorted by it before the deterministic thinning to
    ``config.max_fit_dots``. ``config.kind`` forces a model; ``"auto"`` picks by
    residual. A drifted (twisted) outline is fitted at a coarser loss scale,
    doubled from ``loss_scale_m`` up to ``max_loss_scale_m`` until a closed
    outline fits; its ``rms_m`` then tells how twisted it is. Raises
    ``EstimationError`` saying what is missing when the dots outline no closed
    window at any scale (too few dots, an edge or corner without dots, edges
    that do not link up) — never a made-up rectangle.
    """
    xy = _prepare(dots_xy, config, order)
    errors: list[str] = []
    for level in _scale_levels(config):
        shape = _fit_at(xy, level, errors)
        if shape is not None:
            if level is not config:
                log.info("window fitted at loss scale %.3f m (twisted outline)", level.loss_scale_m)
            return shape
    # The nominal scale's reasons are the informative ones.
    n_first = 2 if config.kind == "auto" else 1
    raise EstimationError("; ".join(errors[:n_first]))


def refine_window(dots_xy: npt.ArrayLike, shape: WindowShape, config: ShapeConfig) -> WindowShape:
    """Refit ``shape`` (same kind and edges) to new dots, starting from it, at its loss scale."""
    xy = _prepare(dots_xy, config, None)
    if shape.loss_scale_m > config.loss_scale_m:
        config = replace(config, loss_scale_m=shape.loss_scale_m)
    if shape.kind == "rectangle":
        p = np.array(
            [
                shape.center[0],
                shape.center[1],
                shape.heading_rad,
                shape.sides_m[1] / 2,
                shape.sides_m[0] / 2,
            ]
        )
        return _rect_shape(xy, p, config)[0]
    c = shape.corners
    d = np.roll(c, -1, axis=0) - c
    phi = np.arctan2(d[:, 1], d[:, 0]) - np.pi / 2  # normal of edge i
    rho = c[:, 0] * np.cos(phi) + c[:, 1] * np.sin(phi)
    return _poly_shape(xy, np.stack([phi, rho], axis=1), config)[0]


def _pose_sensitivity(
    frame_dots: FrameDots, kps: FloatArray, shape: WindowShape, config: ShapeConfig
) -> tuple[FloatArray, FloatArray, FloatArray, Callable[[FloatArray], FloatArray]]:
    """Linearised response of the nominal fit to keyframe pose perturbations.

    Returns ``(Hinv, B, θ, outputs)`` (``outputs(θ)``: sides, then corners). The
    fit's parameters move by ``δθ = −Hinv · Σ_k B_k ξ_k`` for tangent perturbations
    ``ξ_k`` of the keyframes,
    with ``H = Σ w_i J_iᵀJ_i`` (Cauchy IRLS weights ``w_i`` at the solution, dots on
    the nominal fit's edges) and ``B_k = Σ_{i∈k} w_i J_iᵀ (∂r_i/∂p_i) (∂p_i/∂ξ_k)``:
    the implicit-function derivative of the robust fit, on the nominal association.
    """
    xy = place(frame_dots, kps)
    scale = config.loss_scale_m
    edge_of = _assign_to_edges(xy, shape.corners)[0]
    if shape.kind == "rectangle":
        theta = np.array(
            [
                shape.center[0],
                shape.center[1],
                shape.heading_rad,
                shape.sides_m[1] / 2,
                shape.sides_m[0] / 2,
            ]
        )
        outputs: Callable[[FloatArray], FloatArray] = _rect_outputs

        def resid(t: FloatArray) -> FloatArray:
            return _rect_residuals(t, xy, edge_of)

        J = _RectModel(xy, edge_of).jacobian(theta)  # (P, 5)
        c, sn = np.cos(theta[2]), np.sin(theta[2])
        # ∂r/∂p per edge of _rect_residuals: 0: −v, 1: +u, 2: +v, 3: −u
        normals = np.array([[sn, -c], [c, sn], [-sn, c], [-c, -sn]])
        n_i = normals[edge_of]
    else:
        cc = shape.corners
        d = np.roll(cc, -1, axis=0) - cc
        phi = np.arctan2(d[:, 1], d[:, 0]) - np.pi / 2
        rho = cc[:, 0] * np.cos(phi) + cc[:, 1] * np.sin(phi)
        theta = np.stack([phi, rho], axis=1).ravel()
        outputs = _poly_outputs

        def resid(t: FloatArray) -> FloatArray:
            return _poly_residuals(t, xy, edge_of)

        J = _poly_jacobian(theta.reshape(-1, 2), xy, edge_of)  # (P, 2M)
        n_i = np.stack([np.cos(phi[edge_of]), np.sin(phi[edge_of])], axis=1)
    r = resid(theta)
    w = 1.0 / (1.0 + (r / scale) ** 2)  # Cauchy IRLS weight
    H = (J * w[:, None]).T @ J
    # ∂p/∂ξ for p = T_k ⊕ o, ξ = (vx, vy, ω) in the keyframe's body frame: R_k [I | ω×o]
    th = kps[frame_dots.keyframe, 2]
    ck, sk = np.cos(th), np.sin(th)
    o = frame_dots.offset
    nb = np.stack([ck * n_i[:, 0] + sk * n_i[:, 1], -sk * n_i[:, 0] + ck * n_i[:, 1]], axis=1)
    g = np.stack([nb[:, 0], nb[:, 1], -nb[:, 0] * o[:, 1] + nb[:, 1] * o[:, 0]], axis=1)
    per_dot = (J * w[:, None])[:, :, None] * g[:, None, :]  # (P, n, 3)
    B = np.zeros((len(kps), len(theta), 3))
    np.add.at(B, frame_dots.keyframe, per_dot)
    return np.asarray(np.linalg.pinv(H), dtype=np.float64), B, theta, outputs


def fit_window_mc(
    frame_dots: FrameDots,
    keyframe_poses: npt.ArrayLike,
    covariances: npt.ArrayLike,
    config: ShapeConfig,
    *,
    seed: int = 0,
) -> WindowShape:
    """``fit_window`` on the placed dots, with σ from the fit plus the keyframe pose marginals.

    ``covariances`` (N, 3, 3) are the keyframes' marginal covariances in the Pose2
    tangent space (GTSAM convention: body-frame x, y, θ). The pose part is
    propagated *linearly* instead of by refits: the robust fit's parameters
    respond to a keyframe perturbation ``ξ_k`` by ``δθ = −H⁻¹ Σ_k B_k ξ_k``
    (``_pose_sensitivity``: implicit-function theorem at the solution, the nominal
    edge association kept, Cauchy weights frozen), so with keyframes independent
    ``Cov θ = H⁻¹ (Σ_k B_k Σ_k B_kᵀ) H⁻¹``, mapped to sides and corners by their
    Jacobian; σ² = σ²_fit + that. It is what a Monte-Carlo of small pose draws
    over the same association converges to (``tests/core/test_shape.py`` holds
    it to one), at the cost of one Jacobian instead of ``N`` refits. Like that
    Monte-Carlo it ignores the keyframes' correlation, so slow drift is
    under-represented. ``config.monte_carlo_samples < 2`` turns the pose part off;
    ``seed`` is kept for callers and unused (the result is deterministic).
    """
    del seed
    kps = np.asarray(keyframe_poses, dtype=np.float64)
    covs = np.asarray(covariances, dtype=np.float64)
    if covs.shape != (len(kps), 3, 3):
        raise InputError(f"pose covariances: expected ({len(kps)}, 3, 3), got {covs.shape}")
    if not np.all(np.isfinite(covs)):
        raise InputError("pose covariances: NaN or inf")
    shape = fit_window(place(frame_dots, kps), config, order=frame_dots.stamps_ns)
    if config.monte_carlo_samples < 2:
        return shape
    scale_cfg = replace(config, loss_scale_m=shape.loss_scale_m or config.loss_scale_m)
    Hinv, B, theta, outputs = _pose_sensitivity(frame_dots, kps, shape, scale_cfg)
    sym = 0.5 * (covs + np.transpose(covs, (0, 2, 1)))
    M = np.einsum("kni,kij,kmj->nm", B, sym, B)
    cov_theta = Hinv @ M @ Hinv.T
    G = _numeric_jacobian(outputs, theta)
    var = np.maximum(np.diag(G @ cov_theta @ G.T), 0.0)
    m = len(shape.sides_m)
    return replace(
        shape,
        sides_std_m=np.sqrt(shape.sides_std_m**2 + var[:m]),
        corners_std_m=np.sqrt(shape.corners_std_m**2 + var[m:].reshape(-1, 2)),
        uncertainty_method="fit+linearised_pose_marginals",
    )
