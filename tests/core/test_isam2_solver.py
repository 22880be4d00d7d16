"""``IncrementalSolver``: Cholesky with the QR fall-back, guesses read only when needed,
and the relinearization check counted in keyframes."""

from __future__ import annotations

import numpy as np

from wsr_gtsam.core.graph import BetweenEdge, LoopEdge, PoseGraph, pose_values, to_gtsam
from wsr_gtsam.core.model import compose
from wsr_gtsam.core.solvers import IncrementalSolver


def _ill_conditioned(n: int = 30) -> PoseGraph:
    """A chain whose between Σ has eigenvalues 100 and 1e-10 (twice), and one loop:
    Cholesky finds the system indeterminate, QR does not."""
    rng = np.random.default_rng(0)
    g = PoseGraph(prior_mean=np.zeros(3), prior_cov=np.eye(3) * 1e-6)
    g.initial.append(np.zeros(3))
    d = np.array([0.05, 0.0, 0.1])
    for k in range(1, n):
        q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
        sigma = (q * np.array([100.0, 1e-10, 1e-10])) @ q.T
        g.between.append(BetweenEdge(k - 1, k, d.copy(), sigma))
        g.initial.append(compose(g.initial[-1], d))
    g.loops.append(LoopEdge(0, n - 1, np.array([0.5, 0.3, 0.1]), np.eye(3) * 9.0))
    return g


def _feed(g: PoseGraph, s: IncrementalSolver) -> None:
    s.add_prior(g)
    s.update()
    for e in g.between:
        s.add_between(e)
        if e.b == g.loops[0].e:
            s.add_loop(g.loops[0])
        s.update()


def test_cholesky_failure_falls_back_to_qr() -> None:
    g = _ill_conditioned()
    chol = IncrementalSolver(max_deferred=0)  # an iSAM2 update per keyframe
    _feed(g, chol)
    assert chol.n_fallbacks == 1 and chol.qr
    qr = IncrementalSolver(max_deferred=0, qr=True)
    _feed(g, qr)
    assert qr.n_fallbacks == 0
    # the rebuilt solver reaches the minimum the QR one reaches from the start
    chol.converge()
    qr.converge()
    assert np.max(np.abs(chol.poses() - qr.poses())) < 1e-6
    fg, _ = to_gtsam(g)
    e_chol = fg.error(pose_values(chol.poses()))
    assert e_chol <= fg.error(pose_values(qr.poses())) * (1 + 1e-6) + 1e-9


def test_a_vertex_off_the_chain_starts_at_its_neighbours_estimate() -> None:
    """Without an initial guess, a non-leaf vertex enters at a's value composed with d."""
    g = _ill_conditioned(4)
    s = IncrementalSolver(qr=True)
    s.add_prior(g)  # queued, not yet in iSAM2: the edge below is no leaf
    s.add_between(g.between[0])
    assert s.deferred == 0
    s.update()
    assert np.allclose(s.pose(1), compose(g.prior_mean, g.between[0].d), atol=1e-9)


class _Recorder:
    """iSAM2 stand-in that records whether each update checks for relinearization."""

    def __init__(self, isam: object) -> None:
        self._isam = isam
        self.checks: list[bool] = []

    def update(self, *args: object) -> object:
        if len(args) == 3:
            self.checks.append(bool(args[2].force_relinearize))  # type: ignore[attr-defined]
        return self._isam.update(*args)  # type: ignore[attr-defined]

    def __getattr__(self, name: str) -> object:
        return getattr(self._isam, name)


def test_relinearization_is_checked_every_skip_keyframes_with_the_chain_held() -> None:
    """Held-back chains handed over at a loop every 3 keyframes: the check comes every
    10 keyframes (as for plain iSAM2 fed per keyframe), not every 10 updates, and the
    converged answer is the batch one."""
    from wsr_gtsam.core.solvers import solve_lm

    g = PoseGraph(prior_mean=np.zeros(3), prior_cov=np.eye(3) * 1e-6)
    g.initial.append(np.zeros(3))
    d = np.array([0.05, 0.0, 0.02])
    for k in range(1, 61):
        g.between.append(BetweenEdge(k - 1, k, d.copy(), np.eye(3) * 1e-4))
        g.initial.append(compose(g.initial[-1], d))
        if k % 3 == 0:
            r = np.array([*(g.initial[k][:2] - g.initial[k - 3][:2]), 0.0]) + 0.01
            g.loops.append(LoopEdge(k - 3, k, r, np.eye(3) * 10.0))
    s = IncrementalSolver(relinearize_skip=10)
    rec = _Recorder(s._isam)
    s._isam = rec  # type: ignore[assignment]
    s.add_prior(g)
    s.update()
    at_check: list[int] = []
    loops = iter(g.loops)
    for e in g.between:
        s.add_between(e)
        if e.b % 3 == 0:  # a factor touching the chain end hands the chain over
            s.add_loop(next(loops))
        before = len(rec.checks)
        s.update()
        if len(rec.checks) > before and rec.checks[-1]:
            at_check.append(s.n)
    assert rec.checks[0] and s.n_isam_updates == len(rec.checks) == 21
    gaps = np.diff(at_check)
    assert len(gaps) >= 4 and np.all((gaps >= 10) & (gaps <= 12)), at_check
    s.converge()
    lm = solve_lm(g, covariances=False)
    assert np.max(np.abs(s.poses() - lm.poses)) < 1e-6
