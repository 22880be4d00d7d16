"""Benchmark entry point: ``python -m benchmarks.run [--quick] [--out DIR] [--repeats K]``.

Every solver gets the identical graph and initial estimate (``graphs.py``); each (case,
solver) runs in its own subprocess (``worker.py``) for wall time (median of K repeats)
and peak memory, except in ``--quick`` mode, which runs tiny cases in-process in seconds
(memory not measured). The plain dense solver is skipped, and the table says so, where
its predicted time exceeds ``--plain-limit-s`` or its dense matrices would not fit in
half the available memory. Speed claims are ratios to GTSAM LM on the same case in the
same run. Writes ``results.md``, ``results.json`` and ``time_vs_keyframes.png`` to the
output folder, and (full runs into the default folder) the table into
``benchmarks/README.md`` with the machine it ran on.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from benchmarks.graphs import (
    Case,
    load_city10000,
    load_toro,
    recording_case,
    save_case,
    simulated_case,
)
from benchmarks.provenance import code_version
from benchmarks.solvers import LABELS, SOLVERS, available, g2o_loop_is_exact, window_applicable
from benchmarks.worker import REPEAT_BUDGET_S
from wsr_gtsam.config import preset
from wsr_gtsam.errors import EstimationError, WsrError

log = logging.getLogger("benchmarks")

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DEFAULT_OUT = HERE / "results"
QUICK_OUT = HERE.parent / "results" / "bench-quick"  # top-level results/ is git-ignored

COLUMNS = (
    "case",
    "N",
    "loops",
    "solver",
    "time s",
    "× LM",
    "peak MB",
    "iters",
    "J (eq. 16)",
    "χ²",
    "traj RMS mm",
    "side err mm",
    "corner RMS mm",
    "note",
)


# --------------------------------------------------------------------------- machine


def machine() -> dict[str, str]:
    """CPU model, cores, memory, Python and library versions of this run."""
    import scipy

    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    out = {
        "cpu": cpu,
        "cores": str(os.cpu_count()),
        "memory_GB": f"{_mem_kb('MemTotal') / 1e6:.1f}",
        "python": platform.python_version(),
        "gtsam": _version("gtsam"),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
    }
    out["code"] = code_version()
    for mod in ("pyceres", "g2o"):
        try:
            m = __import__(mod)
            out[mod] = str(getattr(m, "__version__", "installed"))
        except Exception:
            out[mod] = "not installed"
    return out


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"


def _mem_kb(key: str) -> float:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith(key + ":"):
                return float(line.split()[1])
    except OSError:
        pass
    return float("nan")


# --------------------------------------------------------------------------- plain limits


def calibrate_plain() -> dict[str, float]:
    """Dense solve rate (flop/s) and per-term Python cost of the plain solver, measured now."""
    from wsr_gtsam.core.model import relative_pose_jacobians

    n = 900
    A = np.random.default_rng(0).standard_normal((n, n))
    A = A @ A.T + n * np.eye(n)
    b = np.ones(n)
    t0 = time.perf_counter()
    for _ in range(3):
        np.linalg.solve(A, b)
        np.linalg.inv(A)
    flops = 3 * (2 / 3 * n**3 + 2 * n**3) / (time.perf_counter() - t0)
    xa, xb, W, H = np.zeros(3), np.ones(3), np.eye(3), np.zeros((30, 30))
    t0 = time.perf_counter()
    for _ in range(2000):
        Ga, Gb = relative_pose_jacobians(xa, xb)
        for M in (Ga.T @ W @ Ga, Gb.T @ W @ Gb, Ga.T @ W @ Gb, Gb.T @ W @ Ga):
            H[0:3, 0:3] += M
    per_term = (time.perf_counter() - t0) / 2000
    return {"flops": flops, "per_term_s": per_term}


def plain_prediction(
    case: Case, cal: dict[str, float], iterations: int = 10
) -> tuple[float, float]:
    """Predicted plain-solver seconds and bytes: ``iterations`` dense solves plus one inverse
    of the 3N × 3N normal matrix, and the Python loop over every term per iteration."""
    m = 3 * case.n
    terms = len(case.graph.between) + len(case.graph.loops) + 1
    t = iterations * (terms * cal["per_term_s"] + (2 / 3) * m**3 / cal["flops"])
    t += 2 * m**3 / cal["flops"]
    return t, 3.0 * 8.0 * m * m  # H, its factor and the inverse


# --------------------------------------------------------------------------- scoring


def score(
    case: Case, poses: np.ndarray, shape: dict[str, Any] | None = None
) -> dict[str, float | None]:
    """J, χ², trajectory RMS against the reference, window side/corner errors.

    The window is ``shape`` when the solver reports its own (the frame-aware
    estimator), else ``fit_window`` on the frame dots placed by ``poses``.
    """
    from wsr_gtsam.core.graph import pose_values, to_gtsam
    from wsr_gtsam.core.plain import paper_cost

    g, _ = to_gtsam(case.graph)
    out: dict[str, float | None] = {
        "J": paper_cost(case.graph, poses),
        "chi2": 2.0 * float(g.error(pose_values(poses))),
        "traj_rms_m": None,
        "side_err_m": None,
        "corner_rms_m": None,
    }
    if case.reference is not None:
        d = poses[:, :2] - case.reference[:, :2]
        out["traj_rms_m"] = float(np.sqrt(np.mean(np.sum(d**2, axis=1))))
    if (
        case.dots_keyframe is not None
        and case.dots_offset is not None
        and case.truth_corners is not None
    ):
        from wsr_gtsam.core.geometry import compose_points
        from wsr_gtsam.core.metrics import corner_errors
        from wsr_gtsam.core.shape import fit_window

        xy = compose_points(poses[case.dots_keyframe], case.dots_offset)
        try:
            fitted: Any
            if shape is not None:
                fitted = SimpleNamespace(
                    kind=shape["kind"],
                    corners=np.asarray(shape["corners"], float),
                    sides_m=np.asarray(shape["sides_m"], float),
                )
            else:
                fitted = fit_window(xy, preset(case.kind).shape)
            sides, rms = corner_errors(fitted, case.truth_corners)
            out["side_err_m"] = float(np.max(np.abs(sides)))
            out["corner_rms_m"] = float(rms)
        except EstimationError as exc:
            log.warning("%s: no window fit (%s)", case.name, exc)
    return out


# --------------------------------------------------------------------------- running


def run_one(
    case: Case,
    case_path: Path,
    solver: str,
    repeats: int,
    timeout_s: float,
    inprocess: bool,
    tmp: Path,
) -> dict[str, Any]:
    """One (case, solver): measured numbers and scores, or why it did not run."""
    if inprocess:
        from benchmarks.worker import measure

        try:
            out, poses = measure(case_path, solver, repeats)
        except (WsrError, np.linalg.LinAlgError) as exc:
            return {"solver": solver, "status": f"failed: {exc}"}
        out["peak_mem_bytes"] = None  # not meaningful inside the benchmark process
    else:
        stem = tmp / f"{case_path.stem}_{solver}"
        cmd = [
            sys.executable,
            "-m",
            "benchmarks.worker",
            str(case_path),
            solver,
            str(repeats),
            str(stem),
        ]
        try:
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return {"solver": solver, "status": f"stopped after {timeout_s:.0f} s (timeout)"}
        if proc.returncode != 0:
            tail = (proc.stderr.strip().splitlines() or [""])[-1][:120]
            why = f"signal {-proc.returncode}" if proc.returncode < 0 else f"exit {proc.returncode}"
            return {"solver": solver, "status": f"crashed ({why}) {tail}".strip()}
        out = json.loads(stem.with_suffix(".json").read_text())
        poses = np.load(stem.with_suffix(".npy"))
    out["status"] = "ok"
    out.update(score(case, poses, out.get("shape")))
    return out


def build_cases(quick: bool) -> list[Case]:
    """The benchmark graphs, smallest first (see module ``graphs``)."""
    t0 = time.perf_counter()
    cases: list[Case] = []
    if quick:
        cases.append(simulated_case(1, "paper", scans=False))
        cases.append(simulated_case(1, "default", scans=True))  # the window row
        cases.append(load_toro("w100.graph"))
        return cases
    for laps in (1, 3, 10):
        cases.append(simulated_case(laps, "paper", scans=True))
    # scans off (ray casting would dominate): the solver rows need only the pose graph
    for laps in (30, 100):
        cases.append(simulated_case(laps, "paper", scans=False))
    for kd in (0.02, 0.10):
        cases.append(simulated_case(3, "paper", keyframe_distance_m=kd, scans=True))
    # the default preset's core graph; its window row is the frame-aware estimator
    for laps in (1, 3, 10):
        cases.append(simulated_case(laps, "default", scans=True))
    recordings = sorted((ROOT / "recordings").glob("*.mcap"))
    runs = [(rec, "paper") for rec in recordings]
    runs += [(rec, "default") for rec in recordings if rec.stem == "paper_900x1800"]
    for rec, name in runs:
        try:
            cases.append(recording_case(rec, name))
        except WsrError as exc:
            log.warning("recording %s (%s) skipped: %s", rec.name, name, exc)
    cases.append(load_toro("w100.graph"))
    cases.append(load_toro("w10000.graph"))
    cases.append(load_city10000())
    log.info("built %d cases in %.1f s", len(cases), time.perf_counter() - t0)
    return cases


def run(
    out_dir: Path,
    *,
    quick: bool,
    repeats: int,
    plain_limit_s: float,
    timeout_s: float,
    pipeline_laps: int,
) -> dict[str, Any]:
    """Run everything and write the outputs; returns the results as stored in JSON."""
    from benchmarks.pipeline import make_log, run_pipeline

    t_run = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    cal = calibrate_plain()
    mem_avail = _mem_kb("MemAvailable") * 1024
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="wsr-bench-") as td:
        tmp = Path(td)
        for ci, case in enumerate(build_cases(quick)):
            path = save_case(case, tmp / f"case{ci}.npz")
            for solver in SOLVERS:
                if solver == "window" and not window_applicable(case):
                    continue  # a row only where the frame-aware estimator can run
                base = {"case": case.name, "kind": case.kind, "N": case.n, "loops": case.n_loops}
                why = available(solver)
                if why is None and solver == "g2o" and not g2o_loop_is_exact(case.graph):
                    why = "loop terms not expressible as EdgeSE2"
                if why is None and solver == "plain":
                    t_pred, b_pred = plain_prediction(case, cal)
                    if t_pred > plain_limit_s or b_pred > 0.5 * mem_avail:
                        why = (
                            f"not run: predicted {t_pred:.0f} s, {b_pred / 1e9:.1f} GB dense "
                            f"(limits {plain_limit_s:.0f} s, {0.5 * mem_avail / 1e9:.1f} GB)"
                        )
                if why is not None:
                    rows.append({**base, "solver": solver, "status": why})
                    continue
                # the bare iSAM2 row is for scale only: it gets the plain solver's limit
                short = solver in ("plain", "isam2_plain")
                limit = min(timeout_s, 3 * plain_limit_s) if short else timeout_s
                r = run_one(case, path, solver, repeats, limit, quick, tmp)
                rows.append({**base, **r})
                log.info("%s / %s: %s %s", case.name, solver, r["status"], r.get("time_s", ""))
        log_path = make_log(tmp / "pipeline.mcap", pipeline_laps)
        pipes = {}
        for name in ("paper",):
            p = run_pipeline(log_path, preset_name=name, repeats=1)
            pipes[name] = {
                **p.__dict__,
                "total_s": p.total_s,
                "real_time_factor": p.real_time_factor,
                "over_floor": p.over_floor,
            }
    _ratios(rows)
    result = {
        "machine": machine(),
        "quick": quick,
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "wall_s": time.perf_counter() - t_run,
        "timeout_s": timeout_s,
        "repeats": repeats,
        "rows": rows,
        "pipeline": pipes,
    }
    (out_dir / "results.json").write_text(json.dumps(result, indent=1, default=float))
    md = render_markdown(result)
    (out_dir / "results.md").write_text(md)
    plot(rows, out_dir / "time_vs_keyframes.png")
    return result


def _ratios(rows: list[dict[str, Any]]) -> None:
    lm = {r["case"]: r["time_s"] for r in rows if r["solver"] == "lm" and r.get("status") == "ok"}
    for r in rows:
        if r.get("status") == "ok" and r["case"] in lm and lm[r["case"]] > 0:
            r["x_lm"] = r["time_s"] / lm[r["case"]]


# --------------------------------------------------------------------------- output


def _f(v: Any, scale: float = 1.0, fmt: str = "{:.3g}") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return fmt.format(v * scale)


def render_markdown(result: dict[str, Any]) -> str:
    """The results as Markdown: solver table, iSAM2 update table, pipeline table."""
    m = result["machine"]
    lines = [
        "# Benchmark results" + (" (quick mode)" if result["quick"] else ""),
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores, {m['memory_GB']} GB; Python {m['python']}, "
        f"gtsam {m['gtsam']}, numpy {m['numpy']}, scipy {m['scipy']}, pyceres {m['pyceres']}, "
        f"g2o {m['g2o']}; code {m.get('code', '?')}. Run {result.get('date_utc', '?')} UTC, "
        f"{result.get('wall_s', float('nan')) / 60:.0f} min in all. Times: median of "
        f"{result['repeats']} repeats (fewer where one takes over "
        f"{REPEAT_BUDGET_S:.0f} s); timeout {result.get('timeout_s', float('nan')):.0f} s "
        "per (case, solver); × LM: ratio to GTSAM LM on the same case in the same run.",
        "",
        "| " + " | ".join(COLUMNS) + " |",
        "|" + "|".join(" --- " for _ in COLUMNS) + "|",
    ]
    for r in result["rows"]:
        ok = r.get("status") == "ok"
        mem = r.get("peak_mem_bytes")
        cells = [
            r["case"],
            str(r["N"]),
            str(r["loops"]),
            LABELS.get(r["solver"], r["solver"]),
            _f(r.get("time_s"), fmt="{:.4g}") if ok else "—",
            _f(r.get("x_lm"), fmt="{:.3g}") if ok else "—",
            _f(mem, 1e-6, "{:.1f}") if ok and mem is not None else "—",
            str(r.get("iterations", "—")) if ok else "—",
            _f(r.get("J"), fmt="{:.6g}") if ok and r["kind"] != "public" else "—",
            _f(r.get("chi2"), fmt="{:.6g}") if ok else "—",
            _f(r.get("traj_rms_m"), 1e3, "{:.2f}") if ok else "—",
            _f(r.get("side_err_m"), 1e3, "{:.2f}") if ok else "—",
            _f(r.get("corner_rms_m"), 1e3, "{:.2f}") if ok else "—",
            ("" if ok else r["status"])
            + ("" if not ok or r.get("converged", True) else "not converged"),
        ]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    lines += [
        "",
        "## iSAM2 per-update times",
        "",
        "Per keyframe: the work the estimator does when that keyframe arrives (held-back "
        "chain: usually no iSAM2 call at all); loop updates: keyframes that bring a loop "
        "term (and, for `IncrementalSolver`, the re-read of that pose). iSAM2 calls: how "
        "many updates reached GTSAM.",
        "",
        "| case | N | solver | keyframe updates | median ms | p99 ms | loop updates "
        "| median ms | p99 ms | iSAM2 calls | final read ms | total s |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in result["rows"]:
        if r["solver"] in ("isam2", "isam2_plain") and r.get("status") == "ok":
            e = r["extra"]
            who = "IncrementalSolver" if r["solver"] == "isam2" else "plain"
            lines.append(
                f"| {r['case']} | {r['N']} | {who} | {e['kf_updates']:.0f} "
                f"| {_f(e['kf_median_s'], 1e3)} | {_f(e['kf_p99_s'], 1e3)} "
                f"| {e['loop_updates']:.0f} | {_f(e['loop_median_s'], 1e3)} "
                f"| {_f(e['loop_p99_s'], 1e3)} | {e.get('isam_updates', float('nan')):.0f} "
                f"| {_f(e.get('estimate_s'), 1e3)} | {_f(r.get('time_s'), fmt='{:.4g}')} |"
            )
    win = [r for r in result["rows"] if r["solver"] == "window" and r.get("status") == "ok"]
    if win:
        lines += [
            "",
            "## Frame-aware estimator (`default` preset, window in the graph)",
            "",
            "Its time is `Estimator.finish()` (batch LM of the core graph, whose loops the "
            "frame re-measures) plus the window graph; J is eq. 16 of the core graph at "
            "its keyframe poses (it minimises a different cost, so J is above the LM row "
            "by design); sides and corners are its own window.",
            "",
            "| case | N | finish s | window graph s | total s | peak MB | J (eq. 16) "
            "| J of LM | traj RMS mm | side err mm | corner RMS mm |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        lmj = {
            r["case"]: r.get("J")
            for r in result["rows"]
            if r["solver"] == "lm" and r.get("status") == "ok"
        }
        for r in win:
            e, j0 = r["extra"], lmj.get(r["case"])
            mem = r.get("peak_mem_bytes")
            lines.append(
                f"| {r['case']} | {r['N']} | {_f(e.get('finish_s'), fmt='{:.3g}')} "
                f"| {_f(e.get('window_s'), fmt='{:.3g}')} | {_f(r.get('time_s'), fmt='{:.3g}')} "
                f"| {_f(mem, 1e-6, '{:.1f}') if mem is not None else '—'} "
                f"| {_f(r.get('J'), fmt='{:.6g}')} "
                f"| {_f(j0, fmt='{:.6g}')} "
                f"| {_f(r.get('traj_rms_m'), 1e3, '{:.2f}')} "
                f"| {_f(r.get('side_err_m'), 1e3, '{:.2f}')} "
                f"| {_f(r.get('corner_rms_m'), 1e3, '{:.2f}')} |"
            )
    lines += [
        "",
        "## Pipeline (whole log, as `wsr optimize`)",
        "",
        "| preset | log duration s | messages | MB | keyframes | loops | dots | read/decode s "
        "| EKF s | graph s | solve s | shape s | total s | real-time factor | × floor "
        "| corner RMS mm |",
        "| " + " | ".join("---" for _ in range(16)) + " |",
    ]
    for name, p in result["pipeline"].items():
        s = p["stage_s"]
        lines.append(
            f"| {name} | {p['log_duration_s']:.0f} | {p['n_messages']} "
            f"| {p['log_bytes'] / 1e6:.1f} | {p['n_keyframes']} | {p['n_loops']} | {p['n_dots']} "
            f"| {s['read_decode']:.2f} | "
            f"{s['ekf']:.2f} | {s['graph']:.2f} | {s['solve']:.2f} | {s['shape']:.2f} | "
            f"{p['total_s']:.2f} | {p['real_time_factor']:.0f} | {p['over_floor']:.2f} | "
            f"{_f(p['corner_rms_m'], 1e3, '{:.1f}')} |"
        )
    return "\n".join(lines) + "\n"


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    """Log–log wall time against keyframes, one line per solver (our graphs + public)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5))
    markers = dict(zip(SOLVERS, "osD^<vxP", strict=True))
    for i, solver in enumerate(SOLVERS):
        for kind, ls in (("paper", "-"), ("default", "--"), ("public", "none")):
            if kind == "default" and solver not in ("lm", "window"):
                continue  # default-preset lines only for LM against the frame-aware solve
            pts = sorted(
                (r["N"], r["time_s"])
                for r in rows
                if r["solver"] == solver
                and r.get("status") == "ok"
                and r["kind"] == kind
                and ("kf 5 cm" in r["case"] or kind == "public")
            )
            if pts:
                n, t = zip(*pts, strict=True)
                ax.loglog(
                    n,
                    t,
                    marker=markers[solver],
                    color=f"C{i}",  # one colour per solver across the kinds
                    linestyle=ls,
                    label=f"{LABELS[solver]}" + ("" if kind == "paper" else f" ({kind})"),
                )
    ax.set_xlabel("keyframes N")
    ax.set_ylabel("wall time s (median)")
    ax.set_title(
        "Solve time vs keyframes (solid: sim paper preset; dashed: default; markers: public)",
        fontsize=9,
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def update_readme(md: str, readme: Path) -> None:
    """Replace the generated section of ``benchmarks/README.md`` with ``md``."""
    start, end = "<!-- results:start -->", "<!-- results:end -->"
    text = readme.read_text() if readme.exists() else f"# Benchmarks\n\n{start}\n{end}\n"
    if start not in text:
        text += f"\n{start}\n{end}\n"
    head, rest = text.split(start, 1)
    tail = rest.split(end, 1)[1] if end in rest else ""
    readme.write_text(
        f"{head}{start}\n{md.replace('# Benchmark results', '## Latest results', 1)}{end}{tail}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes, in-process, seconds")
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output folder (default benchmarks/results; --quick: results/bench-quick)",
    )
    ap.add_argument("--repeats", type=int, default=None, help="repeats per solver (median quoted)")
    ap.add_argument("--plain-limit-s", type=float, default=60.0)
    ap.add_argument("--timeout-s", type=float, default=600.0, help="per (case, solver) subprocess")
    ap.add_argument("--pipeline-laps", type=int, default=None, help="laps of the pipeline log")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    # the quick mode's toy numbers must not overwrite the committed full run
    out = args.out or (QUICK_OUT if args.quick else DEFAULT_OUT)
    repeats = args.repeats or (1 if args.quick else 3)
    # one lap of the paper window is ≈ 63 s: 55 laps ≈ 58 min, the issue's one-hour log
    laps = args.pipeline_laps or (1 if args.quick else 55)
    result = run(
        out,
        quick=args.quick,
        repeats=repeats,
        plain_limit_s=args.plain_limit_s,
        timeout_s=args.timeout_s,
        pipeline_laps=laps,
    )
    if not args.quick and args.out is None:
        update_readme(render_markdown(result), HERE / "README.md")
    print(f"results written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
