"""GTSAM's Levenberg–Marquardt loop driven from Python (``core.window.levenberg``)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from tests.core.window.window_synth import problem_of, synth
from wsr_gtsam.config import default_config
from wsr_gtsam.core.window import assemble as wa
from wsr_gtsam.core.window import batch as wb
from wsr_gtsam.core.window.levenberg import levenberg_marquardt
from wsr_gtsam.core.window.model import KEY_S, KEY_W, poses_of


def _lap_window_graph() -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, int]:
    """One lap's whole window graph (one association round) at a start 10 mm off; its keyframes."""
    lap = synth(laps=1, seed=2)
    problem = problem_of(lap)
    run, values, poses = wb.prepare_batch(
        problem, default_config(), "rectangle", lap.corners + 0.01
    )
    n = len(poses)
    wa.extend_bias_segments(values, run.gyro, n)
    wa.extend_keyframes(values, poses, run.edges, run.gyro, n, n)
    edge_of, weights, sigma = wb._associate_stage(run, values, poses, n, 0.1, problem.dots.key < n)
    base, odometry = run.stage_factors(n)
    return run.round_graph(base, odometry, edge_of, weights, sigma, n), values, n


def test_the_same_steps_as_gtsams_optimizer_on_a_window_graph() -> None:
    """One lap's whole window graph from a drifted start: GTSAM's answer and iterations."""
    graph, values, n = _lap_window_graph()
    for params in (wa.lm_params(30, 1e-7), wa.lm_params(3, 1e-12)):
        ref = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        want = ref.optimize()
        got, iterations = levenberg_marquardt(graph, values, params)
        assert iterations == ref.iterations() >= 2
        assert graph.error(got) == pytest.approx(graph.error(want), rel=1e-12)
        np.testing.assert_allclose(poses_of(got, n), poses_of(want, n), atol=1e-10)
        np.testing.assert_allclose(got.atVector(KEY_S), want.atVector(KEY_S), atol=1e-10)
        assert got.atPose2(KEY_W).equals(want.atPose2(KEY_W), 1e-10)
    assert graph.error(got) < 0.5 * graph.error(values)


def test_a_start_at_the_minimum_takes_no_step() -> None:
    """A prior at its own value: zero error, zero iterations, the start returned."""
    graph = gtsam.NonlinearFactorGraph()
    key = gtsam.symbol("x", 0)
    graph.add(gtsam.PriorFactorPose2(key, gtsam.Pose2(1, 2, 0.3), gtsam.noiseModel.Unit.Create(3)))
    v = gtsam.Values()
    v.insert(key, gtsam.Pose2(1, 2, 0.3))
    got, iterations = levenberg_marquardt(graph, v, wa.lm_params(10, 1e-7))
    assert iterations == 0 and got.atPose2(key).equals(gtsam.Pose2(1, 2, 0.3), 0.0)


def test_a_variable_no_factor_names_is_held_and_the_rest_solved() -> None:
    """A value the graph does not use (an offset held for a later stage) stays as it is."""
    graph = gtsam.NonlinearFactorGraph()
    x, f = gtsam.symbol("x", 0), gtsam.symbol("f", 0)
    graph.add(gtsam.PriorFactorPose2(x, gtsam.Pose2(1, 2, 0.3), gtsam.noiseModel.Unit.Create(3)))
    v = gtsam.Values()
    v.insert(x, gtsam.Pose2(0, 0, 0))
    v.insert(f, np.array([0.004]))
    got, iterations = levenberg_marquardt(graph, v, wa.lm_params(10, 1e-7))
    assert iterations >= 1
    assert got.atPose2(x).equals(gtsam.Pose2(1, 2, 0.3), 1e-6)
    assert got.atVector(f)[0] == pytest.approx(0.004, abs=1e-12)


def test_the_step_tolerance_saves_the_confirming_iteration_within_its_bound() -> None:
    """``step_tol``: fewer linearisations, the answer within the tolerance of the full solve."""
    graph, values, n = _lap_window_graph()
    params = wa.lm_params(30, 1e-12)
    full, its_full = levenberg_marquardt(graph, values, params)
    tol = 1e-5
    got, its = levenberg_marquardt(graph, values, params, tol)
    assert 1 <= its < its_full
    gap = np.abs(poses_of(got, n) - poses_of(full, n)).max()
    assert gap <= tol
    np.testing.assert_allclose(got.atVector(KEY_S), full.atVector(KEY_S), atol=tol)
    # off (0) is GTSAM's rule alone
    same, its0 = levenberg_marquardt(graph, values, params, 0.0)
    assert its0 == its_full and graph.error(same) == graph.error(full)


def test_the_error_from_the_linearisation_gives_the_same_steps(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Without robust noise the first error comes from the linearisation: the same answer."""
    from wsr_gtsam.core.window import levenberg as wl

    graph, values, n = _lap_window_graph()
    assert wl._gaussian(graph)
    params = wa.lm_params(30, 1e-7)
    fast, its_fast = levenberg_marquardt(graph, values, params, 1e-5)
    monkeypatch.setattr(wl, "_gaussian", lambda g: False)
    slow, its_slow = levenberg_marquardt(graph, values, params, 1e-5)
    assert its_fast == its_slow >= 1
    np.testing.assert_allclose(poses_of(fast, n), poses_of(slow, n), atol=1e-12)


def test_a_robust_noise_model_is_seen() -> None:
    """A Huber factor's error is not ½‖whitened r‖²: the graph's own error is taken then."""
    from wsr_gtsam.core.window import levenberg as wl

    graph = gtsam.NonlinearFactorGraph()
    key = gtsam.symbol("x", 0)
    graph.add(gtsam.PriorFactorPose2(key, gtsam.Pose2(), gtsam.noiseModel.Unit.Create(3)))
    assert wl._gaussian(graph)
    huber = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber(1.0), gtsam.noiseModel.Unit.Create(3)
    )
    graph.add(gtsam.PriorFactorPose2(key, gtsam.Pose2(3, 0, 0), huber))
    assert not wl._gaussian(graph)
    v = gtsam.Values()
    v.insert(key, gtsam.Pose2(0.5, 0, 0))
    got, _ = levenberg_marquardt(graph, v, wa.lm_params(30, 1e-12))
    want = gtsam.LevenbergMarquardtOptimizer(graph, v, wa.lm_params(30, 1e-12)).optimize()
    assert got.atPose2(key).equals(want.atPose2(key), 1e-9)
