"""LM and iSAM2 against the paper's plain dense Gauss–Newton on one shared graph."""

from __future__ import annotations

import numpy as np
import pytest

from tests.core.synthetic import rectangle_laps
from wsr_gtsam.config import preset
from wsr_gtsam.core.estimator import Estimator
from wsr_gtsam.core.geometry import wrap_angle
from wsr_gtsam.core.graph import PoseGraph
from wsr_gtsam.core.plain import paper_cost, solve_plain
from wsr_gtsam.core.solvers import IncrementalSolver, solve_lm
from wsr_gtsam.errors import EstimationError


@pytest.fixture(scope="module", params=["default", "paper"])
def est(request: pytest.FixtureRequest) -> Estimator:
    run = rectangle_laps(2, seed=11, long_m=1.2, short_m=0.6)
    e = Estimator(preset(request.param))
    for r in run.records:
        e.add(r)
    assert len(e.graph.loops) == 2
    return e


def _pose_diff(a: np.ndarray, b: np.ndarray) -> float:
    d = a - b
    d[:, 2] = wrap_angle(d[:, 2])
    return float(np.max(np.abs(d)))


def test_lm_matches_plain_solver(est: Estimator) -> None:
    """GTSAM's between error is the SE(2) logarithm Log(d⁻¹·g) with Σ mapped to the tangent,
    the paper's the vector g − d: identical to first order, they differ at second order in
    the residuals (≲ 1e-3 here), so the minima agree to well below 0.1 mm, not exactly."""
    g = est.graph
    plain = solve_plain(g)
    lm = solve_lm(g)
    assert plain.converged
    J_plain = plain.cost
    J_lm = paper_cost(g, lm.poses)
    print(f"\n[{est.config.preset}] N={g.n} J(plain)={J_plain:.9g} J(LM)={J_lm:.9g}")
    assert J_lm >= J_plain * (1 - 1e-9)  # the plain solver is J's minimiser
    assert (J_lm - J_plain) / J_plain < 1e-6
    assert _pose_diff(lm.poses, plain.poses) < 1e-4
    # and the loop closure did move something
    assert _pose_diff(plain.poses, g.initial_array()) > 0.0


def test_isam2_final_matches_lm(est: Estimator) -> None:
    lm = solve_lm(est.graph, covariances=False)
    est.solver.converge()
    assert _pose_diff(est.solver.poses(), lm.poses) < 1e-4


def test_marginals_agree_between_isam2_lm_and_plain(est: Estimator) -> None:
    lm = solve_lm(est.graph)
    plain = solve_plain(est.graph)
    k = est.graph.n - 1
    m = est.solver.marginal(k)
    # iSAM2 keeps some factors at older linearization points: agree to ~0.1 %, not exactly
    assert np.allclose(m, lm.covariances[k], rtol=1e-2, atol=1e-12)
    assert np.allclose(plain.covariances[k], lm.covariances[k], rtol=1e-2, atol=1e-12)


# --------------------------------------------------------------------------- scaling


@pytest.fixture(scope="module")
def long_graph() -> PoseGraph:
    """6,000 keyframes, 35 loops, the paper preset's floored eq. 19 conditioning."""
    from benchmarks.isam2_scaling import lap_graph

    return lap_graph(6000)


def test_long_chain_with_loops_updates_and_matches_lm(long_graph: PoseGraph) -> None:
    """Fed keyframe by keyframe (chain held back between loops), iSAM2 never throws, and
    its converged estimate is LM's within 0.1 mm; the held-back chain really was used."""
    from benchmarks.isam2_scaling import feed

    s = IncrementalSolver()
    t = feed(long_graph, s)
    assert t.failed_at is None, t.error
    assert len(t.loop) == len(long_graph.loops) == 35
    assert s.n_isam_updates < long_graph.n / 10  # not one iSAM2 update per keyframe
    lm = solve_lm(long_graph, covariances=False)
    live = s.poses()
    assert _pose_diff(live, lm.poses) < 1e-3  # the live estimate, before converging
    s.converge()
    assert _pose_diff(s.poses(), lm.poses) < 1e-4


def test_held_back_chain_is_exact() -> None:
    """A held-back keyframe's pose equals iSAM2's answer once it is handed over."""
    from benchmarks.isam2_scaling import lap_graph

    g = lap_graph(400, per_lap=170)
    s = IncrementalSolver()
    s.add_prior(g)
    s.update()
    for e in g.between[:300]:  # one loop at 170 (not added): a pure chain
        s.add_between(e, g.initial[e.b])
        s.update()
    assert s.deferred == 300 and s.n_isam_updates == 1
    held = np.array([s.pose(k) for k in range(s.n)])
    s.flush()
    assert s.deferred == 0 and s.n_isam_updates == 2
    assert _pose_diff(held, s.poses()) < 1e-9
    # a loop hands the chain over with it; reading the estimate needs no flush afterwards
    s.add_between(g.between[300], g.initial[301])
    s.add_loop(g.loops[0])
    s.update()
    assert s.deferred == 0
    lm = solve_lm(PoseGraph(g.prior_mean, g.prior_cov, g.initial[:302], g.between[:301],
                            g.loops[:1]), covariances=False)  # fmt: skip
    s.converge()
    assert _pose_diff(s.poses(), lm.poses) < 1e-4


def test_max_deferred_bounds_the_held_chain() -> None:
    from benchmarks.isam2_scaling import lap_graph

    g = lap_graph(100)
    s = IncrementalSolver(max_deferred=10)
    s.add_prior(g)
    s.update()
    for e in g.between:
        s.add_between(e, g.initial[e.b])
        s.update()
        assert s.deferred <= 10
    with pytest.raises(EstimationError, match="max_deferred"):
        IncrementalSolver(max_deferred=-1)
