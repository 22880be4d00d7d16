"""Start-up of ``wsr`` and the writing stage of ``wsr optimize``.

``python -m benchmarks.cli_startup_write [--repeats K] [--out FILE]`` times, in
fresh interpreters:

* ``wsr --help`` and ``wsr optimize --help`` (wall time of the whole process);
* which heavy libraries ``wsr optimize --no-report`` and ``wsr optimize``
  import (gtsam, rerun, matplotlib, the drivers);
* the ``write`` timing ``wsr optimize`` reports on the bundled recording: with
  ``report.png`` drawn by the report process (as ``wsr optimize`` does), drawn in
  this process after the other files (as before), without it, and the drawing of
  the report alone in a process that has matplotlib loaded.

Medians of K interleaved repeats; the Markdown table goes to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOG = ROOT / "recordings" / "paper_900x1800.mcap"
HEAVY = ("gtsam", "rerun", "matplotlib", "drivers")

_OPTIMIZE = """
import json, sys, time
HEAVY = ("gtsam", "rerun", "matplotlib", "drivers")
from wsr_gtsam.config import preset
from wsr_gtsam.pipeline import optimize_log, write_outputs, write_report
mode, out = sys.argv[2], sys.argv[3]
if mode == "inline":  # the report drawn in this process after the other files (before)
    res = optimize_log(sys.argv[1], preset("default"), out_dir=None)
    t = time.perf_counter()
    write_outputs(res, out, report=True)
    write = time.perf_counter() - t
else:  # as wsr optimize: the report process started with the run
    res = optimize_log(sys.argv[1], preset("default"), out_dir=out, report=mode == "report")
    write = res.timings_s["write"]
heavy = sorted({m.split(".")[0] for m in sys.modules} & set(HEAVY))
t = time.perf_counter()
if mode == "report":
    write_report(res, out + "/again.png")
draw = time.perf_counter() - t
print(json.dumps({"write": write, "draw_again": draw, "heavy": heavy}))
"""


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def _wall(args: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(args, check=True, capture_output=True, env=_env(), cwd=ROOT)
    return time.perf_counter() - t


def _optimize(mode: str) -> dict[str, object]:
    with tempfile.TemporaryDirectory() as d:
        out = subprocess.run(
            [sys.executable, "-c", _OPTIMIZE, str(LOG), mode, d],
            check=True, capture_output=True, text=True, env=_env(), cwd=ROOT,
        )  # fmt: skip
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/cli_startup_write.md")
    a = ap.parse_args()
    cli = [sys.executable, "-m", "wsr_gtsam.cli"]
    rows: dict[str, list[float]] = {
        "floor: python -c 'import typer' (s)": [],
        "wsr --help (s)": [],
        "wsr optimize --help (s)": [],
        "write, report.png by the report process (s)": [],
        "write, report.png drawn here after the other files (before) (s)": [],
        "write, --no-report (s)": [],
        "report.png drawn again, in-process, matplotlib loaded (s)": [],
    }
    heavy: dict[str, list[str]] = {}
    for _ in range(a.repeats):
        rows["floor: python -c 'import typer' (s)"].append(
            _wall([sys.executable, "-c", "import typer"])
        )
        rows["wsr --help (s)"].append(_wall([*cli, "--help"]))
        rows["wsr optimize --help (s)"].append(_wall([*cli, "optimize", "--help"]))
        background = _optimize("report")
        inline = _optimize("inline")
        without = _optimize("none")
        rows["write, report.png by the report process (s)"].append(float(background["write"]))  # type: ignore[arg-type]
        rows["write, report.png drawn here after the other files (before) (s)"].append(
            float(inline["write"])  # type: ignore[arg-type]
        )
        rows["report.png drawn again, in-process, matplotlib loaded (s)"].append(
            float(background["draw_again"])  # type: ignore[arg-type]
        )
        rows["write, --no-report (s)"].append(float(without["write"]))  # type: ignore[arg-type]
        heavy = {"optimize": background["heavy"], "optimize --no-report": without["heavy"]}  # type: ignore[dict-item]
    lines = [
        "# wsr start-up and writing",
        "",
        f"`python -m benchmarks.cli_startup_write --repeats {a.repeats}`, on "
        f"`{LOG.relative_to(ROOT)}` (default preset), {os.cpu_count()} cores; "
        f"medians (min–max) of {a.repeats} interleaved repeats, each a fresh interpreter; "
        f"load average at the end {os.getloadavg()[0]:.1f} (the host is shared: compare "
        "rows with the floor of the same run, not across runs).",
        "",
        "| what | median | min | max |",
        "| --- | --- | --- | --- |",
    ]
    for name, v in rows.items():
        lines.append(f"| {name} | {statistics.median(v):.3f} | {min(v):.3f} | {max(v):.3f} |")
    lines += ["", "Heavy libraries imported in the main process (of " + ", ".join(HEAVY) + "):", ""]
    for name, mods in heavy.items():
        lines.append(f"* `wsr {name}`: {', '.join(mods) or 'none'}")
    lines.append("")
    a.out.write_text("\n".join(lines), encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
