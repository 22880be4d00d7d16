"""A per-edge systematic term from the data: near-face and far-face dots disagreeing.

Every edge is measured twice, by independent means: from ≈ 0.2 m while the robot
follows it (near face, dense rays) and from across the glass (far face, sparse
grazing rays, the frame profile). Both groups estimate the same line. Where
their weighted means differ by more than their statistical spread, one of them
carries an error that is common to all its dots and does not average out
(profile, blind standoff, mixed pixels, mount). The graph cannot tell which; the
fitted edge sits between them by their information shares. This module turns
the excess disagreement into a type-B standard uncertainty of each edge's
offset and propagates it to sides and corners (docs/design.md, The window graph).
"""

from __future__ import annotations

import numpy as np

from wsr_gtsam.types import BoolArray, FloatArray, IntArray

MIN_GROUP_DOTS = 10  # dots in each group before their disagreement is taken as evidence


def edge_disagreement_sigma(
    range_m: FloatArray,
    residual_m: FloatArray,
    edge_of: IntArray,
    inliers: BoolArray,
    sigma_m: FloatArray,
    weight: FloatArray,
    far_m: float,
    n_edges: int,
) -> FloatArray:
    """Standard uncertainty (m) of each edge's offset from its near/far disagreement.

    Per edge j the inlier dots split at ``far_m`` (m from the laser) into near
    and far groups; each group's information-weighted mean residual (m, + outside)
    is m_n, m_f with statistical variances 1/I_n, 1/I_f (I = Σ w/σ²). With
    δ = m_f − m_n and shares p = I/(I_n + I_f), the fitted edge is off by p_f·δ if
    the near group is right and by −p_n·δ if the far group is; the two hypotheses
    equally likely, the mean-square offset is (p_n² + p_f²)·δ²/2. Only the part of
    δ² beyond its statistical variance 1/I_n + 1/I_f counts. Edges with fewer than
    ``MIN_GROUP_DOTS`` in either group get 0 (nothing to compare).
    """
    r = np.asarray(residual_m, dtype=float)
    rng = np.asarray(range_m, dtype=float)
    info = np.asarray(weight, dtype=float) / np.asarray(sigma_m, dtype=float) ** 2
    out = np.zeros(n_edges)
    for j in range(n_edges):
        on = np.asarray(inliers, dtype=bool) & (np.asarray(edge_of) == j) & np.isfinite(r)
        near, far = on & (rng <= far_m), on & (rng > far_m)
        if near.sum() < MIN_GROUP_DOTS or far.sum() < MIN_GROUP_DOTS:
            continue
        i_n, i_f = float(info[near].sum()), float(info[far].sum())
        m_n = float(np.sum(info[near] * r[near]) / i_n)
        m_f = float(np.sum(info[far] * r[far]) / i_f)
        excess = (m_f - m_n) ** 2 - (1.0 / i_n + 1.0 / i_f)
        if excess <= 0.0:
            continue
        p_n, p_f = i_n / (i_n + i_f), i_f / (i_n + i_f)
        out[j] = float(np.sqrt(excess * (p_n**2 + p_f**2) / 2.0))
    return out


def corner_offset_jacobians(alpha: FloatArray, d: FloatArray) -> FloatArray:
    """∂corner/∂d: (m, 2, m) — corner j (lines j−1 and j meet) against each line's offset d."""
    m = len(alpha)
    out = np.zeros((m, 2, m))
    for j in range(m):
        i = (j - 1) % m
        A = np.array([[np.cos(alpha[i]), np.sin(alpha[i])], [np.cos(alpha[j]), np.sin(alpha[j])]])
        inv = np.linalg.inv(A)
        out[j][:, i] += inv[:, 0]
        out[j][:, j] += inv[:, 1]
    return out


def propagate_edge_offsets(
    corners: FloatArray, alpha: FloatArray, d: FloatArray, u: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Corner covariances (m², (m, 2, 2)) and side-length variances (m², side j = corner j → j+1)
    added by independent edge-offset uncertainties ``u`` (m)."""
    J = corner_offset_jacobians(alpha, d)
    U = np.diag(np.asarray(u, dtype=float) ** 2)
    c = np.asarray(corners, dtype=float)
    m = len(c)
    corner_cov = np.einsum("jak,kl,jbl->jab", J, U, J)
    side_var = np.zeros(m)
    for j in range(m):
        k = (j + 1) % m
        t = c[k] - c[j]
        t = t / np.linalg.norm(t)
        g = t @ (J[k] - J[j])  # ∂length/∂d
        side_var[j] = float(g @ U @ g)
    return corner_cov, side_var
