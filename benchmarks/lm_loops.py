"""Batch LM: the loop term as a Python ``CustomFactor`` or as the exact built-in pair, and
the cost tolerance 1e-14 against the step stop (``solvers.lm_until_still``).

Every variant solves the identical graph from the identical start (the EKF poses),
interleaved over ``--repeat`` rounds so the ratios come from the same moments of a
shared machine. The reference is the solver as it was: custom loops, relative and
absolute error tolerances 1e-14 / 1e-16, ``optimize()``. "max |Δ|" is the largest
difference of any pose from that reference (translation mm, heading µrad).

    .venv/bin/python -m benchmarks.lm_loops [--laps 10,30,100] [--repeat 3]

writes ``benchmarks/results/lm_loops.md``.
"""

from __future__ import annotations

import argparse
import platform
import time
from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
import numpy.typing as npt

from benchmarks.graphs import recording_case, simulated_case
from benchmarks.provenance import code_version
from wsr_gtsam.core.graph import (
    PoseGraph,
    between_factor,
    loop_factor,
    loop_factors,
    pose_values,
    prior_factor,
    values_to_poses,
)
from wsr_gtsam.core.model import wrap_angle
from wsr_gtsam.core.solvers import lm_until_still

FloatArray = npt.NDArray[np.float64]
RESULTS = Path(__file__).resolve().parent / "results" / "lm_loops.md"
ROOT = Path(__file__).resolve().parents[1]


def _graph(graph: PoseGraph, builtin: bool) -> gtsam.NonlinearFactorGraph:
    g = gtsam.NonlinearFactorGraph()
    g.add(prior_factor(graph))
    for e in graph.between:
        g.add(between_factor(e))
    for lp in graph.loops:
        for f in loop_factors(replace(lp, form="auto")) if builtin else [loop_factor(lp)]:
            g.add(f)
    return g


def _solve(graph: PoseGraph, builtin: bool, step_stop: bool) -> tuple[FloatArray, int, float]:
    g = _graph(graph, builtin)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    if not step_stop:
        params.setRelativeErrorTol(1e-14)
        params.setAbsoluteErrorTol(1e-16)
    t0 = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(g, pose_values(graph.initial_array()), params)
    result = lm_until_still(opt, 100) if step_stop else opt.optimize()
    dt = time.perf_counter() - t0
    return values_to_poses(result, graph.n), int(opt.iterations()), dt


VARIANTS = {
    "custom, tol 1e-14 (before)": (False, False),
    "custom, step stop": (False, True),
    "built-in, tol 1e-14": (True, False),
    "built-in, step stop (now)": (True, True),
}


def _diff(a: FloatArray, b: FloatArray) -> tuple[float, float]:
    d = a - b
    return float(np.max(np.hypot(d[:, 0], d[:, 1]))), float(np.max(np.abs(wrap_angle(d[:, 2]))))


def run(laps: list[int], repeat: int) -> str:
    cases = [
        recording_case(ROOT / "recordings" / "paper_900x1800.mcap", "default"),
        recording_case(ROOT / "recordings" / "paper_900x1800.mcap", "paper"),
    ]
    cases += [simulated_case(n, "default", seed=1, scans=False) for n in laps]
    lines = [
        "# Batch LM: built-in loop pair and step stop",
        "",
        f"code {code_version()} · {platform.processor() or platform.machine()} · "
        f"median of {repeat} interleaved rounds",
        "",
        "| graph | keyframes | loops | variant | LM s | iterations | × before | "
        "max Δ xy (mm) | max Δ θ (µrad) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for case in cases:
        g = case.graph
        times: dict[str, list[float]] = {k: [] for k in VARIANTS}
        out: dict[str, tuple[FloatArray, int]] = {}
        for _ in range(repeat):
            for name, (b, s) in VARIANTS.items():
                poses, it, dt = _solve(g, b, s)
                times[name].append(dt)
                out[name] = (poses, it)
        ref = out["custom, tol 1e-14 (before)"][0]
        t_ref = float(np.median(times["custom, tol 1e-14 (before)"]))
        for name in VARIANTS:
            t = float(np.median(times[name]))
            dxy, dth = _diff(out[name][0], ref)
            lines.append(
                f"| {case.name} | {g.n} | {len(g.loops)} | {name} | {t:.3f} | {out[name][1]} | "
                f"{t / t_ref:.2f} | {dxy * 1e3:.2g} | {dth * 1e6:.2g} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--laps", default="10,30,100")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    text = run([int(x) for x in a.laps.split(",") if x], a.repeat)
    RESULTS.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
