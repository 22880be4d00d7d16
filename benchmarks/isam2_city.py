"""``IncrementalSolver`` against plain ``gtsam.ISAM2`` with its defaults, on the public
City10000 and w10000 pose graphs of the gtsam wheel (``benchmarks/graphs.py``).

Every variant gets the identical factors and initial estimate (dead reckoning), one
keyframe at a time: at keyframe k, the odometry edge k−1 → k and every other edge
ending at k.

* ``gtsam.ISAM2()`` — GTSAM's defaults (Cholesky, relinearize threshold 0.1, skip 10),
  one ``update`` per keyframe with its edges and its initial value, as GTSAM's own
  City10000 example feeds it;
* ``IncrementalSolver()`` — as the estimator now builds it for the ``default`` preset
  (Cholesky, skip 10, held-back leaf chain, no pose read after a loop);
* ``IncrementalSolver(qr, skip 1) + reads`` — the configuration before (QR, a
  relinearization check at every update, and the pose read after every loop that the
  estimator made), to show where the time went;
* single changes from that, where ``--ablate`` asks for them.

χ² is GTSAM's graph error (½ Σ ‖whitened residual‖²) at each final estimate, from the
same factor graph; City10000's RMS is against the wheel's bundled iSAM2 solution.

    .venv/bin/python -m benchmarks.isam2_city [--cases city10000,w10000] [--max-poses N]

writes ``benchmarks/results/isam2_city.md``.
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable
from pathlib import Path

import gtsam
import numpy as np
import numpy.typing as npt

from benchmarks.graphs import Case, load_city10000, load_toro
from benchmarks.provenance import code_version
from wsr_gtsam.core.graph import X, between_factor, prior_factor, to_gtsam, values_to_poses
from wsr_gtsam.core.model import wrap_angle
from wsr_gtsam.core.solvers import IncrementalSolver

FloatArray = npt.NDArray[np.float64]
RESULTS = Path(__file__).resolve().parent / "results" / "isam2_city.md"


def _by_keyframe(case: Case) -> tuple[list[object], list[list[gtsam.NonlinearFactor]]]:
    n = case.n
    chain: list[object] = [None] * n
    others: list[list[gtsam.NonlinearFactor]] = [[] for _ in range(n)]
    for e in case.graph.between:
        hi = max(e.a, e.b)
        if e.b == e.a + 1 and chain[hi] is None:
            chain[hi] = e
        else:
            others[hi].append(between_factor(e))
    return chain, others


def run_plain(case: Case) -> tuple[FloatArray, float]:
    """Plain ``gtsam.ISAM2()`` (defaults), one update per keyframe."""
    g = case.graph
    x0 = g.initial_array()
    chain, others = _by_keyframe(case)
    isam = gtsam.ISAM2()
    t0 = time.process_time()
    for k in range(case.n):
        fg = gtsam.NonlinearFactorGraph()
        if k == 0:
            fg.add(prior_factor(g))
        e = chain[k]
        if e is not None:
            fg.add(between_factor(e))  # type: ignore[arg-type]
        for f in others[k]:
            fg.add(f)
        v = gtsam.Values()
        v.insert(X(k), gtsam.Pose2(*x0[k]))
        isam.update(fg, v)
    poses = values_to_poses(isam.calculateEstimate(), case.n)
    return poses, time.process_time() - t0


def run_ours(case: Case, *, read_after_loops: bool, **kw: object) -> tuple[FloatArray, float]:
    """``IncrementalSolver(**kw)`` fed as the estimator feeds it."""
    g = case.graph
    x0 = g.initial_array()
    chain, others = _by_keyframe(case)
    s = IncrementalSolver(**kw)  # type: ignore[arg-type]
    t0 = time.process_time()
    s.add_prior(g)
    s.update()
    for k in range(1, case.n):
        e = chain[k]
        if e is not None:
            s.add_between(e)  # type: ignore[arg-type]
        if others[k] or e is None:
            fg = gtsam.NonlinearFactorGraph()
            for f in others[k]:
                fg.add(f)
            vals = gtsam.Values()
            if e is None:
                vals.insert(X(k), gtsam.Pose2(*x0[k]))
                s.n = max(s.n, k + 1)
            s.add_factors(fg, vals)
        s.update()
        if read_after_loops and others[k]:
            s.pose(k)
    poses = s.poses()
    return poses, time.process_time() - t0


VARIANTS: dict[str, Callable[[Case], tuple[FloatArray, float]]] = {
    "gtsam.ISAM2() defaults": run_plain,
    "IncrementalSolver() (now)": lambda c: run_ours(c, read_after_loops=False),
    "IncrementalSolver(qr, skip 1) + reads (before)": lambda c: run_ours(
        c, read_after_loops=True, qr=True, relinearize_skip=1
    ),
}
ABLATIONS: dict[str, Callable[[Case], tuple[FloatArray, float]]] = {
    "IncrementalSolver(skip 1)": lambda c: run_ours(c, read_after_loops=False, relinearize_skip=1),
    "IncrementalSolver(qr)": lambda c: run_ours(c, read_after_loops=False, qr=True),
    "IncrementalSolver() + reads": lambda c: run_ours(c, read_after_loops=True),
}


def _rms(poses: FloatArray, ref: FloatArray | None) -> str:
    if ref is None:
        return "–"
    d = poses[: len(ref)] - ref
    return f"{float(np.sqrt(np.mean(d[:, 0] ** 2 + d[:, 1] ** 2))):.4g}"


def run(cases: list[Case], ablate: bool) -> str:
    variants = {**VARIANTS, **(ABLATIONS if ablate else {})}
    lines = [
        "# iSAM2: IncrementalSolver against plain gtsam.ISAM2",
        "",
        f"code {code_version()} · {platform.processor() or platform.machine()} · "
        "one run per variant, variants in turn on the same graph; s = CPU seconds of this "
        "process (time.process_time), which a shared machine's load inflates less than wall time",
        "",
        "| graph | poses | edges | variant | s | × plain | χ² | RMS vs reference (m) | "
        "max Δ vs plain (m, rad) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for case in cases:
        fg, _ = to_gtsam(case.graph)
        results = {name: fn(case) for name, fn in variants.items()}
        plain, t_plain = results["gtsam.ISAM2() defaults"]
        for name, (poses, t) in results.items():
            chi2 = fg.error(_values(poses))
            d = poses - plain
            d[:, 2] = wrap_angle(d[:, 2])
            lines.append(
                f"| {case.name} | {case.n} | {len(case.graph.between)} | {name} | {t:.1f} | "
                f"{t / t_plain:.2f} | {chi2:.6g} | {_rms(poses, case.reference)} | "
                f"{np.max(np.abs(d[:, :2])):.2g}, {np.max(np.abs(d[:, 2])):.2g} |"
            )
        print("\n".join(lines[-len(results) :]), flush=True)
    return "\n".join(lines) + "\n"


def _values(poses: FloatArray) -> gtsam.Values:
    v = gtsam.Values()
    for k, p in enumerate(poses):
        v.insert(X(k), gtsam.Pose2(*p))
    return v


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="city10000,w10000")
    ap.add_argument("--max-poses", type=int, default=None)
    ap.add_argument("--ablate", action="store_true")
    a = ap.parse_args()
    cases: list[Case] = []
    for name in a.cases.split(","):
        if name == "city10000":
            cases.append(load_city10000(a.max_poses))
        elif name:
            cases.append(load_toro(f"{name}.graph", initial="odometry"))
    text = run(cases, a.ablate)
    RESULTS.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
