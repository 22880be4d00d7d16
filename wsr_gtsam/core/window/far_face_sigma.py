"""What a bias common to an edge's far faces does to the reported window (docs/design.md).

A side length is pinned by two routes: the far faces seen across the glass, and
the near faces joined by the odometry over the other legs, which needs the
distance scale. A bias common to one edge's far dots (a profile, a bead, lone
rays on the top that no geometry flagged, mixed pixels) trades off against the
scale and the curvature: the path absorbs it, the near and far dots then agree
with the wrong window, and neither the marginals nor a residual test can see
it. Its effect on the estimate can still be computed exactly: give the far dots
of each edge j one shift β_j along the edge's normal (``n·p = d_j + β_j``), and
the joint marginals of the graph so extended give the estimate's linear response
to it, ``T = Σ_xβ Σ_ββ⁻¹`` (the regression of the window on β). Where the data
pin β (near dots and odometry that fix the width on their own) T is small; where
the far faces are the only route it is about one. The reported window is the
solve's; its covariance gains ``T diag(τ²) Tᵀ`` for a far-face bias of RMS τ_j.

τ_j has two parts (``far_face_tau``). From the data: the far dots of one edge
are seen from several standoffs, and a bias set by the ray geometry moves with
the standoff; the spread of the standoff classes' mean residuals beyond their
statistical spread measures how large such biases are on this frame. From the
profile: a far face's point may lie anywhere from a bead's height inside the
face (``scan.bead_height_m``) to a bevel's outside it (``scan.top_edge_m``),
and nothing in the data says where for the edge as a whole: the RMS of that
uniform range (``profile_bias_rms``). τ_j is their quadrature sum, times the
calibration ``window.far_face_bias_scale`` (1 by default, i.e. none).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np

from wsr_gtsam.core.geometry import wrap_angle
from wsr_gtsam.core.window.model import (
    FAR_CLASS_M,
    KEY_W,
    RectangleModel,
    WindowModel,
    far_key,
)
from wsr_gtsam.types import BoolArray, FloatArray, IntArray

MIN_EFFECT_DOTS = 10  # far dots of an edge (not on an F_jc) before they get a shift β_j
MIN_CLASS_DOTS = 5  # dots of a standoff class before its mean enters the spread


@dataclass(frozen=True)
class FarFaceTerms:
    """Covariance the far faces' common biases add to the reported window."""

    tau_m: FloatArray  # (m,) RMS far-face bias of each edge (m); 0: no shift
    response: FloatArray  # (m, m) ∂side_i/∂β_j (side i = corner i → i+1)
    corner_response: FloatArray  # (m, n, 2) ∂corner_k/∂β_j (j first)
    heading_response: FloatArray  # (m,) ∂heading/∂β_j (rad/m)
    corner_cov: FloatArray  # (m, 2, 2) m²
    side_var: FloatArray  # (m,) m², side j = corner j → j+1
    heading_var: float  # rad²


def far_members(
    range_m: FloatArray,
    edge_of: IntArray,
    weights: FloatArray,
    far_cls: IntArray,
    far_side_m: float,
) -> IntArray:
    """Edge of each far dot that is not already on a far-face offset F_jc; −1 for the others.

    Far: farther than ``far_side_m`` (m) from the laser, associated, weighted.
    An edge with fewer than ``MIN_EFFECT_DOTS`` such dots gets none.
    """
    e = np.asarray(edge_of, dtype=np.int64)
    on = (e >= 0) & (np.asarray(range_m) > far_side_m) & (np.asarray(weights) > 0.0)
    on &= np.asarray(far_cls) < 0
    out = np.where(on, e, -1)
    for j in np.unique(out[out >= 0]):
        if np.sum(out == j) < MIN_EFFECT_DOTS:
            out[out == j] = -1
    return np.asarray(out, dtype=np.int64)


def profile_bias_rms(outward_m: float, inward_m: float) -> float:
    """RMS (m) about the face of a bias uniform from ``inward_m`` inside to ``outward_m`` outside.

    ∫ x² dx / (a + b) over [−b, a] = (a³ + b³) / (3 (a + b)).
    """
    a, b = max(float(outward_m), 0.0), max(float(inward_m), 0.0)
    if a + b <= 0.0:
        return 0.0
    return float(np.sqrt((a**3 + b**3) / (3.0 * (a + b))))


def far_face_tau(
    range_m: FloatArray,
    residual_m: FloatArray,
    member: IntArray,
    info: FloatArray,
    n_edges: int,
    scale: float,
    profile_m: float,
) -> FloatArray:
    """RMS (m) of a bias common to each edge's far dots: their standoff classes' spread and
    the profile's bound.

    The ``member`` dots of edge j (``far_members``) fall in standoff classes of
    ``FAR_CLASS_M`` of range. Class c's information-weighted mean residual m_c
    (m, + outward; ``info`` = w/σ², 1/m²) has statistical variance 1/I_c. With
    class weights I_c, the between-class variance beyond the statistical one is
    τ̂² = Σ I_c (m_c − m̄)² / Σ I_c − (K − 1)/Σ I_c over the K classes (≥ 0). The
    edge's τ_j is ``scale·hypot(τ̂, profile_m)`` (``profile_bias_rms``); 0 for an
    edge without members.
    """
    r = np.asarray(residual_m, dtype=float)
    cls = np.floor(np.asarray(range_m, dtype=float) / FAR_CLASS_M).astype(np.int64)
    out = np.zeros(n_edges)
    for j in range(n_edges):
        sel = (np.asarray(member) == j) & np.isfinite(r)
        if not np.any(sel):
            continue
        means, infos = [], []
        for c in np.unique(cls[sel]):
            s = sel & (cls == c)
            i_c = float(np.sum(info[s]))
            if s.sum() < MIN_CLASS_DOTS or i_c <= 0.0:
                continue
            means.append(float(np.sum(info[s] * r[s]) / i_c))
            infos.append(i_c)
        spread2 = 0.0
        if len(means) >= 2:
            m, w = np.array(means), np.array(infos)
            mbar = float(np.sum(w * m) / w.sum())
            spread2 = float(np.sum(w * (m - mbar) ** 2) / w.sum() - (len(m) - 1) / w.sum())
        out[j] = scale * float(np.hypot(np.sqrt(max(spread2, 0.0)), profile_m))
    return out


def effect_class(member: IntArray, used: BoolArray) -> IntArray:
    """For each edge a far class no F_jc uses (``used``: (m, FAR_CLASSES)), per member dot.

    The shift β_j of edge j's far dots reuses the key ``far_key(j, c)`` of a class
    that is not in the graph; −1 for dots that are not members.
    """
    free = [int(np.flatnonzero(~used[j])[-1]) for j in range(used.shape[0])]
    m = np.asarray(member, dtype=np.int64)
    return np.asarray(np.where(m >= 0, np.array(free)[np.maximum(m, 0)], -1), dtype=np.int64)


def _window_keys(model: WindowModel) -> list[int]:
    keys: list[int] = []
    for j in range(model.n_edges):
        keys += [k for k in model.dot_keys(j) if k not in keys]
    return keys


def _heading(model: WindowModel, values: gtsam.Values, j: int) -> float:
    """The reported heading's angle (rad): the rectangle's, else edge j's normal (the longest)."""
    if isinstance(model, RectangleModel):
        return float(values.atPose2(KEY_W).theta())
    alpha, _ = model.lines(values)
    return float(alpha[j])


def _shifted(
    values: gtsam.Values, keys: list[int], dims: list[int], dx: FloatArray
) -> gtsam.Values:
    out = gtsam.Values()
    at = 0
    for k, n in zip(keys, dims, strict=True):
        d = dx[at : at + n]
        at += n
        if n == 3:
            out.insert(k, values.atPose2(k).retract(d))
        else:
            out.insert(k, np.asarray(values.atVector(k), dtype=float) + d)
    return out


def far_face_terms(
    model: WindowModel,
    values: gtsam.Values,
    build: Callable[[IntArray], gtsam.NonlinearFactorGraph],
    member: IntArray,
    used: BoolArray,
    tau_m: FloatArray,
) -> FarFaceTerms:
    """Sides', corners' and heading's added covariance from far-face shifts β_j of RMS ``tau_m``.

    ``build(far)`` gives the solve's graph with the far classes ``far`` (the
    F_jc ones, and each member dot on its edge's β_j key, ``effect_class``).
    β_j gets a zero-mean prior of τ_j; the regression T of the window variables
    on β (from the joint marginals at ``values``) does not depend on it.
    """
    m = model.n_edges
    corners0 = model.corners(values)
    n = len(corners0)
    zeros = FarFaceTerms(
        np.zeros(m), np.zeros((m, m)), np.zeros((m, n, 2)), np.zeros(m),
        np.zeros((n, 2, 2)), np.zeros(m), 0.0,
    )  # fmt: skip
    effects = [j for j in range(m) if tau_m[j] > 0.0 and np.any(member == j)]
    if not effects:
        return zeros
    cls = effect_class(member, used)
    graph = build(cls)
    vals = gtsam.Values(values)
    bkeys = []
    for j in effects:
        q = far_key(j, int(cls[np.flatnonzero(member == j)[0]]))
        bkeys.append(q)
        if not vals.exists(q):
            vals.insert(q, np.zeros(1))
        else:
            vals.update(q, np.zeros(1))
        noise = gtsam.noiseModel.Isotropic.Sigma(1, float(tau_m[j]))
        graph.add(gtsam.PriorFactorVector(q, np.zeros(1), noise))
    wkeys = _window_keys(model)
    dims = [3 if k == KEY_W else len(values.atVector(k)) for k in wkeys]
    marg = gtsam.Marginals(graph, vals)
    P = marg.jointMarginalCovariance(gtsam.KeyVector(wkeys + bkeys)).fullMatrix()
    nw = sum(dims)
    T = P[:nw, nw:] @ np.linalg.inv(P[nw:, nw:])  # window per unit β
    side0 = np.linalg.norm(np.roll(corners0, -1, axis=0) - corners0, axis=1)
    j_long = int(np.argmax(side0))  # the reported heading's edge (batch: longest_edge_heading)
    h0 = _heading(model, values, j_long)
    dc = np.zeros((len(effects), len(corners0), 2))
    ds = np.zeros((len(effects), m))
    dh = np.zeros(len(effects))
    step = 1e-3  # m of β: the response is linear over it
    for i in range(len(effects)):
        v = _shifted(values, wkeys, dims, T[:, i] * step)
        c = model.corners(v)
        dc[i] = (c - corners0) / step
        ds[i] = (np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1) - side0) / step
        dh[i] = float(wrap_angle(_heading(model, v, j_long) - h0)) / step
    tau = np.array([tau_m[j] for j in effects])
    response = np.zeros((m, m))
    response[:, effects] = ds.T
    corner_response = np.zeros((m, n, 2))
    corner_response[effects] = dc
    heading_response = np.zeros(m)
    heading_response[effects] = dh
    return FarFaceTerms(
        tau_m=np.where(np.isin(np.arange(m), effects), tau_m, 0.0),
        response=response,
        corner_response=corner_response,
        heading_response=heading_response,
        corner_cov=np.einsum("i,ika,ikb->kab", tau**2, dc, dc),
        side_var=np.einsum("i,ik->k", tau**2, ds**2),
        heading_var=float(np.sum(tau**2 * dh**2)),
    )
