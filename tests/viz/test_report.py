"""report.png: exists, fixed pixel size, draws every stage; bad input is a clear error."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from tests.fakes import make_shape
from wsr_gtsam.core.estimate import Estimate, Loop
from wsr_gtsam.errors import ResultError
from wsr_gtsam.viz.report import REASON_WIDTH, REPORT_SIZE_PX, build_report, render_report

SHAPE = make_shape(np.array([[-0.1, -0.1], [0.8, -0.1], [0.8, 1.7], [-0.1, 1.7]]))


def lap(n: int = 80) -> Estimate:
    s = np.linspace(0, 1, n)
    x = np.interp(s, [0, 0.25, 0.5, 0.75, 1], [0, 0.7, 0.7, 0, 0])
    y = np.interp(s, [0, 0.25, 0.5, 0.75, 1], [0, 0, 1.6, 1.6, 0])
    th = np.arctan2(np.gradient(y), np.gradient(x))
    p = np.column_stack([x, y, th])
    t = np.arange(n, dtype=np.int64) * 500_000_000
    return Estimate(
        t, p + 0.02, p + 0.01, p, np.zeros((n, 3, 3)), loops=[Loop(0, n - 1, 0.01, (0, 0, 0.262))]
    )


def png_size(path: Path) -> tuple[int, int]:
    with path.open("rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = struct.unpack(">II", head[16:24])
    return int(w), int(h)


def test_report_png_has_fixed_size(tmp_path: Path) -> None:
    e = lap()
    rng = np.random.default_rng(0)
    dots = {
        s: SHAPE.corners[rng.integers(0, 4, 200)] + rng.normal(0, 0.01, (200, 2))
        for s in ("measured", "ekf", "optimized")
    }
    out = render_report(
        tmp_path / "report.png",
        e,
        dots_by_stage=dots,
        shapes_by_stage={"measured": "no outline", "ekf": SHAPE, "optimized": SHAPE},
        truth_corners=SHAPE.corners,
        truth_poses=(e.stamps_ns, e.optimized),
    )
    assert out.is_file()
    assert png_size(out) == REPORT_SIZE_PX == (1600, 1000)


def test_size_does_not_depend_on_content(tmp_path: Path) -> None:
    e = lap(5)
    e.optimized = e.optimized * 100.0  # a very different extent and labels
    out = render_report(tmp_path / "r.png", e)
    assert png_size(out) == REPORT_SIZE_PX


def test_figure_has_seven_panels_with_all_stages() -> None:
    fig = build_report(lap(), shapes_by_stage={"optimized": SHAPE})
    axes = fig.get_axes()
    assert len(axes) == 7
    assert axes[0].get_title().startswith("(a) measurement")
    assert "900.0 × 1800.0 mm" in axes[2].get_title()
    assert axes[3].get_title().startswith("(d) distance to the optimised window")
    labels = [ln.get_label() for ln in axes[4].get_lines()]
    assert labels == ["measured", "ekf", "optimized"]
    # θ is unwrapped: a full counter-clockwise lap ends near +2π above its start, not back at 0
    theta = axes[6].get_lines()[2].get_ydata()
    assert np.max(np.abs(np.diff(theta))) < np.pi


def _frame_dots(n: int = 2000) -> np.ndarray:
    """Dots along SHAPE's outline, 1 mm outside it."""
    from wsr_gtsam.core.metrics import outline_residuals

    c = np.asarray(SHAPE.corners)  # counter-clockwise: the outward normal is (dy, -dx)
    parts = []
    for i in range(4):
        a, b = c[i], c[(i + 1) % 4]
        normal = np.array([b[1] - a[1], a[0] - b[0]]) / np.linalg.norm(b - a)
        t = np.linspace(0.05, 0.95, n // 4)[:, None]
        parts.append(a + t * (b - a) + 0.001 * normal)
    out = np.concatenate(parts)
    _, d = outline_residuals(out, c)
    assert np.all(d > 0)
    return out


def test_stray_dots_do_not_set_the_extent() -> None:
    dots = _frame_dots()
    stray = np.array([[3.0, 3.0], [-3.0, -2.5], [2.9, -3.1]])
    fig = build_report(
        lap(),
        dots_by_stage={s: np.vstack([dots, stray]) for s in ("measured", "ekf", "optimized")},
        shapes_by_stage={"optimized": SHAPE},
    )
    for ax in fig.get_axes()[:3]:
        lo, hi = ax.get_xlim()
        assert -0.4 < lo < -0.1 and 0.8 < hi < 1.1, (lo, hi)
        lo, hi = ax.get_ylim()
        assert -0.4 < lo < -0.1 and 1.7 < hi < 2.0, (lo, hi)


def test_residual_panel_is_in_millimetres_and_loops_have_a_legend_entry() -> None:
    fig = build_report(
        lap(), dots_by_stage={"optimized": _frame_dots()}, shapes_by_stage={"optimized": SHAPE}
    )
    residuals = fig.get_axes()[3]
    assert residuals.get_ylabel() == "distance (mm)"
    offsets = residuals.collections[0].get_offsets()
    assert np.allclose(offsets[:, 1], 1.0, atol=1e-6)  # every dot 1 mm outside
    assert 5.0 <= residuals.get_ylim()[1] < 20.0  # a millimetre scale, not metres
    legend = [t.get_text() for t in fig.get_axes()[2].get_legend().get_texts()]
    assert "loops (1)" in legend


def test_a_failure_reason_is_wrapped_between_words() -> None:
    reason = (
        "no outline: the dots of the left side cover only 12 % of its length and the "
        "corner at the top right has no support from either edge within 0.05 m"
    )
    title = build_report(lap(), shapes_by_stage={"ekf": reason}).get_axes()[1].get_title()
    shown = title.split("\n")[1:]
    words = set(reason.split()) | {"…"}
    for line in shown:
        assert len(line) <= REASON_WIDTH
        assert set(line.split()) <= words, line  # no word cut in two
    assert " ".join(shown).replace(" …", "") in reason


def test_outline_residuals_position_and_sign() -> None:
    from wsr_gtsam.core.metrics import outline_residuals

    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    s, d = outline_residuals([[0.25, -0.002], [1.003, 0.5], [0.5, 0.99]], square)
    np.testing.assert_allclose(s, [0.25, 1.5, 2.5])
    np.testing.assert_allclose(d, [0.002, 0.003, -0.01])


def test_bad_input_is_a_clear_error(tmp_path: Path) -> None:
    e = lap()
    e.ekf = e.ekf[:-1]
    with pytest.raises(ResultError, match=r"ekf poses must be \(80, 3\)"):
        render_report(tmp_path / "x.png", e)
    with pytest.raises(ResultError, match="window corners"):
        build_report(lap(), truth_corners=[[0, 0], [1, 1]])
    with pytest.raises(ResultError, match="cannot write"):
        render_report(tmp_path / "no" / "such" / "dir" / "r.png", lap())
