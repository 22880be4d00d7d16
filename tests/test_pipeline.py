"""The batch pipeline: records → estimator → window graph → stages → result folder and sink."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from wsr_gtsam.config import TopicsConfig, default_config, paper_config
from wsr_gtsam.errors import ConfigError
from wsr_gtsam.io.log import LogReader
from wsr_gtsam.pipeline import (
    RunResult,
    log_run_result,
    mount_from,
    optimize_log,
    remap_topics,
    run_records,
    solve_stages,
)
from wsr_gtsam.records import Mount, Scan

RECORDING = Path(__file__).resolve().parent.parent / "recordings" / "facade_1200x2000_1lap.mcap"


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[RunResult, Path, list[float]]:
    out = tmp_path_factory.mktemp("facade")
    seen: list[float] = []
    result = optimize_log(
        RECORDING, default_config(), out_dir=out, report=False, progress=seen.append
    )
    return result, out, seen


def test_a_recording_goes_through_every_stage_into_the_result_folder(
    run: tuple[RunResult, Path, list[float]],
) -> None:
    result, out, progress = run
    est = result.estimate
    assert set(result.stages) == {"measured", "ekf", "optimized"}
    assert all(s.shape is not None for s in result.stages.values())
    wg = result.window_graph
    assert wg is not None  # the default preset solves the window graph
    # the optimised stage is the window graph's: its poses and its window
    np.testing.assert_array_equal(est.optimized, wg.poses)
    assert result.stages["optimized"].shape is wg.shape
    assert est.stats["window_kind"] == wg.shape.kind and est.stats["window_iterations"] > 0
    assert set(result.timings_s) >= {"index", "read_and_estimate", "solve", "window_graph", "shape"}
    assert result.log_summary is not None and result.extraction is not None
    assert result.extraction.n_scans_with_face > 0
    cal = result.calibration()
    assert cal is not None and cal.gyro_scale is not None
    assert 0.9 < cal.distance_scale < 1.1
    assert result.truth_error is not None and "optimized" in result.truth_error
    window = json.loads((out / "window.json").read_text())
    assert window["shape"]["kind"] == wg.shape.kind
    assert result.paths is not None and (out / "config.toml").exists()
    assert progress[-1] == 1.0 and all(0.0 <= p <= 1.0 for p in progress)


class FakeSink:
    def __init__(self) -> None:
        self.calls: list[tuple[Any, dict[str, Any]]] = []

    def log_result(self, estimate: Any, **kw: Any) -> None:
        self.calls.append((estimate, kw))


def test_the_sink_gets_the_whole_result(run: tuple[RunResult, Path, list[float]]) -> None:
    result, _, _ = run
    sink = FakeSink()
    log_run_result(sink, result)
    [(estimate, kw)] = sink.calls
    assert estimate is result.estimate
    assert set(kw["dots_by_stage"]) == {"measured", "ekf", "optimized"}
    assert kw["shapes_by_stage"]["optimized"] is result.stages["optimized"].shape
    assert kw["truth_corners"] is not None and kw["truth_poses"] is result.truth_poses


def test_without_frame_dots_the_stages_say_why() -> None:
    cfg = paper_config()
    with LogReader(RECORDING, cfg.topics) as reader:
        mount, source = mount_from(cfg, reader.mount)
        records = [r for r in reader.records() if not isinstance(r, Scan)]
    assert source == "tf_static"
    est, tracker, _ = run_records(records, cfg, mount)
    estimate, stages, window_graph, _ = solve_stages(est, tracker, cfg)
    assert window_graph is None and estimate.n_keyframes > 2
    assert all(
        s.shape is None and s.problem and "no frame dots" in s.problem for s in stages.values()
    )


def test_mount_and_topic_remaps() -> None:
    cfg = paper_config()
    logged = Mount((0.1, 0.0, 0.2), (0.5, 0.5, 0.5, 0.5))
    assert mount_from(cfg, logged) == (logged, "tf_static")
    mount, source = mount_from(cfg, None)
    assert source == "config" and tuple(mount.translation) == cfg.scan.mount_xyz
    topics = remap_topics(TopicsConfig(), ["odom=/wheel/odom", "imu=imu/data"])
    assert topics.odom == "/wheel/odom" and topics.imu == "/imu/data" and topics.scan == "/scan"
    with pytest.raises(ConfigError, match="expected NAME=TOPIC"):
        remap_topics(TopicsConfig(), ["odom"])
    with pytest.raises(ConfigError, match="unknown name 'wheels'"):
        remap_topics(TopicsConfig(), ["wheels=/x"])
