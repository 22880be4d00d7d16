"""The initial window when the near frame is hidden: far faces, room walls, a box, stray returns.

A low laser looks past the robot's own body only at shallow rays: the near
face (≈ 0.2 m beside the robot) is never seen, the far face across the window
by a few rays, most of which miss it between two rays and fly on to the room's
walls 1.5 m beyond the frame or to a box on the floor beside it. The walls
then outweigh the frame, and a fit of the dots alone has no window.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.core.window.window_synth import Synth, _ray_exit, synth
from wsr_gtsam.config import default_config
from wsr_gtsam.core.dots import interpolate_poses
from wsr_gtsam.core.metrics import corner_errors
from wsr_gtsam.core.shape import fit_rectangle_around_path, fit_window
from wsr_gtsam.core.window import batch as wb
from wsr_gtsam.core.window import problem as wp
from wsr_gtsam.errors import EstimationError


def _box(x0: float, y0: float, w: float, h: float) -> np.ndarray:
    return np.array([[x0, y0], [x0 + w, y0], [x0 + w, y0 + h], [x0, y0 + h]])


def _hidden_near_face(
    s: Synth, box: np.ndarray, *, seed: int = 0, p_face: float = 0.4, blind_side: int = -1
) -> tuple[wp.WindowProblem, np.ndarray]:
    """The run ``s`` as a low laser sees it; returns the problem and the true keyframe poses.

    Near rays (< 0.5 m) are hidden; a far ray lands on the frame with ``p_face``,
    else on ``box`` or the room's walls (1.5 m beyond the window); 3 % are stray
    returns over the glass. Edge ``blind_side`` (≥ 0) of the window is never hit.
    """
    rng = np.random.default_rng(seed)
    lo, hi = s.corners.min(axis=0) - 1.5, s.corners.max(axis=0) + 1.5
    room = _box(lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1])
    stamps, xy, sides = [], [], []
    for i in range(0, len(s.true_poses), 5):
        p = s.true_poses[i]
        c, sn = np.cos(p[2]), np.sin(p[2])
        for side in (1, -1):
            d = np.array([-sn * side, c * side])
            r_face = _ray_exit(p[:2], d, s.corners)
            if not np.isfinite(r_face) or r_face < 0.5:
                continue
            hit = p[:2] + r_face * d
            on_blind = blind_side >= 0 and _nearest_edge(hit, s.corners) == blind_side
            if rng.random() < p_face and not on_blind:
                r = r_face
            else:
                r = min(_ray_exit(p[:2], d, box), _ray_exit(p[:2], d, room))
            r += rng.normal(0.0, np.hypot(0.001, 0.005 * r))
            if rng.random() < 0.03:
                r = rng.uniform(0.15, r_face)
            stamps.append(s.true_stamps[i])
            xy.append([0.0, side * r])
            sides.append(side)
    dots = wp.anchor_ray_dots(
        np.array(stamps), np.array(xy), np.array(sides), (0.0, 0.0), s.true_stamps,
        s.odom_poses, s.key_stamps,
    )  # fmt: skip
    problem = wp.WindowProblem(
        key_stamps_ns=s.key_stamps,
        key_poses=s.key_poses,
        odom_stamps_ns=s.odom_stamps,
        odom_poses=s.odom_poses,
        dots=dots,
    )
    return problem, interpolate_poses(s.true_stamps, s.true_poses, s.key_stamps)


def _nearest_edge(pt: np.ndarray, corners: np.ndarray) -> int:
    return int(np.argmin([wb.outline_distance(pt[None, :], c)[0] for c in _edges(corners)]))


def _edges(corners: np.ndarray) -> list[np.ndarray]:
    return [np.array([a, b]) for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True)]


@pytest.fixture(scope="module")
def run() -> Synth:
    return synth(size=(2.0, 1.4), laps=1, seed=3, inset=0.2)


def _box_beyond_top(s: Synth, length: float) -> np.ndarray:
    """A box on the floor 0.25 m beyond the window's top edge (y max), ``length`` along it."""
    xmid = float(s.corners[:, 0].mean())
    return _box(xmid - length / 2, float(s.corners[:, 1].max()) + 0.25, length, 0.3)


def test_walls_outweigh_the_frame(run: Synth) -> None:
    # the premise: most dots are walls and the box, so the dots alone give no window
    problem, poses = _hidden_near_face(run, _box_beyond_top(run, 0.6))
    xy = problem.dots.world(poses)
    on_frame = wb.outline_distance(xy, run.corners) < 0.03
    assert on_frame.mean() < 0.5
    assert np.mean(problem.dots.range_m <= 0.5) < 0.05  # stray returns only
    with pytest.raises(EstimationError):
        fit_window(xy, default_config().shape)


def test_initial_window_is_the_frame_not_the_room(run: Synth) -> None:
    problem, poses = _hidden_near_face(run, _box_beyond_top(run, 0.6))
    shape = wb.initial_window(problem, default_config(), poses)
    sides, rms = corner_errors(shape, run.corners)
    assert shape.kind == "rectangle"
    assert max(abs(v) for v in sides) < 0.003, sides
    assert rms < 0.003, rms


def test_a_side_without_frame_dots_is_refused_not_put_on_the_box(run: Synth) -> None:
    # the top edge is never hit: its innermost line is the box's face, 0.25 m farther
    # out than the other sides' frame; no window rather than one on the box
    top = 2  # corner 2 → 3 of the synthetic run's counter-clockwise outline
    assert np.allclose(run.corners[2:, 1], run.corners[:, 1].max())
    problem, poses = _hidden_near_face(run, _box_beyond_top(run, 0.6), blind_side=top)
    with pytest.raises(EstimationError, match="near frame was hardly seen"):
        wb.initial_window(problem, default_config(), poses)
    xy = problem.dots.world(poses)
    wc = default_config().window
    with pytest.raises(EstimationError, match="not the frame the robot followed"):
        fit_rectangle_around_path(
            xy, poses[:, :2], default_config().shape, max_gap_m=wc.initial_max_follow_m,
            max_spread_m=wc.initial_follow_spread_m, gate_m=wc.initial_gate_m,
        )  # fmt: skip


def test_an_l_shape_is_not_taken_for_its_bounding_rectangle() -> None:
    # frame dots of an L (2 × 1.6 m, a 1 × 0.8 m notch) and a path 0.2 m inside it
    L = np.array([[0, 0], [2, 0], [2, 0.8], [1, 0.8], [1, 1.6], [0, 1.6]], dtype=float)
    inner = np.array([[0.2, 0.2], [1.8, 0.2], [1.8, 0.6], [0.8, 0.6], [0.8, 1.4], [0.2, 1.4]])
    rng = np.random.default_rng(1)
    pts = []
    for a, b in zip(L, np.roll(L, -1, axis=0), strict=True):
        t = rng.uniform(0, 1, int(400 * np.linalg.norm(b - a)))
        pts.append(a + t[:, None] * (b - a) + rng.normal(0, 0.002, (len(t), 2)))
    legs = zip(inner, np.roll(inner, -1, axis=0), strict=True)
    path = np.concatenate([a + np.linspace(0, 1, 50)[:, None] * (b - a) for a, b in legs])
    with pytest.raises(EstimationError):
        fit_rectangle_around_path(
            np.concatenate(pts), path, default_config().shape, max_gap_m=0.5,
            max_spread_m=0.1, gate_m=0.1,
        )  # fmt: skip
