"""Window shape fits: accuracy on exact synthetic laps, robustness, uncertainty, bad input."""

from __future__ import annotations

import dataclasses
from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.core.synthetic_scans import l_shape, rectangle, synthetic_log
from wsr_gtsam.config import ScanConfig, ShapeConfig
from wsr_gtsam.core.dots import FrameDots, anchor_dots, interpolate_poses, place
from wsr_gtsam.core.scan import extract_faces
from wsr_gtsam.core.shape import WindowShape, fit_window, fit_window_mc, refine_window
from wsr_gtsam.errors import EstimationError, InputError
from wsr_gtsam.records import Mount

CFG = ShapeConfig()


def corner_errors(shape: WindowShape, truth: np.ndarray) -> tuple[np.ndarray, float]:
    """Signed edge-length errors and corner RMS after the best cyclic match of corners."""
    assert len(shape.corners) == len(truth)
    best = None
    for k in range(len(truth)):
        c = np.roll(shape.corners, -k, axis=0)
        rms = float(np.sqrt(np.mean(np.sum((c - truth) ** 2, axis=1))))
        if best is None or rms < best[1]:
            best = (c, rms)
    assert best is not None
    c, rms = best
    lengths = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
    true_lengths = np.linalg.norm(np.roll(truth, -1, axis=0) - truth, axis=1)
    return lengths - true_lengths, rms


@cache
def lap_dots(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, FrameDots, np.ndarray]:
    cases = {
        "rect_900x1800_ccw": (rectangle(0.9, 1.8), Mount(), "ccw"),
        "rect_1200x600_cw": (rectangle(1.2, 0.6), Mount(), "cw"),
        "square_700_ccw_offset": (
            rectangle(0.7, 0.7),
            Mount(translation=(0.05, -0.02, 0.15), rotation=(0.5, 0.5, 0.5, 0.5)),
            "ccw",
        ),
        "l_cw_offset": (l_shape(), Mount(translation=(0.04, 0.02, 0.15)), "cw"),
        "l_ccw": (l_shape(), Mount(), "ccw"),
    }
    corners, mount, direction = cases[name]
    log = synthetic_log(corners, mount=mount, direction=direction)
    faces, _ = extract_faces(log.scans, log.mount, ScanConfig())
    kst = log.pose_stamps_ns[::20]
    dots = anchor_dots(faces, log.pose_stamps_ns, log.poses, kst)
    kps = interpolate_poses(log.pose_stamps_ns, log.poses, kst)
    return corners, place(dots, kps), dots.stamps_ns, dots, kps


@pytest.mark.parametrize(
    ("name", "kind"),
    [
        ("rect_900x1800_ccw", "rectangle"),
        ("rect_1200x600_cw", "rectangle"),
        ("square_700_ccw_offset", "rectangle"),
        ("l_cw_offset", "polygon"),
        ("l_ccw", "polygon"),
    ],
)
def test_true_poses_recover_the_window_within_1mm(name: str, kind: str) -> None:
    corners, xy, order, _, _ = lap_dots(name)
    shape = fit_window(xy, CFG, order=order)
    assert shape.kind == kind
    side_err, rms = corner_errors(shape, corners)
    assert np.max(np.abs(side_err)) < 1e-3
    assert rms < 1e-3
    assert shape.rms_m < 1e-3
    assert _signed_area(shape.corners) > 0  # counter-clockwise
    assert shape.n_dots == len(xy)
    assert np.all(np.isfinite(shape.sides_std_m)) and np.all(shape.sides_std_m < 1e-3)


def _signed_area(c: np.ndarray) -> float:
    x, y = c[:, 0], c[:, 1]
    return float(0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def test_rectangle_record_conventions() -> None:
    _, xy, order, _, _ = lap_dots("rect_900x1800_ccw")
    shape = fit_window(xy, CFG, order=order)
    np.testing.assert_allclose(shape.sides_m, [0.9, 1.8], atol=1e-4)  # shorter first
    np.testing.assert_allclose(shape.center, [0.45, 0.9], atol=1e-4)
    # heading along the longer side (the y axis here), wrapped to (−π/2, π/2]
    assert abs(shape.heading_rad) == pytest.approx(np.pi / 2, abs=1e-4)
    assert shape.corners.shape == (4, 2) and shape.edge_rms_m.shape == (4,)
    assert shape.corners_std_m.shape == (4, 2)
    assert shape.uncertainty_method == "fit"


def test_forcing_a_rectangle_on_the_l_shape_is_worse_than_the_polygon() -> None:
    _, xy, order, _, _ = lap_dots("l_ccw")
    strict = dataclasses.replace(CFG, kind="rectangle", min_inlier_fraction=0.8)
    with pytest.raises(EstimationError, match="no rectangle outline: only"):
        fit_window(xy, strict)
    assert fit_window(xy, CFG, order=order).kind == "polygon"  # auto picks by residual
    lax = dataclasses.replace(CFG, kind="rectangle", min_edge_coverage=0.0, min_inlier_fraction=0.0)
    rect = fit_window(xy, lax)
    poly = fit_window(xy, dataclasses.replace(CFG, kind="polygon"), order=order)
    assert rect.kind == "rectangle" and poly.kind == "polygon"
    assert len(poly.corners) == 6
    assert rect.rms_m > 10 * poly.rms_m


def test_clutter_and_noise_do_not_pull_the_rectangle() -> None:
    corners, xy, _, _, _ = lap_dots("rect_900x1800_ccw")
    rng = np.random.default_rng(1)
    noisy = xy + rng.normal(0, 0.002, xy.shape)
    clutter = rng.uniform([-0.5, -0.5], [1.4, 2.3], (len(xy) // 20, 2))
    both = np.concatenate([noisy, clutter])
    shape = fit_window(both, CFG)
    side_err, rms = corner_errors(shape, corners)
    assert shape.kind == "rectangle"
    assert np.max(np.abs(side_err)) < 1.5e-3
    assert rms < 1.5e-3
    # the fit's σ reflects the noise: positive and small
    assert np.all(shape.sides_std_m > 0) and np.all(shape.sides_std_m < 1e-3)


def _perimeter_dots(w: float, h: float, gap: float, step: float) -> np.ndarray:
    pts = []
    for a, b in (((0, 0), (w, 0)), ((w, 0), (w, h)), ((w, h), (0, h)), ((0, h), (0, 0))):
        a_, b_ = np.array(a, float), np.array(b, float)
        length = np.linalg.norm(b_ - a_)
        s = np.arange(gap, length - gap, step)
        pts.append(a_ + s[:, None] * (b_ - a_) / length)
    return np.concatenate(pts)


@settings(max_examples=25, deadline=None)
@given(
    w=st.floats(0.4, 2.5),
    h=st.floats(0.4, 2.5),
    cx=st.floats(-3, 3),
    cy=st.floats(-3, 3),
    th=st.floats(-np.pi, np.pi),
)
def test_any_rigidly_moved_rectangle_is_recovered(w, h, cx, cy, th) -> None:  # type: ignore[no-untyped-def]
    local = _perimeter_dots(w, h, gap=0.12, step=0.005)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    xy = local @ R.T + [cx, cy]
    truth = rectangle(w, h) @ R.T + [cx, cy]
    shape = fit_window(xy, CFG)
    assert shape.kind == "rectangle"
    side_err, rms = corner_errors(shape, truth)
    assert np.max(np.abs(side_err)) < 1e-6 and rms < 1e-6
    np.testing.assert_allclose(np.sort(shape.sides_m), np.sort([w, h]), atol=1e-6)


def test_trapezoid_is_a_polygon() -> None:
    truth = np.array([[0.0, 0.0], [1.4, 0.0], [1.1, 0.9], [0.3, 0.9]])
    pts = []
    for i in range(4):
        a, b = truth[i], truth[(i + 1) % 4]
        s = np.linspace(0.1, 0.9, 300)
        pts.append(a + s[:, None] * (b - a))
    shape = fit_window(np.concatenate(pts), CFG)
    assert shape.kind == "polygon"
    side_err, rms = corner_errors(shape, truth)
    assert np.max(np.abs(side_err)) < 1e-6 and rms < 1e-6


def test_two_edges_only_is_no_closed_outline() -> None:
    local = _perimeter_dots(0.9, 1.8, gap=0.12, step=0.005)
    two = local[(local[:, 1] < 1e-9) | (local[:, 0] > 0.9 - 1e-9)]  # bottom and right edges
    with pytest.raises(EstimationError, match="no closed outline"):
        fit_window(two, CFG)
    # forced, the rectangle is refused too: most dots are off its edges or an edge is bare
    with pytest.raises(EstimationError, match=r"no (closed|rectangle) outline"):
        fit_window(two, dataclasses.replace(CFG, kind="rectangle"))


def test_a_single_line_or_a_handful_of_dots_is_an_error() -> None:
    line = np.stack([np.linspace(0, 1, 200), np.zeros(200)], axis=1)
    with pytest.raises(EstimationError):
        fit_window(line, CFG)
    with pytest.raises(EstimationError, match="only 5 frame dots"):
        fit_window(line[:5], CFG)


def test_malformed_dots_are_input_errors() -> None:
    with pytest.raises(InputError, match=r"\(P, 2\)"):
        fit_window(np.zeros((30, 3)), CFG)
    bad = _perimeter_dots(0.9, 1.8, 0.1, 0.01)
    bad[3, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        fit_window(bad, CFG)


def test_thinning_is_deterministic_and_keeps_accuracy() -> None:
    corners, xy, order, _, _ = lap_dots("rect_900x1800_ccw")
    cfg = dataclasses.replace(CFG, max_fit_dots=500)
    a = fit_window(xy, cfg, order=order)
    b = fit_window(xy, cfg, order=order)
    assert a.n_dots == 500
    np.testing.assert_array_equal(a.corners, b.corners)
    assert corner_errors(a, corners)[1] < 1e-3


def test_refine_from_a_shape_follows_moved_dots() -> None:
    _, xy, order, _, _ = lap_dots("l_ccw")
    shape = fit_window(xy, CFG, order=order)
    shift = np.array([0.01, -0.02])
    moved = refine_window(xy + shift, shape, CFG)
    np.testing.assert_allclose(moved.corners, shape.corners + shift, atol=1e-5)


def test_pose_marginals_add_uncertainty_deterministically() -> None:
    corners, _, _, dots, kps = lap_dots("rect_900x1800_ccw")
    zero = fit_window_mc(dots, kps, np.zeros((len(kps), 3, 3)), CFG)
    assert zero.uncertainty_method == "fit+linearised_pose_marginals"
    assert np.all(zero.sides_std_m < 1e-5)
    cov = np.tile(np.diag([1e-6, 1e-6, 1e-6]), (len(kps), 1, 1))
    a = fit_window_mc(dots, kps, cov, CFG)
    b = fit_window_mc(dots, kps, cov, CFG)
    np.testing.assert_array_equal(a.sides_std_m, b.sides_std_m)
    assert np.all(a.sides_std_m > zero.sides_std_m)
    assert np.all(a.sides_std_m < 5e-3)
    assert corner_errors(a, corners)[1] < 1e-3  # the nominal shape is unchanged
    off = fit_window_mc(dots, kps, cov, dataclasses.replace(CFG, monte_carlo_samples=0))
    assert off.uncertainty_method == "fit"


@pytest.mark.parametrize("name", ["rect_1200x600_cw", "l_ccw"])
def test_linearised_pose_sigma_matches_a_monte_carlo_of_refits(name: str) -> None:
    """The linear propagation equals what refits under sampled keyframe poses give."""
    _, _, _, dots, kps = lap_dots(name)
    rng = np.random.default_rng(7)
    sig = np.array([2e-3, 2e-3, 2e-3])
    cov = np.tile(np.diag(sig**2), (len(kps), 1, 1))
    lin = fit_window_mc(dots, kps, cov, CFG)
    nominal = fit_window(place(dots, kps), CFG, order=dots.stamps_ns)
    draws = []
    for _ in range(48):
        xi = rng.standard_normal((len(kps), 3)) * sig
        c, s = np.cos(kps[:, 2]), np.sin(kps[:, 2])
        # pose ⊕ Exp(ξ) to first order: translation R·v, heading + ω
        moved = kps + np.stack(
            [c * xi[:, 0] - s * xi[:, 1], s * xi[:, 0] + c * xi[:, 1], xi[:, 2]], axis=1
        )
        draws.append(refine_window(place(dots, moved), nominal, CFG).sides_m)
    mc = np.std(np.array(draws), axis=0, ddof=1)
    pose_part = np.sqrt(np.maximum(lin.sides_std_m**2 - nominal.sides_std_m**2, 0.0))
    # 48 draws: the sample σ is within ±25 % of the true one (3σ of its own spread)
    np.testing.assert_allclose(pose_part, mc, rtol=0.3)

    _, _, _, dots, kps = lap_dots("rect_900x1800_ccw")
    with pytest.raises(InputError, match="covariances"):
        fit_window_mc(dots, kps, np.zeros((3, 3, 3)), CFG)


@settings(max_examples=40, deadline=None)
@given(
    p=st.tuples(
        st.floats(-2, 2),
        st.floats(-2, 2),
        st.floats(-3.2, 3.2),
        st.floats(0.2, 2),
        st.floats(0.2, 2),
    ),
    seed=st.integers(0, 2**16),
)
def test_rectangle_jacobian_is_the_derivative_of_its_residuals(
    p: tuple[float, float, float, float, float], seed: int
) -> None:
    """The fit's analytic Jacobian against central differences, its residuals are
    ``_rect_residuals`` (to rounding), and its per-edge normal equations are the dense
    ``Jᵀq``, ``Jᵀ diag(h) J`` and that matrix's diagonal."""
    from wsr_gtsam.core.shape import _numeric_jacobian, _rect_residuals, _RectModel

    rng = np.random.default_rng(seed)
    xy = rng.uniform(-3, 3, (200, 2))
    edge = rng.integers(0, 4, 200)
    pp = np.array(p)
    model = _RectModel(xy, edge)
    assert np.allclose(model.residuals(pp), _rect_residuals(pp, xy, edge), rtol=0, atol=1e-12)
    num = _numeric_jacobian(lambda t: _rect_residuals(t, xy, edge), pp, eps=1e-6)
    J = model.jacobian(pp)
    assert np.allclose(J, num, atol=1e-7)
    q, h = rng.normal(size=200), rng.normal(size=200)
    hf = np.abs(h)
    assert np.array_equal(model.residuals_by_edge(pp), model.residuals(pp)[model.order])
    o = model.order
    g, H, D = model.normal_equations(pp, q[o], h[o], hf[o])
    assert np.allclose(g, J.T @ q, rtol=1e-12, atol=1e-10)
    assert np.allclose(H, (J * h[:, None]).T @ J, rtol=1e-12, atol=1e-10)
    assert np.allclose(D, np.diag((J * hf[:, None]).T @ J), rtol=1e-12, atol=1e-10)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**16))
def test_a_dot_beyond_a_corner_goes_to_the_lower_edge_whatever_the_rounding(seed: int) -> None:
    """Dots on a corner's outward diagonal are equally far from both edges that meet
    there: they go to the lower edge index however the corners round (here moved by
    1e-15 m), and every other dot to its strictly nearest edge."""
    from wsr_gtsam.core.shape.common import _assign_to_edges

    rng = np.random.default_rng(seed)
    corners = np.array([[0.0, 0.0], [0.9, 0.0], [0.9, 1.8], [0.0, 1.8]])
    corners = corners @ np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]]).T
    out = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) / np.sqrt(2)
    out = out @ np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]]).T
    d = rng.uniform(0.001, 0.05, 4)
    beyond = corners + d[:, None] * out  # corner i lies between edges i − 1 and i
    moved = corners + rng.uniform(-1e-15, 1e-15, corners.shape)
    edge, dist = _assign_to_edges(beyond, moved)
    assert edge.tolist() == [0, 0, 1, 2]  # corner 0: edges 3 and 0 → 0
    assert np.allclose(dist, d, atol=1e-12)
    inside = np.array([[0.45, 0.01], [0.89, 0.9], [0.45, 1.79], [0.01, 0.9]])
    inside = inside @ np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]]).T
    assert _assign_to_edges(inside, moved)[0].tolist() == [0, 1, 2, 3]
