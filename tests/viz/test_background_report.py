"""report.png drawn by the report process: the same image as drawn here, and the
fall-backs (a process that cannot answer, a write that fails) leave no stray files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.viz.test_report import SHAPE, lap
from wsr_gtsam.viz.background import ReportProcess
from wsr_gtsam.viz.report import render_report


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
