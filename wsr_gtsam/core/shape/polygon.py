"""The polygon model: straight edges grown from local directions, linked into a cycle,
and all lines refined together by IRLS (see the package docstring).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from wsr_gtsam.config.schema import ShapeConfig
from wsr_gtsam.core.shape.common import (
    _MIN_LINEARITY,
    WindowShape,
    _assign_to_edges,
    _check_coverage,
    _check_inliers,
    _clipped_rms,
    _numeric_jacobian,
    _param_cov,
    _thinned_directions,
)
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.types import FloatArray, IntArray

log = logging.getLogger(__package__)  # the package's one logger, "wsr_gtsam.core.shape"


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
    # Only pairs of two linear points can join; the others need not be searched.
    reach = config.segment_radius_m * 0.7
    linear = np.flatnonzero(lin > _MIN_LINEARITY)
    pairs = cKDTree(pts[linear]).query_pairs(reach, output_type="ndarray")
    if len(pairs) == 0:
        # no pair at all within reach (every point's nearest other point beyond it)?
        if len(pts) < 2 or float(cKDTree(pts).query(pts, k=2)[0][:, 1].min()) > reach:
            raise EstimationError("no outline: the frame dots are too sparse to form edges")
        pairs = np.zeros((0, 2), dtype=np.int64)
    i, j = linear[pairs[:, 0]], linear[pairs[:, 1]]
    dang = np.abs(np.angle(np.exp(2j * (alpha[i] - alpha[j])))) / 2
    nrm = np.stack([-np.sin(alpha[i]), np.cos(alpha[i])], axis=1)
    perp = np.abs(np.sum(nrm * (pts[j] - pts[i]), axis=1))
    ok = (dang < np.radians(10)) & (perp < config.loss_scale_m)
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
    # Which thinned dots lie in each candidate's band, once: a round removes dots and
    # candidates, so its band counts are these rows and columns, summed again.
    t_full = np.stack([np.cos(alpha[cand]), np.sin(alpha[cand])], axis=1)
    # Distance across each candidate's line: (p − c) × t = Δx·t_y − Δy·t_x.
    in_band = np.empty((len(cand), len(pts)), dtype=bool)
    for lo in range(0, len(cand), 32):  # blocks of candidates that stay in cache
        c_blk, t_blk = cand[lo : lo + 32], t_full[lo : lo + 32]
        dx = pts[:, 0][None, :] - pts[c_blk, 0][:, None]
        dx *= t_blk[:, 1:2]
        dy = pts[:, 1][None, :] - pts[c_blk, 1][:, None]
        dy *= t_blk[:, 0:1]
        dx -= dy
        np.less_equal(np.abs(dx, out=dx), band, out=in_band[lo : lo + 32])
    row = np.arange(len(cand))  # each remaining candidate's row of in_band
    n_in_band = in_band.sum(axis=1)  # over the alive dots
    for _ in range(24):
        idx = np.flatnonzero(alive)
        if len(idx) < min_support or len(cand) == 0:
            break
        best: tuple[int, int, IntArray] | None = None
        # Band counts of all candidates at once; run lengths only for the top few.
        counts = n_in_band[row]
        for ci in np.argsort(-counts, kind="stable")[:8]:
            if counts[ci] < min_support:
                break
            c, t = cand[ci], t_full[row[ci]]
            sel = idx[in_band[row[ci], idx]]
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
        n_in_band -= in_band[:, run].sum(axis=1)
        keep = alive[cand]
        cand, row = cand[keep], row[keep]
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
