"""``wsr batch`` throughput: logs per minute on 1, 2 and all cores, on a process pool and on Ray.

The same simulated logs (``--logs``, 20 by default: one lap each of windows
from 0.7 × 0.9 to 1.1 × 1.6 m, the simulator's ``paper`` noise and scan
settings, a fresh seed each, written once into a temporary folder) are
re-optimised

* one ``wsr optimize`` process at a time (``python -m wsr_gtsam.cli``, the
  baseline: what a shell loop does today),
* by ``run_batch`` on a ``ProcessPoolExecutor`` of 1, 2 and all usable cores,
* by ``run_batch`` on a local Ray of 2 CPUs (the cluster started before and
  timed apart, so the row is the per-task cost of Ray; a cold start adds it),
* and once more on the pool into the finished folder (every log skipped: the
  cost of the resume check, which reads and hashes each log).

Each run writes into a fresh folder, report.png included (as ``wsr optimize``
does). Per run: wall time, logs per minute, the largest peak resident memory
of any worker (``ru_maxrss``), and whether every window.json equals the
baseline's (timings aside). Then the bundled 3-lap recording
(``recordings/paper_900x1800.mcap``) once on one worker with a decode-only
pass, the per-log cost of a real-sized log behind the 10,000-log estimate.

    nice -n 10 .venv/bin/python -m benchmarks.batch [--logs N] [--quick]

prints Markdown and writes ``benchmarks/results/batch.md`` (``--quick``: 4
logs, printed only).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from benchmarks.provenance import ROOT, code_version
from wsr_gtsam.batch import BatchResult, run_batch
from wsr_gtsam.config import preset
from wsr_gtsam.sim.simulate import SimConfig, simulate, write_simulation

log = logging.getLogger(__name__)
RECORDING = ROOT / "recordings" / "paper_900x1800.mcap"
RESULT = ROOT / "benchmarks" / "results" / "batch.md"


@dataclass
class Run:
    """One way of re-optimising the logs, and what it cost."""

    label: str
    workers: int
    wall_s: float
    n_logs: int
    peak_worker_mb: float | None
    same_as_baseline: str = ""
    note: str = ""
    stage_s: dict[str, float] = field(default_factory=dict)
    cpu_per_log_s: float | None = None
    load: tuple[float, float] | None = None  # 1-minute load average before and after

    @property
    def per_min(self) -> float:
        return 60.0 * self.n_logs / self.wall_s


def make_logs(folder: Path, n: int) -> list[Path]:
    """``n`` one-lap simulated drives of different windows, seeds 100, 101, ..."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        w, h = 0.7 + 0.4 * (i % 5) / 4, 0.9 + 0.7 * (i % 4) / 3
        cfg = SimConfig(
            corners=((0.0, 0.0), (w, 0.0), (w, h), (0.0, h)),
            laps=1,
            direction="ccw" if i % 2 == 0 else "cw",
        )
        p = folder / f"pane_{i:03d}.mcap"
        write_simulation(simulate(cfg, seed=100 + i), p)
        paths.append(p)
    return paths


def _doc(folder: Path) -> dict[str, Any]:
    d: dict[str, Any] = json.loads((folder / "window.json").read_text())
    d["stats"] = {k: v for k, v in d["stats"].items() if not k.endswith("_s")}
    return d


def _compare(out: Path, baseline: Path, logs: Sequence[Path]) -> str:
    same = sum(_doc(out / p.stem) == _doc(baseline / p.stem) for p in logs)
    return f"{same}/{len(logs)}"


def run_sequential(logs: Sequence[Path], out: Path) -> Run:
    """One ``wsr optimize`` process per log, one after the other."""
    load0 = os.getloadavg()[0]
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    for p in logs:
        subprocess.run(
            [sys.executable, "-m", "wsr_gtsam.cli", "-q", "optimize", str(p), "--out",
             str(out / p.stem)],
            check=True, stdout=subprocess.DEVNULL, cwd=ROOT,
        )  # fmt: skip
    wall = time.perf_counter() - t0
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (ru.ru_utime - ru0.ru_utime + ru.ru_stime - ru0.ru_stime) / len(logs)
    run = Run("`wsr optimize`, one process at a time", 1, wall, len(logs), ru.ru_maxrss / 1024.0)
    run.cpu_per_log_s, run.load = cpu, (load0, os.getloadavg()[0])
    return run


def _batch_run(label: str, res: BatchResult, n: int) -> Run:
    peaks: dict[str, float] = {}
    stages: dict[str, list[float]] = {}
    for r in res.records:
        if r.worker and r.peak_rss_mb:
            peaks[r.worker] = max(peaks.get(r.worker, 0.0), r.peak_rss_mb)
        for k, v in r.timings_s.items():
            stages.setdefault(k, []).append(v)
    failed = res.count("failed")
    cpus = [r.cpu_s for r in res.records if r.cpu_s is not None]
    return Run(
        label,
        res.jobs,
        res.wall_s,
        n,
        max(peaks.values()) if peaks else None,
        note=f"{failed} failed" if failed else "",
        stage_s={k: sum(v) / len(v) for k, v in stages.items()},
        cpu_per_log_s=sum(cpus) / len(cpus) if cpus else None,
    )


def run_pool(logs: Sequence[Path], out: Path, jobs: int, label: str) -> Run:
    load0 = os.getloadavg()[0]
    res = run_batch(logs, preset("default"), out_dir=out, jobs=jobs)
    run = _batch_run(label, res, len(logs))
    run.load = (load0, os.getloadavg()[0])
    return run


def run_ray(logs: Sequence[Path], out: Path, jobs: int) -> tuple[Run, float]:
    import ray

    t0 = time.perf_counter()
    ray.init(num_cpus=jobs, include_dashboard=False, log_to_driver=False)
    init_s = time.perf_counter() - t0
    load0 = os.getloadavg()[0]
    try:
        res = run_batch(logs, preset("default"), out_dir=out, jobs=jobs, executor="ray")
    finally:
        ray.shutdown()
    run = _batch_run(f"`run_batch`, Ray local ({jobs} CPUs, started before)", res, len(logs))
    run.load = (load0, os.getloadavg()[0])
    return run, init_s


def decode_only(path: Path) -> tuple[float, float, int]:
    """Seconds to read + index, and to decode every record of a log (no estimation)."""
    from wsr_gtsam.io.log import LogReader

    t0 = time.perf_counter()
    with LogReader(path, preset("default").topics) as reader:
        t1 = time.perf_counter()
        n = sum(1 for _ in reader.records())
    return t1 - t0, time.perf_counter() - t1, n


def _cores() -> int:
    return len(os.sched_getaffinity(0))


def render(
    runs: list[Run],
    n: int,
    log_mb: float,
    ray_init_s: float | None,
    real: Run,
    decode: tuple[float, float, int],
    resume: Run,
) -> str:
    base = runs[0]
    pool2 = next(
        (r for r in runs if r.label.startswith("`run_batch`, pool") and r.workers == 2), None
    )
    ray_run = next((r for r in runs if "Ray" in r.label), None)
    lines = [
        "# Many logs: `wsr batch` throughput (`benchmarks/batch.py`)",
        "",
        f"Code {code_version()}, Python {platform.python_version()} on {platform.machine()}, "
        f"{_cores()} usable cores (os.cpu_count {os.cpu_count()}). **The machine is shared** "
        "with other jobs and the benchmark ran under `nice -n 10`: absolute times are noisy "
        'and only rows of this one run compare; with 2 cores, "all cores" is the 2-core '
        "pool again.",
        "",
        f"{n} simulated one-lap logs (windows 0.7 × 0.9 to 1.1 × 1.6 m, `paper` noise, "
        f"mean {log_mb:.2f} MB each), preset `default`, every result folder written with "
        "report.png, fresh output folder per row. `same`: window.json equal to the "
        "baseline's, timings aside. Peak memory: the largest peak resident set of any one "
        "worker process (the baseline: of any one `wsr optimize` process).",
        "",
        "`CPU s/log`: user + system time of the task (the baseline: of the whole process, "
        "interpreter start and imports included); `load`: the machine's 1-minute load "
        "average before → after the row, the measure of how much of the 2 cores the row "
        "really had.",
        "",
        "| run | workers | wall s | logs/min | × baseline | CPU s/log | peak MB per worker "
        "| same | load | note |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- | --- |",
    ]
    for r in [*runs, resume]:
        peak = "—" if r.peak_worker_mb is None else f"{r.peak_worker_mb:.0f}"
        cpu = "—" if r.cpu_per_log_s is None else f"{r.cpu_per_log_s:.2f}"
        load = "—" if r.load is None else f"{r.load[0]:.1f} → {r.load[1]:.1f}"
        lines.append(
            f"| {r.label} | {r.workers} | {r.wall_s:.1f} | {r.per_min:.1f} | "
            f"{r.per_min / base.per_min:.2f} | {cpu} | {peak} | {r.same_as_baseline} | "
            f"{load} | {r.note} |"
        )
    lines.append("")
    if pool2 is not None and pool2.cpu_per_log_s and base.cpu_per_log_s:
        lines += [
            f"At these CPU costs an idle machine would bound the 2-worker pool at "
            f"{2 * 60 / pool2.cpu_per_log_s:.0f} logs/min and the one-process-per-log "
            f"baseline at {60 / base.cpu_per_log_s:.0f} (one core, interpreter start and "
            "imports paid per log).",
            "",
        ]
    if ray_run is not None and pool2 is not None:
        per_task = (ray_run.wall_s - pool2.wall_s) / n
        lines += [
            f"Ray against the pool, both on 2 workers: starting the local Ray took "
            f"{ray_init_s:.1f} s (paid once per `--ray` run that starts one); with it "
            f"running, Ray's batch took {ray_run.wall_s - pool2.wall_s:+.1f} s against the "
            f"pool's ({per_task * 1000:+.0f} ms per log, "
            f"{100 * (ray_run.wall_s / pool2.wall_s - 1):+.0f} %), a worker held "
            f"{(ray_run.peak_worker_mb or 0) - (pool2.peak_worker_mb or 0):+.0f} MB more and "
            f"a task used {ray_run.cpu_per_log_s or 0:.2f} against "
            f"{pool2.cpu_per_log_s or 0:.2f} CPU s. When the load average is several times "
            "the cores, the wall-time difference is inside the noise of this machine; the "
            "start, the memory and the CPU per task are Ray's measurable costs. A pool's own "
            "start (a forkserver that imports the pipeline once) is inside its rows.",
            "",
        ]
    st = real.stage_s
    t_real = real.cpu_per_log_s or real.wall_s
    index_s, decode_s, n_rec = decode
    mb = RECORDING.stat().st_size / 1e6
    lines += [
        "## One real-sized log",
        "",
        f"`recordings/paper_900x1800.mcap` ({mb:.1f} MB, 179 s of driving, 3 laps) on one "
        f"worker: {real.wall_s:.1f} s wall, {t_real:.1f} s CPU for the task (hash, "
        "optimise, write); stage wall times "
        + ", ".join(f"{k} {v:.2f} s" for k, v in st.items())
        + f". A decode-only pass: read + index {index_s:.2f} s, decode {n_rec} records "
        f"{decode_s:.2f} s.",
        "",
        "## On paper: 10,000 logs on N Ray nodes",
        "",
    ]
    lines += _paper_scaling(t_real, mb, st, index_s + decode_s, ray_run, pool2, n)
    return "\n".join(lines) + "\n"


def _paper_scaling(
    t_log: float,
    mb: float,
    stages: dict[str, float],
    decode_s: float,
    ray_run: Run | None,
    pool2: Run | None,
    n: int,
) -> list[str]:
    n_logs, cores = 10_000, 16
    per_task = 0.0
    if ray_run is not None and pool2 is not None:
        per_task = max((ray_run.wall_s - pool2.wall_s) / n * pool2.workers, 0.0)
    cpu_h = n_logs * t_log / 3600
    total = sum(stages.values()) or 1.0
    share = {
        "reading and indexing the file": stages.get("index", 0.0) / total,
        "decoding and the estimator pass (EKF, keyframes, loops, iSAM2)": stages.get(
            "read_and_estimate", 0.0
        )
        / total,
        "the final solve, the window graph and the fits": sum(
            stages.get(k, 0.0) for k in ("solve", "window_graph", "shape")
        )
        / total,
        "writing the folder (report.png most of it)": stages.get("write", 0.0) / total,
    }
    rows = [
        f"Per log, from the row above: {t_log:.1f} CPU seconds and {mb:.1f} MB read. Its "
        "stages, as shares of the task's wall time: "
        + "; ".join(f"{k} {100 * v:.0f} %" for k, v in share.items())
        + f"; decode alone (the decode-only pass) is {decode_s:.2f} s wall, a small part. "
        f"10,000 such logs are {cpu_h:.0f} CPU hours and {n_logs * mb / 1000:.0f} GB of "
        f"reads. Nodes of {cores} cores, one task per core (memory is not the limit: a "
        "worker peaks at a few hundred MB, above), Ray's measured per-task cost added:",
        "",
        "| nodes N | cores | compute h | read rate needed MB/s |",
        "| ---: | ---: | ---: | ---: |",
    ]
    for nodes in (1, 4, 16, 64):
        c = nodes * cores
        hours = n_logs * (t_log + per_task) / c / 3600
        rows.append(f"| {nodes} | {c} | {hours:.2f} | {c * mb / t_log:.0f} |")
    rows += [
        "",
        "Where it bottlenecks, in order: (1) **the solve side is CPU in Python** — the "
        "estimator pass and the window graph are single-threaded per log and logs are "
        "independent, so throughput grows with the cores that are really free (this run "
        "cannot show it: its load average was several times its 2 cores, so the 2-worker "
        "rows did not get 2 cores; the CPU-time bound above is the better guide); (2) "
        "**storage "
        f"reads** only when the cluster reads faster than the shared file system serves: "
        f"each core wants ≈ {mb / t_log:.1f} MB/s, so a 1 GB/s file system carries about "
        f"{1000 / (mb / t_log):.0f} cores before reads dominate, and every log is read twice "
        "(the content hash, then the decode; the second from the page cache on the same "
        "node); (3) **decode** is per-core work inside (1), not a shared resource; (4) the "
        "driver: Ray schedules thousands of tasks a second and the summary of 10,000 rows "
        "is written once at the end (summary.png draws the first 400), so neither is the "
        "limit. A re-run after a code change redoes everything (the code version is in the "
        "key); a re-run after adding logs costs one hash read per finished log.",
    ]
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=20)
    ap.add_argument("--quick", action="store_true", help="4 logs, printed only")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    n = 4 if args.quick else args.logs
    with tempfile.TemporaryDirectory(prefix="wsr-batch-bench-") as tmp:
        root = Path(tmp)
        logs = make_logs(root / "logs", n)
        log_mb = sum(p.stat().st_size for p in logs) / len(logs) / 1e6
        base_dir = root / "seq"
        runs = [run_sequential(logs, base_dir)]
        runs[0].same_as_baseline = "—"
        cores = _cores()
        for jobs in sorted({1, 2, cores}):
            label = f"`run_batch`, pool of {jobs}" + (" (all cores)" if jobs == cores else "")
            out = root / f"pool{jobs}"
            runs.append(run_pool(logs, out, jobs, label))
            runs[-1].same_as_baseline = _compare(out, base_dir, logs)
        resume = run_pool(logs, root / "pool2", 2, "`run_batch`, pool of 2, all done (skips)")
        resume.same_as_baseline = _compare(root / "pool2", base_dir, logs)
        # a skipped record carries the costs of the task that made the folder, not its own
        resume.cpu_per_log_s = resume.peak_worker_mb = None
        ray_init_s = None
        try:
            import ray  # noqa: F401
        except ImportError:
            log.warning("ray is not installed: no Ray row")
        else:
            ray_run, ray_init_s = run_ray(logs, root / "ray", 2)
            ray_run.same_as_baseline = _compare(root / "ray", base_dir, logs)
            runs.append(ray_run)
        res = run_batch([RECORDING], preset("default"), out_dir=root / "real", jobs=1)
        real = _batch_run("bundled recording", res, 1)
        real.wall_s = res.records[0].wall_s or res.wall_s
        decode = decode_only(RECORDING)
        text = render(runs, n, log_mb, ray_init_s, real, decode, resume)
        shutil.rmtree(root / "seq", ignore_errors=True)
    print(text)
    if not args.quick:
        RESULT.write_text(text, encoding="utf-8")
        print(f"wrote {RESULT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
