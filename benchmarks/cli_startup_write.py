"""Start-up of ``wsr``, the fixed costs of ``wsr optimize`` on the bundled recording, and
its writing stage.

``python -m benchmarks.cli_startup_write [--repeats K] [--out FILE]`` times, in
fresh interpreters:

* ``wsr --help`` and ``wsr optimize --help`` (wall time of the whole process);
* the CPU time of each import on the ``wsr optimize`` path, one fresh interpreter
  per row, each measured after the rows above it were imported (so a row is what
  it adds): Typer's Pydantic coercion layer (built when a command runs), NumPy,
  GTSAM, the SciPy parts the fits use, the rest of ``wsr_gtsam.pipeline`` (the
  log reader's ROS type store, MCAP, the project's modules), and those the write
  adds (jsonschema always, pyarrow only for files of 100 000 values or more);
* ``wsr optimize recordings/paper_900x1800.mcap``: wall and CPU time of the whole
  process (interpreter, imports and the report process included) against the
  read+decode floor of the same log in the same round, measured two ways: as
  ``benchmarks.pipeline.read_decode`` does it (in a process that has already
  imported the reader: no interpreter start-up, no imports) and as a fresh
  interpreter that imports the reader and reads the log (start-up included);
* which heavy libraries ``wsr optimize --no-report`` and ``wsr optimize`` import
  (gtsam, rerun, matplotlib, the drivers);
* the ``write`` stage on the bundled recording: wall (as ``wsr optimize`` prints
  it) and the CPU time of this process, with ``report.png`` drawn by the report
  process (as ``wsr optimize`` does), drawn in this process after the other files,
  without it, and the drawing of the report alone in a process that has
  matplotlib loaded.

Medians of K interleaved repeats; the Markdown table goes to ``--out`` (JSON beside it).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
LOG = ROOT / "recordings" / "paper_900x1800.mcap"
HEAVY = ("gtsam", "rerun", "matplotlib", "drivers")

_OPTIMIZE = """
import json, sys, time
HEAVY = ("gtsam", "rerun", "matplotlib", "drivers")
from wsr_gtsam.config import preset
from wsr_gtsam.pipeline import optimize_log, write_outputs, write_report
mode, out = sys.argv[2], sys.argv[3]
if mode == "inline":  # the report drawn in this process after the other files
    res = optimize_log(sys.argv[1], preset("default"), out_dir=None)
    t, c = time.perf_counter(), time.process_time()
    write_outputs(res, out, report=True)
    write, write_cpu = time.perf_counter() - t, time.process_time() - c
else:  # as wsr optimize: the report process started with the run
    import wsr_gtsam.pipeline as pl
    cpu = {}
    inner = pl.write_outputs
    def timed(*a, **k):
        c = time.process_time()
        try:
            return inner(*a, **k)
        finally:
            cpu["write"] = time.process_time() - c
    pl.write_outputs = timed
    res = optimize_log(sys.argv[1], preset("default"), out_dir=out, report=mode == "report")
    write, write_cpu = res.timings_s["write"], cpu["write"]
heavy = sorted({m.split(".")[0] for m in sys.modules} & set(HEAVY))
t = time.perf_counter()
if mode == "report":
    write_report(res, out + "/again.png")
draw = time.perf_counter() - t
print(json.dumps({"write": write, "write_cpu": write_cpu, "draw_again": draw, "heavy": heavy}))
"""

# each step's CPU seconds in one fresh interpreter, every step importing on top of the last
_IMPORTS = """
import json, time
steps = [
    ("typer", "import typer"),
    ("typer's Pydantic coercion (typer._adapters)", "import typer._adapters"),
    ("numpy", "import numpy"),
    ("gtsam", "import gtsam"),
    ("scipy.spatial + scipy.sparse.csgraph", "import scipy.spatial, scipy.sparse.csgraph"),
    ("rest of wsr_gtsam.pipeline (ROS types, MCAP, the project)", "import wsr_gtsam.pipeline"),
    ("jsonschema (window.json validation, at the write)", "import jsonschema"),
    ("pyarrow + pyarrow.compute (files of >= 100k values only)", "import pyarrow.compute"),
]
out = {}
for name, stmt in steps:
    c = time.process_time()
    exec(stmt)
    out[name] = time.process_time() - c
print(json.dumps(out))
"""

_READ_FRESH = """
import sys
from wsr_gtsam.config import preset
from wsr_gtsam.io.log import LogReader
with LogReader(sys.argv[1], preset("default").topics) as reader:
    n = sum(1 for _ in reader.records())
assert n > 0
"""


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    env["COLUMNS"] = "400"
    return env


def _run(args: list[str]) -> tuple[float, float, str]:
    """Wall and CPU (user + system, children included) seconds of a process; its stdout."""
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    done = subprocess.run(args, check=True, capture_output=True, text=True, env=_env(), cwd=ROOT)
    wall = time.perf_counter() - t
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
    return wall, cpu, done.stdout


def _optimize(mode: str) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as d:
        out = _run([sys.executable, "-c", _OPTIMIZE, str(LOG), mode, d])[2]
    return dict(json.loads(out.strip().splitlines()[-1]))


def _timings(stdout: str) -> dict[str, float]:
    from benchmarks.pipeline import _parse_timings

    return _parse_timings(stdout)


def main() -> None:
    from benchmarks.pipeline import read_decode

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks/results/cli_startup_write.md")
    a = ap.parse_args()
    cli = [sys.executable, "-m", "wsr_gtsam.cli"]
    rows: dict[str, list[float]] = {}
    imports: dict[str, list[float]] = {}
    stages: dict[str, list[float]] = {}
    heavy: dict[str, list[str]] = {}

    def add(name: str, v: float) -> None:
        rows.setdefault(name, []).append(v)

    read_decode(LOG)  # the reader imported and the file in the page cache before round 1
    load0 = os.getloadavg()[0]
    for _ in range(a.repeats):
        add("python -c pass: wall (s)", _run([sys.executable, "-c", "pass"])[0])
        add("python -c 'import typer': wall (s)", _run([sys.executable, "-c", "import typer"])[0])
        add("wsr --help: wall (s)", _run([*cli, "--help"])[0])
        add("wsr optimize --help: wall (s)", _run([*cli, "optimize", "--help"])[0])
        for k, v in json.loads(_run([sys.executable, "-c", _IMPORTS])[2]).items():
            imports.setdefault(k, []).append(float(v))
        # the bundled recording, end to end, against its read+decode floor
        rd, rd_cpu = read_decode(LOG)
        add("read+decode, warm process (benchmarks.pipeline.read_decode): wall (s)", rd)
        add("read+decode, warm process: CPU (s)", rd_cpu)
        w, c, _ = _run([sys.executable, "-c", _READ_FRESH, str(LOG)])
        add("read+decode, fresh interpreter (start-up and imports included): wall (s)", w)
        add("read+decode, fresh interpreter: CPU (s)", c)
        with tempfile.TemporaryDirectory() as d:
            w, c, out = _run([*cli, "optimize", str(LOG), "--out", str(Path(d) / "r")])
        add("wsr optimize bundled recording: wall (s)", w)
        add("wsr optimize bundled recording: CPU, report process included (s)", c)
        add("wsr optimize wall / read+decode wall (warm)", w / rd)
        add("wsr optimize CPU / read+decode CPU (warm)", c / rd_cpu)
        for k, v in _timings(out).items():
            stages.setdefault(k, []).append(v)
        background = _optimize("report")
        inline = _optimize("inline")
        without = _optimize("none")
        add("write, report.png by the report process: wall (s)", float(background["write"]))
        add("write, report.png by the report process: CPU here (s)", float(background["write_cpu"]))
        add("write, report.png drawn here after the other files: wall (s)", float(inline["write"]))
        add("write, --no-report: wall (s)", float(without["write"]))
        add("write, --no-report: CPU (s)", float(without["write_cpu"]))
        add(
            "report.png drawn again, in-process, matplotlib loaded: wall (s)",
            float(background["draw_again"]),
        )
        heavy = {"optimize": background["heavy"], "optimize --no-report": without["heavy"]}
    load1 = os.getloadavg()[0]

    def table(d: dict[str, list[float]], what: str) -> list[str]:
        out = [f"| {what} | median | min | max |", "| --- | --- | --- | --- |"]
        for name, v in d.items():
            out.append(f"| {name} | {statistics.median(v):.3f} | {min(v):.3f} | {max(v):.3f} |")
        return out

    lines = [
        "# wsr start-up, fixed costs and writing",
        "",
        f"`python -m benchmarks.cli_startup_write --repeats {a.repeats}`, on "
        f"`{LOG.relative_to(ROOT)}` (default preset), {os.cpu_count()} cores; "
        f"medians (min–max) of {a.repeats} interleaved repeats, each a fresh interpreter; "
        f"load average {load0:.1f} at the start, {load1:.1f} at the end (the host is shared: "
        "compare rows of the same run, and read CPU rows on a loaded host).",
        "",
        *table(rows, "what"),
        "",
        "Stage seconds `wsr optimize` printed on the bundled recording (wall):",
        "",
        *table(stages, "stage"),
        "",
        "CPU seconds each import adds on the `wsr optimize` path (fresh interpreter, in "
        "this order):",
        "",
        *table(imports, "import"),
        "",
        "Heavy libraries imported in the main process (of " + ", ".join(HEAVY) + "):",
        "",
    ]
    for name, mods in heavy.items():
        lines.append(f"* `wsr {name}`: {', '.join(mods) or 'none'}")
    lines.append("")
    a.out.write_text("\n".join(lines), encoding="utf-8")
    doc = {"rows": rows, "stages": stages, "imports": imports, "heavy": heavy,
           "load": [load0, load1], "repeats": a.repeats}  # fmt: skip
    a.out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
