"""Frame-aware window refreshes in ``wsr live``: how often, how fast, how close to the end result.

Two parts, one process, one configuration after the other (the machine is
shared: only figures of the same run compare).

**A. The bundled 3-lap recording** (``recordings/paper_900x1800.mcap``, 179 s)
through ``LiveRunner`` with the ``default`` preset at ``--rate 1.0``, refreshes
on the background thread (one asked for every 0.5 s of data, started when the
previous one is done): the issue's target, ≥ 1 refresh per second of driving.
Rows: the sliding window as shipped (``LiveOptions.window_keyframes = 150``)
and the old full refresh (``window_keyframes = 0``); plus the sliding one at
``--rate max`` refreshing in the loop every 1 s of data (each refresh's own
cost, no contention). Per row: refreshes per second of data, the longest
stretch of data between two refreshes, refresh latency (request → result),
keyframe update p99, the last refresh's window against the final batch window
of the run (which equals ``wsr optimize``) and the truth.

**B. A long simulated drive** (10 laps of the paper window, ``sim`` preset
``paper``, seed 0, ≈ 585 s, ≈ 1300 keyframes; written to a temporary file):
driven on data time, not at rate 1.0 — the estimator takes the records as
fast as it can and every 1 s of data the problem is snapshot (incrementally,
``live.snapshot.ProblemSnapshots``, as ``LiveRunner`` takes it) and refreshed by
both a full (``window_keyframes=0``) and a sliding (150) ``LiveWindowGraph``,
interleaved, so both see the same problems and the same machine load. Per
minute of driving: keyframes, variables optimised, latency (snapshot + refresh,
median / max) of each against the 1 s budget, and the corner gap sliding vs
full; then the sliding refresh's last minute against its second (median
latency, and the refreshing thread's CPU time, which the other processes on a
shared machine disturb less). A refresh over budget at rate 1.0 means the
live display falls behind.

    .venv/bin/python -m benchmarks.live_window_refresh [--quick]

prints Markdown and writes ``benchmarks/results/live_window_refresh.md``
(``--quick``: part B on 3 laps only, printed, not written).
"""

from __future__ import annotations

import argparse
import itertools
import logging
import os
import platform
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.provenance import code_version
from wsr_gtsam.config import preset
from wsr_gtsam.core.window import LiveWindowEstimate, LiveWindowGraph
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.io.log import LogReader
from wsr_gtsam.live import LiveOptions, LiveResult, LiveRunner, ReplaySource
from wsr_gtsam.live.snapshot import ProblemSnapshots
from wsr_gtsam.pipeline import mount_from, run_records

ROOT = Path(__file__).resolve().parent.parent
RECORDING = ROOT / "recordings" / "paper_900x1800.mcap"
RESULTS = ROOT / "benchmarks" / "results" / "live_window_refresh.md"
SLIDING = LiveOptions().window_keyframes


@dataclass(frozen=True)
class Row:
    name: str
    res: LiveResult
    run_s: float


def corner_rms_mm(a: np.ndarray, b: np.ndarray) -> float:
    """RMS distance (mm) between two corner sets, matched by nearest corner."""
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return float(np.sqrt(np.mean(d.min(axis=1) ** 2)) * 1e3)


# --------------------------------------------------------------------------- A: LiveRunner


def run(name: str, rate: float | None, options: LiveOptions) -> Row:
    cfg = preset("default")
    t = time.perf_counter()
    res = LiveRunner(cfg, ReplaySource(RECORDING, rate), options=options).run()
    return Row(name, res, time.perf_counter() - t)


def table(rows: list[Row]) -> str:
    head = (
        "| run | data s | wall s | refreshes | per s of data | longest gap s | first at s "
        "| seeds / failures | latency median / p99 / max ms | keyframe p99 ms "
        "| last vs final: corners RMS mm, sides mm | final vs truth corners RMS mm "
        "| final batch window s |\n"
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- | ---: | --- | ---: | ---: |\n"
    )
    out = [head]
    for r in rows:
        res = r.res
        lat = res.window_latency
        final = res.run.stages["optimized"].shape
        last = res.live_window
        if last is not None and final is not None:
            c = corner_rms_mm(np.asarray(last.shape.corners), np.asarray(final.corners))
            ds = (np.asarray(last.shape.sides_m) - np.asarray(final.sides_m)) * 1e3
            vs = f"{c:.2f}, {', '.join(f'{x:+.2f}' for x in ds)} ({last.n_keyframes} kf)"
        else:
            vs = "—"
        truth = res.run.truth_error["optimized"] if res.run.truth_error else None
        t_rms = getattr(truth, "corner_rms_m", None) if truth is not None else None
        t_txt = f"{t_rms * 1e3:.2f}" if t_rms is not None else "—"
        out.append(
            f"| {r.name} | {res.data_span_s:.1f} | {res.wall_s:.1f} | {res.window_refreshes} "
            f"| {res.window_refresh_rate:.2f} | {res.window_max_gap_s:.2f} "
            f"| {res.window_first_s:.1f} | {res.window_seeds} / {res.window_failures} "
            f"| {lat.median_ms:.0f} / {lat.p99_ms:.0f} / {lat.max_ms:.0f} "
            f"| {res.keyframe_latency.p99_ms:.1f} | {vs} | {t_txt} "
            f"| {res.run.timings_s.get('window_graph', float('nan')):.2f} |\n"
        )
    return "".join(out)


# --------------------------------------------------------------------------- B: long drive


@dataclass(frozen=True)
class Tick:
    """One refresh of both graphs on the same problem."""

    data_s: float
    n_keyframes: int
    snapshot_s: float
    full: LiveWindowEstimate
    slide: LiveWindowEstimate
    slide_cpu_s: float = 0.0  # this thread's CPU time in snapshot + sliding refresh


def make_long_log(path: Path, laps: int) -> Path:
    """``laps`` laps of the paper window (simulator defaults, noise ``paper``, seed 0)."""
    from wsr_gtsam.sim.simulate import SimConfig, simulate, write_simulation

    sim = simulate(SimConfig(laps=laps, max_duration_s=max(1800.0, 120.0 * laps)), seed=0)
    return write_simulation(sim, path)


def long_drive(path: Path, every_s: float = 1.0) -> tuple[list[Tick], LiveWindowGraph]:
    """Records as fast as possible; every ``every_s`` of data both graphs refresh (module doc)."""
    cfg = preset("default")
    full = LiveWindowGraph(cfg, window_keyframes=0)
    slide = LiveWindowGraph(cfg, window_keyframes=SLIDING)
    ticks: list[Tick] = []
    with LogReader(path, cfg.topics) as reader:
        mount, _ = mount_from(cfg, reader.mount)
        est, tracker, _ = run_records([], cfg, mount)
        snapshots = ProblemSnapshots(est, tracker)  # as LiveRunner takes them
        t0: int | None = None
        due = every_s
        for r in reader.records():
            est.add(r)
            t0 = r.stamp_ns if t0 is None else t0
            data_s = (r.stamp_ns - t0) * 1e-9
            if data_s < due:
                continue
            due += every_s
            t, c = time.perf_counter(), time.thread_time()
            try:
                problem = snapshots.take()
                snap, snap_cpu = time.perf_counter() - t, time.thread_time() - c
                a = full.update(problem)
                c = time.thread_time()
                b = slide.update(problem)
                cpu = snap_cpu + time.thread_time() - c
            except EstimationError:
                continue  # no window yet
            ticks.append(Tick(data_s, len(problem.key_stamps_ns), snap, a, b, cpu))
    return ticks, slide


def long_table(ticks: list[Tick], bin_s: float = 60.0) -> str:
    head = (
        "| data s | keyframes | variables full / sliding "
        "| full: latency median / max ms | sliding: latency median / max ms "
        "| of which snapshot ms | back to back per s full / sliding "
        "| over 1 s full / sliding | corners sliding vs full max mm |\n"
        "| --- | ---: | --- | --- | --- | ---: | --- | --- | ---: |\n"
    )
    out = [head]
    warm = [t for t in ticks if t.full.mode == "warm" and t.slide.mode == "warm"]
    edges = bin_s * np.arange(int(max(t.data_s for t in warm) // bin_s) + 2)
    for lo, hi in itertools.pairwise(edges):
        sel = [t for t in warm if lo <= t.data_s < hi]
        if not sel:
            continue
        lf = np.array([t.snapshot_s + t.full.solve_s for t in sel]) * 1e3
        ls = np.array([t.snapshot_s + t.slide.solve_s for t in sel]) * 1e3
        snap = np.array([t.snapshot_s for t in sel]) * 1e3
        gap = max(
            float(np.max(np.linalg.norm(t.full.shape.corners - t.slide.shape.corners, axis=1)))
            for t in sel
        )
        out.append(
            f"| {lo:.0f}–{hi:.0f} | {sel[0].n_keyframes}–{sel[-1].n_keyframes} "
            f"| {max(t.full.n_variables for t in sel)} / {max(t.slide.n_variables for t in sel)} "
            f"| {np.median(lf):.0f} / {lf.max():.0f} | {np.median(ls):.0f} / {ls.max():.0f} "
            f"| {np.median(snap):.0f} | {1e3 / np.median(lf):.1f} / {1e3 / np.median(ls):.1f} "
            f"| {int((lf > 1e3).sum())} / {int((ls > 1e3).sum())} "
            f"| {gap * 1e3:.2f} |\n"
        )
    lf = np.array([t.snapshot_s + t.full.solve_s for t in warm])
    ls = np.array([t.snapshot_s + t.slide.solve_s for t in warm])
    out.append(
        f"| all | {warm[0].n_keyframes}–{warm[-1].n_keyframes} "
        f"| {max(t.full.n_variables for t in warm)} / {max(t.slide.n_variables for t in warm)} "
        f"| {np.median(lf) * 1e3:.0f} / {lf.max() * 1e3:.0f} "
        f"| {np.median(ls) * 1e3:.0f} / {ls.max() * 1e3:.0f} | | "
        f"| {int((lf > 1).sum())} / {int((ls > 1).sum())} | |\n"
    )
    return "".join(out)


def flatness(ticks: list[Tick], bin_s: float = 60.0) -> str:
    """The sliding refresh's last minute against its second: median latency and CPU time."""
    warm = [t for t in ticks if t.slide.mode == "warm"]
    last_bin = int(max(t.data_s for t in warm) // bin_s)

    def med(b: int, cpu: bool) -> float:
        sel = [t for t in warm if int(t.data_s // bin_s) == b]
        v = [t.slide_cpu_s if cpu else t.snapshot_s + t.slide.solve_s for t in sel]
        return float(np.median(v)) * 1e3

    wall = (med(1, False), med(last_bin, False))
    cpu = (med(1, True), med(last_bin, True))
    lo, hi = bin_s * last_bin, bin_s * (last_bin + 1)
    return (
        f"Sliding refresh, last minute ({lo:.0f}–{hi:.0f} s) against the second (60–120 s), "
        f"medians: latency {wall[1]:.0f} / {wall[0]:.0f} ms = **{wall[1] / wall[0]:.2f}×**; "
        f"CPU time of the refreshing thread (snapshot + refresh; less sensitive to the other "
        f"processes on the machine) {cpu[1]:.0f} / {cpu[0]:.0f} ms = "
        f"**{cpu[1] / cpu[0]:.2f}×**.\n"
    )


def long_summary(ticks: list[Tick], slide: LiveWindowGraph) -> str:
    """The sums: refresh seconds per second of data (> 1: cannot keep up at rate 1.0)."""
    span = ticks[-1].data_s - ticks[0].data_s
    busy_f = sum(t.snapshot_s + t.full.solve_s for t in ticks)
    busy_s = sum(t.snapshot_s + t.slide.solve_s for t in ticks)
    last = ticks[-1]
    gap = float(np.max(np.linalg.norm(last.full.shape.corners - last.slide.shape.corners, axis=1)))
    return (
        f"{len(ticks)} refreshes of each over {span:.0f} s of data (one per 1 s from the first "
        f"window on). Refresh time per second of data: full {busy_f / span:.2f} s, sliding "
        f"{busy_s / span:.2f} s (the full one's share grows with the drive: see the "
        "last bins; back to back at rate 1.0 a refresh rate is 1 / its latency). "
        f"Sliding: {slide.n_seeds} seed, {slide.n_resummaries} re-summaries, "
        f"{slide.n_dropped} late factors dropped; last refresh ({last.n_keyframes} kf) "
        f"corners {gap * 1e3:.2f} mm (max) from the full one, calibration "
        f"{np.max(np.abs(last.full.calibration - last.slide.calibration)):.1e} apart.\n"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="part B on 3 laps only, not written")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    text = (
        "# Live frame-aware window refreshes (`benchmarks/live_window_refresh.py`)\n\n"
        f"Preset `default`, {platform.python_version()} on {platform.machine()} (2 shared "
        "cores; figures of one run compare, absolute times are noisy). Sliding: "
        f"`LiveOptions.window_keyframes = {SLIDING}` (the default); full: 0, every "
        "keyframe optimised on every refresh (the behaviour before the sliding window).\n\n"
    )
    if not args.quick:
        rows = [
            run(f"rate 1.0, thread, sliding ({SLIDING})", 1.0, LiveOptions()),
            run("rate 1.0, thread, full", 1.0, LiveOptions(window_keyframes=0)),
            run(
                f"rate max, in loop (1 s of data), sliding ({SLIDING})",
                None,
                LiveOptions(window_thread=False, window_refresh_s=1.0),
            ),
        ]
        text += (
            f"## A. `{RECORDING.relative_to(ROOT)}` through `LiveRunner`\n\n"
            "Latency: request (data snapshot) → result, including the problem snapshot "
            "and any wait for the GIL. `longest gap`: data seconds between two refreshes' "
            "snapshots (from the last one to the end of data included). Seeds: batch "
            "solves of the prefix (the first refresh, and after a failure); failures: "
            "requests with no window yet (too little of the frame seen for the initial "
            "fit).\n\n" + table(rows) + "\n"
        )
    laps = 3 if args.quick else 10
    with tempfile.TemporaryDirectory() as tmp:
        log_path = make_long_log(Path(tmp) / "long.mcap", laps)
        ticks, slide = long_drive(log_path)
    text += (
        f"## B. A simulated {laps}-lap drive on data time\n\n"
        "Paper window, simulator noise `paper`, seed 0. Records as fast as the "
        "estimator takes them; every 1 s of data one problem snapshot, refreshed by "
        "the full and then the sliding graph (each warm-started from its own previous "
        "solution). Latency = snapshot + refresh, against the 1 s of data between two "
        "refreshes. `variables`: the most optimised by one refresh in the bin.\n\n"
        + long_table(ticks)
        + "\n"
        + flatness(ticks)
        + "\n"
        + long_summary(ticks, slide)
    )
    load = os.getloadavg()[0]
    text += f"\nLoad average (1 min) at the end of the run: {load:.1f} on {os.cpu_count()} cores.\n"
    text += f"Code: {code_version()}.\n"
    print(text)
    if not args.quick:
        RESULTS.write_text(text, encoding="utf-8")


if __name__ == "__main__":
    main()
