"""The compared solvers, each on the identical ``PoseGraph`` and initial estimate.

* ``plain``: the paper's dense Gauss–Newton (``wsr_gtsam.core.plain``), cost J of eq. 16;
* ``scipy``: ``scipy.optimize.least_squares(method="trf")`` on the same J residuals
  (eq. 16–18, whitened), Jacobian by finite differences with ``jac_sparsity``;
* ``lm``: GTSAM Levenberg–Marquardt batch (``wsr_gtsam.core.solvers.solve_lm``);
* ``isam2``: the estimator's own ``IncrementalSolver`` (iSAM2, Cholesky, held-back leaf
  chain) fed keyframe by keyframe exactly as ``Estimator`` feeds it (per-update times);
* ``isam2_plain``: bare GTSAM iSAM2, one Cholesky ``update`` per keyframe (for scale);
* ``ceres``: ``pyceres`` with Python cost functions for the same J residuals;
* ``g2o``: ``g2o-python`` with built-in ``EdgeSE2``;
* ``window``: the ``default`` preset's frame-aware estimator (``Estimator.finish`` then
  ``core.window.batch.solve_for_estimator``, as ``pipeline.solve_stages``), a different
  estimator with a different cost, run on the records the case was built from.

GTSAM and g2o measure the between error on the SE(2) tangent (first-order equal to J,
see ``graph.py``); plain, scipy and Ceres minimise J exactly. All final estimates are
scored by the same two functions afterwards (J and GTSAM χ²), never by the solver.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from wsr_gtsam.core.graph import BetweenEdge, LoopEdge, PoseGraph, tangent_covariance
from wsr_gtsam.core.model import relative_pose_jacobians
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.types import FloatArray

if TYPE_CHECKING:
    from benchmarks.graphs import Case


SOLVERS: tuple[str, ...] = (
    "plain",
    "scipy",
    "lm",
    "isam2",
    "isam2_plain",
    "ceres",
    "g2o",
    "window",
)


@dataclass
class SolverRun:
    """Poses (N, 3) a solver returned, its iteration count, and solver-specific numbers.

    ``shape`` is the window an estimator reports itself (``window``: its ``kind``,
    ``corners`` (M, 2) and ``sides_m``, odom frame, m); None: scored by a fit to the
    frame dots placed by ``poses``.
    """

    poses: FloatArray
    iterations: int
    converged: bool
    extra: dict[str, float] = field(default_factory=dict)
    shape: dict[str, Any] | None = None


def _wrap(a: npt.ArrayLike) -> FloatArray:
    return np.asarray(np.mod(np.asarray(a, dtype=float) + np.pi, 2.0 * np.pi) - np.pi)


# --------------------------------------------------------------------------- terms of J


@dataclass(frozen=True)
class Terms:
    """All terms of J (eq. 16) as arrays: prior, between (eq. 17), loops (eq. 18).

    ``U*`` are upper-triangular whitening matrices: ``‖U r‖² = rᵀ C⁻¹ r``.
    """

    prior_mean: FloatArray  # (3,)
    U0: FloatArray  # (3, 3)
    a: npt.NDArray[np.int64]  # (m,)
    b: npt.NDArray[np.int64]
    d: FloatArray  # (m, 3)
    Ub: FloatArray  # (m, 3, 3)
    s: npt.NDArray[np.int64]  # (l,)
    e: npt.NDArray[np.int64]
    r: FloatArray  # (l, 3)
    Ul: FloatArray  # (l, 3, 3)

    @property
    def n_rows(self) -> int:
        return 3 * (1 + len(self.a) + len(self.s))


def _whitener(C: FloatArray) -> FloatArray:
    L = np.linalg.cholesky(np.linalg.inv(C))  # info = L Lᵀ → ‖Lᵀ r‖² = rᵀ info r
    return np.asarray(L.T)


def terms_of(graph: PoseGraph) -> Terms:
    """The graph's terms as arrays (vectorised residuals for scipy and Ceres)."""
    nb, nl = len(graph.between), len(graph.loops)
    return Terms(
        prior_mean=np.asarray(graph.prior_mean, float),
        U0=_whitener(np.asarray(graph.prior_cov, float)),
        a=np.array([e.a for e in graph.between], dtype=np.int64),
        b=np.array([e.b for e in graph.between], dtype=np.int64),
        d=np.array([e.d for e in graph.between], dtype=float).reshape(nb, 3),
        Ub=np.array([_whitener(e.sigma) for e in graph.between]).reshape(nb, 3, 3),
        s=np.array([lp.s for lp in graph.loops], dtype=np.int64),
        e=np.array([lp.e for lp in graph.loops], dtype=np.int64),
        r=np.array([lp.r for lp in graph.loops], dtype=float).reshape(nl, 3),
        Ul=np.array([_whitener(lp.S) for lp in graph.loops]).reshape(nl, 3, 3),
    )


def residuals(t: Terms, x: FloatArray) -> FloatArray:
    """Whitened residuals of J at poses ``x`` (N, 3), flattened: ``J = ‖·‖²``."""
    r0 = x[0] - t.prior_mean
    r0[2] = _wrap(r0[2])
    xa, xb = x[t.a], x[t.b]
    c, s = np.cos(xa[:, 2]), np.sin(xa[:, 2])
    dx, dy = xb[:, 0] - xa[:, 0], xb[:, 1] - xa[:, 1]
    rb = np.stack(
        [
            c * dx + s * dy - t.d[:, 0],
            -s * dx + c * dy - t.d[:, 1],
            _wrap(xb[:, 2] - xa[:, 2] - t.d[:, 2]),
        ],
        axis=1,
    )
    xs, xe = x[t.s], x[t.e]
    rl = xe - xs - t.r
    rl[:, 2] = _wrap(xe[:, 2] - xs[:, 2] - t.r[:, 2])  # as graph.loop_error
    return np.concatenate(
        [
            t.U0 @ r0,
            np.einsum("mij,mj->mi", t.Ub, rb).ravel(),
            np.einsum("lij,lj->li", t.Ul, rl).ravel(),
        ]
    )


def jacobian_sparsity(t: Terms, n: int):
    """Which (row, column) of the residual Jacobian can be non-zero."""
    from scipy.sparse import coo_matrix

    rows: list[npt.NDArray[np.int64]] = []
    cols: list[npt.NDArray[np.int64]] = []
    blk_r, blk_c = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")

    def add(row0: npt.NDArray[np.int64], pose: npt.NDArray[np.int64]) -> None:
        rows.append((row0[:, None, None] + blk_r[None]).ravel())
        cols.append((3 * pose[:, None, None] + blk_c[None]).ravel())

    add(np.array([0]), np.array([0]))
    rb0 = 3 + 3 * np.arange(len(t.a))
    add(rb0, t.a)
    add(rb0, t.b)
    rl0 = 3 + 3 * len(t.a) + 3 * np.arange(len(t.s))
    add(rl0, t.s)
    add(rl0, t.e)
    r, c = np.concatenate(rows), np.concatenate(cols)
    return coo_matrix((np.ones(len(r)), (r, c)), shape=(t.n_rows, 3 * n)).tocsr()


# --------------------------------------------------------------------------- solvers


def run_plain(graph: PoseGraph, initial: FloatArray) -> SolverRun:
    from wsr_gtsam.core.plain import solve_plain

    p = solve_plain(graph, initial)
    return SolverRun(p.poses, p.iterations, p.converged)


def run_scipy(graph: PoseGraph, initial: FloatArray) -> SolverRun:
    from scipy.optimize import least_squares

    t = terms_of(graph)
    n = graph.n
    sol = least_squares(
        lambda v: residuals(t, v.reshape(n, 3)),
        np.asarray(initial, float).ravel(),
        jac_sparsity=jacobian_sparsity(t, n),
        method="trf",
        x_scale="jac",  # without it lsmr crawls on J's 1e-9 vs 10 covariance spread
        ftol=1e-10,
        xtol=1e-10,
        gtol=1e-10,
        max_nfev=500,
    )
    x = sol.x.reshape(n, 3)
    x[:, 2] = _wrap(x[:, 2])
    return SolverRun(x, int(sol.nfev), bool(sol.status > 0), {"njev": float(sol.njev or 0)})


def run_lm(graph: PoseGraph, initial: FloatArray) -> SolverRun:
    from wsr_gtsam.core.solvers import solve_lm

    s = solve_lm(graph, initial, covariances=False)
    return SolverRun(s.poses, s.iterations, True)


def _update_stats(times: FloatArray, is_loop: npt.NDArray[np.bool_]) -> dict[str, float]:
    """Count, median and p99 (s) of the keyframe updates and of the loop updates."""
    kf, lo = times[~is_loop], times[is_loop]

    def q(v: FloatArray, p: float) -> float:
        return float(np.percentile(v, p)) if len(v) else float("nan")

    return {
        "kf_updates": float(len(kf)),
        "kf_median_s": q(kf, 50),
        "kf_p99_s": q(kf, 99),
        "loop_updates": float(len(lo)),
        "loop_median_s": q(lo, 50),
        "loop_p99_s": q(lo, 99),
    }


def run_isam2(graph: PoseGraph, initial: FloatArray) -> SolverRun:
    """The estimator's ``IncrementalSolver`` fed as ``Estimator._add_keyframe`` feeds it.

    Per keyframe k: the chain edge k−1 → k (``add_between``), every other term ending
    at k (non-chain between edges of public graphs, eq. 18 loops), one ``update()``,
    and no pose read after a loop (the estimator makes none). The initial estimate
    enters for x0 (the prior's mean, = initial[0] in every case here) and for vertices
    not reached by a chain edge; the held-back chain inserts its vertices at their
    exact MAP instead (see ``IncrementalSolver``). The final read is ``poses()``, as
    ``Estimator.estimate()``; ``finish("isam2")`` would relinearise further.
    """
    import gtsam

    from wsr_gtsam.core.graph import X, between_factor
    from wsr_gtsam.core.solvers import IncrementalSolver

    x0 = np.asarray(initial, float)
    n = graph.n
    chain: list[BetweenEdge | None] = [None] * n
    others: list[list[gtsam.NonlinearFactor]] = [[] for _ in range(n)]
    for e in graph.between:
        hi = max(e.a, e.b)
        if e.b == e.a + 1 and chain[hi] is None:
            chain[hi] = e
        else:
            others[hi].append(between_factor(e))
    loops: list[list[LoopEdge]] = [[] for _ in range(n)]
    for lp in graph.loops:
        loops[max(lp.s, lp.e)].append(lp)
    is_loop = np.array([bool(others[k] or loops[k]) for k in range(n)])
    solver = IncrementalSolver()
    times = np.zeros(n)
    t0 = time.perf_counter()
    solver.add_prior(graph)
    solver.update()
    times[0] = time.perf_counter() - t0
    for k in range(1, n):
        t0 = time.perf_counter()
        edge = chain[k]
        if edge is not None:
            solver.add_between(edge, x0[k])
        if others[k] or edge is None:
            fg = gtsam.NonlinearFactorGraph()
            for f in others[k]:
                fg.add(f)
            vals = gtsam.Values()
            if edge is None:
                vals.insert(X(k), gtsam.Pose2(*x0[k]))
                solver.n = max(solver.n, k + 1)
            solver.add_factors(fg, vals)
        for lp in loops[k]:
            solver.add_loop(lp)
        solver.update()
        times[k] = time.perf_counter() - t0
    t0 = time.perf_counter()
    poses = solver.poses()
    t_est = time.perf_counter() - t0
    extra = _update_stats(times[1:], is_loop[1:])
    extra.update(estimate_s=t_est, isam_updates=float(solver.n_isam_updates))
    return SolverRun(poses, n, True, extra)


def run_isam2_plain(graph: PoseGraph, initial: FloatArray) -> SolverRun:
    """Bare iSAM2 (Cholesky), one ``update`` per keyframe with every term ending there
    (the runner before ``IncrementalSolver``: what a first GTSAM user would write)."""
    import gtsam

    from wsr_gtsam.core.graph import X, between_factor, loop_factor, prior_factor, values_to_poses

    x0 = np.asarray(initial, float)
    n = graph.n
    by_b: list[list[gtsam.NonlinearFactor]] = [[] for _ in range(n)]
    is_loop = np.zeros(n, dtype=bool)
    for e in graph.between:
        hi = max(e.a, e.b)
        by_b[hi].append(between_factor(e))
        is_loop[hi] |= abs(e.b - e.a) != 1
    for lp in graph.loops:
        hi = max(lp.s, lp.e)
        by_b[hi].append(loop_factor(lp))
        is_loop[hi] = True
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.01)  # as the tables before IncrementalSolver
    params.relinearizeSkip = 1
    isam = gtsam.ISAM2(params)
    times = np.zeros(n)
    for k in range(n):
        fg = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        if k == 0:
            fg.add(prior_factor(graph))
        for f in by_b[k]:
            fg.add(f)
        vals.insert(X(k), gtsam.Pose2(*x0[k]))
        t0 = time.perf_counter()
        isam.update(fg, vals)
        times[k] = time.perf_counter() - t0
    t0 = time.perf_counter()
    poses = values_to_poses(isam.calculateEstimate(), n)
    t_est = time.perf_counter() - t0
    extra = _update_stats(times[1:], is_loop[1:])
    extra.update(estimate_s=t_est, isam_updates=float(n))
    return SolverRun(poses, n, True, extra)


def run_ceres(graph: PoseGraph, initial: FloatArray) -> SolverRun:
    """Ceres (pyceres) on J with analytic Jacobians; poses as plain (x, y, θ) blocks."""
    import pyceres

    t = terms_of(graph)
    blocks = [np.array(p, dtype=float) for p in np.asarray(initial, float)]

    class Between(pyceres.CostFunction):  # type: ignore[misc]
        def __init__(self, d: FloatArray, U: FloatArray) -> None:
            super().__init__()
            self.set_num_residuals(3)
            self.set_parameter_block_sizes([3, 3])
            self.d, self.U = d, U

        def Evaluate(self, params, res, jac) -> bool:  # noqa: N802 - Ceres API
            xa, xb = params[0], params[1]
            c, s = np.cos(xa[2]), np.sin(xa[2])
            dx, dy = xb[0] - xa[0], xb[1] - xa[1]
            r = np.array([c * dx + s * dy, -s * dx + c * dy, xb[2] - xa[2]]) - self.d
            r[2] = (r[2] + np.pi) % (2 * np.pi) - np.pi
            res[:] = self.U @ r
            if jac is not None:
                Ga, Gb = relative_pose_jacobians(xa, xb)
                if jac[0] is not None:
                    jac[0][:] = (self.U @ Ga).ravel()
                if jac[1] is not None:
                    jac[1][:] = (self.U @ Gb).ravel()
            return True

    class Loop(pyceres.CostFunction):  # type: ignore[misc]
        def __init__(self, r: FloatArray, U: FloatArray) -> None:
            super().__init__()
            self.set_num_residuals(3)
            self.set_parameter_block_sizes([3, 3])
            self.r, self.U = r, U

        def Evaluate(self, params, res, jac) -> bool:  # noqa: N802
            xs, xe = params[0], params[1]
            r = xe - xs - self.r
            r[2] = (r[2] + np.pi) % (2 * np.pi) - np.pi
            res[:] = self.U @ r
            if jac is not None:
                if jac[0] is not None:
                    jac[0][:] = (-self.U).ravel()
                if jac[1] is not None:
                    jac[1][:] = self.U.ravel()
            return True

    class Prior(pyceres.CostFunction):  # type: ignore[misc]
        def __init__(self, m: FloatArray, U: FloatArray) -> None:
            super().__init__()
            self.set_num_residuals(3)
            self.set_parameter_block_sizes([3])
            self.m, self.U = m, U

        def Evaluate(self, params, res, jac) -> bool:  # noqa: N802
            r = params[0] - self.m
            r[2] = (r[2] + np.pi) % (2 * np.pi) - np.pi
            res[:] = self.U @ r
            if jac is not None and jac[0] is not None:
                jac[0][:] = self.U.ravel()
            return True

    prob = pyceres.Problem()
    keep: list[object] = []  # the cost functions must outlive the solve
    f0 = Prior(t.prior_mean, t.U0)
    keep.append(f0)
    prob.add_residual_block(f0, None, [blocks[0]])
    for a, b, d, U in zip(t.a, t.b, t.d, t.Ub, strict=True):
        f = Between(d, U)
        keep.append(f)
        prob.add_residual_block(f, None, [blocks[a], blocks[b]])
    for s, e, r, U in zip(t.s, t.e, t.r, t.Ul, strict=True):
        f = Loop(r, U)
        keep.append(f)
        prob.add_residual_block(f, None, [blocks[s], blocks[e]])
    opts = pyceres.SolverOptions()
    opts.linear_solver_type = pyceres.LinearSolverType.SPARSE_NORMAL_CHOLESKY
    opts.max_num_iterations = 100
    opts.function_tolerance = 1e-12
    opts.parameter_tolerance = 1e-12
    opts.gradient_tolerance = 1e-14
    opts.num_threads = 1
    summary = pyceres.SolverSummary()
    pyceres.solve(opts, prob, summary)
    x = np.array(blocks)
    x[:, 2] = _wrap(x[:, 2])
    ok = summary.termination_type == pyceres.TerminationType.CONVERGENCE
    return SolverRun(x, int(summary.num_successful_steps + summary.num_unsuccessful_steps), ok)


def g2o_loop_is_exact(graph: PoseGraph) -> bool:
    """A loop term (world-frame difference) equals a g2o ``EdgeSE2`` exactly when r_xy = 0
    and S is isotropic in x–y and uncoupled from θ (a rotation leaves ‖Δt‖ unchanged)."""
    for lp in graph.loops:
        S = np.asarray(lp.S)
        if abs(lp.r[0]) > 0 or abs(lp.r[1]) > 0:
            return False
        if not (np.isclose(S[0, 0], S[1, 1]) and np.allclose([S[0, 1], S[0, 2], S[1, 2]], 0)):
            return False
    return True


def run_g2o(graph: PoseGraph, initial: FloatArray) -> SolverRun:
    """g2o LM with built-in ``EdgeSE2`` (loops mapped exactly, see ``g2o_loop_is_exact``);
    the prior on x0 (K = 1e-6 I) becomes a fixed x0."""
    import g2o

    if not g2o_loop_is_exact(graph):
        raise EstimationError("g2o: loop terms with r_xy ≠ 0 or anisotropic S have no EdgeSE2 form")
    opt = g2o.SparseOptimizer()
    opt.set_algorithm(
        g2o.OptimizationAlgorithmLevenberg(g2o.BlockSolverSE2(g2o.LinearSolverEigenSE2()))
    )
    keep: list[object] = []
    for k, p in enumerate(np.asarray(initial, float)):
        v = g2o.VertexSE2()
        v.set_id(k)
        v.set_estimate(g2o.SE2(*p))
        v.set_fixed(k == 0)
        opt.add_vertex(v)
        keep.append(v)
    verts = keep[:]

    def edge(i: int, j: int, meas: tuple[float, float, float], cov: FloatArray) -> None:
        e = g2o.EdgeSE2()
        e.set_vertex(0, verts[i])
        e.set_vertex(1, verts[j])
        e.set_measurement(g2o.SE2(*meas))
        e.set_information(np.linalg.inv(cov))
        opt.add_edge(e)
        keep.append(e)

    for be in graph.between:
        edge(be.a, be.b, tuple(be.d), tangent_covariance(be.d, be.sigma))
    for lp in graph.loops:
        edge(lp.s, lp.e, (0.0, 0.0, float(lp.r[2])), np.asarray(lp.S))
    opt.initialize_optimization()
    it = int(opt.optimize(100))
    x = np.array([verts[k].estimate().to_vector() for k in range(graph.n)])  # type: ignore[attr-defined]
    return SolverRun(x, it, it > 0)


def prepare_window(case: Case) -> Callable[[], SolverRun]:
    """The frame-aware ``default`` estimator on the records ``case`` was built from.

    Setup (not timed): the records are regenerated (``graphs.case_records``) and fed to
    an ``Estimator`` with a ``FrameTracker`` as scan handler, as ``pipeline.run_records``
    does; its keyframes and EKF initial estimate must be the case's. The returned call
    is what ``pipeline.solve_stages`` runs before its stage fits: ``Estimator.finish()``
    (the preset's batch LM; its loops feed the frame check) and the window graph, which
    starts from the same EKF keyframe poses. Its own window is reported as ``shape``.
    """
    from benchmarks.graphs import case_records
    from wsr_gtsam.core.window import solve_for_estimator
    from wsr_gtsam.pipeline import run_records

    records, mount, cfg = case_records(case)
    if not cfg.window.enabled:
        raise EstimationError(f"{case.name}: preset {cfg.preset} has no window graph")
    est, tracker, _ = run_records(records, cfg, mount)
    ekf0 = np.array([kf.ekf for kf in est.keyframes]).reshape(-1, 3)
    if ekf0.shape != (case.n, 3) or not np.allclose(ekf0, case.graph.initial_array()):
        raise EstimationError(
            f"{case.name}: re-run gives {len(ekf0)} keyframes, not the case's {case.n} "
            "(or other initial poses)"
        )

    def run() -> SolverRun:
        t0 = time.perf_counter()
        estimate = est.finish()
        t1 = time.perf_counter()
        res = solve_for_estimator(est, tracker, estimate, cfg)
        t2 = time.perf_counter()
        sh = res.shape
        extra = {"finish_s": t1 - t0, "window_s": t2 - t1}
        extra.update({k: float(v) for k, v in res.stats.items() if isinstance(v, int | float)})
        shape = {
            "kind": str(sh.kind),
            "corners": np.asarray(sh.corners, float).tolist(),
            "sides_m": np.asarray(sh.sides_m, float).ravel().tolist(),
        }
        it = int(res.stats.get("iterations", 0))
        return SolverRun(np.asarray(res.poses, float), it, True, extra, shape)

    return run


def window_applicable(case: Case) -> bool:
    """The window row runs on our ``default`` cases that can regenerate their records."""
    return case.kind == "default" and "records" in case.meta


CASE_RUNNERS: dict[str, Callable[[Case], Callable[[], SolverRun]]] = {"window": prepare_window}
"""Solvers that need more of the case than its graph (set up before timing)."""


RUNNERS: dict[str, Callable[[PoseGraph, FloatArray], SolverRun]] = {
    "plain": run_plain,
    "scipy": run_scipy,
    "lm": run_lm,
    "isam2": run_isam2,
    "isam2_plain": run_isam2_plain,
    "ceres": run_ceres,
    "g2o": run_g2o,
}

LABELS: dict[str, str] = {
    "plain": "plain GN (paper, dense numpy)",
    "scipy": "scipy least_squares trf (sparse FD Jacobian)",
    "lm": "GTSAM LM (batch)",
    "isam2": "GTSAM iSAM2 (IncrementalSolver, as the estimator)",
    "isam2_plain": "GTSAM iSAM2 plain (1 Cholesky update per keyframe)",
    "ceres": "Ceres (pyceres, Python costs)",
    "g2o": "g2o (g2o-python)",
    "window": "frame-aware window graph (default preset, different cost)",
}


_SMOKE: dict[str, str | None] = {}


def _g2o_smoke() -> str | None:
    """Build one ``EdgeSE2`` with an information matrix in a child process: some
    g2o-python wheels crash there (SIGSEGV), which would take the benchmark down."""
    import subprocess
    import sys

    code = "import g2o, numpy; e = g2o.EdgeSE2(); e.set_information(numpy.eye(3))"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    if p.returncode == 0:
        return None
    how = f"signal {-p.returncode}" if p.returncode < 0 else f"exit {p.returncode}"
    return f"g2o-python installed but EdgeSE2.set_information crashes ({how})"


def available(name: str) -> str | None:
    """None when solver ``name`` can run here, else why not (one line)."""
    import importlib.util

    mod = {"ceres": "pyceres", "g2o": "g2o"}.get(name)
    if mod is not None and importlib.util.find_spec(mod) is None:
        return f"{mod} not installed (pip install '.[peers]')"
    if name == "g2o":
        if "g2o" not in _SMOKE:
            _SMOKE["g2o"] = _g2o_smoke()
        return _SMOKE["g2o"]
    return None
