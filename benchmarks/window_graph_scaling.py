"""The batch window graph's time against the drive's length: staged from scratch vs fixed lag.

On simulated paper-window logs (``benchmarks.pipeline.make_log``: 30 Hz
odometry, 10 Hz scans, seed 1) of 3, 10 and 30 laps, the problem
``wsr optimize`` hands the window graph (estimator pass, frame-dot anchoring,
loops re-measured by the frame) is built once per log, then
``solve_window_graph`` runs on it with ``window.stage_window_keyframes = 0``
(every stage re-solves its prefix from scratch: the code before the fixed-lag
stages) and with the shipped default (150: ``core/window/stages.py``), every
size and both stagings once per round, the order alternating between rounds.
The code before (``--before``, a git ref: exported and run in a subprocess on
the same pickled problem) runs in the same rounds. Per row: wall and process
CPU seconds (medians), the stages before the last (wall), LM iterations, and
the answer's gap to the code before's: sides, corners, keyframe positions.
The fitted exponent is the slope of log time against log keyframes (least
squares over the sizes run).

    .venv/bin/python -m benchmarks.window_graph_scaling [--laps 3,10,30] [--repeats 3]
        [--before REF] [--modes "fixed lag (150)"] [--log-dir DIR]

prints Markdown and writes ``benchmarks/results/window_graph_scaling.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pickle
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.pipeline import fitted_exponent, make_log
from benchmarks.provenance import code_version
from wsr_gtsam.config import Config, preset
from wsr_gtsam.core.window import WindowProblem
from wsr_gtsam.core.window.batch import WindowGraphResult, solve_window_graph
from wsr_gtsam.core.window.loops import measure_loops
from wsr_gtsam.core.window.problem import problem_of_run
from wsr_gtsam.io.log import LogReader
from wsr_gtsam.pipeline import mount_from, run_records

MODES = {"from scratch (0)": 0, "fixed lag (150)": 150}

_BEFORE_RUN = """
import json, pickle, sys, time
import numpy as np
from wsr_gtsam.config import preset
from wsr_gtsam.core.window.batch import solve_window_graph
problem = pickle.load(open(sys.argv[1], "rb"))
t0, c0 = time.perf_counter(), time.process_time()
res = solve_window_graph(problem, preset("default"))
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
np.savez(sys.argv[2], sides=res.shape.sides_m, corners=res.shape.corners, poses=res.poses)
print(json.dumps({"wall": wall, "cpu": cpu, "iterations": int(res.stats["iterations"])}))
"""


@dataclasses.dataclass
class _Answer:
    """What ``gap_mm`` compares, from a result of this code or of the code before."""

    sides: np.ndarray
    corners: np.ndarray
    poses: np.ndarray
    stats: dict[str, object]


def before_runner(ref: str, tmp: Path) -> Path:
    """The code at git ``ref`` exported into ``tmp`` (run in a subprocess, its own imports)."""
    import subprocess

    out = tmp / "before"
    out.mkdir()
    root = Path(__file__).resolve().parents[1]
    archive = subprocess.run(["git", "archive", ref], cwd=root, capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive.stdout, check=True)
    return out


def timed_before(code: Path, problem_path: Path, tmp: Path) -> tuple[float, float, _Answer]:
    """``solve_window_graph`` of the code in ``code`` on the pickled problem: wall, CPU, answer."""
    import json
    import subprocess
    import sys

    npz = tmp / "before_answer.npz"
    env = {**os.environ, "PYTHONPATH": str(code)}
    done = subprocess.run(
        [sys.executable, "-c", _BEFORE_RUN, str(problem_path), str(npz)],
        env=env, cwd=tmp, capture_output=True, text=True, check=True,
    )  # fmt: skip
    info = json.loads(done.stdout.strip().splitlines()[-1])
    d = np.load(npz)
    ans = _Answer(d["sides"], d["corners"], d["poses"], {"iterations": info["iterations"]})
    return float(info["wall"]), float(info["cpu"]), ans


def problem_of_log(path: Path, cfg: Config) -> WindowProblem:
    """The window problem ``wsr optimize`` solves for ``path`` (as ``solve_for_estimator``)."""
    with LogReader(path, cfg.topics) as reader:
        mount, _ = mount_from(cfg, reader.mount)
        est, tracker, _ = run_records(reader.records(), cfg, mount)
    estimate = est.finish(None)
    tracker.require_faces()
    problem = problem_of_run(est, tracker)
    if cfg.loops.verify_with_frame and cfg.loops.frame_loop_factors:
        loops = measure_loops(problem, estimate.loops, cfg)
        problem = dataclasses.replace(problem, loops=tuple(loops))
    return problem


def timed(problem: WindowProblem, cfg: Config) -> tuple[float, float, _Answer]:
    """Wall and process CPU seconds of one ``solve_window_graph``, and its answer."""
    t0, c0 = time.perf_counter(), time.process_time()
    res = solve_window_graph(problem, cfg)
    return time.perf_counter() - t0, time.process_time() - c0, answer(res)


def answer(res: WindowGraphResult) -> _Answer:
    return _Answer(res.shape.sides_m, res.shape.corners, res.poses, dict(res.stats))


def gap_mm(a: _Answer, b: _Answer) -> tuple[float, float, float]:
    """Largest side, corner and keyframe-position difference between two answers (mm)."""
    side = float(np.max(np.abs(a.sides - b.sides)))
    corner = float(np.max(np.linalg.norm(a.corners - b.corners, axis=1)))
    pose = float(np.max(np.linalg.norm(a.poses[:, :2] - b.poses[:, :2], axis=1)))
    return 1e3 * side, 1e3 * corner, 1e3 * pose


def main() -> None:
    ap = argparse.ArgumentParser(description="window graph time against keyframes")
    ap.add_argument("--laps", default="3,10,30")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--repeats-long", type=int, default=2, help="repeats at 30 laps and more")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--out",
        default=str(Path(__file__).resolve().parent / "results" / "window_graph_scaling.md"),
    )
    ap.add_argument(
        "--before", default="8d8fe12", help="git ref of the code before (run exported); '' none"
    )
    ap.add_argument(
        "--modes", default=",".join(MODES), help="this code's stagings to run (comma list)"
    )
    ap.add_argument("--log-dir", default="", help="read (or keep) the simulated logs here")
    a = ap.parse_args()
    base = preset("default")
    laps_list = [int(x) for x in a.laps.split(",") if x]
    chosen = [m for m in a.modes.split(",") if m]
    unknown = [m for m in chosen if m not in MODES]
    if unknown:
        ap.error(f"unknown --modes {unknown}: choose among {list(MODES)}")
    modes = ([f"before ({a.before})"] if a.before else []) + chosen
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        problems: dict[int, WindowProblem] = {}
        for laps in laps_list:
            log = Path(a.log_dir) / f"laps{laps}_seed{a.seed}.mcap" if a.log_dir else None
            if log is None or not log.is_file():
                log = make_log(log or tmp / f"l{laps}.mcap", laps, a.seed)
            problems[laps] = problem_of_log(log, base)
            with (tmp / f"p{laps}.pkl").open("wb") as f:
                pickle.dump(problems[laps], f)
        code = before_runner(a.before, tmp) if a.before else None
        runs: dict[tuple[int, str], list[tuple[float, float, _Answer]]] = {}
        for r in range(max(a.repeats, a.repeats_long)):
            # every size and every code in each round, so that the machine's load
            # falls alike on all of them; the order alternates between rounds
            for laps in laps_list:
                if r >= (a.repeats if laps < 30 else a.repeats_long):
                    continue
                for m in modes if r % 2 == 0 else modes[::-1]:
                    if m in MODES:
                        wc = dataclasses.replace(base.window, stage_window_keyframes=MODES[m])
                        got = timed(problems[laps], dataclasses.replace(base, window=wc))
                    else:
                        assert code is not None
                        got = timed_before(code, tmp / f"p{laps}.pkl", tmp)
                    runs.setdefault((laps, m), []).append(got)
                    print(f"round {r}: {laps} laps, {m}: {got[1]:.2f} s CPU", flush=True)
    rows: list[dict[str, object]] = []
    for laps in laps_list:
        ref = runs[laps, modes[0]][0][2]
        for m in modes:
            rs = runs[laps, m]
            res = rs[0][2]
            st = res.stats
            stages_s = statistics.median(float(x[2].stats.get("stages_s", 0.0)) for x in rs)  # type: ignore[arg-type]
            row = {
                "mode": m, "laps": laps, "keyframes": len(res.poses),
                "dots": len(problems[laps].dots), "wall": statistics.median(x[0] for x in rs),
                "cpu": statistics.median(x[1] for x in rs),
                "stages": stages_s if MODES.get(m) else float("nan"),
                "iterations": int(st["iterations"]),  # type: ignore[call-overload]
                "gap": gap_mm(ref, res), "repeats": len(rs),
            }  # fmt: skip
            rows.append(row)
    text = _report(rows, a.seed)
    print(text)
    Path(a.out).write_text(text)


def _row(r: dict[str, object]) -> str:
    side, corner, pose = r["gap"]  # type: ignore[misc]
    n = int(r["keyframes"])  # type: ignore[call-overload]
    wall, cpu, stages = float(r["wall"]), float(r["cpu"]), float(r["stages"])  # type: ignore[arg-type]
    st = "–" if np.isnan(stages) else f"{stages:.2f}"
    return (
        f"| {r['mode']} | {r['laps']} | {n} | {r['dots']} | {r['repeats']} | {wall:.2f} | "
        f"{cpu:.2f} | {1e3 * cpu / n:.1f} | {st} | {r['iterations']} | "
        f"{side:.4f} | {corner:.4f} | {pose:.4f} |"
    )


def _report(rows: list[dict[str, object]], seed: int) -> str:
    """The Markdown table of ``rows`` and the fitted exponents."""
    head = (
        "| stages | laps | keyframes | dots | repeats | wall s | CPU s | CPU ms/keyframe | "
        "stages before the last s | LM iterations | Δ sides mm | Δ corners mm | Δ keyframes mm |\n"
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
    )
    lines = [
        "# Window graph time against the drive's length",
        "",
        f"Code {code_version()}; {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores shared with other jobs (load average "
        f"{os.getloadavg()[0]:.1f} at the end), "
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}. "
        f"Simulated paper-window logs (seed {seed}, 30 Hz odometry, 10 Hz scans), "
        "`default` preset; `solve_window_graph` on the problem `wsr optimize` builds: the code "
        "before (its commit exported, in a subprocess) and this code's stagings in this "
        "process, every size and staging once per round (the order "
        "alternating), medians of the rounds "
        "(`python -m benchmarks.window_graph_scaling`). Δ: the answer's largest gap to the "
        "first row's (the code before) on the same log.",
        "",
        head,
        *[_row(r) for r in rows],
        "",
        "Fitted exponent of time against keyframes (t ∝ N^p, all sizes run):",
        "",
        "| stages | wall | CPU |",
        "| --- | --- | --- |",
    ]
    for m in dict.fromkeys(str(r["mode"]) for r in rows):
        sel = [r for r in rows if r["mode"] == m]
        n = [float(r["keyframes"]) for r in sel]  # type: ignore[arg-type]
        w = fitted_exponent(n, [float(r["wall"]) for r in sel])  # type: ignore[arg-type]
        c = fitted_exponent(n, [float(r["cpu"]) for r in sel])  # type: ignore[arg-type]
        lines.append(f"| {m} | {w:.2f} | {c:.2f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
