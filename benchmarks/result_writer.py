"""CPU time of the result folder's big text files: ``frame_dots.csv`` and ``truth.tum``.

``python -m benchmarks.result_writer [--laps 1,10,55] [--repeats 3] [--out FILE]``
writes, for simulated-size inputs (per lap of the paper window: 6 862 frame dots
per stage, three stages, and 1 755 true poses at 30 Hz; dots scattered over the
window in odom metres), ``frame_dots.csv`` and ``truth.tum`` two ways in the same
run: formatted value by value in Python (``io.text`` below its Arrow threshold,
the bytes of the row-by-row writers) and a column at a time by Arrow (as
``wsr optimize`` does from 100 000 values), checks that the bytes are the same,
and reports the CPU seconds (medians of interleaved repeats; pyarrow is imported
before timing, its import is in ``cli_startup_write``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from wsr_gtsam.io import text
from wsr_gtsam.io.results import PlacedDots, format_tum, write_frame_dots

DOTS_PER_LAP = 6862  # per stage, the 10-lap simulated log's 68 623 / 10
TRUTH_PER_LAP = 1755  # true poses, 30 Hz over a 58 s lap


def _inputs(laps: int, seed: int = 1) -> tuple[dict[str, PlacedDots], np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = DOTS_PER_LAP * laps
    stamps = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 8_500_000
    dots = {
        stage: PlacedDots(
            stamps,
            np.arange(n, dtype=np.int64) // 50,
            np.where(rng.random(n) < 0.5, 1, -1).astype(np.int8),
            rng.uniform([-0.5, -0.25], [0.5, 1.65], (n, 2)),
        )
        for stage in ("measured", "ekf", "optimized")
    }
    m = TRUTH_PER_LAP * laps
    ts = 1_700_000_000_000_000_000 + np.arange(m, dtype=np.int64) * 33_333_333
    poses = np.column_stack(
        [rng.uniform(-0.5, 0.5, m), rng.uniform(-0.2, 1.6, m), rng.uniform(-np.pi, np.pi, m)]
    )
    return dots, ts, poses


def _once(folder: Path, laps: int, arrow: bool) -> tuple[float, bytes, str]:
    dots, ts, poses = _inputs(laps)
    old = text.ARROW_MIN_VALUES
    text.ARROW_MIN_VALUES = old if arrow else 1 << 62
    try:
        c = time.process_time()
        write_frame_dots(folder / "frame_dots.csv", dots)
        tum = format_tum(ts, poses)
        (folder / "truth.tum").write_text(tum, encoding="utf-8")
        cpu = time.process_time() - c
    finally:
        text.ARROW_MIN_VALUES = old
    return cpu, (folder / "frame_dots.csv").read_bytes(), tum


def main() -> None:
    import pyarrow.compute  # noqa: F401 (imported before timing)

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--laps", default="1,10,55")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    load0 = os.getloadavg()[0]
    lines = [
        "| laps | frame dots (rows) | true poses | Python CPU s | Arrow CPU s | ratio "
        "| same bytes |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for laps in [int(x) for x in a.laps.split(",") if x]:
            py: list[float] = []
            ar: list[float] = []
            same = True
            for _ in range(a.repeats):
                p_cpu, p_csv, p_tum = _once(Path(tmp), laps, arrow=False)
                a_cpu, a_csv, a_tum = _once(Path(tmp), laps, arrow=True)
                py.append(p_cpu)
                ar.append(a_cpu)
                same = same and p_csv == a_csv and p_tum == a_tum
            mp, ma = statistics.median(py), statistics.median(ar)
            lines.append(
                f"| {laps} | {3 * DOTS_PER_LAP * laps} | {TRUTH_PER_LAP * laps} | {mp:.3f} "
                f"| {ma:.3f} | {mp / ma:.1f} | {'yes' if same else 'NO'} |"
            )
            print(lines[-1], flush=True)
    text_out = "\n".join(
        [
            "# Result writer: frame_dots.csv and truth.tum, Python against Arrow formatting",
            "",
            f"`python -m benchmarks.result_writer --laps {a.laps} --repeats {a.repeats}`; "
            f"medians of {a.repeats} interleaved repeats, CPU seconds of this process; "
            f"{os.cpu_count()} cores, load average {load0:.1f} at the start, "
            f"{os.getloadavg()[0]:.1f} at the end.",
            "",
            *lines,
            "",
        ]
    )
    if a.out is not None:
        a.out.write_text(text_out, encoding="utf-8")
    print(text_out)


if __name__ == "__main__":
    main()
