"""The window graph's CustomFactors, their error functions top level (GTSAM's example style).

* Dot summary (one per keyframe ``k`` and edge ``j``): a dot at offset ``o``
  has the residual ``r = n_j·p − d_j = (n_j·t_k − d_j) + u·o`` with
  ``u = R(θ_k)ᵀ n_j``, so the weighted squares of all dots of the pair are
  exactly ``zᵀ M z`` with ``z = (n_j·t_k − d_j, u)`` and the 3×3 moment matrix
  ``M = Σ w_i/σ_i² (1, o_i)(1, o_i)ᵀ``: one 3-row factor instead of one per dot,
  no approximation (``summary_rows``). The Cauchy loss enters as IRLS weights
  ``w_i``. The mount variables add columns (``AnchoredDots.mount_columns``).
* Odometry (one per keyframe edge, on ``X_a, X_b, C`` [, bias, gyro scale]): the
  raw steps ``(Δs_i, Δθ_i)`` corrected to ``Δs' = s_d Δs``, ``Δθ' = s_θ Δθ + c Δs``
  and composed into the predicted relative pose; the gyro adds a heading row
  ``θ_b − θ_a = g ∫ω dt − b Δt``.
* Block: several consecutive keyframes' odometry and dot summaries in one
  factor, the same cost evaluated with array operations over the block:
  GTSAM's Python call-out per factor costs more than the math of a small one.

Each error function takes the factor's data first, then GTSAM's
``(this, values, jacobians)``; the factories bind the data with ``partial``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial

import gtsam
import numpy as np

from wsr_gtsam.core.geometry import wrap, wrap_angle
from wsr_gtsam.core.window.model import (
    KEY_C,
    KEY_G,
    KEY_M,
    KEY_R,
    KEY_S,
    KEY_W,
    RECT_NORMAL_ANGLE,
    RECT_SIDE_INDEX,
    B,
    L,
    RectangleModel,
    WindowModel,
    X,
    far_key,
    key_dim,
)
from wsr_gtsam.core.window.problem import OdometryEdge, OdometryTerm
from wsr_gtsam.types import BoolArray, FloatArray, IntArray

Jacobians = list[FloatArray] | None  # what GTSAM passes: None when it wants no Jacobians


def _fill(H: list[FloatArray], Hs: Sequence[FloatArray]) -> None:
    for q, Jq in enumerate(Hs):
        H[q] = Jq


def mount_keys(mount: bool, rotation: bool) -> list[int]:
    """Mount variables a dot factor depends on, in column order (``AnchoredDots.mount_columns``)."""
    return ([KEY_M] if mount else []) + ([KEY_R] if rotation else [])


def dot_residual(
    model: WindowModel,
    kx: int,
    j: int,
    rows: FloatArray,
    mount: bool,
    v: gtsam.Values,
    want: bool,
    rotation: bool = False,
    far: int = -1,
) -> tuple[FloatArray, list[FloatArray]]:
    """Whitened residual ``rows @ ζ`` of one (keyframe, edge) summary and its Jacobians.

    Jacobians in key order: pose, the window's variables of edge j, the edge's
    far-face offset F_jc of standoff class ``far`` ≥ 0 (the dots lie at
    ``n·p = d_j + F_jc``), then
    the mount variables (lateral offset, rotation).
    """
    z, Jz = model.z_and_jacobian(v, kx, j, want)
    if far >= 0:
        z = z.copy()
        z[0] -= float(v.atVector(far_key(j, far))[0])
    if not (mount or rotation):
        e = rows @ z
        if not want:
            return e, []
        Hs = [rows @ Jq for Jq in Jz]
        if far >= 0:
            Hs.append(-rows[:, :1])
        return e, Hs
    mkeys = mount_keys(mount, rotation)
    mu = np.concatenate([v.atVector(q) for q in mkeys])
    # a dot is o + Σ μ_q g_q, so its residual z₀ + u·o + Σ μ_q u·g_q = a·ζ with
    # ζ = (z, μ_q u, …); rows·ζ folds into (rows₀ + Σ μ_q rows_q)·z (cheaper)
    rm = rows[:, 3:].reshape(len(rows), len(mu), 2)
    A = rows[:, :3].copy()
    A[:, 1:] += np.einsum("nqk,q->nk", rm, mu)
    if not want:
        return A @ z, []
    Hs = [A @ Jq for Jq in Jz]
    if far >= 0:
        Hs.append(-A[:, :1])
    Jm = np.einsum("nqk,k->nq", rm, z[1:])
    c0 = 0
    for q in mkeys:
        d = key_dim(q)
        Hs.append(Jm[:, c0 : c0 + d])
        c0 += d
    return A @ z, Hs


def dot_summary_error(
    model: WindowModel,
    kx: int,
    j: int,
    rows: FloatArray,
    mount: bool,
    rotation: bool,
    far: int,
    this: gtsam.CustomFactor,
    v: gtsam.Values,
    H: Jacobians,
) -> FloatArray:
    """Error of a dot-summary factor: ``dot_residual``, Jacobians written into ``H``."""
    e, Hs = dot_residual(model, kx, j, rows, mount, v, H is not None, rotation, far)
    if H is not None:
        _fill(H, Hs)
    return e


def dot_summary_factor(
    model: WindowModel,
    kx: int,
    j: int,
    rows: FloatArray,
    noise: gtsam.noiseModel.Base | None = None,
    mount: bool = False,
    rotation: bool = False,
    far: int = -1,
) -> gtsam.CustomFactor:
    """One factor for all dots of (keyframe, edge): residual ``rows @ ζ`` (whitened).

    ``ζ = z = (n·t − d, u)``; with the lateral scan-plane offset ``m`` (``mount``)
    a dot is ``o + m·e`` and ``ζ = (z, m·u)`` against rows ``(1, o, e)``; with the
    mount rotation ω (``rotation``) likewise ``o + Σ ω_q g_q``, ``ζ = (z, ω_q u, …)``.
    ``far`` ≥ 0: dots of the edge's far face of that standoff class, on ``F_jc``:
    ``z₀ = n·t − d − F_jc``.
    """
    fk = [far_key(j, far)] if far >= 0 else []
    keys = [kx, *model.dot_keys(j), *fk, *mount_keys(mount, rotation)]
    if noise is None:
        noise = gtsam.noiseModel.Unit.Create(rows.shape[0])
    return gtsam.CustomFactor(
        noise, keys, partial(dot_summary_error, model, kx, j, rows, mount, rotation, far)
    )


def summary_rows(
    offsets: FloatArray, info: FloatArray, lateral: FloatArray | None = None
) -> FloatArray:
    """Rows R with ‖R ζ‖² = Σ info_i (a_i·ζ)², a_i = (1, o_i[, e_i]): exact, at most 3 + 2Q rows.

    The moment matrix ``M = Σ info_i a_i a_iᵀ`` factored as ``RᵀR`` (eigen
    decomposition); with no more dots than columns, the dots' own rows.
    """
    cols = [np.ones((len(offsets), 1)), offsets] + ([lateral] if lateral is not None else [])
    A = np.hstack(cols)
    if len(offsets) <= A.shape[1]:
        return np.sqrt(info)[:, None] * A
    M = (A * info[:, None]).T @ A
    lam, V = np.linalg.eigh(M)
    return np.sqrt(np.clip(lam, 0.0, None))[:, None] * V.T


_GROUPED_CHUNK_ROWS = 1 << 16  # dots per chunk of outer products (memory: rows × columns²)


def _psd_factor(M: FloatArray) -> FloatArray:
    """R (G, c, c) with RᵀR = M for each positive semi-definite M (G, c, c).

    Cholesky with diagonal pivoting, all G matrices at once: each row is the
    largest remaining pivot's column of the Schur complement over its square
    root, and what is left once every remaining pivot is within rounding of
    zero (dependent columns: the mount columns of dots with one lateral
    direction, say) is at most that in every entry, so ``RᵀR = M`` to rounding.
    """
    G, c, _ = M.shape
    S = M.copy()
    R = np.zeros_like(M)
    at = np.arange(G)
    diag = np.einsum("gii->gi", M)
    tol = (c * np.finfo(float).eps) * np.maximum(diag.max(axis=1), np.finfo(float).tiny)
    for k in range(c):
        d = np.einsum("gii->gi", S)
        p = np.argmax(d, axis=1)
        piv = d[at, p]
        ok = piv > tol
        if not ok.any():
            break
        row = np.where(ok[:, None], S[at, :, p] / np.sqrt(np.where(ok, piv, 1.0))[:, None], 0.0)
        R[:, k] = row
        S -= row[:, :, None] * row[:, None, :]
    return R


def summary_rows_grouped(
    offsets: FloatArray, info: FloatArray, lateral: FloatArray | None, starts: IntArray
) -> list[FloatArray]:
    """``summary_rows`` of each group of consecutive dots, in one pass of array operations.

    Group g is dots ``starts[g] … starts[g+1] − 1`` (``starts`` ascending, from
    0, ending at the dot count). Equal ``RᵀR`` (the cost), the rows themselves
    from a pivoted Cholesky (``_psd_factor``) where ``summary_rows`` takes the eigen
    decomposition: a Python loop of that per group costs more than its arithmetic.
    """
    cols = [np.ones((len(offsets), 1)), offsets] + ([lateral] if lateral is not None else [])
    A = np.hstack(cols)
    c = A.shape[1]
    starts = np.asarray(starts, dtype=np.int64)
    size = np.diff(starts)
    out: list[FloatArray] = [np.zeros((0, c))] * len(size)
    small = np.flatnonzero(size <= c)
    sq = np.sqrt(info)[:, None] * A
    for g in small:
        out[g] = sq[starts[g] : starts[g + 1]]
    big = np.flatnonzero(size > c)
    if len(big) == 0:
        return out
    iu, ju = np.triu_indices(c)
    At = np.ascontiguousarray(A.T)
    Awt = At * info[None, :]
    upper = np.empty((len(iu), len(size)))
    # chunks of whole groups, each summed along the dots with one reduceat: the
    # moment matrices' upper triangles, (entries, dots) contiguous along the dots
    g0 = 0
    while g0 < len(size):
        g1 = int(np.searchsorted(starts, starts[g0] + _GROUPED_CHUNK_ROWS, side="right")) - 1
        g1 = min(max(g1, g0 + 1), len(size))
        lo, hi = int(starts[g0]), int(starts[g1])
        prod = Awt[iu, lo:hi] * At[ju, lo:hi]
        ne = np.flatnonzero(size[g0:g1] > 0) + g0  # reduceat cannot sum an empty group
        if len(ne):
            upper[:, ne] = np.add.reduceat(prod, starts[ne] - lo, axis=1)
        g0 = g1
    M = np.empty((len(big), c, c))
    M[:, iu, ju] = upper[:, big].T
    M[:, ju, iu] = upper[:, big].T
    R = _psd_factor(M)
    for i, g in enumerate(big):
        out[g] = R[i]
    return out


def odometry_residual(
    edge: OdometryEdge, a: int, gyro: tuple[float, float, int] | None, v: gtsam.Values, want: bool
) -> tuple[FloatArray, list[FloatArray]]:
    """Unwhitened odometry (+ gyro) residual of edge a → a+1 and its Jacobians.

    Jacobians in key order: X_a, X_{a+1}, C[, bias, gyro scale].
    """
    pa, pb = v.atPose2(X(a)), v.atPose2(X(a + 1))
    calib = v.atVector(KEY_C)
    tha, thb = pa.theta(), pb.theta()
    ca, sa = math.cos(tha), math.sin(tha)
    dx, dy = pb.x() - pa.x(), pb.y() - pa.y()
    h0, h1 = ca * dx + sa * dy, -sa * dx + ca * dy
    p, th_pred, Jc = edge.predict(calib)
    dth = wrap(thb - tha)
    n = 4 if gyro else 3
    e = np.empty(n)
    e[0], e[1] = h0 - p[0], h1 - p[1]
    e[2] = wrap(dth - th_pred)
    if gyro:
        g_scale = v.atVector(KEY_G)[0]
        e[3] = wrap(dth - g_scale * gyro[0] + v.atVector(B(gyro[2]))[0] * gyro[1])
    if not want:
        return e, []
    cd, sd = math.cos(thb - tha), math.sin(thb - tha)
    Ja = np.zeros((n, 3))
    Ja[0, 0] = Ja[1, 1] = -1.0
    Ja[0, 2], Ja[1, 2] = h1, -h0
    Ja[2, 2] = -1.0
    Jb = np.zeros((n, 3))
    Jb[0, 0], Jb[0, 1], Jb[1, 0], Jb[1, 1] = cd, -sd, sd, cd
    Jb[2, 2] = 1.0
    Jcal = np.zeros((n, 3))
    Jcal[:3] = -Jc
    if not gyro:
        return e, [Ja, Jb, Jcal]
    Ja[3, 2] = -1.0
    Jb[3, 2] = 1.0
    Jbias = np.zeros((n, 1))
    Jbias[3, 0] = gyro[1]
    Jg = np.zeros((n, 1))
    Jg[3, 0] = -gyro[0]
    return e, [Ja, Jb, Jcal, Jbias, Jg]


def odometry_error(
    edge: OdometryEdge,
    a: int,
    gyro: tuple[float, float, int] | None,
    this: gtsam.CustomFactor,
    v: gtsam.Values,
    H: Jacobians,
) -> FloatArray:
    """Error of an odometry factor: ``odometry_residual``, Jacobians written into ``H``."""
    e, Hs = odometry_residual(edge, a, gyro, v, H is not None)
    if H is not None:
        _fill(H, Hs)
    return e


def odometry_factor(
    edge: OdometryEdge,
    a: int,
    sigmas: FloatArray,
    gyro: tuple[float, float, int] | None,
    huber_k: float = 0.0,
) -> gtsam.CustomFactor:
    """Odometry (+ gyro heading) between keyframes a and a+1 with the calibration."""
    keys = [X(a), X(a + 1), KEY_C] + ([B(gyro[2]), KEY_G] if gyro else [])
    model: gtsam.noiseModel.Base = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    if huber_k > 0:
        # traction loss: the wheels report motion (or a turn) the robot did not make
        model = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber(huber_k), model)
    return gtsam.CustomFactor(model, keys, partial(odometry_error, edge, a, gyro))


DotTerm = tuple[int, FloatArray] | tuple[int, FloatArray, int]
"""One dot summary of a keyframe: (edge j, rows[, far class c ≥ 0: on the offset F_jc])."""
BlockItem = tuple[int, OdometryTerm | None, Sequence[DotTerm]]
"""One keyframe of a block: its index k, its odometry term (k → k+1) or None, its dot terms."""


@dataclass(frozen=True)
class BlockLayout:
    """Where a block factor's odometry and dot rows go: index arrays over its stacked residual.

    Rows: ``n_e × n_o`` odometry rows (whitened, 3 or 4 per edge), then one row
    per summary row of every (keyframe, edge) term. Columns: the factor's keys'
    tangents concatenated in key order (``col0``).
    """

    keys: list[int]
    col0: IntArray  # (K+1,) first column of each key
    col: dict[int, int]  # key → its first column
    n_rows: int
    n_cols: int
    pose_ids: list[int]  # keyframes the block reads
    # odometry: edges padded to the longest (zero steps add nothing)
    n_e: int
    n_o: int
    has_gyro: bool
    ia: IntArray  # (n_e,) pose index of each edge's start / end
    ib: IntArray
    ds: FloatArray  # (n_e, steps)
    th_mid: FloatArray
    s_mid: FloatArray
    turn: FloatArray  # (n_e,)
    dist: FloatArray
    inv_sigma: FloatArray  # (n_e, n_o)
    segs: list[int]  # bias segments the block uses
    g_turn: FloatArray
    g_dt: FloatArray
    g_seg: IntArray  # (n_e,) index into segs
    o_rows: IntArray  # (n_e, n_o)
    ja_cols: IntArray  # (n_e, 3)
    jb_cols: IntArray
    seg_cols: IntArray
    # dots: every summary row stacked
    rect: bool
    edges_used: list[int]
    mkeys: list[int]
    rows_all: FloatArray  # (n_d, 3 + 2·n_mu)
    row_term: IntArray  # (n_d,) term of each row
    t_pose: IntArray  # per term: pose index, edge
    t_edge: IntArray
    n_d: int
    d_rows: IntArray
    r_pose_cols: IntArray  # (n_d, 3)
    r_edge: IntArray
    n_mu: int
    rm: FloatArray  # (n_d, n_mu, 2) the mount columns of the rows
    nw: FloatArray  # rectangle: W-frame normal of each row's edge (n_d, 2)
    s_cols: IntArray  # rectangle: S column of each row
    r_l_cols: IntArray  # polygon: (n_d, 2) line columns of each row
    m_col: int
    r_far: BoolArray  # (n_d,) the row is a far-face summary's: on F_j of its edge
    f_cols: IntArray  # (n_d,) column of that F_jc (0 where not far)
    r_fkey: IntArray  # (n_d,) its key (0 where not far)


def block_layout(
    model: WindowModel, items: Sequence[BlockItem], mount: bool, rotation: bool
) -> BlockLayout:
    """The keys and index arrays of a block factor over ``items`` (see ``block_factor``)."""
    odo = [(k, o) for k, o, _ in items if o is not None]
    terms = [(k, t[0], t[1]) for k, _, dt in items for t in dt]
    term_far = [int(t[2]) if len(t) > 2 else -1 for _, _, dt in items for t in dt]  # type: ignore[misc]
    n_e = len(odo)
    has_gyro = n_e > 0 and odo[0][1][2] is not None
    pose_ids = sorted({k for k, _, _ in items} | {k + 1 for k, _ in odo})
    pose_of = {k: i for i, k in enumerate(pose_ids)}
    keys: list[int] = [X(k) for k in pose_ids]
    if n_e:
        keys.append(KEY_C)
    segs: list[int] = []
    if has_gyro:
        segs = sorted({int(o[2][2]) for _, o in odo if o[2] is not None})
        keys += [B(s) for s in segs] + [KEY_G]
    edges_used = sorted({j for _, j, _ in terms})
    win_keys = list(dict.fromkeys(q for j in edges_used for q in model.dot_keys(j)))
    far_keys = sorted(
        {far_key(j, c) for (_, j, _), c in zip(terms, term_far, strict=True) if c >= 0}
    )
    mkeys = mount_keys(mount, rotation) if terms else []
    keys += win_keys + far_keys + mkeys
    dims = [key_dim(q) for q in keys]
    col0 = np.concatenate([[0], np.cumsum(dims)]).astype(np.int64)
    col = {q: int(col0[i]) for i, q in enumerate(keys)}
    pose_col = col0[: len(pose_ids)]

    n_o = 4 if has_gyro else 3
    n_steps = max((len(o[0].ds) for _, o in odo), default=0)
    ds, th_mid, s_mid = (np.zeros((n_e, n_steps)) for _ in range(3))
    turn, dist = np.zeros(n_e), np.zeros(n_e)
    inv_sigma = np.ones((n_e, n_o))
    g_turn, g_dt = np.zeros(n_e), np.zeros(n_e)
    g_seg = np.zeros(n_e, dtype=np.int64)
    ia = np.array([pose_of[k] for k, _ in odo], dtype=np.int64)
    ib = np.array([pose_of[k + 1] for k, _ in odo], dtype=np.int64)
    seg_index = {s: i for i, s in enumerate(segs)}
    for i, (_, (edge, sig, gy)) in enumerate(odo):
        m = len(edge.ds)
        ds[i, :m], th_mid[i, :m], s_mid[i, :m] = edge.ds, edge.theta_mid, edge.s_mid
        turn[i], dist[i] = edge.turn, edge.dist
        inv_sigma[i] = 1.0 / np.asarray(sig, dtype=float)
        if gy is not None:
            g_turn[i], g_dt[i], g_seg[i] = gy[0], gy[1], seg_index[int(gy[2])]
    cols3 = np.arange(3)

    rows_all = np.vstack([r for _, _, r in terms]) if terms else np.zeros((0, 3 + 2 * len(mkeys)))
    row_term = np.concatenate(
        [np.full(len(r), t, dtype=np.int64) for t, (_, _, r) in enumerate(terms)]
    ) if terms else np.zeros(0, dtype=np.int64)  # fmt: skip
    t_pose = np.array([pose_of[k] for k, _, _ in terms], dtype=np.int64)
    t_edge = np.array([j for _, j, _ in terms], dtype=np.int64)
    n_d = len(rows_all)
    r_edge = t_edge[row_term]
    n_mu = sum(key_dim(q) for q in mkeys)  # rows: (1, o, then a pair per mount dim)
    rect = isinstance(model, RectangleModel)
    nw = np.zeros((0, 2))
    s_cols = r_l_cols = np.zeros(0, dtype=np.int64)
    if rect and terms:
        nw = np.stack([np.cos(RECT_NORMAL_ANGLE), np.sin(RECT_NORMAL_ANGLE)], axis=1)[r_edge]
        s_cols = col[KEY_S] + RECT_SIDE_INDEX[r_edge]
    elif terms:
        l_col_of = np.full(model.n_edges, -1, dtype=np.int64)
        for j in edges_used:
            l_col_of[j] = col[L(j)]
        r_l_cols = l_col_of[r_edge][:, None] + np.arange(2)
    r_cls = np.asarray(term_far, dtype=np.int64)[row_term] if terms else np.zeros(0, np.int64)
    r_far = r_cls >= 0
    r_fkey = np.array(
        [far_key(int(j), int(c)) if c >= 0 else 0 for j, c in zip(r_edge, r_cls, strict=True)],
        dtype=np.int64,
    )
    f_cols = np.array([col[int(q)] if q else 0 for q in r_fkey], dtype=np.int64)
    return BlockLayout(
        keys=keys, col0=col0, col=col, n_rows=n_e * n_o + n_d, n_cols=int(col0[-1]),
        pose_ids=pose_ids, n_e=n_e, n_o=n_o, has_gyro=has_gyro, ia=ia, ib=ib,
        ds=ds, th_mid=th_mid, s_mid=s_mid, turn=turn, dist=dist, inv_sigma=inv_sigma,
        segs=segs, g_turn=g_turn, g_dt=g_dt, g_seg=g_seg,
        o_rows=np.arange(n_e * n_o, dtype=np.int64).reshape(n_e, n_o),
        ja_cols=pose_col[ia][:, None] + cols3, jb_cols=pose_col[ib][:, None] + cols3,
        seg_cols=np.array([col[B(s)] for s in segs], dtype=np.int64),
        rect=rect, edges_used=edges_used, mkeys=mkeys, rows_all=rows_all, row_term=row_term,
        t_pose=t_pose, t_edge=t_edge, n_d=n_d,
        d_rows=n_e * n_o + np.arange(n_d, dtype=np.int64),
        r_pose_cols=pose_col[t_pose[row_term]][:, None] + cols3, r_edge=r_edge, n_mu=n_mu,
        rm=rows_all[:, 3:].reshape(n_d, n_mu, 2), nw=nw, s_cols=s_cols, r_l_cols=r_l_cols,
        m_col=col[mkeys[0]] if mkeys else 0, r_far=r_far, f_cols=f_cols, r_fkey=r_fkey,
    )  # fmt: skip


def _block_odometry(
    b: BlockLayout, v: gtsam.Values, P: FloatArray, out: FloatArray, J: FloatArray | None
) -> None:
    """The block's whitened odometry (+ gyro) rows and Jacobian columns (``odometry_residual``)."""
    n_e, n_o = b.n_e, b.n_o
    ds, th_mid, s_mid, turn, dist = b.ds, b.th_mid, b.s_mid, b.turn, b.dist
    inv_sigma = b.inv_sigma
    sd, st, cu = v.atVector(KEY_C)
    pa, pb = P[b.ia], P[b.ib]
    ca, sa = np.cos(pa[:, 2]), np.sin(pa[:, 2])
    dx, dy = pb[:, 0] - pa[:, 0], pb[:, 1] - pa[:, 1]
    h0, h1 = ca * dx + sa * dy, -sa * dx + ca * dy
    phi = st * th_mid + cu * s_mid
    cph, sph = np.cos(phi), np.sin(phi)
    b0, b1 = (ds * cph).sum(axis=1), (ds * sph).sum(axis=1)
    dth = wrap_angle(pb[:, 2] - pa[:, 2])
    e = np.empty((n_e, n_o))
    e[:, 0], e[:, 1] = h0 - sd * b0, h1 - sd * b1
    e[:, 2] = wrap_angle(dth - (st * turn + cu * dist))
    if b.has_gyro:
        g = v.atVector(KEY_G)[0]
        bias = np.array([v.atVector(B(s))[0] for s in b.segs])
        e[:, 3] = wrap_angle(dth - g * b.g_turn + bias[b.g_seg] * b.g_dt)
    out[: n_e * n_o] = (e * inv_sigma).ravel()
    if J is None:
        return
    cd, sn = np.cos(pb[:, 2] - pa[:, 2]), np.sin(pb[:, 2] - pa[:, 2])
    Ja = np.zeros((n_e, n_o, 3))
    Ja[:, 0, 0] = Ja[:, 1, 1] = Ja[:, 2, 2] = -1.0
    Ja[:, 0, 2], Ja[:, 1, 2] = h1, -h0
    Jb = np.zeros((n_e, n_o, 3))
    Jb[:, 0, 0], Jb[:, 0, 1], Jb[:, 1, 0], Jb[:, 1, 1] = cd, -sn, sn, cd
    Jb[:, 2, 2] = 1.0
    if b.has_gyro:
        Ja[:, 3, 2], Jb[:, 3, 2] = -1.0, 1.0
    w = inv_sigma[:, :, None]
    J[b.o_rows[:, :, None], b.ja_cols[:, None, :]] = Ja * w
    J[b.o_rows[:, :, None], b.jb_cols[:, None, :]] = Jb * w
    # ∂p/∂calibration, as OdometryEdge.predict (minus: e = h − p)
    px, py = -sph * ds, cph * ds
    Jc = np.zeros((n_e, n_o, 3))
    Jc[:, 0, 0], Jc[:, 1, 0] = -b0, -b1
    Jc[:, 0, 1] = -sd * (px * th_mid).sum(axis=1)
    Jc[:, 1, 1] = -sd * (py * th_mid).sum(axis=1)
    Jc[:, 0, 2] = -sd * (px * s_mid).sum(axis=1)
    Jc[:, 1, 2] = -sd * (py * s_mid).sum(axis=1)
    Jc[:, 2, 1], Jc[:, 2, 2] = -turn, -dist
    c = b.col[KEY_C]
    J[: n_e * n_o, c : c + 3] = (Jc * w).reshape(n_e * n_o, 3)
    if b.has_gyro:
        J[b.o_rows[:, 3], b.seg_cols[b.g_seg]] = b.g_dt * inv_sigma[:, 3]
        J[b.o_rows[:, 3], b.col[KEY_G]] = -b.g_turn * inv_sigma[:, 3]


def _block_dots(
    b: BlockLayout,
    model: WindowModel,
    v: gtsam.Values,
    P: FloatArray,
    out: FloatArray,
    J: FloatArray | None,
) -> None:
    """The block's dot-summary rows and their Jacobian columns (``dot_residual``, vectorised)."""
    if b.rect:
        alpha, dl = model.lines(v)
    else:  # only this factor's edges: the others are not its keys
        alpha, dl = np.zeros(model.n_edges), np.zeros(model.n_edges)
        for j in b.edges_used:
            alpha[j], dl[j] = v.atVector(L(j))
    r_edge, d_rows = b.r_edge, b.d_rows
    tp = P[b.t_pose[b.row_term]]
    a = alpha[r_edge]
    cn, sn_ = np.cos(a), np.sin(a)
    z0 = cn * tp[:, 0] + sn_ * tp[:, 1] - dl[r_edge]
    far = b.r_far
    if far.any():  # far-face rows: n·p = d_j + F_j
        f_of = {int(q): float(v.atVector(int(q))[0]) for q in np.unique(b.r_fkey[far])}
        z0[far] -= np.array([f_of[int(q)] for q in b.r_fkey[far]])
    cA, sA = np.cos(a - tp[:, 2]), np.sin(a - tp[:, 2])
    A = b.rows_all[:, :3].copy()
    if b.n_mu:
        mu = np.concatenate([v.atVector(q) for q in b.mkeys])
        A[:, 1:] += np.einsum("rqk,q->rk", b.rm, mu)
    out[b.n_e * b.n_o :] = A[:, 0] * z0 + A[:, 1] * cA + A[:, 2] * sA
    if J is None:
        return
    a0 = A[:, 0]
    tail = A[:, 1] * sA - A[:, 2] * cA  # ∂(u·(A1, A2))/∂θ_pose
    J[d_rows[:, None], b.r_pose_cols] = np.stack([a0 * cA, a0 * sA, tail], axis=1)
    if b.rect:
        w_pose = v.atPose2(KEY_W)
        rel_x, rel_y = tp[:, 0] - w_pose.x(), tp[:, 1] - w_pose.y()
        cw = b.col[KEY_W]
        J[d_rows, cw] = -a0 * b.nw[:, 0]
        J[d_rows, cw + 1] = -a0 * b.nw[:, 1]
        J[d_rows, cw + 2] = a0 * (-sn_ * rel_x + cn * rel_y) - tail
        J[d_rows, b.s_cols] = -0.5 * a0
    else:
        jl0 = a0 * (-sn_ * tp[:, 0] + cn * tp[:, 1]) - tail
        J[d_rows[:, None], b.r_l_cols] = np.stack([jl0, -a0], axis=1)
    if far.any():
        J[d_rows[far], b.f_cols[far]] = -a0[far]
    if b.n_mu:
        zu = np.stack([cA, sA], axis=1)
        J[d_rows, b.m_col : b.m_col + b.n_mu] = np.einsum("rqk,rk->rq", b.rm, zu)


def block_error(
    b: BlockLayout, model: WindowModel, this: gtsam.CustomFactor, v: gtsam.Values, H: Jacobians
) -> FloatArray:
    """Error of a block factor: its odometry rows, then its dot rows (whitened)."""
    P = np.empty((len(b.pose_ids), 3))
    for i, k in enumerate(b.pose_ids):
        p = v.atPose2(X(k))
        P[i] = p.x(), p.y(), p.theta()
    J = np.zeros((b.n_rows, b.n_cols)) if H is not None else None
    out = np.empty(b.n_rows)
    if b.n_e:
        _block_odometry(b, v, P, out, J)
    if b.n_d:
        _block_dots(b, model, v, P, out, J)
    if H is not None and J is not None:
        for i in range(len(b.keys)):
            H[i] = J[:, b.col0[i] : b.col0[i + 1]]
    return out


def block_factor(
    model: WindowModel, items: Sequence[BlockItem], mount: bool = False, rotation: bool = False
) -> gtsam.CustomFactor:
    """Several keyframes' odometry edges (k → k+1, whitened by σ) and dot summaries in one factor.

    ``items``: (keyframe k, its odometry term or None, its (edge j, rows) dot
    summaries). The same cost as one ``odometry_factor`` per edge plus one
    ``dot_summary_factor`` per (keyframe, edge), evaluated with array
    operations over the whole block.
    """
    b = block_layout(model, items, mount, rotation)
    return gtsam.CustomFactor(
        gtsam.noiseModel.Unit.Create(b.n_rows), b.keys, partial(block_error, b, model)
    )


def bounded_offset_error(
    key: int,
    lo: float,
    hi: float,
    this: gtsam.CustomFactor,
    v: gtsam.Values,
    H: Jacobians,
) -> FloatArray:
    """Error of ``bounded_offset_factor``: how far the offset lies outside ``[lo, hi]`` (m).

    On a wall itself the Jacobian is the outside one: an offset that starts there (0, on
    the face) would otherwise see no wall, and Levenberg–Marquardt's first step along the
    free face-plus-offset direction could cross it unseen.
    """
    f = float(v.atVector(key)[0])
    e = f - min(max(f, lo), hi)
    if H is not None:
        H[0] = np.array([[1.0 if (f <= lo or f >= hi) else 0.0]])
    return np.array([e])


def bounded_offset_factor(key: int, lo: float, hi: float, sigma: float) -> gtsam.CustomFactor:
    """A flat prior on a 1-vector offset within ``[lo, hi]`` (m), of σ ``sigma`` beyond.

    What a far-face offset's physics says when nothing ranks the values between its
    bounds (``assemble.offset_box``).
    """
    return gtsam.CustomFactor(
        gtsam.noiseModel.Isotropic.Sigma(1, sigma),
        [key],
        partial(bounded_offset_error, key, lo, hi),
    )
