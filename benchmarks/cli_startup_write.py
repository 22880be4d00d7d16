"""Start-up of ``wsr`` and the writing stage of ``wsr optimize``.

``python -m benchmarks.cli_startup_write [--repeats K] [--out FILE]`` times, in
fresh interpreters:

* ``wsr --help`` and ``wsr optimize --help`` (wall time of the whole process);
* which heavy libraries ``wsr optimize --no-report`` and ``wsr optimize``
  import (gtsam, rerun, matplotlib, the drivers);
* the ``write`` timing ``wsr optimize`` reports on the bundled recording, with
  and without ``report.png``, and the drawing of the report alone.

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
from wsr_gtsam.pipeline import optimize_log, write_report
report = sys.argv[2] == "report"
res = optimize_log(sys.argv[1], preset("default"), out_dir=sys.argv[3], report=report)
t = time.perf_counter()
if report:
    write_report(res, sys.argv[3] + "/again.png")
draw = time.perf_counter() - t
heavy = sorted({m.split(".")[0] for m in sys.modules} & set(HEAVY))
print(json.dumps({"write": res.timings_s["write"], "draw_again": draw, "heavy": heavy}))
"""


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def _wall(args: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(args, check=True, capture_output=True, env=_env(), cwd=ROOT)
    return time.perf_counter() - t


def _optimize(report: bool) -> dict[str, object]:
    with tempfile.TemporaryDirectory() as d:
        out = subprocess.run(
            [sys.executable, "-c", _OPTIMIZE, str(LOG), "report" if report else "none", d],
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
        "write, report.png (s)": [],
        "write, --no-report (s)": [],
        "report.png drawn again (s)": [],
    }
    heavy: dict[str, list[str]] = {}
    for _ in range(a.repeats):
        rows["floor: python -c 'import typer' (s)"].append(
            _wall([sys.executable, "-c", "import typer"])
        )
        rows["wsr --help (s)"].append(_wall([*cli, "--help"]))
        rows["wsr optimize --help (s)"].append(_wall([*cli, "optimize", "--help"]))
        with_report = _optimize(True)
        without = _optimize(False)
        rows["write, report.png (s)"].append(float(with_report["write"]))  # type: ignore[arg-type]
        rows["report.png drawn again (s)"].append(float(with_report["draw_again"]))  # type: ignore[arg-type]
        rows["write, --no-report (s)"].append(float(without["write"]))  # type: ignore[arg-type]
        heavy = {"optimize": with_report["heavy"], "optimize --no-report": without["heavy"]}  # type: ignore[dict-item]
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
    lines += ["", "Heavy libraries imported (of " + ", ".join(HEAVY) + "):", ""]
    for name, mods in heavy.items():
        lines.append(f"* `wsr {name}`: {', '.join(mods) or 'none'}")
    lines.append("")
    a.out.write_text("\n".join(lines), encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
