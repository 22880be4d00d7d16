"""Recorder start-up: seconds from calling ``record`` to the first message in the log.

Emulated RPLIDAR and Dynamixel devices on pseudo-terminals (``drivers/emulators``) on
the real clock; each trial records 2 s to a temporary file and reads back the log
time of its first message. ``python -m benchmarks.recorder_startup [--trials 5]``
prints the figures and writes ``benchmarks/results/recorder_startup.md``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "recorder_startup.md"


def trial(directory: Path, *, cli: bool = False) -> tuple[float, float]:
    """(start-up s, first odometry s) of one 2 s recording with emulated devices; with
    ``cli`` through ``wsr record`` in a new process (interpreter start-up included)."""
    from mcap.reader import make_reader

    from drivers.emulators.dynamixel import DynamixelEmulator
    from drivers.emulators.rplidar import RPLidarEmulator
    from drivers.emulators.world import World
    from drivers.recorder import record

    window = np.array([[0.0, 0.0], [0.8, 0.0], [0.8, 0.55], [0.0, 0.55]])
    world = World(window, (0.17, 0.15, 0.0), noise="paper")
    lidar = RPLidarEmulator(str(directory / "ttyLIDAR"), world)
    base = DynamixelEmulator(str(directory / "ttyBASE"), world)
    lidar.start()
    base.start()
    out = directory / "rec.mcap"
    try:
        t0 = time.time_ns()
        if cli:
            cmd = [sys.executable, "-m", "wsr_gtsam.cli", "record", str(out)]
            cmd += ["--lidar", str(lidar.link), "--base", str(base.link), "--duration", "2"]
            subprocess.run(cmd, check=True, capture_output=True, env=dict(os.environ))
        else:
            record(str(lidar.link), str(base.link), out, 2.0)
    finally:
        lidar.close()
        base.close()
    with out.open("rb") as f:
        times = [
            (m.log_time, c.topic)
            for _, c, m in make_reader(f).iter_messages(log_time_order=False)
            if c.topic != "/tf_static"
        ]
    first = min(t for t, _ in times)
    odom = min(t for t, topic in times if topic == "/odom")
    return (first - t0) * 1e-9, (odom - t0) * 1e-9


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    rows, cli_rows = [], []
    for _ in range(args.trials):
        with tempfile.TemporaryDirectory(prefix="wsr-rec-") as tmp:
            rows.append(trial(Path(tmp)))
        with tempfile.TemporaryDirectory(prefix="wsr-rec-") as tmp:
            cli_rows.append(trial(Path(tmp), cli=True))
    first = [r[0] for r in rows]
    first_cli = [r[0] for r in cli_rows]
    lines = [
        "# Recorder start-up: from `record()` to the first message in the log",
        "",
        f"`python -m benchmarks.recorder_startup --trials {args.trials}`: emulated RPLIDAR and"
        " Dynamixel devices on pseudo-terminals, real clock, 2 s recordings.",
        "",
        "| trial | `record()`: first message (s) | first /odom (s) |"
        " `wsr record`: first message (s) | first /odom (s) |",
        "| --- | --- | --- | --- | --- |",
        *[
            f"| {i + 1} | {a:.3f} | {b:.3f} | {c:.3f} | {d:.3f} |"
            for i, ((a, b), (c, d)) in enumerate(zip(rows, cli_rows, strict=True))
        ],
        "",
        f"Median {statistics.median(first):.2f} s (worst {max(first):.2f} s) from `record()`,"
        f" {statistics.median(first_cli):.2f} s (worst {max(first_cli):.2f} s) from starting"
        " `wsr record` (the interpreter and its imports included) to the first message.",
        "",
    ]
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
