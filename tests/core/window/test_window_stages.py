"""The batch's stages as a fixed-lag smoother (``core.window.stages``) vs re-solved prefixes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.core.window.window_synth import Synth, problem_of, synth
from wsr_gtsam.config import Config, default_config
from wsr_gtsam.core.geometry import relative_pose
from wsr_gtsam.core.window import assemble as wa
from wsr_gtsam.core.window import batch as wb
from wsr_gtsam.core.window.model import poses_of
from wsr_gtsam.core.window.problem import LoopMeasurement, WindowProblem
from wsr_gtsam.core.window.stages import FixedLagStages


def _config(**window: float) -> Config:
    cfg = default_config()
    return dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, **window))


def _start(lap: Synth) -> np.ndarray:
    """The true window turned 20 mrad and shifted 1 cm: where the solve starts."""
    c = lap.corners
    ctr = c.mean(axis=0)
    t = 0.02
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    return (c - ctr) @ R.T + ctr + np.array([0.01, -0.01])


COARSE = wa.lm_params(8, 1e-4)  # the batch's intermediate stages
CONVERGED = wa.lm_params(100, 1e-12)  # to compare graphs, not where LM happened to stop


def _scratch_stages(
    problem: WindowProblem, cfg: Config, init: np.ndarray, params: object = COARSE
) -> list[np.ndarray]:
    """Each stage but the last re-solved over its whole prefix (the reference): poses, corners."""
    run, values, poses = wb.prepare_batch(problem, cfg, "rectangle", init)
    wc = cfg.window
    stages = wb._stage_ends(run.edges, wc.stage_m, len(poses), wc.stage_max_step_m)
    stats = wa.AssociationStats()
    out, n_done = [], 0
    for si, n in enumerate(stages[:-1]):
        wa.extend_bias_segments(values, run.gyro, n)
        wa.extend_keyframes(values, poses, run.edges, run.gyro, n_done or n, n)
        values, *_ = wb._solve_stage(run, values, poses, n, params, stats, si, final=False)
        poses[:n] = poses_of(values, n)
        n_done = n
        out.append(np.concatenate([poses[:n, :2].ravel(), run.model.corners(values).ravel()]))
    return out


def _lag_stages(
    problem: WindowProblem, cfg: Config, init: np.ndarray, params: object = COARSE
) -> tuple[list[np.ndarray], FixedLagStages]:
    run, values, poses = wb.prepare_batch(problem, cfg, "rectangle", init)
    wc = cfg.window
    stages = wb._stage_ends(run.edges, wc.stage_m, len(poses), wc.stage_max_step_m)
    lag = FixedLagStages(run, values, poses, wc.stage_window_keyframes)
    out = []
    for n in stages[:-1]:
        lag.advance(n, params, wc.initial_gate_m)
        out.append(np.concatenate([poses[:n, :2].ravel(), run.model.corners(values).ravel()]))
    return out, lag


@pytest.fixture(scope="module")
def lap() -> Synth:
    return synth(laps=1, seed=1)


@pytest.fixture(scope="module")
def two_laps() -> Synth:
    return synth(laps=2, seed=3)


def test_without_a_lag_each_stage_is_the_from_scratch_stage(lap: Synth) -> None:
    """No keyframe marginalised and every block re-associated: the same solve, stage by stage.

    Both solved to convergence: at the intermediate stages' loose tolerance LM
    stops where round-off in a differently grouped graph happens to leave it.
    """
    cfg = _config(stage_window_keyframes=10_000, stage_reassociate_m=0.0)
    problem = problem_of(lap)
    ref = _scratch_stages(problem, cfg, _start(lap), CONVERGED)
    got, lag = _lag_stages(problem, cfg, _start(lap), CONVERGED)
    assert len(ref) == len(got) >= 2
    for a, b in zip(ref, got, strict=True):
        np.testing.assert_allclose(b, a, atol=1e-7)
    assert lag.k0 == 0 and lag.counts.marginalised == 0
    # every stage rebuilt every block that was already there
    assert lag.counts.rebuilt_blocks > 0


def test_each_keyframes_factors_are_built_once_when_nothing_moves(two_laps: Synth) -> None:
    """Infinite tolerance: each keyframe's factors built exactly once, the old part summarised."""
    W = 40
    cfg = _config(stage_window_keyframes=W, stage_reassociate_m=np.inf)
    problem = problem_of(two_laps)
    _, lag = _lag_stages(problem, cfg, _start(two_laps))
    n = lag.n
    np.testing.assert_array_equal(lag.counts.builds[:n], 1)
    np.testing.assert_array_equal(lag.counts.builds[n:], 0)
    assert lag.counts.rebuilt_blocks == 0
    assert lag.k0 > 0 and lag.counts.marginalised == lag.k0
    # bounded: the window, a slide before the next cut, one stage's new keyframes
    stage = int(np.max(np.diff([0, *wb._stage_ends(lag.run.edges, 2.0, n + 1, 1.5)])))
    assert lag.counts.max_active <= W + lag.slide + stage


def test_the_lagged_stages_track_the_from_scratch_ones(two_laps: Synth) -> None:
    """With the default tolerance: each stage's window within 1 mm of the re-solved prefix's,
    each keyframe's factors built at most three times, and the batch answer within 0.1 mm."""
    W = 40
    cfg = _config(stage_window_keyframes=W)
    problem = problem_of(two_laps)
    ref = _scratch_stages(problem, cfg, _start(two_laps))
    got, lag = _lag_stages(problem, cfg, _start(two_laps))
    assert lag.k0 > 0
    for a, b in zip(ref, got, strict=True):
        assert np.max(np.abs(b[-8:] - a[-8:])) < 1e-3
    builds = lag.counts.builds[: lag.n]
    assert builds.min() >= 1 and builds.max() <= 3
    full = wb.solve_window_graph(
        problem, _config(stage_window_keyframes=0), initial_kind="rectangle",
        initial_corners=_start(two_laps),
    )  # fmt: skip
    lagged = wb.solve_window_graph(
        problem, cfg, initial_kind="rectangle", initial_corners=_start(two_laps)
    )
    assert lagged.stats["stage_marginalised"] > 0
    np.testing.assert_allclose(lagged.shape.corners, full.shape.corners, atol=1e-4)
    np.testing.assert_allclose(lagged.shape.sides_m, full.shape.sides_m, atol=1e-4)
    np.testing.assert_allclose(lagged.poses[:, :2], full.poses[:, :2], atol=1e-4)

    # a loop from a keyframe marginalised long before: a prior through its held pose
    s, e = 2, lag.n - 1
    ps, pe = full.poses[s], full.poses[e]
    rel = tuple(float(v) for v in relative_pose(ps, pe))
    looped = dataclasses.replace(problem, loops=(LoopMeasurement(s, e, rel, np.eye(3) * 1e-6),))
    _, lag_loop = _lag_stages(looped, cfg, _start(two_laps))
    assert lag_loop.counts.late_loops == 1 and lag_loop.counts.dropped_loops == 0
