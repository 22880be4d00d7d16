"""report.png drawn by the report process: the same image as drawn here, and the
fall-backs (a process that cannot answer, a write that fails) leave no stray files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.viz.test_report import SHAPE, lap
from wsr_gtsam.viz.background import ReportProcess
from wsr_gtsam.viz.report import ReportDraft, render_report


def _args() -> dict[str, object]:
    e = lap()
    rng = np.random.default_rng(1)
    dots = {
        s: SHAPE.corners[rng.integers(0, 4, 300)] + rng.normal(0, 0.01, (300, 2))
        for s in ("measured", "ekf", "optimized")
    }
    return {
        "estimate": e,
        "dots_by_stage": dots,
        "shapes_by_stage": {"measured": "no outline", "ekf": SHAPE, "optimized": SHAPE},
        "truth_corners": SHAPE.corners,
        "truth_poses": (e.stamps_ns, e.optimized),
        "title": "background",
    }


def _pixels(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGBA"))


def test_the_report_process_draws_the_same_image(tmp_path: Path) -> None:
    args = _args()
    here = render_report(tmp_path / "here.png", **args)  # type: ignore[arg-type]
    with ReportProcess() as rp:
        a = dict(args)
        pending = rp.start(a.pop("estimate"), **a)  # type: ignore[arg-type]
        there = pending.finish(tmp_path / "there.png")
    assert there.is_file()
    assert np.array_equal(_pixels(here), _pixels(there))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["here.png", "there.png"]


def test_a_draft_drawn_in_two_steps_is_the_same_image(tmp_path: Path) -> None:
    args = _args()
    here = render_report(tmp_path / "here.png", **args)  # type: ignore[arg-type]
    a = dict(args)
    shapes = a.pop("shapes_by_stage")
    draft = ReportDraft(**a)  # type: ignore[arg-type]
    two = draft.finish(tmp_path / "two.png", shapes)  # type: ignore[arg-type]
    assert here.read_bytes() == two.read_bytes()


def test_a_report_begun_early_in_the_process_is_the_same_image(tmp_path: Path) -> None:
    args = _args()
    here = render_report(tmp_path / "here.png", **args)  # type: ignore[arg-type]
    with ReportProcess() as rp:
        a = dict(args)
        e = a.pop("estimate")
        early = {k: a[k] for k in ("dots_by_stage", "truth_corners", "truth_poses", "title")}
        rp.begin(e, **early)  # type: ignore[arg-type]
        pending = rp.start(e, **a)  # type: ignore[arg-type]
        there = pending.finish(tmp_path / "there.png")
    assert np.array_equal(_pixels(here), _pixels(there))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["here.png", "there.png"]


def test_a_process_dead_after_begin_draws_here(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    args = _args()
    rp = _dead()
    a = dict(args)
    e = a.pop("estimate")
    rp.begin(e, dots_by_stage=a["dots_by_stage"], title="background")  # type: ignore[arg-type]
    out = rp.start(e, **a).finish(tmp_path / "report.png")  # type: ignore[arg-type]
    assert out.is_file() and "drawing the report here" in caplog.text
    assert np.array_equal(_pixels(out), _pixels(render_report(tmp_path / "r.png", **args)))  # type: ignore[arg-type]


def test_the_residual_panel_drawn_early_is_the_same_image(tmp_path: Path) -> None:
    args = _args()
    here = render_report(tmp_path / "here.png", **args)  # type: ignore[arg-type]
    a = dict(args)
    shapes = a.pop("shapes_by_stage")
    draft = ReportDraft(**a, optimized_shape=SHAPE, early_residual=True)  # type: ignore[arg-type]
    two = draft.finish(tmp_path / "two.png", shapes)  # type: ignore[arg-type]
    assert here.read_bytes() == two.read_bytes()


def test_an_optimised_window_changed_after_begin_is_drawn_here(tmp_path: Path) -> None:
    import dataclasses

    args = _args()
    moved = dataclasses.replace(SHAPE, corners=np.asarray(SHAPE.corners) + 0.01)
    with ReportProcess() as rp:
        a = dict(args)
        e = a.pop("estimate")
        early = {k: a[k] for k in ("dots_by_stage", "truth_corners", "truth_poses", "title")}
        rp.begin(e, **early, optimized_shape=moved, optimized_known=True)  # type: ignore[arg-type]
        pending = rp.start(e, **a)  # type: ignore[arg-type]
        assert pending._proc is None  # the process drew the old window: not asked
        there = pending.finish(tmp_path / "there.png")
    here = render_report(tmp_path / "here.png", **args)  # type: ignore[arg-type]
    assert np.array_equal(_pixels(here), _pixels(there))


def _dead() -> ReportProcess:
    rp = ReportProcess()
    assert rp._proc is not None
    rp._proc.kill()  # the process dies before it is asked
    rp._proc.wait()
    return rp


def test_without_an_answer_the_report_is_drawn_here(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    args = _args()
    rp = _dead()
    a = dict(args)
    pending = rp.start(a.pop("estimate"), **a)  # type: ignore[arg-type]
    folder = pending._folder
    out = pending.finish(tmp_path / "report.png")
    assert out.is_file() and not folder.exists()
    assert "drawing the report here" in caplog.text


def test_a_discarded_report_leaves_nothing(tmp_path: Path) -> None:
    args = _args()
    with _dead() as rp:
        a = dict(args)
        pending = rp.start(a.pop("estimate"), **a)  # type: ignore[arg-type]
        folder = pending._folder
        pending.discard()
    assert not folder.exists() and not list(tmp_path.iterdir())


def test_many_dots_and_poses_are_subsampled_before_the_pipe(tmp_path: Path) -> None:
    """The process is sent only what is drawn, and draws the image drawn here from all."""
    from wsr_gtsam.viz.subsample import MAX_PLOTTED_DOTS, MAX_PLOTTED_TRUTH, plotted

    args = _args()
    rng = np.random.default_rng(2)
    n = 3 * MAX_PLOTTED_DOTS + 7
    args["dots_by_stage"] = {
        s: SHAPE.corners[rng.integers(0, 4, n)] + rng.normal(0, 0.01, (n, 2))
        for s in ("measured", "ekf", "optimized")
    }
    e = args["estimate"]
    m = 2 * MAX_PLOTTED_TRUTH + 3
    ts = np.linspace(e.stamps_ns[0], e.stamps_ns[-1], m).astype(np.int64)  # type: ignore[attr-defined]
    tp = np.column_stack([np.sin(np.arange(m) / 500), np.cos(np.arange(m) / 700), np.zeros(m)])
    args["truth_poses"] = (ts, tp)
    dots, truth = plotted(args["dots_by_stage"], (ts, tp))  # type: ignore[arg-type]
    assert truth is not None
    assert all(len(v) <= MAX_PLOTTED_DOTS for v in dots.values())
    assert len(truth[0]) <= MAX_PLOTTED_TRUTH
    assert truth[0][0] == ts[0] and truth[0][-1] == ts[-1]
    again, truth2 = plotted(dots, truth)
    assert truth2 is not None
    assert all(np.array_equal(again[k], dots[k]) for k in dots)  # a second pass keeps all
    assert np.array_equal(truth2[1], truth[1])
    here = render_report(tmp_path / "here.png", **args)  # type: ignore[arg-type]
    with ReportProcess() as rp:
        a = dict(args)
        there = rp.start(a.pop("estimate"), **a).finish(tmp_path / "there.png")  # type: ignore[arg-type]
    assert np.array_equal(_pixels(here), _pixels(there))
