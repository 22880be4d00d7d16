"""Whole-log pipeline time, as ``wsr optimize`` spends it, split by stage.

On one simulated log (written to MCAP through ``write_simulation``): read/decode
(``LogReader.records``: the floor — no pipeline can beat the time to read its input),
EKF (the filter alone over commands and odometry), graph (the ``Estimator`` pass —
EKF, keyframes, between edges, loop detection, iSAM2 updates — minus the EKF alone),
solve (the final batch LM with marginals, as ``Estimator.finish("lm")``), and shape
(face extraction, keyframe anchoring, placement by the optimised poses, window fit).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wsr_gtsam.config import preset
from wsr_gtsam.core.dots import anchor_dots, place
from wsr_gtsam.core.ekf import Ekf
from wsr_gtsam.core.estimator import Estimator
from wsr_gtsam.core.metrics import corner_errors
from wsr_gtsam.core.scan import extract_faces
from wsr_gtsam.core.shape import fit_window
from wsr_gtsam.core.solvers import solve_lm
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.io.log import LogReader
from wsr_gtsam.records import Command, Odometry, Scan

log = logging.getLogger(__name__)

STAGES = ("read_decode", "ekf", "graph", "solve", "shape")


@dataclass
class PipelineRun:
    """Seconds per stage (median over repeats), log size, and what came out."""

    log_path: str
    log_bytes: int
    log_duration_s: float
    n_messages: int
    n_keyframes: int
    n_loops: int
    n_dots: int
    stage_s: dict[str, float]
    repeats: int
    corner_rms_m: float | None

    @property
    def total_s(self) -> float:
        return sum(self.stage_s.values())

    @property
    def real_time_factor(self) -> float:
        """Log duration over pipeline time: how many times faster than real time."""
        return self.log_duration_s / self.total_s

    @property
    def over_floor(self) -> float:
        """Pipeline time over the time to just read and decode the log."""
        return self.total_s / self.stage_s["read_decode"]


def make_log(path: Path, laps: int, seed: int = 0) -> Path:
    """Simulate ``laps`` laps (30 Hz odometry, 10 Hz scans) of the paper window to MCAP."""
    from wsr_gtsam.sim.simulate import SimConfig, simulate, write_simulation

    sim = simulate(SimConfig(laps=laps, odom_hz=30.0, scan_hz=10.0), seed=seed)
    return write_simulation(sim, path)


def _once(path: Path, preset_name: str) -> tuple[dict[str, float], dict[str, object]]:
    cfg = preset(preset_name)
    t: dict[str, float] = {}
    t0 = time.perf_counter()
    with LogReader(path, cfg.topics) as reader:
        records = list(reader.records())
        mount = reader.mount
        truth = reader.window_truth
    t["read_decode"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    ekf = Ekf(cfg.ekf)
    for r in records:
        if isinstance(r, Command):
            ekf.add_command(r.stamp_ns, r.v, r.omega)
        elif isinstance(r, Odometry):
            ekf.add_odometry(r.stamp_ns, np.array([r.x, r.y, r.theta]), np.array([r.v, r.omega]))
    t["ekf"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    est = Estimator(cfg, mount)
    scans: list[Scan] = []
    for r in records:
        est.add(r)
        if isinstance(r, Scan):
            scans.append(r)
    t["graph"] = max(time.perf_counter() - t0 - t["ekf"], 0.0)

    t0 = time.perf_counter()
    sol = solve_lm(est.graph, covariances=True)
    t["solve"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    corner_rms: float | None = None
    n_dots = 0
    if mount is not None and scans:
        try:
            faces, _ = extract_faces(scans, mount, cfg.scan)
            states = est.ekf_states()
            kst = np.array([kf.stamp_ns for kf in est.keyframes], dtype=np.int64)
            kps = np.array([kf.ekf for kf in est.keyframes])
            dots = anchor_dots(faces, states.stamps_ns, states.poses, kst, kps)
            n_dots = len(dots)
            shape = fit_window(place(dots, sol.poses), cfg.shape, order=dots.stamps_ns)
            if truth is not None:
                corner_rms = corner_errors(shape, np.array(truth.corners))[1]
        except EstimationError as exc:
            log.warning("pipeline shape stage failed: %s", exc)
    t["shape"] = time.perf_counter() - t0
    info: dict[str, object] = {
        "n_messages": len(records),
        "duration_s": (records[-1].stamp_ns - records[0].stamp_ns) * 1e-9 if records else 0.0,
        "n_keyframes": len(est.keyframes),
        "n_loops": len(est.graph.loops),
        "n_dots": n_dots,
        "corner_rms_m": corner_rms,
    }
    return t, info


def run_pipeline(path: Path, *, preset_name: str = "paper", repeats: int = 1) -> PipelineRun:
    """Time every stage on the log at ``path``; the median of ``repeats`` runs per stage."""
    runs = [_once(path, preset_name) for _ in range(max(1, repeats))]
    stage = {k: float(np.median([r[0][k] for r in runs])) for k in STAGES}
    info = runs[-1][1]
    return PipelineRun(
        log_path=path.name,
        log_bytes=path.stat().st_size,
        log_duration_s=float(info["duration_s"]),  # type: ignore[arg-type]
        n_messages=int(info["n_messages"]),  # type: ignore[call-overload]
        n_keyframes=int(info["n_keyframes"]),  # type: ignore[call-overload]
        n_loops=int(info["n_loops"]),  # type: ignore[call-overload]
        n_dots=int(info["n_dots"]),  # type: ignore[call-overload]
        stage_s=stage,
        repeats=len(runs),
        corner_rms_m=info["corner_rms_m"],  # type: ignore[arg-type]
    )


# --------------------------------------------------------------------------- `wsr optimize`

CLI_STAGES = ("index", "read_and_estimate", "solve", "window_graph", "shape", "write")


@dataclass
class CliRun:
    """One ``wsr optimize`` run, timed from outside: wall seconds (process start to exit,
    imports included) and the stage seconds it printed."""

    code: str
    preset: str
    laps: int
    n_keyframes: int
    log_duration_s: float
    read_decode_s: float
    wall_s: float
    stage_s: dict[str, float]
    read_decode_cpu_s: float = 0.0  # CPU s of the same read (0: not measured)


def read_decode_s(path: Path) -> float:
    """Seconds to read and decode every record of ``path`` (the floor of any pipeline)."""
    return read_decode(path)[0]


def read_decode(path: Path) -> tuple[float, float]:
    """Wall and CPU seconds to read and decode every record of ``path``."""
    cfg = preset("default")
    t0, c0 = time.perf_counter(), time.process_time()
    with LogReader(path, cfg.topics) as reader:
        n = sum(1 for _ in reader.records())
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    if n == 0:
        raise EstimationError(f"{path.name}: no records")
    return dt, dc


_READ_DECODE = """
import sys, time
from wsr_gtsam.config import preset
from wsr_gtsam.io.log import LogReader
cfg = preset("default")
t0, c0 = time.perf_counter(), time.process_time()
with LogReader(sys.argv[1], cfg.topics) as reader:
    n = sum(1 for _ in reader.records())
print(time.perf_counter() - t0, time.process_time() - c0, n)
"""


def read_decode_with(path: Path, code_dir: Path, python: str) -> tuple[float, float]:
    """``read_decode`` by the reader of the code in ``code_dir`` (a subprocess): each code's
    rows are measured against its own floor."""
    import os
    import subprocess

    env = {**os.environ, "PYTHONPATH": str(code_dir)}
    done = subprocess.run(
        [python, "-c", _READ_DECODE, str(path)],
        env=env, cwd=path.parent, capture_output=True, text=True, check=False,
    )  # fmt: skip
    if done.returncode != 0:
        raise EstimationError(f"read+decode of {path.name} failed: {done.stderr.strip()[-300:]}")
    wall, cpu, n = done.stdout.split()
    if int(n) == 0:
        raise EstimationError(f"{path.name}: no records")
    return float(wall), float(cpu)


_ESTIMATE = """
import contextlib, logging, sys, time
from wsr_gtsam.config import preset
from wsr_gtsam.io.log import LogReader
from wsr_gtsam.pipeline import mount_from, run_records
try:
    from wsr_gtsam.io.log import paused_collector
except ImportError:  # code from before the collector was paused
    paused_collector = contextlib.nullcontext
logging.basicConfig(level=logging.ERROR)
cfg = preset(sys.argv[2])
c0 = time.process_time()
with LogReader(sys.argv[1], cfg.topics) as reader:
    n = sum(1 for _ in reader.records())
c1 = time.process_time()
require = ("odom", "scan") if cfg.window.enabled else ("odom",)
with paused_collector(), LogReader(sys.argv[1], cfg.topics, require=require, limits=cfg.input) as r:
    c2 = time.process_time()
    est, _, _ = run_records(r.records(), cfg, mount_from(cfg, r.mount)[0])
c3 = time.process_time()
print(c1 - c0, c2 - c1, c3 - c2, len(est.keyframes))
"""


def estimate_stages(
    path: Path, preset_name: str, code_dir: Path, python: str
) -> tuple[float, float, float, int]:
    """CPU seconds of read+decode, of ``wsr optimize``'s index and of its read_and_estimate
    (as ``pipeline._optimize_log`` runs them), by the code in ``code_dir``; keyframes."""
    import os
    import subprocess

    env = {**os.environ, "PYTHONPATH": str(code_dir)}
    done = subprocess.run(
        [python, "-c", _ESTIMATE, str(path), preset_name],
        env=env, cwd=path.parent, capture_output=True, text=True, check=False,
    )  # fmt: skip
    if done.returncode != 0:
        raise EstimationError(f"estimation of {path.name} failed: {done.stderr.strip()[-300:]}")
    rd, index, run, kf = done.stdout.split()
    return float(rd), float(index), float(run), int(kf)


def _codes(compare: str) -> list[tuple[str, Path]]:
    """The codes to time, (name, checkout): ``compare``'s ``NAME=DIR`` first, then this one."""
    from benchmarks.provenance import code_version

    codes = [(code_version(), Path(__file__).resolve().parents[1])]
    if compare:
        name, _, d = compare.partition("=")
        codes.insert(0, (name, Path(d)))
    return codes


def estimate_main() -> None:
    """CPU of the stages before the window graph, per code, interleaved repeats (medians).

    ``python -m benchmarks.pipeline estimate --laps 10,55 --compare main=DIR``: one
    subprocess per (log, preset, code, repeat), codes in turn, so load drifts hit all."""
    import argparse
    import statistics
    import sys

    ap = argparse.ArgumentParser(description="CPU of index + read_and_estimate, per code")
    ap.add_argument("mode", choices=["estimate"])
    ap.add_argument("--laps", default="10")
    ap.add_argument("--presets", default="default,paper")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compare", default="", help="NAME=DIR: also the code in DIR")
    ap.add_argument("--log-dir", required=True)
    a = ap.parse_args()
    codes = _codes(a.compare)
    print(
        "| code | preset | laps | keyframes | read+decode CPU s | index CPU s "
        "| read_and_estimate CPU s | (index + read_and_estimate) / read+decode |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for laps in [int(x) for x in a.laps.split(",") if x]:
        path = Path(a.log_dir) / f"laps{laps}_seed{a.seed}.mcap"
        for p in a.presets.split(","):
            got: dict[str, list[tuple[float, float, float, int]]] = {c: [] for c, _ in codes}
            for _ in range(a.repeats):
                for code, d in codes:
                    got[code].append(estimate_stages(path, p, d, sys.executable))
            for code, _ in codes:
                rd, ix, run = (statistics.median(r[i] for r in got[code]) for i in range(3))
                kf = got[code][0][3]
                print(
                    f"| {code} | {p} | {laps} | {kf} | {rd:.2f} | {ix:.2f} | {run:.2f} "
                    f"| {(ix + run) / rd:.2f} |",
                    flush=True,
                )


def recording_main() -> None:
    """``wsr optimize`` on one recording, per code, interleaved repeats (medians).

    ``python -m benchmarks.pipeline recording PATH --compare main=DIR --repeats 3``:
    each repeat measures every code's read+decode and then its ``wsr optimize`` (both
    subprocesses), codes in turn; the table gives the medians and the ratios of each
    repeat's own numbers (CPU: the process and its report process)."""
    import argparse
    import statistics
    import sys
    import tempfile

    ap = argparse.ArgumentParser(description="`wsr optimize` on one recording, per code")
    ap.add_argument("mode", choices=["recording"])
    ap.add_argument("path")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compare", default="", help="NAME=DIR: also the code in DIR")
    a = ap.parse_args()
    codes = _codes(a.compare)
    path = Path(a.path).resolve()
    keys = ("index", "read_and_estimate", "solve", "window_graph", "shape", "write")
    got: dict[str, list[tuple[float, float, float, dict[str, float]]]] = {c: [] for c, _ in codes}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(a.repeats):
            for code, d in codes:
                _rd, rd_cpu = read_decode_with(path, d, sys.executable)
                wall, stages, _info = run_cli(
                    path, a.preset, Path(tmp) / "out", d, sys.executable, {}
                )
                got[code].append((rd_cpu, wall, stages["cpu"], stages))
    print(
        "| code | read+decode CPU s | wall s | process CPU s | CPU / read+decode CPU | "
        + " | ".join(f"{k} s" for k in keys)
        + " |"
    )
    print("|" + " --- |" * (5 + len(keys)))
    for code, _ in codes:
        rows = got[code]
        med = [statistics.median(r[i] for r in rows) for i in range(3)]
        ratio = statistics.median(r[2] / r[0] for r in rows)
        st = [statistics.median(r[3].get(k, 0.0) for r in rows) for k in keys]
        print(
            f"| {code} | {med[0]:.2f} | {med[1]:.2f} | {med[2]:.2f} | {ratio:.1f} | "
            + " | ".join(f"{v:.2f}" for v in st)
            + " |",
            flush=True,
        )


def _parse_timings(stdout: str) -> dict[str, float]:
    lines = stdout.splitlines()
    at = next((i for i, ln in enumerate(lines) if ln.startswith("timings:")), None)
    if at is None:
        raise EstimationError("wsr optimize printed no timings line")
    text = lines[at]
    for ln in lines[at + 1 :]:  # the line may be wrapped: continuations are indented
        if not ln.startswith(" "):
            break
        text += " " + ln.strip()
    out: dict[str, float] = {}
    for part in text.removeprefix("timings:").split(","):
        if part.strip():
            name, value, _unit = part.split()
            out[name] = float(value)
    return out


def run_cli(
    path: Path,
    preset_name: str,
    out_dir: Path,
    code_dir: Path,
    python: str,
    env_extra: dict[str, str],
) -> tuple[float, dict[str, float], dict[str, object]]:
    """``wsr optimize path --preset ...`` run from ``code_dir``: wall s, stage s, window.json."""
    import json
    import os
    import resource
    import subprocess

    env = {**os.environ, "PYTHONPATH": str(code_dir), "COLUMNS": "400", **env_extra}
    cmd = [python, "-m", "wsr_gtsam.cli", "optimize", str(path), "--preset", preset_name]
    cmd += ["--out", str(out_dir)]
    t0 = time.perf_counter()
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    # cwd outside any checkout: ``python -m`` puts the cwd first on sys.path
    done = subprocess.run(
        cmd, env=env, cwd=out_dir.parent, capture_output=True, text=True, check=False
    )
    wall = time.perf_counter() - t0
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
    if done.returncode != 0:
        raise EstimationError(f"wsr optimize {path.name} failed: {done.stderr.strip()[-300:]}")
    info = json.loads((out_dir / "window.json").read_text())
    stages = _parse_timings(done.stdout)
    stages["cpu"] = cpu
    return wall, stages, info


def fitted_exponent(n: list[float], t: list[float]) -> float:
    """Slope of log t against log n (least squares): t ∝ n^slope."""
    if len(n) < 2:
        return float("nan")
    return float(np.polyfit(np.log(n), np.log(t), 1)[0])


def cli_table(runs: list[CliRun]) -> str:
    """Markdown: one row per (code, preset, laps), then the fitted exponents."""
    lines = [
        "| code | preset | laps | keyframes | log s | read+decode s | wall s | "
        + " | ".join(f"{s} s" for s in CLI_STAGES)
        + " | process CPU s | × real time | wall / read+decode | × real time (CPU) "
        "| CPU / read+decode CPU |",
        "| --- | --- | --- | --- | --- | --- | --- | "
        + " | ".join("---" for _ in CLI_STAGES)
        + " | --- | --- | --- | --- | --- |",
    ]
    for r in runs:
        stages = " | ".join(f"{r.stage_s.get(s, 0.0):.2f}" for s in CLI_STAGES)
        cpu = r.stage_s.get("cpu", 0.0)
        by_cpu = f"{r.log_duration_s / cpu:.0f}" if cpu > 0 else "–"
        over_cpu = f"{cpu / r.read_decode_cpu_s:.1f}" if r.read_decode_cpu_s > 0 else "–"
        lines.append(
            f"| {r.code} | {r.preset} | {r.laps} | {r.n_keyframes} | {r.log_duration_s:.0f} | "
            f"{r.read_decode_s:.2f} | {r.wall_s:.2f} | {stages} | {cpu:.1f} "
            f"| "
            f"{r.log_duration_s / r.wall_s:.0f} | {r.wall_s / r.read_decode_s:.1f} | {by_cpu} "
            f"| {over_cpu} |"
        )
    lines += ["", "Fitted exponent of time against keyframes (t ∝ N^p), 3 laps and more:", ""]
    lines += ["| code | preset | wall | process CPU | window_graph | shape | read_and_estimate |"]
    lines += ["| --- | --- | --- | --- | --- | --- | --- |"]
    for code in dict.fromkeys(r.code for r in runs):
        for p in dict.fromkeys(r.preset for r in runs):
            sel = [r for r in runs if r.code == code and r.preset == p and r.laps >= 3]
            n = [float(r.n_keyframes) for r in sel]

            def ex(vals: list[float], _n: list[float] = n) -> str:
                ok = [(a, b) for a, b in zip(_n, vals, strict=True) if b > 0]
                if len(ok) < 2:
                    return "–"
                return f"{fitted_exponent([a for a, _ in ok], [b for _, b in ok]):.2f}"

            lines.append(
                f"| {code} | {p} | {ex([r.wall_s for r in sel])} | "
                f"{ex([r.stage_s.get('cpu', 0.0) for r in sel])} | "
                f"{ex([r.stage_s.get('window_graph', 0.0) for r in sel])} | "
                f"{ex([r.stage_s.get('shape', 0.0) for r in sel])} | "
                f"{ex([r.stage_s.get('read_and_estimate', 0.0) for r in sel])} |"
            )
    return "\n".join(lines) + "\n"


RESULTS_MD = Path(__file__).resolve().parent / "results" / "pipeline_cli.md"


def _row_key(r: CliRun) -> tuple[str, str, int]:
    return (r.code, r.preset, r.laps)


def load_rows(path: Path) -> list[CliRun]:
    """The rows measured so far (the JSON kept next to the table); none if absent."""
    import json

    if not path.is_file():
        return []
    return [CliRun(**d) for d in json.loads(path.read_text(encoding="utf-8"))["rows"]]


def save_rows(path: Path, rows: list[CliRun], notes: list[str]) -> None:
    """Rows sorted by preset, code and laps; ``notes`` say under what each run ran."""
    import dataclasses
    import json

    order = sorted(rows, key=lambda r: (r.preset, r.code, r.laps))
    doc = {"rows": [dataclasses.asdict(r) for r in order], "notes": notes}
    path.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")


def merge_rows(old: list[CliRun], new: list[CliRun]) -> list[CliRun]:
    """``old`` with each (code, preset, laps) that ``new`` measured again replaced."""
    fresh = {_row_key(r) for r in new}
    return [r for r in old if _row_key(r) not in fresh] + new


def render(rows: list[CliRun], notes: list[str]) -> str:
    """The Markdown of ``pipeline_cli.md`` from every row kept."""
    order = sorted(rows, key=lambda r: (r.preset, r.code, r.laps))
    return (
        "# `wsr optimize` end to end\n\n"
        "Simulated paper-window logs (30 Hz odometry, 10 Hz scans), each row one run of "
        "`wsr optimize` as a subprocess, with the read+decode time of the same log measured "
        "just before it in the same run, by the same code's reader (a subprocess too). "
        "Stage columns are the wall seconds `wsr optimize` "
        "prints; process CPU is the child's user + system time (including the report "
        "process), which a shared machine's load inflates far less than wall time: on a "
        "loaded host read the CPU columns (× real time and the ratio to the read+decode "
        "CPU time of the same log). Rows of different runs (see the notes) compare only "
        "through their own read+decode columns.\n\n"
        + cli_table(order)
        + "\nRuns (`python -m benchmarks.pipeline`; the rows of each run replace the same "
        "code/preset/laps rows of earlier ones):\n\n" + "".join(f"* {n}\n" for n in notes)
    )


def main() -> None:
    """Time ``wsr optimize`` on simulated logs of several lengths, both presets.

    Each row is saved as soon as it is measured (``--out`` with ``.json`` beside it) and
    merged with the rows of earlier runs, so a long run can be stopped and resumed:
    ``--resume`` skips the (code, preset, laps) rows already kept. ``--log-dir`` keeps
    the simulated logs between runs (a 55-lap log takes minutes to simulate)."""
    import argparse
    import os
    import platform
    import sys
    import tempfile

    from benchmarks.provenance import code_version

    ap = argparse.ArgumentParser(description="time `wsr optimize` itself, stage by stage")
    ap.add_argument("--laps", default="1,3,10", help="comma list, e.g. 30,55 (≈ 1 h of log)")
    ap.add_argument("--presets", default="default,paper")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument(
        "--compare", default="", help="NAME=DIR: also run the code in DIR (same logs, same run)"
    )
    ap.add_argument("--compare-presets", default="default", help="presets to run DIR's code on")
    ap.add_argument("--out", default=str(RESULTS_MD))
    ap.add_argument("--log-dir", default="", help="keep the simulated logs here (reused)")
    ap.add_argument("--resume", action="store_true", help="skip rows already in --out's JSON")
    ap.add_argument("--fresh", action="store_true", help="drop the rows kept from earlier runs")
    ap.add_argument("--render", action="store_true", help="only rewrite the table from the JSON")
    a = ap.parse_args()
    out = Path(a.out)
    store = out.with_suffix(".json")
    if a.render:
        import json

        notes_kept = list(json.loads(store.read_text(encoding="utf-8")).get("notes", []))
        out.write_text(render(load_rows(store), notes_kept), encoding="utf-8")
        return
    kept = [] if a.fresh else load_rows(store)
    old_notes: list[str] = []
    if store.is_file() and not a.fresh:
        import json

        old_notes = list(json.loads(store.read_text(encoding="utf-8")).get("notes", []))
    here = Path(__file__).resolve().parents[1]
    codes = [(code_version(), here)]
    if a.compare:
        name, _, d = a.compare.partition("=")
        codes.insert(0, (name, Path(d)))
    done = {_row_key(r) for r in kept}
    blas = os.environ.get("OPENBLAS_NUM_THREADS", "unset")
    note = (
        f"laps {a.laps}, presets {a.presets}, seed {a.seed}, code "
        + ", ".join(c for c, _ in codes)
        + f": {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"OPENBLAS_NUM_THREADS={blas}, nice {os.nice(0)}, load average at the start "
        f"{os.getloadavg()[0]:.1f}"
    )
    notes = [*old_notes, note]
    new: list[CliRun] = []
    with tempfile.TemporaryDirectory() as tmp:
        logs = Path(a.log_dir) if a.log_dir else Path(tmp)
        logs.mkdir(parents=True, exist_ok=True)
        for laps in [int(x) for x in a.laps.split(",") if x]:
            path = logs / f"laps{laps}_seed{a.seed}.mcap"
            if not path.is_file():
                make_log(path, laps, seed=a.seed)
            for p in a.presets.split(","):
                for code, d in codes:  # interleaved: each log, each preset, each code in turn
                    if d != here and p not in a.compare_presets.split(","):
                        continue
                    if a.resume and (code, p, laps) in done:
                        continue
                    rd, rd_cpu = read_decode_with(path, d, sys.executable)
                    wall, stages, info = run_cli(path, p, Path(tmp) / "out", d, sys.executable, {})
                    dur = (int(info["end_stamp_ns"]) - int(info["start_stamp_ns"])) * 1e-9  # type: ignore[call-overload]
                    kf = info["keyframes"]
                    r = CliRun(code, p, laps, len(kf) if isinstance(kf, list) else int(kf),  # type: ignore[call-overload]
                               dur, rd, wall, stages, rd_cpu)  # fmt: skip
                    new.append(r)
                    print(cli_table([r]).splitlines()[2], flush=True)
                    rows = merge_rows(kept, new)
                    save_rows(store, rows, notes)
                    out.write_text(render(rows, notes), encoding="utf-8")
    rows = merge_rows(kept, new)
    notes[-1] += f", at the end {os.getloadavg()[0]:.1f}"
    save_rows(store, rows, notes)
    text = render(rows, notes)
    out.write_text(text, encoding="utf-8")
    print(text)


if __name__ == "__main__":
    import sys as _sys

    if _sys.argv[1:2] == ["estimate"]:
        estimate_main()
    elif _sys.argv[1:2] == ["recording"]:
        recording_main()
    else:
        main()
