"""The far faces' common bias in the reported σ (core/window/far_face_sigma.py)."""

from __future__ import annotations

import dataclasses
from typing import Any

import gtsam
import numpy as np
import pytest

from tests.core.window.window_synth import Synth, problem_of, synth
from wsr_gtsam.config import default_config
from wsr_gtsam.core.metrics import corner_errors
from wsr_gtsam.core.window import assemble as wa
from wsr_gtsam.core.window import batch as wb
from wsr_gtsam.core.window import problem as wp
from wsr_gtsam.core.window.far_face_sigma import (
    FarFaceTerms,
    effect_class,
    far_face_tau,
    far_members,
    profile_bias_rms,
)
from wsr_gtsam.core.window.levenberg import levenberg_marquardt
from wsr_gtsam.core.window.model import FAR_CLASSES, far_key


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


def _captured(monkeypatch: pytest.MonkeyPatch) -> tuple[dict[str, Any], FarFaceTerms]:
    """One biased lap solved; the far-face step's inputs and its (solved) terms."""
    problem, _ = _biased(0.006)
    cap: dict[str, Any] = {}
    real = wb._far_face_terms

    def spy(*args: Any) -> FarFaceTerms:
        cap["args"] = args
        cap["terms"] = real(*args)
        return cap["terms"]

    monkeypatch.setattr(wb, "_far_face_terms", spy)
    wb.solve_window_graph(problem, default_config())
    return cap, cap["terms"]


def test_the_response_from_the_final_factorisation_is_that_of_the_joint_marginals(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """T = −H_xx⁻¹ H_xβ from the solve's linearisation against T = Σ_xβ Σ_ββ⁻¹ of the graph
    rebuilt with the β keys (at the same dot σ): equal to rounding, and so are the terms."""
    cap, solved = _captured(monkeypatch)
    run, values, edge_of, weights, residual, (_, sigma_graph) = cap["args"]
    assert np.count_nonzero(solved.tau_m) >= 2  # the test has shifts to compare
    monkeypatch.setattr(wb, "dot_sigmas", lambda *a, **k: sigma_graph)
    ref = wb._far_face_terms(run, values, edge_of, weights, residual, None)
    for a, b in (
        (solved.response, ref.response),
        (solved.corner_response, ref.corner_response),
        (solved.heading_response, ref.heading_response),
    ):
        assert np.abs(a).max() > 0.0
        np.testing.assert_allclose(a, b, rtol=0.0, atol=1e-6 * np.abs(b).max())
    tau2 = solved.tau_m**2  # the variances at one τ (τ itself depends on the σ)
    side_var = np.einsum("j,ij->i", tau2, ref.response**2)
    np.testing.assert_allclose(solved.side_var, side_var, rtol=1e-6)
    cc = np.einsum("j,jka,jkb->kab", tau2, ref.corner_response, ref.corner_response)
    np.testing.assert_allclose(solved.corner_cov, cc, rtol=1e-6, atol=1e-12)


def test_the_response_is_the_solve_moved_by_a_small_far_face_shift(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Finite difference: the graph with edge j's member dots on β_j, re-solved with β_j held
    at ±0.1 mm, moves the corners by the reported corner response × β_j."""
    cap, solved = _captured(monkeypatch)
    run, values, edge_of, weights, _, (_, sigma_graph) = cap["args"]
    dots, config, model = run.problem.dots, run.config, run.model
    N = len(run.problem.key_stamps_ns)
    cls = wa.far_face_classes(dots, config, edge_of)
    member = far_members(dots.range_m, edge_of, weights, cls, config.window.far_side_m)
    used = np.zeros((model.n_edges, FAR_CLASSES), dtype=bool)
    on = (cls >= 0) & (edge_of >= 0)
    used[edge_of[on], cls[on]] = True
    eff = effect_class(member, used)
    base, odo = run.stage_factors(N)
    params = wa.lm_params(100, 1e-12)
    j = int(np.argmax(solved.tau_m))
    q = far_key(j, int(eff[np.flatnonzero(member == j)[0]]))

    def corners_at(beta: float) -> np.ndarray:
        g = wa.build_graph(
            base, run.window_prior, config, model, dots, edge_of, weights, sigma_graph, odo, N,
            far=np.where(member == j, eff, cls),  # edge j's members on β_j alone
        )  # fmt: skip
        g.add(
            gtsam.PriorFactorVector(q, np.array([beta]), gtsam.noiseModel.Isotropic.Sigma(1, 1e-8))
        )
        v = gtsam.Values(values)
        if v.exists(q):  # a far class key the final graph does not use
            v.update(q, np.array([beta]))
        else:
            v.insert(q, np.array([beta]))
        out, _ = levenberg_marquardt(g, v, params)
        return np.asarray(model.corners(out))

    step = 1e-4
    fd = (corners_at(step) - corners_at(-step)) / (2 * step)
    want = solved.corner_response[j]
    assert np.abs(want).max() > 0.1  # a shift the solve cannot ignore
    np.testing.assert_allclose(fd, want, rtol=0.0, atol=3e-3 * np.abs(want).max())
