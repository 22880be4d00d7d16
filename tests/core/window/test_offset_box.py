"""The far-face offsets' box prior: the factor, the interval of each class, what it keeps."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from tests.core.window.window_synth import one_pose_rectangle
from wsr_gtsam.config import Config, default_config
from wsr_gtsam.core.window import assemble as wa
from wsr_gtsam.core.window import factors as wf
from wsr_gtsam.core.window import model as wm
from wsr_gtsam.core.window.problem import AnchoredDots

KEY = wm.far_key(1, 3)


@pytest.mark.parametrize(
    ("f", "expected"),
    [(-0.004, -0.004), (0.0005, 0.0), (0.003, 0.0), (0.0075, 0.0), (0.011, 0.003)],
)
def test_the_box_costs_nothing_inside_and_grows_linearly_beyond(f: float, expected: float) -> None:
    factor = wf.bounded_offset_factor(KEY, 0.0, 0.008, 0.002)
    v = gtsam.Values()
    v.insert(KEY, np.array([f]))
    assert factor.unwhitenedError(v)[0] == pytest.approx(expected, abs=1e-12)
    h = 1e-7
    vp, vm = gtsam.Values(), gtsam.Values()
    vp.insert(KEY, np.array([f + h]))
    vm.insert(KEY, np.array([f - h]))
    numeric = (factor.unwhitenedError(vp)[0] - factor.unwhitenedError(vm)[0]) / (2 * h)
    analytic = factor.linearize(v).jacobian()[0][0, 0] * 0.002  # whitened by σ
    assert analytic == pytest.approx(numeric, abs=1e-6)


def test_on_a_wall_the_box_linearises_as_outside() -> None:
    """An offset starting on a wall (0: on the face) sees the wall, so the first step can be
    taken: with no slope there the face-plus-offset direction is free in the linear model."""
    factor = wf.bounded_offset_factor(KEY, 0.0, 0.008, 0.002)
    for f in (0.0, 0.008):
        v = gtsam.Values()
        v.insert(KEY, np.array([f]))
        assert factor.linearize(v).jacobian()[0][0, 0] == pytest.approx(1 / 0.002)


def _far_dots(x: np.ndarray, y: np.ndarray, bias: np.ndarray, sigma: np.ndarray) -> AnchoredDots:
    n = len(x)
    return AnchoredDots(
        key=np.zeros(n, np.int64),
        offset=np.column_stack([x, y]),
        origin=np.zeros((n, 2)),
        side=-np.ones(n, np.int8),
        stamps_ns=np.arange(n, dtype=np.int64),
        sigma=sigma,
        bias=bias,
    )


def test_each_inward_class_gets_the_interval_its_bounds_allow() -> None:
    """A bead's inward bounds: [−mean b, 0], walls of the class mean's σ; an outward class
    (a top, a bevel) keeps its zero-mean prior and has no box."""
    n = 40
    w = default_config().scan.top_width_max_m
    bias = np.r_[np.full(n, w), np.full(n, -0.008)]
    dots = _far_dots(np.full(2 * n, 1.5), np.zeros(2 * n), bias, np.full(2 * n, 0.005))
    cfg = _box(default_config())
    edge = np.ones(2 * n, np.int64)
    cls = wa.far_face_classes(dots, cfg, edge)
    assert len(set(cls[:n])) == 1 and len(set(cls[n:])) == 1 and cls[0] != cls[-1]
    box = wa.offset_box(dots, cfg, cls, edge)
    assert set(box) == {(1, int(cls[-1]))}
    lo, hi, sig = box[1, int(cls[-1])]
    assert (lo, hi) == (pytest.approx(-0.008), 0.0)
    assert sig == pytest.approx(max(np.hypot(0.005, 0.008 / 12**0.5) / n**0.5, 0.001))


def _box(cfg: Config, on: bool = True) -> Config:
    """``cfg`` with the inward far-face offsets and their box prior on (or both off)."""
    return dataclasses.replace(
        cfg,
        window=dataclasses.replace(cfg.window, far_face_offset_box=on, far_face_offset_inward=on),
    )


def _side_from_far_dots(cfg: Config) -> float:
    """A 2 × 1 m rectangle seen from one pose: near dots pin edges 0, 2, 3; edge 1 (x = 1 m)
    only its far dots: 60 on the face carrying a bead's inward bound (they may lie up to
    8 mm inside it, never outside), and 10 that claim no bias but lie 12 mm inside.
    The side ``a`` the solve gives (m)."""
    a, b = 2.0, 1.0
    model, _, v, g = one_pose_rectangle(a, b)
    t = np.linspace(-0.3, 0.3, 20)
    near = {
        0: np.column_stack([t, np.full(20, -b / 2)]),
        2: np.column_stack([t, np.full(20, b / 2)]),
        3: np.column_stack([np.full(20, -a / 2), t]),
    }
    for j, pts in near.items():
        g.add(wf.dot_summary_factor(model, wm.X(0), j, wf.summary_rows(pts, np.full(20, 1e6))))
    nb, ne = 60, 10
    x = np.r_[np.full(nb, a / 2), np.full(ne, a / 2 - 0.012)]
    y = np.r_[np.linspace(-0.3, 0.3, nb), np.linspace(-0.3, 0.3, ne)]
    bias = np.r_[np.full(nb, -cfg.scan.bead_height_m), np.zeros(ne)]
    dots = _far_dots(x, y, bias, np.r_[np.full(nb, 0.005), np.full(ne, 0.010)])
    edge = np.ones(nb + ne, np.int64)
    sigma = wa.dot_sigmas(dots, cfg, edge)
    cls = wa.far_face_classes(dots, cfg, edge)
    for c in np.unique(cls):
        sel = cls == c
        rows = wf.summary_rows(dots.offset[sel], sigma[sel] ** -2.0)
        g.add(wf.dot_summary_factor(model, wm.X(0), 1, rows, far=int(c)))
    g.push_back(wa.far_offset_priors(model, cfg, dots, edge))
    out = gtsam.LevenbergMarquardtOptimizer(g, v).optimize()
    return float(out.atVector(wm.KEY_S)[0])


def test_a_bead_bounded_far_face_holds_the_edge_against_dots_that_claim_no_bias() -> None:
    """The box keeps the bound's sign: the edge cannot lie inside dots that can only be on the
    face or inside it. The bead's shared σ term, or a zero-mean prior on its offset, let the
    dots with no bound drag the side 12 mm inward."""
    cfg = default_config()
    assert abs(_side_from_far_dots(_box(cfg)) - 2.0) < 0.0025
    assert _side_from_far_dots(_box(cfg, on=False)) - 2.0 < -0.008
    gauss = dataclasses.replace(
        _box(cfg), window=dataclasses.replace(_box(cfg).window, far_face_offset_box=False)
    )
    assert _side_from_far_dots(gauss) - 2.0 < -0.008
