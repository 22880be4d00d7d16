"""End-to-end: the ``wsr`` command on the bundled recording and on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from wsr_gtsam.cli import app
from wsr_gtsam.io.results import read_tum, validate_window
from wsr_gtsam.viz.report import REPORT_SIZE_PX

ROOT = Path(__file__).resolve().parents[1]
PAPER_LOG = ROOT / "recordings" / "paper_900x1800.mcap"
RESULT_FILES = (
    "window.json",
    "measured.tum",
    "ekf.tum",
    "optimized.tum",
    "frame_dots.csv",
    "config.toml",
    "report.png",
)
runner = CliRunner()


@pytest.fixture(scope="module", params=["paper", "default"])
def optimized(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp(f"result-{request.param}")
    rrd = out / "view.rrd"
    res = runner.invoke(
        app,
        [
            "optimize",
            str(PAPER_LOG),
            "--preset",
            request.param,
            "--out",
            str(out),
            "--rrd",
            str(rrd),
        ],
    )
    return request.param, out, rrd, res


def test_optimize_writes_every_file(optimized) -> None:
    _, out, rrd, res = optimized
    assert res.exit_code == 0, res.output
    for name in RESULT_FILES:
        assert (out / name).is_file(), name
    assert rrd.is_file()
    assert "loops" in res.output and "keyframes" in res.output


def test_window_json_validates_and_has_truth_error(optimized) -> None:
    _, out, _, _ = optimized
    doc = json.loads((out / "window.json").read_text())
    validate_window(doc)
    assert doc["shape"]["kind"] == "rectangle"
    assert set(doc["truth_error"]) == {"measured", "ekf", "optimized"}
    sides = np.array(doc["shape"]["sides_m"])
    assert sides[0] <= sides[1]
    np.testing.assert_allclose(sides, [0.9, 1.8], atol=0.03)


def test_calibration_is_reported_by_the_frame_aware_preset(optimized) -> None:
    preset, out, _, res = optimized
    doc = json.loads((out / "window.json").read_text())
    if preset == "paper":
        assert "calibration" not in doc  # the paper estimates no calibration
        return
    from wsr_gtsam.sim.presets import NOISE_PRESETS

    cal = doc["calibration"]
    assert "calibration: distance" in res.output
    # the simulated wheels over-count turns by ≈ 1.4 % and the gyro's z bias is known
    assert 0.97 < cal["turn_scale"]["value"] < 1.0
    true_bias = NOISE_PRESETS["paper"].gyro_bias_radps[2]
    biases = [b["value"] for b in cal["gyro_bias_radps"]]
    assert len(biases) > 1
    assert abs(float(np.median(biases)) - true_bias) < 5e-4


def test_tum_files_parse_and_align(optimized) -> None:
    _, out, _, _ = optimized
    trajectories = {s: read_tum(out / f"{s}.tum") for s in ("measured", "ekf", "optimized")}
    stamps = [t[0] for t in trajectories.values()]
    assert len(stamps[0]) > 100
    for s in stamps[1:]:
        np.testing.assert_array_equal(s, stamps[0])


def test_report_png_has_fixed_size(optimized) -> None:
    _, out, _, _ = optimized
    with Image.open(out / "report.png") as im:
        assert im.size == REPORT_SIZE_PX


def test_rrd_holds_the_entity_paths(optimized) -> None:
    _, _, rrd, _ = optimized
    from rerun.chunk import RrdReader

    paths = {str(c.entity_path) for c in RrdReader(rrd).stream()}
    for expected in (
        "/world/trajectory/optimized",
        "/world/dots/optimized",
        "/world/window/optimized",
    ):
        assert any(p.startswith(expected) for p in paths), (expected, sorted(paths)[:20])


def test_config_in_force_is_written(optimized) -> None:
    preset, out, _, _ = optimized
    from wsr_gtsam.config import load_config
    from wsr_gtsam.config import preset as make_preset

    assert load_config(out / "config.toml") == make_preset(preset)


@pytest.mark.parametrize(
    ("content", "needle"),
    [(b"", "empty"), (b"not an mcap file at all" * 10, "MCAP")],
)
def test_bad_log_gives_exit_1_and_one_line(tmp_path: Path, content: bytes, needle: str) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    res = runner.invoke(app, ["optimize", str(bad), "--out", str(tmp_path / "out")])
    assert res.exit_code == 1
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1, res.output
    assert "bad.mcap" in lines[0]
    assert "Traceback" not in res.output
    assert not (tmp_path / "out").exists()


def test_missing_file_and_bad_preset(tmp_path: Path) -> None:
    res = runner.invoke(app, ["optimize", str(tmp_path / "nope.mcap")])
    assert res.exit_code == 1 and "nope.mcap" in res.output
    res = runner.invoke(app, ["optimize", str(PAPER_LOG), "--preset", "fast"])
    assert res.exit_code == 1 and "preset" in res.output


def test_usage_error_is_exit_2() -> None:
    res = runner.invoke(app, ["optimize"])
    assert res.exit_code == 2
    res = runner.invoke(app, ["optimize", str(PAPER_LOG), "--bogus"])
    assert res.exit_code == 2


def test_bad_topic_remap(tmp_path: Path) -> None:
    res = runner.invoke(app, ["optimize", str(PAPER_LOG), "--topic", "odometry"])
    assert res.exit_code == 1 and "NAME=TOPIC" in res.output


def test_view_result_folder_saves_rrd(optimized, tmp_path: Path) -> None:
    _, out, _, res = optimized
    assert res.exit_code == 0
    rrd = tmp_path / "folder.rrd"
    res = runner.invoke(app, ["view", str(out), "--rrd", str(rrd)])
    assert res.exit_code == 0, res.output
    from rerun.chunk import RrdReader

    paths = {str(c.entity_path) for c in RrdReader(rrd).stream()}
    assert any(p.startswith("/world/dots/optimized") for p in paths)
    assert any(p.startswith("/world/window/optimized") for p in paths)


def test_view_rejects_a_folder_without_result(tmp_path: Path) -> None:
    res = runner.invoke(app, ["view", str(tmp_path), "--rrd", str(tmp_path / "x.rrd")])
    assert res.exit_code == 1
    assert str(tmp_path) in res.output


def test_live_replay_writes_the_result_folder_and_latency(tmp_path: Path) -> None:
    log = ROOT / "recordings" / "facade_1200x2000_1lap.mcap"
    out = tmp_path / "live"
    res = runner.invoke(
        app,
        ["live", "--replay", str(log), "--rate", "max", "--preset", "paper", "--out", str(out)],
    )
    assert res.exit_code == 0, res.output
    for name in RESULT_FILES:
        assert (out / name).is_file(), name
    stats = json.loads((out / "live_stats.json").read_text())
    assert stats["latency"]["keyframe"]["n"] > 10
    assert stats["latency"]["keyframe"]["median_ms"] > 0
    assert "keyframe update" in res.output


def test_live_needs_a_source() -> None:
    res = runner.invoke(app, ["live"])
    assert res.exit_code == 2
    res = runner.invoke(app, ["live", "--replay", str(PAPER_LOG), "--rate", "fast"])
    assert res.exit_code == 2


def test_the_summary_gives_the_heading_and_its_sigma_where_known(optimized) -> None:
    preset, out, _, res = optimized
    doc = json.loads((out / "window.json").read_text())
    line = next(x for x in res.output.splitlines() if x.startswith("heading of the longest side"))
    heading_deg = float(line.split(":")[1].split("°")[0])
    assert heading_deg == pytest.approx(np.degrees(doc["shape"]["heading_rad"]), abs=0.01)
    if preset == "paper":  # the fit of the dots reports no heading σ
        assert "mrad" not in line and doc["shape"]["heading_std_rad"] is None
    else:  # the window graph's marginal of the window's heading
        assert 0 < doc["shape"]["heading_std_rad"] < 0.01 and "mrad" in line
