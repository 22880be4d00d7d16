"""End-to-end: the ``wsr`` command on the bundled recording and on bad input."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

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
    assert res.exit_code == 2 and "preset" in res.output


def test_usage_error_is_exit_2() -> None:
    res = runner.invoke(app, ["optimize"])
    assert res.exit_code == 2
    res = runner.invoke(app, ["optimize", str(PAPER_LOG), "--bogus"])
    assert res.exit_code == 2


def test_bad_topic_remap(tmp_path: Path) -> None:
    res = runner.invoke(app, ["optimize", str(PAPER_LOG), "--topic", "odometry"])
    assert res.exit_code == 2 and "NAME=TOPIC" in res.output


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


# ------------------------------------------------------------------ what a new user trips on


def one_line_error(res: Any) -> str:
    """The single non-empty line of a failed command (and no traceback)."""
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1, res.output
    assert "Traceback" not in res.output
    return lines[0]


def no_work(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make any attempt to read a log or simulate fail the test."""

    def fail(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("the work started before the arguments were checked")

    monkeypatch.setattr("wsr_gtsam.pipeline.optimize_log", fail)
    monkeypatch.setattr("wsr_gtsam.sim.simulate.simulate", fail)


def test_view_without_a_display_says_so_in_one_line_before_any_work(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("wsr_gtsam.viz.rerun_sink._port_open", lambda port, host="": False)
    no_work(monkeypatch)
    res = runner.invoke(app, ["view", str(PAPER_LOG)])
    assert res.exit_code == 1
    line = one_line_error(res)
    assert "no display" in line and "--rrd FILE" in line and "--serve" in line
    res = runner.invoke(app, ["view", str(PAPER_LOG), "--rrd", "x.rrd", "--serve"])
    assert res.exit_code == 2


def test_view_serve_prints_the_url_and_serves_until_interrupted(
    optimized, monkeypatch: pytest.MonkeyPatch
) -> None:
    import socket

    preset, out, _, _ = optimized
    if preset != "default":
        pytest.skip("one result folder is enough")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr("wsr_gtsam.viz.view.VIEWER_PORT", port)
    seen: list[bool] = []

    def user_is_done(seconds: float) -> None:
        from wsr_gtsam.viz.rerun_sink import _port_open

        seen.append(_port_open(port))
        raise KeyboardInterrupt

    monkeypatch.setattr("wsr_gtsam.cli._idle", user_is_done)
    res = runner.invoke(app, ["view", str(out), "--serve"])
    assert res.exit_code == 0, res.output
    assert f"serving on rerun+http://127.0.0.1:{port}/proxy" in res.output
    assert seen == [True]  # served while the command waited


def test_the_solver_says_what_it_applies_to(optimized) -> None:
    preset, _, _, res = optimized
    line = next(x for x in res.output.splitlines() if x.startswith("solver "))
    if preset == "default":
        assert line == "solver lm: the pose adjustment; the window graph after it is solved by LM"
    else:
        assert line == "solver lm: the pose adjustment"
    assert "window graph" in " ".join(runner.invoke(app, ["optimize", "--help"]).output.split())


def test_a_preset_flag_conflicting_with_the_file_is_a_usage_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from wsr_gtsam.cli import _config

    cfg = tmp_path / "config.toml"
    cfg.write_text('preset = "default"\n[adjust]\nsolver = "isam2"\n')
    no_work(monkeypatch)
    res = runner.invoke(
        app, ["optimize", str(PAPER_LOG), "--preset", "paper", "--config", str(cfg)]
    )
    assert res.exit_code == 2
    text = " ".join(res.output.split())
    assert "--preset paper conflicts with preset = 'default'" in text and "config.toml" in text
    # without the flag the file's preset is the base; with an agreeing flag too
    assert _config(None, cfg).preset == "default" and _config(None, cfg).adjust.solver == "isam2"
    assert _config("default", cfg).window.enabled
    cfg.write_text('preset = "paper"\n')
    assert _config(None, cfg).preset == "paper"


@pytest.mark.parametrize(
    ("args", "missing", "hint"),
    [
        (["optimize", str(PAPER_LOG), "--topic", "odom=/wheel/odom"], "/wheel/odom", "odom=/odom"),
        (
            ["optimize", str(PAPER_LOG), "--topic", "scan=/rplidar/scan"],
            "/rplidar/scan",
            "scan=/scan",
        ),
        (
            ["live", "--replay", str(PAPER_LOG), "--topic", "odom=/wheel/odom"],
            "/wheel/odom",
            "odom=/odom",
        ),
    ],
)
def test_a_missing_topic_names_the_file_and_suggests_the_remap(
    args: list[str], missing: str, hint: str, tmp_path: Path
) -> None:
    res = runner.invoke(app, [*args, "--out", str(tmp_path / "out")])
    assert res.exit_code == 1, res.output
    line = one_line_error(res)
    assert "paper_900x1800.mcap" in line and f"no messages on {missing}" in line
    assert f"remap with --topic {hint}" in line


@pytest.mark.parametrize(
    "args",
    [
        ["optimize", str(PAPER_LOG), "--solver", "nonsense"],
        ["optimize", str(PAPER_LOG), "--preset", "nonsense"],
        ["optimize", str(PAPER_LOG), "--topic", "odm=/wheel/odom"],
        ["optimize", str(PAPER_LOG), "--topic", "odom"],
        ["simulate", "x.mcap", "--noise", "extreme"],
        ["simulate", "x.mcap", "--window", "1.2by1.5"],
        ["simulate", "x.mcap", "--window", "1x2", "--polygon", "0,0;1,0;1,1"],
        ["simulate", "x.mcap", "--direction", "up"],
        ["simulate", "x.mcap", "--laps", "0"],
        ["view", str(PAPER_LOG), "--preset", "nonsense"],
        ["live"],
        ["live", "--replay", str(PAPER_LOG), "--rate", "fast"],
        ["live", "--replay", str(PAPER_LOG), "--rate", "-1"],
        ["live", "--replay", str(PAPER_LOG), "--topic", "odm=/x"],
        ["live", "--replay", str(PAPER_LOG), "--preset", "nonsense"],
        ["live", "--lidar", "/dev/null"],
        ["record", "x.mcap"],
        ["record", "x.mcap", "--lidar", "/dev/null", "--teleop"],
        ["--debug", "true"],
    ],
)
def test_every_bad_argument_is_a_usage_error(
    args: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    no_work(monkeypatch)
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output


def test_output_paths_are_checked_before_the_work(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    no_work(monkeypatch)
    a_file = tmp_path / "taken"
    a_file.write_text("")
    res = runner.invoke(app, ["optimize", str(PAPER_LOG), "--out", str(a_file)])
    assert res.exit_code == 1 and "exists and is not a folder" in one_line_error(res)
    res = runner.invoke(app, ["optimize", str(PAPER_LOG), "--out", str(a_file / "below")])
    assert res.exit_code == 1 and "is a file" in one_line_error(res)
    res = runner.invoke(app, ["simulate", str(tmp_path / "missing" / "x.mcap")])
    assert res.exit_code == 1 and "does not exist" in one_line_error(res)
    res = runner.invoke(app, ["simulate", str(tmp_path)])
    assert res.exit_code == 1 and "is a folder" in one_line_error(res)
    res = runner.invoke(
        app, ["live", "--replay", str(PAPER_LOG), "--record", str(tmp_path / "no" / "x.mcap")]
    )
    assert res.exit_code == 1 and "does not exist" in one_line_error(res)


def test_flags_are_flags_and_there_is_a_version() -> None:
    from wsr_gtsam import __version__

    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"wsr-gtsam {__version__}"
    help_text = runner.invoke(app, ["--help"]).output
    for flag in ("--debug", "-v, --verbose", "-q, --quiet"):
        line = next(ln for ln in help_text.splitlines() if ln.strip().startswith(flag))
        assert "<" not in line, line  # no "<bool>" / "<int>": it takes no value


def test_loops_are_verified_by_the_frame_in_default_only(optimized) -> None:
    preset, out, _, res = optimized
    loops = json.loads((out / "window.json").read_text())["loops"]
    assert loops
    if preset == "default":
        assert all(lp["verified"] for lp in loops)
        assert f"({len(loops)} verified)" in res.output
    else:  # the paper's method has nothing to verify them with
        assert not any(lp["verified"] for lp in loops)


def test_the_summary_fits_80_columns_between_items_and_is_quiet_off_a_terminal(
    optimized,
) -> None:
    _, _, _, res = optimized
    lines = res.output.splitlines()
    start = next(i for i, x in enumerate(lines) if x.startswith("corners"))
    for line in lines[start : start + 3]:
        if line.startswith(("corners", "  (")):
            assert len(line) <= 80
            assert line.count("(") == line.count(")"), line  # no tuple cut in two
    assert "optimizing" not in res.output  # no progress bar when stderr is not a terminal
    for line in lines:
        if line.startswith(("calibration", "timings", "keyframes")) or line.startswith("  "):
            assert len(line) <= 80, line


def test_progress_names_the_stages_on_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    import io

    from rich.console import Console

    import wsr_gtsam.cli as cli

    buf = io.StringIO()
    term = Console(file=buf, force_terminal=True, width=100)
    monkeypatch.setattr(cli, "_err", lambda: term)
    with cli._Steps("optimizing x.mcap") as steps:
        steps(0.5)
        steps.stage("window graph")
        steps.bar.refresh()
    assert "optimizing x.mcap: window graph" in buf.getvalue()


def test_a_failure_reason_is_shown_once(capsys: pytest.CaptureFixture[str]) -> None:
    from tests.fakes import make_shape
    from wsr_gtsam.cli import _print_summary
    from wsr_gtsam.config import paper_config
    from wsr_gtsam.core.estimate import Estimate
    from wsr_gtsam.pipeline import RunResult, StageResult
    from wsr_gtsam.records import Mount

    n = 3
    reason = "no outline: a frame seen on the left side only, " * 3
    est = Estimate(
        np.arange(n, dtype=np.int64), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)),
        np.zeros((n, 3, 3)),
    )  # fmt: skip
    result = RunResult(
        "x.mcap", paper_config(), est,
        {"measured": StageResult("measured", None, None, reason),
         "ekf": StageResult("ekf", None, make_shape()),
         "optimized": StageResult("optimized", None, make_shape())},
        Mount((0, 0, 0), (0, 0, 0, 1)), "config",
    )  # fmt: skip
    _print_summary(result)
    printed = capsys.readouterr()
    assert (printed.out + printed.err).count(reason.strip()) == 1
    assert f"measured: no window: {reason.strip()}" in " ".join(printed.out.split())


def test_at_max_rate_the_summary_says_how_refreshes_pace() -> None:
    from types import SimpleNamespace

    from wsr_gtsam.cli import _pacing_note

    run = SimpleNamespace(window_refreshes=5, data_span_s=180.0, wall_s=11.0)
    note = _pacing_note(run, None)
    assert note is not None and "pace with real time" in note and "5 over 180 s" in note
    assert _pacing_note(run, 1.0) is None


def test_a_log_without_imu_is_said_once(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    log = ROOT / "recordings" / "facade_1200x2000_1lap.mcap"
    args = ["optimize", str(log), "--topic", "imu=/no_imu", "--no-report", "--out", str(tmp_path)]
    with caplog.at_level("WARNING"):
        res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert res.output.count("no messages on /no_imu") == 1
    assert "no gyro sample within" not in res.output + caplog.text


def test_polygon_stages_start_at_the_same_edge() -> None:
    from tests.fakes import make_shape
    from wsr_gtsam.pipeline import StageResult, same_start

    c = np.array([[0.0, 0.0], [1.0, 0.0], [1.4, 0.8], [0.5, 1.5], [-0.3, 0.8]])
    stages = {
        "measured": StageResult(
            "measured", None, make_shape(np.roll(c, -2, axis=0) + 0.01, "polygon")
        ),
        "ekf": StageResult("ekf", None, make_shape(np.roll(c, -4, axis=0), "polygon")),
        "optimized": StageResult("optimized", None, make_shape(c, "polygon")),
    }
    same_start(stages)
    for st in stages.values():
        assert st.shape is not None
        np.testing.assert_allclose(st.shape.corners, c, atol=0.011)
        # the per-edge values moved with their edges
        np.testing.assert_allclose(
            st.shape.sides_m, np.linalg.norm(np.roll(c, -1, 0) - c, axis=1), atol=0.03
        )
