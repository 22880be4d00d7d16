"""The rectangle model: centre, heading, two side lengths, fitted by Cauchy-weighted
Levenberg–Marquardt with its analytic Jacobian (see the package docstring).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from wsr_gtsam.config.schema import ShapeConfig
from wsr_gtsam.core.shape.common import (
    _MIN_LINEARITY,
    WindowShape,
    _assign_to_edges,
    _check_corner_support,
    _check_coverage,
    _check_inliers,
    _clipped_rms,
    _numeric_jacobian,
    _param_cov,
    _rot,
    _thinned_directions,
)
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.types import FloatArray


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

    Written per dot as ``r = c A + s B − k_e`` with ``(A, B) = σ(x, y)`` on edges 1, 3 and
    ``σ(y, −x)`` on edges 0, 2, and ``k_e`` the same of the centre plus a or b: only the
    φ column ``∂r/∂φ = −s A + c B − m_e`` varies within an edge, the other four are the
    edge's constants ``K_e``. So the normal equations ``Σ h_i J_iᵀJ_i`` and ``Σ q_i J_i``
    need only three weighted sums per edge (:meth:`normal_equations`), not the (P, 5)
    Jacobian; the dots are kept sorted by edge (``order``) so that those are slice sums.
    """

    def __init__(self, xy: FloatArray, edge: npt.NDArray[np.int64]) -> None:
        self.x, self.y = xy[:, 0], xy[:, 1]
        self.edge = edge
        self.on_u = (edge == 1) | (edge == 3)
        self.sign = np.where((edge == 1) | (edge == 2), 1.0, -1.0)
        self.J = np.empty((len(xy), 5))
        self.J[:, 3] = np.where(self.on_u, -1.0, 0.0)
        self.J[:, 4] = np.where(self.on_u, 0.0, -1.0)
        self.A = self.sign * np.where(self.on_u, self.x, self.y)
        self.B = self.sign * np.where(self.on_u, self.y, -self.x)
        self._e_sign = np.array([-1.0, 1.0, 1.0, -1.0])  # σ of edges 0..3
        self._e_u = np.array([False, True, False, True])  # edges 1, 3: r = σu − a
        self.order = np.argsort(edge, kind="stable")  # dots by edge
        self.A_by_edge, self.B_by_edge = self.A[self.order], self.B[self.order]
        self.counts = np.bincount(edge, minlength=4)[:4]
        self._used = np.flatnonzero(self.counts)  # edges with dots
        self._starts = np.concatenate([[0], np.cumsum(self.counts)[:-1]])[self._used]

    def _edge_terms(self, p: FloatArray) -> tuple[float, float, FloatArray, FloatArray]:
        """c, s of φ and per edge k_e (residual offset) and m_e (φ-column offset)."""
        c, s = float(np.cos(p[2])), float(np.sin(p[2]))
        sg, on_u = self._e_sign, self._e_u
        ac = sg * np.where(on_u, p[0], p[1])
        bc = sg * np.where(on_u, p[1], -p[0])
        half = np.where(on_u, p[3], p[4])
        return c, s, c * ac + s * bc + half, -s * ac + c * bc

    def _uv(self, p: FloatArray) -> tuple[float, float, FloatArray, FloatArray]:
        c, s = np.cos(p[2]), np.sin(p[2])
        dx, dy = self.x - p[0], self.y - p[1]
        return c, s, c * dx + s * dy, -s * dx + c * dy

    def residuals(self, p: FloatArray) -> FloatArray:
        """Equal to ``_rect_residuals(p, xy, edge)`` (to rounding)."""
        c, s, k, _m = self._edge_terms(p)
        return c * self.A + s * self.B - k[self.edge]

    def residuals_by_edge(self, p: FloatArray) -> FloatArray:
        """``residuals(p)[order]``: the dots sorted by edge."""
        c, s, k, _m = self._edge_terms(p)
        return c * self.A_by_edge + s * self.B_by_edge - np.repeat(k, self.counts)

    def normal_equations(
        self, p: FloatArray, q: FloatArray, h: FloatArray, h_floor: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(Jᵀq, Jᵀ diag(h) J, diag(Jᵀ diag(h_floor) J))`` at p from per-edge sums; ``q``,
        ``h`` and ``h_floor`` are per dot in the ``order`` of :meth:`residuals_by_edge`."""
        c, s, _k, m = self._edge_terms(p)
        j2 = -s * self.A_by_edge + c * self.B_by_edge - np.repeat(m, self.counts)
        hj2, fj2 = h * j2, h_floor * j2
        per_edge = np.zeros((7, 4))
        per_edge[:, self._used] = np.add.reduceat(
            np.stack([h, hj2, hj2 * j2, q, q * j2, h_floor, fj2 * j2]), self._starts, axis=1
        )
        s0, s1, s2, t0, t1, f0, f2 = per_edge
        sg, on_u = self._e_sign, self._e_u
        K = np.zeros((4, 5))  # per-edge constant columns (the φ column is j2)
        K[:, 0] = np.where(on_u, -sg * c, sg * s)
        K[:, 1] = np.where(on_u, -sg * s, -sg * c)
        K[:, 3] = np.where(on_u, -1.0, 0.0)
        K[:, 4] = np.where(on_u, 0.0, -1.0)
        g = K.T @ t0
        g[2] += float(t1.sum())
        H = (K * s0[:, None]).T @ K
        cross = K.T @ s1  # Σ_e S1_e K_e
        H[:, 2] += cross
        H[2, :] += cross
        H[2, 2] += float(s2.sum())
        D = (K * K).T @ f0
        D[2] = float(f2.sum())
        return g, H, D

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

    r = model.residuals_by_edge(p)  # in the model's order until the end
    c = cost(r)
    lam = 1e-3
    for _ in range(max_iterations):
        z = r * r / s2
        w = 1.0 / (1.0 + z)
        # Gauss–Newton with the loss's curvature ρ' + 2ρ''r² (negative beyond r = s):
        # nearly Newton's step, quadratic near the minimum; damped by the floored one
        h = (1.0 - z) * w * w
        g, H, D = model.normal_equations(p, w * r, h, np.maximum(h, np.finfo(float).eps))
        moved = False
        while lam < 1e12:
            A = H + lam * np.diag(D)
            try:
                np.linalg.cholesky(A)  # positive definite, or damp more
                step = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam = max(lam, 1e-6) * 10.0
                continue
            r_new = model.residuals_by_edge(p + step)
            c_new = cost(r_new)
            if c_new <= c:
                p, r, c = p + step, r_new, c_new
                lam = max(lam / 10.0, 1e-12)
                moved = True
                break
            lam *= 10.0
        if not moved or float(np.max(np.abs(step))) < 1e-12:
            break
    r = model.residuals(p)  # back in the dots' order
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


def _rect_shape(
    xy: FloatArray, p: FloatArray, config: ShapeConfig, coverage_bin_m: float = 0.01
) -> tuple[WindowShape, float]:
    """The rectangle's robust fit from ``p``, checked (inliers, coverage in ``coverage_bin_m``
    bins, corner support), and its clipped RMS."""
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
    _check_coverage(xy, corners, inlier, edge, config, "rectangle", coverage_bin_m)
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
