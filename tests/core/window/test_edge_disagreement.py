"""The per-edge near/far disagreement term and its propagation to sides and corners."""

from __future__ import annotations

import dataclasses

import numpy as np

from benchmarks.robustness import evaluate_world
from wsr_gtsam.config import default_config
from wsr_gtsam.core.window.model import RECT_NORMAL_ANGLE
from wsr_gtsam.core.window.systematic import edge_disagreement_sigma, propagate_edge_offsets
from wsr_gtsam.sim.worlds import draw_world


def _groups(offset_far_m: float, n: int = 400, sigma: float = 0.005) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(3)
    range_m = np.r_[np.full(n, 0.25), np.full(n, 2.0)]
    residual = np.r_[rng.normal(0.0, sigma, n), offset_far_m + rng.normal(0.0, sigma, n)]
    edge = np.zeros(2 * n, dtype=np.int64)
    return range_m, residual, edge, np.ones(2 * n, bool), np.full(2 * n, sigma), np.ones(2 * n)


def test_agreeing_groups_add_nothing() -> None:
    rng, r, e, inl, s, w = _groups(0.0)
    assert edge_disagreement_sigma(rng, r, e, inl, s, w, 0.5, 4)[0] == 0.0


def test_disagreeing_groups_add_their_excess_split_by_shares() -> None:
    """Equal shares: the edge is δ/2 off under either hypothesis, so u = δ/2."""
    rng, r, e, inl, s, w = _groups(0.010)
    u = edge_disagreement_sigma(rng, r, e, inl, s, w, 0.5, 4)
    assert abs(u[0] - 0.005) < 0.0005
    assert np.all(u[1:] == 0.0)  # edges without dots


def test_a_lone_group_is_no_evidence() -> None:
    rng, r, e, inl, s, w = _groups(0.010)
    inl[rng > 0.5] = False
    inl[np.flatnonzero(rng > 0.5)[:5]] = True  # fewer than MIN_GROUP_DOTS far dots
    assert edge_disagreement_sigma(rng, r, e, inl, s, w, 0.5, 4)[0] == 0.0


def test_rectangle_offsets_reach_the_sides_they_set() -> None:
    """Side a (corner 0 → 1) is set by edges 1 and 3; a corner by its two edges."""
    a, b = 2.0, 1.0
    corners = np.array([[-a / 2, -b / 2], [a / 2, -b / 2], [a / 2, b / 2], [-a / 2, b / 2]])
    alpha = RECT_NORMAL_ANGLE.copy()
    d = np.array([b / 2, a / 2, b / 2, a / 2])
    u = np.array([0.0, 0.003, 0.0, 0.004])
    cov, side_var = propagate_edge_offsets(corners, alpha, d, u)
    assert np.allclose(side_var, [0.003**2 + 0.004**2, 0.0, 0.003**2 + 0.004**2, 0.0])
    # corner 1 (edges 0 and 1): only edge 1 moves it, along x
    assert np.allclose(cov[1], np.diag([0.003**2, 0.0]))
    assert np.allclose(cov[0], np.diag([0.004**2, 0.0]))


def test_a_world_whose_far_faces_disagree_reports_a_sigma_that_covers_its_error() -> None:
    """World 32 of the family without the profile-bias term and the far-face offsets: a side
    beyond the 3 mm bound (the shorter one ≈ 4.7 mm off with far points classified by their
    own heights, which the graph's marginals alone put at 4.5σ; the longer one ≈ 10 mm with
    them classified by their rays' heights); its near and far faces disagree, and that
    disagreement covers it."""
    cfg = default_config()
    wc = dataclasses.replace(cfg.window, profile_bias=False, far_face_offset=False)
    cfg = dataclasses.replace(cfg, window=wc)
    r = evaluate_world(draw_world(32), cfg)
    assert not r["error"]
    err, std = np.abs(np.asarray(r["side_err"])), np.asarray(r["side_std"])
    k = int(np.argmax(err))
    assert err[k] > 0.003  # the world is a hard one: a side is beyond the 3 mm bound
    assert err[k] <= 3.0 * std[k]
