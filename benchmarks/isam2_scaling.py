"""iSAM2 per-update latency as the graph grows: keyframe and loop updates at 1k, 3k, 10k.

The graph is a synthetic lap pattern with the ``paper`` preset's conditioning: between
covariances shaped like its floored eq. 19 Σ (one direction ~1.4 mm, the others at the
``adjust.eigen_floor``), loop terms S = 10·I, one loop per lap. Every configuration gets
the identical graph, fed one keyframe at a time as ``Estimator._add_keyframe`` does
(add the edge, add the loop(s) ending there, ``update()``; after a loop, read the pose).

Configurations, measured in the same run so the ratios mean something on a shared machine:

* ``held chain, QR`` — ``IncrementalSolver(qr=True)`` as the ``paper`` preset builds it;
* ``every update, QR`` — the same with ``max_deferred=0`` (an iSAM2 update per keyframe);
* ``every update, Cholesky`` — Cholesky elimination (on an "Indeterminant linear
  system" it rebuilds itself with QR; ``n_fallbacks`` counts it).

    .venv/bin/python -m benchmarks.isam2_scaling [--sizes 1000,3000,10000] [--repeat 1]

prints a Markdown table and writes it to ``benchmarks/results/isam2_scaling.md``.
"""

from __future__ import annotations

import argparse
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wsr_gtsam.core.geometry import compose, relative_pose
from wsr_gtsam.core.graph import BetweenEdge, LoopEdge, PoseGraph
from wsr_gtsam.core.solvers import IncrementalSolver
from wsr_gtsam.types import FloatArray

RESULTS = Path(__file__).resolve().parent / "results" / "isam2_scaling.md"


def lap_graph(n: int, *, per_lap: int = 170, seed: int = 0, floor: float = 1e-9) -> PoseGraph:
    """``n`` keyframes on rectangle-like laps (5 cm steps, turns in place), one loop a lap.

    Between Σ: R diag(2e-6, 4e-9, floor) Rᵀ with a random rotation per edge (the
    ``paper`` preset's floored eq. 19 spectrum); the measurements are the true relative
    poses plus noise of that Σ; loops (s, e) one lap apart with r = true offset, S = 10·I.
    """
    rng = np.random.default_rng(seed)
    truth = np.zeros((n, 3))
    side = per_lap // 4
    for k in range(1, n):
        j = k % per_lap
        step = (0.0, 0.0, np.pi / 2 / 8) if j % side >= side - 8 else (0.05, 0.0, 0.0)
        truth[k] = compose(truth[k - 1], np.array(step))
    g = PoseGraph(prior_mean=truth[0].copy(), prior_cov=np.eye(3) * 1e-6)
    est = truth[0].copy()
    g.initial.append(est.copy())
    for k in range(1, n):
        q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
        sigma = (q * np.array([2e-6, 4e-9, floor])) @ q.T
        d = relative_pose(truth[k - 1], truth[k]) + rng.multivariate_normal(np.zeros(3), sigma)
        g.between.append(BetweenEdge(k - 1, k, d, sigma, True))
        est = compose(est, d)
        g.initial.append(est.copy())
    for e in range(per_lap, n, per_lap):
        s = e - per_lap
        r = np.array([*(truth[e, :2] - truth[s, :2]), 0.0])
        g.loops.append(LoopEdge(s, e, r, np.eye(3) * 10.0))
    return g


@dataclass
class Timing:
    kf: FloatArray  # seconds per keyframe update (no loop)
    loop: FloatArray  # seconds per loop-closure update
    total_s: float
    isam_updates: int
    failed_at: int | None = None
    error: str = ""


def feed(graph: PoseGraph, solver: IncrementalSolver) -> Timing:
    """Feed ``graph`` keyframe by keyframe as the estimator does; time each step."""
    loops_at: dict[int, list[LoopEdge]] = {}
    for lp in graph.loops:
        loops_at.setdefault(max(lp.s, lp.e), []).append(lp)
    solver.add_prior(graph)
    solver.update()
    last = graph.prior_mean.copy()
    kf: list[float] = []
    lo: list[float] = []
    t_all = time.perf_counter()
    for e in graph.between:
        t0 = time.perf_counter()
        last = compose(last, e.d)
        solver.add_between(e, last)
        closing = loops_at.get(e.b, [])
        for lp in closing:
            solver.add_loop(lp)
        try:
            solver.update()
        except RuntimeError as exc:  # GTSAM's IndeterminantLinearSystemException
            msg = str(exc).strip().splitlines()[0]
            return Timing(np.array(kf), np.array(lo), time.perf_counter() - t_all,
                          solver.n_isam_updates, e.b, msg)  # fmt: skip
        if closing:
            last = solver.pose(e.b)
        (lo if closing else kf).append(time.perf_counter() - t0)
    total = time.perf_counter() - t_all
    return Timing(np.array(kf), np.array(lo), total, solver.n_isam_updates)


CONFIGS: dict[str, dict[str, object]] = {
    "held chain, QR": {"qr": True},
    "every update, QR": {"max_deferred": 0, "qr": True},
    "every update, Cholesky": {"max_deferred": 0, "qr": False},
}


def _ms(a: FloatArray, q: float) -> str:
    return f"{np.percentile(a, q) * 1e3:.3f}" if len(a) else "–"


def run(sizes: list[int], repeat: int) -> str:
    rows = []
    for n in sizes:
        g = lap_graph(n)
        base: dict[str, float] = {}
        for name, kw in CONFIGS.items():
            best: Timing | None = None
            for _ in range(repeat):  # the fastest run: the least disturbed by others
                t = feed(g, IncrementalSolver(**kw))  # type: ignore[arg-type]
                if best is None or t.total_s < best.total_s:
                    best = t
            assert best is not None
            base[name] = float(np.median(best.kf)) if len(best.kf) else float("nan")
            ratio = base[name] / base["held chain, QR"]
            note = f"threw at x{best.failed_at}: {best.error[:60]}" if best.failed_at else ""
            rows.append(
                f"| {n} | {name} | {_ms(best.kf, 50)} | {_ms(best.kf, 99)} | "
                f"{best.kf.max() * 1e3 if len(best.kf) else float('nan'):.2f} | "
                f"{_ms(best.loop, 50)} | {_ms(best.loop, 99)} | {best.total_s:.2f} | "
                f"{best.isam_updates} | {ratio:.1f}× | {note} |"
            )
            print(rows[-1], flush=True)
    head = (
        f"iSAM2 scaling (`benchmarks/isam2_scaling.py`), {platform.machine()}, "
        f"{platform.python_version()}; times in ms, one run per configuration "
        f"(fastest of {repeat}).\n\n"
        "| keyframes | configuration | kf median | kf p99 | kf max | loop median | loop p99 | "
        "total s | iSAM2 updates | kf median / held | note |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    return head + "\n".join(rows) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,3000,10000")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--out", type=Path, default=RESULTS)
    a = ap.parse_args()
    md = run([int(s) for s in a.sizes.split(",")], a.repeat)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(md)
    print(md)


if __name__ == "__main__":
    main()
