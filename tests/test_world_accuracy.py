"""Three fixed worlds of the simulator's family held to the accuracy bounds and the 3σ rule.

Each is a draw of ``wsr_gtsam.sim.worlds.draw_world`` made small (one lap of a
window ≤ 1.5 m) so the suite stays quick: its frame profile, scanner, returns
and start are the draw's own. The third sits at a blind standoff: across the
window, no ray of its scan lands on the in-band part of the far inner face
(computed from the geometry below), so the far side's only frame returns are
those of the frame's top.

The bounds: sides within 3 mm, corners within 5 mm RMS, and no side's error
beyond 3 times the σ the window reports. A fourth world, as drawn, has a laser
too low to see the near face past the robot's body: its initial window (the
rectangle around the path) is held to the truth.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from benchmarks.robustness import CORNER_BOUND_M, SIDE_BOUND_M, evaluate_world
from wsr_gtsam.config import default_config
from wsr_gtsam.core.metrics import match_corners, signed_area
from wsr_gtsam.core.window.batch import prepare_batch
from wsr_gtsam.core.window.problem import problem_of_run
from wsr_gtsam.pipeline import run_records
from wsr_gtsam.sim.simulate import simulate
from wsr_gtsam.sim.worlds import RANGES, WorldParams, draw_world, far_face_hits


def _small(
    seed: int,
    width_m: float,
    height_m: float,
    *,
    follow_m: float | None = None,
    exact_angles: bool = False,
) -> WorldParams:
    """World ``seed`` on a smaller window, one lap; its start mapped into the new window.

    ``exact_angles`` removes the angle jitter and the bracket error, so the
    rays leave at the scan's nominal angles (what the blind-standoff geometry
    assumes).
    """
    w = draw_world(seed)
    m = RANGES["start_margin_m"].lo
    sx = m + (w.start[0] - m) * (width_m - 2 * m) / (w.width_m - 2 * m)
    sy = m + (w.start[1] - m) * (height_m - 2 * m) / (w.height_m - 2 * m)
    changes: dict[str, Any] = {
        "width_m": width_m,
        "height_m": height_m,
        "laps": 1,
        "start": (sx, sy, w.start[2]),
    }
    if follow_m is not None:
        changes["follow_distance_m"] = follow_m
    if exact_angles:
        changes.update(angle_jitter_rad=0.0, bracket_error_rpy_rad=(0.0, 0.0, 0.0))
    return dataclasses.replace(w, **changes)


# A bevelled 26 mm face, 0.41° step with jitter, mixed pixels, bright frame, lab.
PLAIN = _small(114, 1.0, 1.4)
# A dark frame (half its returns lost), mixed pixels on most beams, an 8 mm gasket, façade.
DARK_GASKET = _small(123, 1.0, 1.4)
# 0.60° step, laser 0.19 m, an 11 mm bevelled face, no bead, façade: both far faces blind.
BLIND = _small(177, 1.423, 1.516, follow_m=0.2, exact_angles=True)


def _far_standoffs(w: WorldParams) -> list[float]:
    """Lateral distance from the laser to the far face while driving along each side (m)."""
    return [w.width_m - w.follow_distance_m, w.height_m - w.follow_distance_m]


def test_blind_world_is_blind_at_its_standoffs() -> None:
    """No ray lands on the in-band far face at either standoff, over ±20 mm of drift."""
    n_rays = round(360.0 / BLIND.scan_step_deg)
    band = default_config().scan.frame_band_m
    for d in _far_standoffs(BLIND):
        for dd in np.linspace(-0.02, 0.02, 21):
            hits = far_face_hits(BLIND.profile, BLIND.laser_height_m, n_rays, d + dd, band)
            assert all(len(z) == 0 for z in hits.values()), (d + dd, hits)
    # the other two are not blind: some ray lands on each far face's in-band part
    for w in (PLAIN, DARK_GASKET):
        n = round(360.0 / w.scan_step_deg)
        for d in _far_standoffs(w):
            hits = far_face_hits(w.profile, w.laser_height_m, n, d, band)
            assert all(len(z) > 0 for z in hits.values()), (w.seed, d, hits)


def _check(world: WorldParams, *, clear_view: bool = True) -> None:
    r = evaluate_world(world, clear_view=clear_view)
    assert not r["error"], r["error"]
    sides = np.asarray(r["side_err"])
    sigma = np.asarray(r["side_std"])
    msg = (
        f"sides {np.round(1e3 * sides, 2)} mm (σ {np.round(1e3 * sigma, 2)}), "
        f"corners {1e3 * r['corner_rms']:.2f} mm RMS"
    )
    assert np.all(np.abs(sides) <= SIDE_BOUND_M), msg
    assert r["corner_rms"] <= CORNER_BOUND_M, msg
    assert np.all(np.abs(sides) <= 3.0 * sigma), msg


@pytest.mark.slow
def test_plain_world_within_bounds() -> None:
    _check(PLAIN)


@pytest.mark.slow
def test_dark_gasket_world_within_bounds_on_the_paper_body() -> None:
    """The 136 mm laser on the paper robot's uncut body: the near face half hidden."""
    _check(DARK_GASKET, clear_view=False)


@pytest.mark.slow
def test_dark_gasket_world_within_bounds() -> None:
    """The near face in full view above an 8 mm gasket on a dark frame (the bead learned)."""
    _check(DARK_GASKET)


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="blind standoff: the far faces, a few rays under the frame's top and biased "
    "inward at their foot, still leave a side beyond the 3 mm bound (its σ now covers it "
    "within 3σ, and the corners are within theirs)",
)
def test_blind_standoff_world_within_bounds() -> None:
    _check(BLIND)


def _aligned_rms(est: np.ndarray, truth: np.ndarray) -> float:
    """RMS corner error (m) after the best rotation and shift of ``est`` onto ``truth``."""
    e = est if signed_area(est) > 0 else est[::-1]
    t = truth if signed_area(truth) > 0 else truth[::-1]
    k, _ = match_corners(e, t)
    a = np.roll(t, -k, axis=0)
    a, b = a - a.mean(axis=0), e - e.mean(axis=0)
    u, _, vt = np.linalg.svd(b.T @ a)
    return float(np.sqrt(np.mean(np.sum((b @ (u @ vt) - a) ** 2, axis=1))))


@pytest.mark.slow
def test_hidden_near_face_world_gets_its_initial_window() -> None:
    """World 79 on the paper robot's uncut body: its 128 mm laser sees the near face past
    the body at no standoff, room walls and two boxes share the band with the far faces;
    the dots alone give no outline, the rectangle around the path is the frame within a
    few mm."""
    world = draw_world(79)
    sim = simulate(world.sim_config(clear_view=False), seed=world.seed)
    config = default_config()
    est, tracker, _ = run_records(sim.records, config, sim.mount)
    problem = problem_of_run(est, tracker)
    assert np.mean(problem.dots.range_m <= config.window.far_side_m) < 0.15
    run, values, _poses = prepare_batch(problem, config, None, None)
    corners = np.asarray(run.model.corners(values))
    truth = np.asarray(sim.truth.corners, dtype=float)
    sides = np.sort(np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)[:2])
    true_sides = np.sort(np.linalg.norm(truth - np.roll(truth, -1, axis=0), axis=1)[:2])
    assert np.all(np.abs(sides - true_sides) < 0.003), 1e3 * (sides - true_sides)
    assert _aligned_rms(corners, truth) < 0.003
    # placed by the gyro's dead reckoning: well inside the graph's first association gate
    assert np.sqrt(np.mean(np.sum((corners - _matched(corners, truth)) ** 2, axis=1))) < 0.03


def _matched(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    t = truth if signed_area(truth) * signed_area(est) > 0 else truth[::-1]
    k, _ = match_corners(est, t)
    return np.roll(t, -k, axis=0)
