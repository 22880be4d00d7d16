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
    batch_graph = run.round_graph(base, odometry, warm.edge_of, warm.weights, n)

    assert live_graph.size() == batch_graph.size() > n // cfg.window.factor_block_keyframes
    values = warm.values
    for i in range(batch_graph.size()):
        fb, fl = batch_graph.at(i), live_graph.at(i)
        assert type(fb) is type(fl)
        assert list(fb.keys()) == list(fl.keys())
        assert fb.error(values) == pytest.approx(fl.error(values), rel=1e-12, abs=1e-12)
    assert batch_graph.error(values) == pytest.approx(live_graph.error(values), rel=1e-12)
    assert batch_graph.error(values) > 0
