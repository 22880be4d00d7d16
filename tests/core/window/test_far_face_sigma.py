"""The far faces' common bias in the reported σ (core/window/far_face_sigma.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.core.window.window_synth import Synth, problem_of, synth
from wsr_gtsam.config import default_config
from wsr_gtsam.core.metrics import corner_errors
from wsr_gtsam.core.window import batch as wb
from wsr_gtsam.core.window import problem as wp
from wsr_gtsam.core.window.far_face_sigma import far_face_tau, far_members, profile_bias_rms


def test_tau_is_the_spread_between_standoff_classes_beyond_their_noise() -> None:
    """Two classes 10 mm apart (±5 mm about their mean): τ̂ = 5 mm; one class: the profile's."""
    rng = np.random.default_rng(0)
    n = 400
    range_m = np.r_[np.full(n, 1.1), np.full(n, 1.5)]
    residual = np.r_[np.full(n, 0.010), np.zeros(n)] + rng.normal(0.0, 0.002, 2 * n)
    member = np.zeros(2 * n, dtype=np.int64)
    info = np.full(2 * n, 0.002**-2)
    tau = far_face_tau(range_m, residual, member, info, 2, 1.0, 0.0)
    assert tau[0] == pytest.approx(0.005, abs=3e-4)
    assert tau[1] == 0.0  # an edge without far dots has no shift
    one = far_face_tau(range_m[:n], residual[:n], member[:n], info[:n], 1, 1.0, 0.003)
    assert one[0] == pytest.approx(0.003)
    both = far_face_tau(range_m, residual, member, info, 1, 1.0, 0.003)
    assert both[0] == pytest.approx(np.hypot(tau[0], 0.003))
    assert far_face_tau(range_m, residual, member, info, 1, 2.0, 0.0)[0] == pytest.approx(
        2 * tau[0]
    )


def test_profile_bias_rms_is_that_of_a_uniform_range_about_the_face() -> None:
    assert profile_bias_rms(0.006, 0.0) == pytest.approx(0.006 / np.sqrt(3))
    assert profile_bias_rms(0.005, 0.005) == pytest.approx(0.005 / np.sqrt(3))
    x = np.linspace(-0.008, 0.010, 200001)
    assert profile_bias_rms(0.010, 0.008) == pytest.approx(np.sqrt(np.mean(x**2)), rel=1e-4)
    assert profile_bias_rms(0.0, 0.0) == 0.0


def test_far_members_skip_near_dots_offsets_and_thin_edges() -> None:
    range_m = np.r_[np.full(20, 0.2), np.full(20, 1.5), np.full(5, 1.5)]
    edge = np.r_[np.zeros(40, np.int64), np.ones(5, np.int64)]
    cls = np.full(45, -1, np.int64)
    cls[20:25] = 7  # on a far-face offset F_jc already
    m = far_members(range_m, edge, np.ones(45), cls, 0.5)
    assert np.all(m[:25] == -1) and np.all(m[25:40] == 0)
    assert np.all(m[40:] == -1)  # fewer than MIN_EFFECT_DOTS on edge 1


def _biased(bias_m: float) -> tuple[wp.WindowProblem, Synth]:
    """One lap of a 1.8 × 0.9 m window; every far dot (across the glass) ``bias_m`` outward."""
    s = synth(laps=1, seed=1)
    d = s.dots
    ray = d.offset - d.origin
    rng = np.linalg.norm(ray, axis=1)
    far = rng > 0.5
    off = d.offset + np.where(far, bias_m / rng, 0.0)[:, None] * ray
    return problem_of(dataclasses.replace(s, dots=dataclasses.replace(d, offset=off))), s


def test_a_far_bias_the_path_absorbs_is_covered_by_the_reported_sigma() -> None:
    """All far dots 6 mm outward: the distance scale takes part of it, so near and far dots
    agree on a window several mm too large. The graph's marginals alone claim about a
    millimetre; with the far faces' common bias in the σ (here the profile's bound, a
    bevel's 10 mm out to a bead's 8 mm in: 5.3 mm RMS), the error is within 2σ."""
    problem, s = _biased(0.006)
    base = default_config()
    off = dataclasses.replace(
        base,
        window=dataclasses.replace(base.window, far_face_bias_scale=0.0),
    )
    on = base
    r_off = wb.solve_window_graph(problem, off)
    r_on = wb.solve_window_graph(problem, on)
    err_off, _ = corner_errors(r_off.shape, s.corners)
    err_on, _ = corner_errors(r_on.shape, s.corners)
    np.testing.assert_allclose(err_on, err_off)  # the estimate is not changed
    z_off = np.abs(err_off) / r_off.shape.sides_std_m
    z_on = np.abs(err_on) / r_on.shape.sides_std_m
    assert np.max(np.abs(err_off)) > 0.003  # the bias reached the sides
    assert np.max(z_off) > 3.0  # ... and the marginals alone do not show it
    assert np.max(z_on) < 2.0
    assert np.all(r_on.shape.sides_std_m > r_off.shape.sides_std_m)
