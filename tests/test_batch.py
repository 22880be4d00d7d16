"""``wsr batch``: many logs on a process pool or Ray, resumable, with a summary.

The logs are tiny simulated drives (one lap of a 0.6–0.7 m window, coarse
scans), written once per session, plus one log that is not MCAP and one whose
scans never see the frame.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from wsr_gtsam.batch import MARKER, TMP_PREFIX, BatchProgress, LogRecord, find_logs, run_batch
from wsr_gtsam.cli import app
from wsr_gtsam.config import preset
from wsr_gtsam.records import Scan
from wsr_gtsam.sim.simulate import SimConfig, simulate, write_simulation

runner = CliRunner()
GOOD = {
    "floor1/pane_a": ((0.6, 0.7), "ccw", 1),
    "floor1/pane_b": ((0.7, 0.6), "cw", 2),
    "floor2/pane_c": ((0.65, 0.8), "ccw", 3),
    "floor2/pane_d": ((0.6, 0.75), "cw", 4),
}
BAD = {"floor2/corrupt": "MCAP", "floor1/frameless": "no frame dots"}


def _rect(w: float, h: float) -> tuple[tuple[float, float], ...]:
    return ((0.0, 0.0), (w, 0.0), (w, h), (0.0, h))


def _tiny(size: tuple[float, float], direction: Any, seed: int) -> Any:
    cfg = SimConfig(
        corners=_rect(*size), laps=1, direction=direction, scan_resolution_deg=1.0, scan_hz=5.0
    )
    return simulate(cfg, seed=seed)


@pytest.fixture(scope="session")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("batch_logs")
    for name, (size, direction, seed) in GOOD.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        write_simulation(_tiny(size, direction, seed), root / f"{name}.mcap")
    (root / "floor2/corrupt.mcap").write_bytes(b"not an mcap file at all" * 10)
    sim = _tiny((0.6, 0.7), "ccw", 5)
    blind = [
        dataclasses.replace(r, ranges=np.full_like(r.ranges, np.inf)) if isinstance(r, Scan) else r
        for r in sim.records
    ]
    write_simulation(dataclasses.replace(sim, records=blind), root / "floor1/frameless.mcap")
    return root


def _name(key: str) -> str:
    return key.replace("/", "__")


def _rows(out: Path) -> dict[str, dict[str, str]]:
    with (out / "summary.csv").open(encoding="utf-8") as fh:
        return {r["name"]: r for r in csv.DictReader(fh)}


@pytest.fixture(scope="module")
def first_run(logs: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    out = tmp_path_factory.mktemp("batch_out")
    res = runner.invoke(app, ["batch", str(logs), "--out", str(out), "--jobs", "2"])
    return out, res


def _without_timings(doc: dict[str, Any]) -> dict[str, Any]:
    d = json.loads(json.dumps(doc))
    d["stats"] = {k: v for k, v in d["stats"].items() if not k.endswith("_s")}
    return d


def test_each_good_folder_equals_a_single_optimize(
    first_run: tuple[Path, Any], logs: Path, tmp_path: Path
) -> None:
    out, res = first_run
    assert res.exit_code == 1, res.output  # two logs failed
    for key in GOOD:
        log = logs / f"{key}.mcap"
        single = tmp_path / _name(key)
        r = runner.invoke(app, ["optimize", str(log), "--out", str(single)])
        assert r.exit_code == 0, r.output
        folder = out / _name(key)
        files = sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))
        assert files == sorted(p.name for p in single.iterdir())
        a = json.loads((folder / "window.json").read_text())
        b = json.loads((single / "window.json").read_text())
        assert set(a) == set(b)
        for field in a:  # field by field, so a difference names its field
            assert _without_timings(a)[field] == _without_timings(b)[field], field
        for name in files:
            if name != "window.json":
                assert (folder / name).read_bytes() == (single / name).read_bytes(), name


def test_bad_logs_are_listed_with_one_line_errors(first_run: tuple[Path, Any]) -> None:
    out, res = first_run
    rows = _rows(out)
    assert set(rows) == {_name(k) for k in (*GOOD, *BAD)}
    for key, needle in BAD.items():
        row = rows[_name(key)]
        assert row["status"] == "failed"
        assert needle in row["error"] and f"{Path(key).name}.mcap" in row["error"]
        assert "\n" not in row["error"]
        assert not (out / _name(key)).exists()
        assert any(needle in ln and Path(key).name in ln for ln in res.output.splitlines())
    assert "Traceback" not in res.output
    for key in GOOD:
        row = rows[_name(key)]
        assert row["status"] == "done" and row["kind"] == "rectangle"
        sides = json.loads(row["sides_m"])
        assert sorted(sides) == pytest.approx(sorted(GOOD[key][0]), abs=0.01)
        assert float(row["distance_scale"]) == pytest.approx(1.0, abs=0.05)
        assert len(row["content_hash"]) == 64


def test_summary_parquet_and_png(first_run: tuple[Path, Any]) -> None:
    out, _ = first_run
    table = pq.read_table(out / "summary.parquet").to_pylist()
    by_name = {r["name"]: r for r in table}
    assert set(by_name) == set(_rows(out))
    good = by_name[_name("floor1/pane_a")]
    assert len(good["corners"]) == 4 and len(good["corners"][0]) == 2
    assert good["n_dots"] > 100 and good["wall_s"] > 0 and good["peak_rss_mb"] > 10
    assert by_name[_name("floor2/corrupt")]["kind"] is None
    png = (out / "summary.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_second_run_skips_and_a_changed_config_redoes(
    first_run: tuple[Path, Any], logs: Path, tmp_path: Path
) -> None:
    out = tmp_path / "copy"  # the other tests keep the first run's folders
    shutil.copytree(first_run[0], out)
    folder = out / _name("floor1/pane_a")
    before = (folder / "window.json").stat().st_mtime_ns
    res = runner.invoke(app, ["batch", str(logs), "--out", str(out), "--jobs", "2"])
    assert res.exit_code == 1, res.output
    rows = _rows(out)
    assert all(rows[_name(k)]["status"] == "skipped" for k in GOOD)
    assert all(rows[_name(k)]["status"] == "failed" for k in BAD)  # failures are retried
    assert (folder / "window.json").stat().st_mtime_ns == before

    cfg = tmp_path / "over.toml"  # a changed value: every good log is redone
    cfg.write_text("[keyframes]\ninterval_s = 0.8\n")
    res = runner.invoke(
        app, ["batch", str(logs), "--out", str(out), "--jobs", "2", "--config", str(cfg)]
    )
    assert res.exit_code == 1, res.output
    rows = _rows(out)
    assert all(rows[_name(k)]["status"] == "done" for k in GOOD)
    assert "interval_s = 0.8" in (folder / "config.toml").read_text()
    assert not list(out.glob(f"{TMP_PREFIX}*"))


def test_find_logs_names_folders_globs_and_bags(logs: Path, tmp_path: Path) -> None:
    found = dict((name, lg) for lg, name in find_logs([logs]))
    assert set(found) == {_name(k) for k in (*GOOD, *BAD)}
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (bag / "bag_0.mcap").write_bytes(b"x")
    (tmp_path / "pane_a.mcap").write_bytes(b"x")
    pairs = find_logs([tmp_path, str(logs / "floor1" / "pane_*.mcap")])
    names = sorted(n for _, n in pairs)
    assert "bag" in names  # a rosbag2 folder is one log, not searched into
    assert len([n for n in names if n.startswith("pane_a-")]) == 2  # same stem: disambiguated
    with pytest.raises(Exception, match="matches nothing"):
        find_logs([str(tmp_path / "nothing_*.mcap")])


def test_a_timeout_is_a_recorded_failure(logs: Path, tmp_path: Path) -> None:
    res = run_batch(
        [logs / "floor1/pane_a.mcap"],
        preset("default"),
        out_dir=tmp_path / "out",
        jobs=1,
        report=False,
        log_timeout_s=0.05,
    )
    (rec,) = res.records
    assert rec.status == "failed" and "timed out after 0.05 s" in (rec.error or "")
    assert not res.ok
    assert not (tmp_path / "out" / "pane_a").exists()
    assert not list((tmp_path / "out").glob(f"{TMP_PREFIX}*"))


def test_ctrl_c_leaves_no_half_folder_and_a_rerun_finishes(logs: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    good = [logs / f"{k}.mcap" for k in list(GOOD)[:2]]

    def interrupt(rec: LogRecord, counts: BatchProgress) -> None:
        raise KeyboardInterrupt

    res = run_batch(good, preset("default"), out_dir=out, jobs=2, report=False, progress=interrupt)
    assert res.interrupted and len(res.records) == 1 and not res.ok
    assert not list(out.glob(f"{TMP_PREFIX}*"))
    finished = [p for p in out.iterdir() if p.is_dir()]
    for folder in finished:  # whatever is there is complete
        assert (folder / MARKER).is_file() and (folder / "window.json").is_file()
    again = run_batch(good, preset("default"), out_dir=out, jobs=2, report=False)
    assert again.ok and again.count("done") + again.count("skipped") == len(good)
    assert again.count("skipped") >= 1


def test_ray_gives_the_pools_results(
    first_run: tuple[Path, Any], logs: Path, tmp_path: Path
) -> None:
    pytest.importorskip("ray", reason="ray is not installed (the [cluster] extra)")
    out = tmp_path / "ray_out"
    keys = list(GOOD)[:3]
    good = [logs / f"{k}.mcap" for k in keys]
    res = run_batch(good, preset("default"), out_dir=out, jobs=2, executor="ray", report=False)
    assert res.executor == "ray" and res.ok
    assert [r.status for r in res.records] == ["done"] * len(good)
    pool_out, _ = first_run
    for key in keys:
        a = json.loads((out / Path(key).name / "window.json").read_text())
        b = json.loads((pool_out / _name(key) / "window.json").read_text())
        assert _without_timings(a) == _without_timings(b), key


def test_a_worker_that_dies_costs_no_log(logs: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    good = [logs / f"{k}.mcap" for k in list(GOOD)[:3]]
    killed: list[int] = []

    def kill_a_worker(rec: LogRecord, counts: BatchProgress) -> None:
        if not killed and rec.worker:
            pid = int(rec.worker.rsplit(":", 1)[1])
            os.kill(pid, signal.SIGKILL)  # as a crash in native code would
            killed.append(pid)

    res = run_batch(
        good, preset("default"), out_dir=out, jobs=2, report=False, progress=kill_a_worker
    )
    assert killed and not res.failed and len(res.records) == len(good)
    # "skipped": the folder was complete before the pool noticed the death
    assert {r.status for r in res.records} <= {"done", "skipped"}
    assert all((out / p.stem / "window.json").is_file() for p in good)
    assert not list(out.glob(f"{TMP_PREFIX}*"))
