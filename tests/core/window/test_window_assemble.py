"""The rules the batch and the live refresh share: association, the graph they build."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.core.window.window_synth import problem_of, synth
from wsr_gtsam.config import default_config
from wsr_gtsam.core.window import LiveWindowGraph
from wsr_gtsam.core.window import assemble as wa
from wsr_gtsam.core.window import batch as wb
from wsr_gtsam.core.window.problem import AnchoredDots


def test_associate_respects_facing_and_gate() -> None:
    c = np.array([[0, 0], [2, 0], [2, 1], [0, 1]], dtype=float)
    dots = np.array([[1.0, 0.001], [1.0, 0.999], [1.0, 0.5], [1.0, -0.002]])
    origins = np.array([[1.0, 0.1], [1.0, 0.1], [1.0, 0.4], [1.0, 0.9]])
    edge, r = wa.associate(dots, origins, c, gate_m=0.03)
    # bottom seen from above; top seen across the window (far side); a dot in the
    # middle matches nothing; the last dot is near the bottom but its ray runs downward
    # from y = 0.9, i.e. it crossed the bottom edge from inside: still the bottom
    assert list(edge) == [0, 2, -1, 0]
    assert abs(r[0] + 0.001) < 1e-12 and abs(r[3] - 0.002) < 1e-12
    # a ray travelling inward (from outside) never matches
    e2, _ = wa.associate(np.array([[1.0, 0.001]]), np.array([[1.0, -0.2]]), c, gate_m=0.03)
    assert e2[0] == -1


def _short_edge_seen_off_by(offset_m: float, n: int = 60) -> tuple[np.ndarray, ...]:
    """A 3.9 × 1.4 m window; the near dots of its short right edge lie ``offset_m`` outside.

    As when the path along a long edge was overestimated: every near dot of the
    short edge misses the edge together, by one offset.
    """
    c = np.array([[0, 0], [1.4, 0], [1.4, 3.9], [0, 3.9]], dtype=float)
    rng = np.random.default_rng(3)
    y = np.linspace(0.2, 3.7, n)
    right = np.stack([1.4 + offset_m + rng.normal(0, 0.002, n), y], axis=1)
    bottom = np.stack([np.linspace(0.2, 1.2, n), rng.normal(0, 0.002, n)], axis=1)
    dots = np.concatenate([right, bottom])
    origins = np.concatenate([right - np.array([0.2, 0.0]), bottom + np.array([0.0, 0.2])])
    return c, dots, origins


def test_near_dots_that_miss_their_edge_together_keep_it() -> None:
    c, dots, origins = _short_edge_seen_off_by(0.15)
    near = np.ones(len(dots), dtype=bool)
    plain, _ = wa.associate(dots, origins, c, gate_m=0.1)
    assert np.all(plain[:60] == -1) and np.all(plain[60:] == 0)  # the short edge loses them
    edge, r = wa.associate(dots, origins, c, gate_m=0.1, near=near, recentre_m=0.3)
    assert np.all(edge[:60] == 1) and np.all(edge[60:] == 0)
    # measured from the common offset, so the robust weights keep them as inliers
    assert np.all(np.abs(r[:60]) < 0.01)
    np.testing.assert_allclose(wa.recentred_gates(
        np.stack([dots[:60, 0] - 1.4], axis=1), np.ones((60, 1), bool), 0.1, 0.3, 30
    ), [0.15], atol=0.002)  # fmt: skip


def test_scattered_stray_dots_do_not_move_a_gate() -> None:
    c, dots, origins = _short_edge_seen_off_by(0.0)
    rng = np.random.default_rng(4)
    stray = np.stack([1.4 + rng.uniform(0.11, 0.3, 40), rng.uniform(0.2, 3.7, 40)], axis=1)
    dots2 = np.concatenate([dots, stray])
    orig2 = np.concatenate([origins, stray - [0.2, 0.0]])
    near = np.ones(len(dots2), dtype=bool)
    edge, _ = wa.associate(dots2, orig2, c, gate_m=0.03, near=near, recentre_m=0.3)
    assert np.all(edge[:120] == np.r_[np.ones(60), np.zeros(60)])
    assert np.all(edge[120:] == -1)  # 40 dots spread over 0.19 m hold no 2-gate interval of 30


@pytest.mark.parametrize("grouped", [True, False])
def test_a_live_refresh_over_all_keyframes_builds_the_batch_graph(grouped: bool) -> None:
    """Same factors, same keys, same error at the same values as the batch solve's round."""
    cfg = default_config()
    cfg = dataclasses.replace(
        cfg, window=dataclasses.replace(cfg.window, group_by_keyframe=grouped)
    )
    problem = problem_of(synth(laps=1, seed=2))
    live = LiveWindowGraph(cfg, window_keyframes=0)
    seed = live.update(problem)  # a batch solve of the whole problem
    live_graph, warm = live.graph_for(problem)
    n = len(problem.key_stamps_ns)
    # the batch's own assembly, started at the window the live graph was seeded with
    run, _, _ = wb.prepare_batch(problem, cfg, seed.shape.kind, seed.shape.corners)
    base, odometry = run.stage_factors(n)
    batch_graph = run.round_graph(base, odometry, warm.edge_of, warm.weights, warm.sigma, n)

    assert live_graph.size() == batch_graph.size() > n // cfg.window.factor_block_keyframes
    values = warm.values
    for i in range(batch_graph.size()):
        fb, fl = batch_graph.at(i), live_graph.at(i)
        assert type(fb) is type(fl)
        assert list(fb.keys()) == list(fl.keys())
        assert fb.error(values) == pytest.approx(fl.error(values), rel=1e-12, abs=1e-12)
    assert batch_graph.error(values) == pytest.approx(live_graph.error(values), rel=1e-12)
    assert batch_graph.error(values) > 0


def test_graph_sigma_is_the_dots_own_where_known() -> None:
    r = np.array([0.3, 2.0, 2.0])
    sig = wa.graph_dot_sigma(r, np.array([0.004, np.nan, 0.01]), None, None, 0.005, 0.005)
    np.testing.assert_allclose(sig, [0.004, np.hypot(0.005, 0.01), 0.01])


@pytest.mark.parametrize("n", [10, 100, 1000])
def test_a_shared_profile_bias_pins_an_edge_no_better_than_one_dot(n: int) -> None:
    """n far dots of one edge with a bias bound b: together the information of σ ≈ b."""
    b = 0.008
    r = np.full(n, 2.0)
    sig = wa.graph_dot_sigma(
        r, np.full(n, 0.003), np.full(n, -b), np.zeros(n, np.int64), 0.005, 0.005
    )
    info = float(np.sum(1.0 / sig**2))
    assert info == pytest.approx(1.0 / (b**2 + 0.003**2 / n)) and info < 1.0 / b**2
    # ... but each independently when not associated (no edge known yet)
    alone = wa.graph_dot_sigma(r, np.full(n, 0.003), np.full(n, -b), None, 0.005, 0.005)
    np.testing.assert_allclose(alone, np.hypot(0.003, b))


def test_a_profile_bias_the_data_pin_shrinks() -> None:
    """The biased dots agree with the same edge's dense-face dots: the bias is measured small."""
    rng = np.random.default_rng(0)
    n = 400
    edge = np.zeros(2 * n, np.int64)
    bias = np.concatenate([np.zeros(n), np.full(n, 0.01)])
    res = rng.normal(0.0, 0.003, 2 * n)
    kw = dict(sigma_m=np.full(2 * n, 0.003), bias_m=bias, edge_of=edge, floor_m=0.005, per_m=0.0)
    pinned = wa.graph_dot_sigma(np.ones(2 * n), residual_m=res, **kw)  # type: ignore[arg-type]
    bound = wa.graph_dot_sigma(np.ones(2 * n), **kw)  # type: ignore[arg-type]
    info_pinned = float(np.sum(1.0 / pinned[n:] ** 2))
    assert info_pinned > 10.0 * float(np.sum(1.0 / bound[n:] ** 2))
    # an offset the data show (5 mm outward) is kept as the shared term
    off = res + np.concatenate([np.zeros(n), np.full(n, 0.005)])
    shown = wa.graph_dot_sigma(np.ones(2 * n), residual_m=off, **kw)  # type: ignore[arg-type]
    assert 1.0 / float(np.sum(1.0 / shown[n:] ** 2)) >= 0.004**2
    np.testing.assert_array_equal(pinned[:n], np.full(n, 0.003))


def test_the_profile_bias_enters_a_dots_sigma_only_when_switched_on() -> None:
    """``window.profile_bias`` off: each dot's own σ; on: plus the edge's shared bias term."""
    n = 20
    dots = AnchoredDots(
        key=np.zeros(n, np.int64),
        offset=np.column_stack([np.zeros(n), np.full(n, 2.0)]),
        origin=np.zeros((n, 2)),
        side=np.ones(n, np.int8),
        stamps_ns=np.arange(n, dtype=np.int64),
        sigma=np.full(n, 0.003),
        bias=np.full(n, 0.008),
    )
    cfg = default_config()
    assert cfg.window.profile_bias and cfg.window.far_face_offset
    # without the far-face offsets the bound is a shared term of the dots' σ
    on = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, far_face_offset=False))
    edge = np.zeros(n, np.int64)
    off = dataclasses.replace(on, window=dataclasses.replace(on.window, profile_bias=False))
    np.testing.assert_allclose(wa.dot_sigmas(dots, off, edge), 0.003)
    np.testing.assert_allclose(wa.dot_sigmas(dots, on, edge), np.sqrt(0.003**2 + n * 0.008**2))
    np.testing.assert_allclose(
        wa.dot_sigmas(dots.select(np.arange(n) < 5), on), np.hypot(0.003, 0.008)
    )
    # with them (the default) a bevel's bound stays that term; a blind standoff's (a frame top
    # width) is the variable F_jc: the dots' σ keeps only the spread about it (b/√12), and
    # the variable's prior is b/√3
    np.testing.assert_allclose(wa.dot_sigmas(dots, cfg, edge), np.sqrt(0.003**2 + n * 0.008**2))
    w = cfg.scan.top_width_max_m
    blind = dataclasses.replace(dots, bias=np.full(n, w))
    np.testing.assert_allclose(wa.dot_sigmas(blind, cfg, edge), np.hypot(0.003, w / 12**0.5))
    cls = wa.far_face_classes(blind, cfg)
    assert np.all(cls == 10)  # 2 m away: the class of 2.0–2.2 m
    assert np.all(wa.far_face_classes(dots, cfg) == -1)
    sig = wa.far_offset_sigmas(blind.bias, cls, edge, 4, 1.0)
    assert sig[0, 10] == pytest.approx(w / 3**0.5)
    assert sig[0, 9] == 1.0 and sig[1, 10] == 1.0
