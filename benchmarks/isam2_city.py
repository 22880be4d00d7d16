"""``IncrementalSolver`` against plain ``gtsam.ISAM2`` with its defaults, on the public
City10000 and w10000 pose graphs of the gtsam wheel (``benchmarks/graphs.py``).

Every variant gets the identical factors and initial estimate (dead reckoning), one
keyframe at a time: at keyframe k, the odometry edge k−1 → k and every other edge
ending at k.

* ``gtsam.ISAM2()`` — GTSAM's defaults (Cholesky, relinearize threshold 0.1, skip 10),
  one ``update`` per keyframe with its edges and its initial value, as GTSAM's own
  City10000 example feeds it;
* ``IncrementalSolver()`` — as the estimator now builds it for the ``default`` preset
  (Cholesky, skip 10, held-back leaf chain handed over at the anchor's linearization
  point, no pose read after a loop);
* ``IncrementalSolver() + anchor read at hand-over`` — the solver before: the anchor's
  estimate read at every hand-over, which makes iSAM2 back-substitute at every loop;
* single changes from that, where ``--ablate`` asks for them.

χ² is GTSAM's graph error (½ Σ ‖whitened residual‖²) at each final estimate, from the
same factor graph; City10000's RMS is against the wheel's bundled iSAM2 solution.

    .venv/bin/python -m benchmarks.isam2_city [--cases city10000,w10000] [--max-poses N]
        [--repeats R] [--ablate]

``--repeats``: rounds over all variants in turn (interleaved); the table gives the median
CPU seconds and the ratio to plain as the median of the per-round ratios.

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


def run_ours(
    case: Case,
    *,
    read_after_loops: bool,
    solver: type[IncrementalSolver] = IncrementalSolver,
    **kw: object,
) -> tuple[FloatArray, float]:
    """``solver(**kw)`` fed as the estimator feeds it."""
    g = case.graph
    x0 = g.initial_array()
    chain, others = _by_keyframe(case)
    s = solver(**kw)  # type: ignore[arg-type]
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


class _AnchorReadSolver(IncrementalSolver):
    """The solver as it was before: the anchor's estimate read at every hand-over of the
    held-back chain (which makes iSAM2 back-substitute its pending deltas), and the
    relinearization check at every 10th iSAM2 update, however many keyframes each
    brought."""

    def _check_due(self) -> bool:
        return self.n_isam_updates - self._updates_at_check >= self._skip

    def _hand_over_chain(self) -> None:
        if not self._chain_factors:
            return
        a = self._isam.calculateEstimatePose2(X(self._anchor))
        for i, (f, r) in enumerate(zip(self._chain_factors, self._chain_rel, strict=True)):
            self._factors.add(f)
            self._values.insert(X(self._anchor + 1 + i), a.compose(r))
        self._chain_factors, self._chain_rel = [], []


def run_anchor_read(case: Case) -> tuple[FloatArray, float]:
    return run_ours(case, read_after_loops=False, solver=_AnchorReadSolver)


VARIANTS: dict[str, Callable[[Case], tuple[FloatArray, float]]] = {
    "gtsam.ISAM2() defaults": run_plain,
    "IncrementalSolver() (now)": lambda c: run_ours(c, read_after_loops=False),
    "IncrementalSolver() + anchor read at hand-over (before)": run_anchor_read,
}
ABLATIONS: dict[str, Callable[[Case], tuple[FloatArray, float]]] = {
    "IncrementalSolver(qr, skip 1) + reads (first version)": lambda c: run_ours(
        c, read_after_loops=True, qr=True, relinearize_skip=1
    ),
    "IncrementalSolver(skip 1)": lambda c: run_ours(c, read_after_loops=False, relinearize_skip=1),
    "IncrementalSolver(qr)": lambda c: run_ours(c, read_after_loops=False, qr=True),
    "IncrementalSolver() + reads": lambda c: run_ours(c, read_after_loops=True),
}


def _rms(poses: FloatArray, ref: FloatArray | None) -> str:
    if ref is None:
        return "–"
    d = poses[: len(ref)] - ref
    return f"{float(np.sqrt(np.mean(d[:, 0] ** 2 + d[:, 1] ** 2))):.4g}"


def run(cases: list[Case], ablate: bool, repeats: int = 1, out: Path | None = None) -> str:
    variants = {**VARIANTS, **(ABLATIONS if ablate else {})}
    lines = [
        "# iSAM2: IncrementalSolver against plain gtsam.ISAM2",
        "",
        f"code {code_version()} · {platform.processor() or platform.machine()} · "
        f"{repeats} round(s), variants in turn on the same graph in each round; s = median "
        "CPU seconds of this process (time.process_time), which a shared machine's load "
        "inflates less than wall time; × plain = median of the per-round ratios",
        "",
        "| graph | poses | edges | variant | s | × plain | χ² | RMS vs reference (m) | "
        "max Δ vs plain (m, rad) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for case in cases:
        fg, _ = to_gtsam(case.graph)
        times: dict[str, list[float]] = {name: [] for name in variants}
        answers: dict[str, FloatArray] = {}
        for _ in range(repeats):
            for name, fn in variants.items():
                answers[name], t = fn(case)
                times[name].append(t)
        plain = answers["gtsam.ISAM2() defaults"]
        t_plain = times["gtsam.ISAM2() defaults"]
        for name, poses in answers.items():
            chi2 = fg.error(_values(poses))
            d = poses - plain
            d[:, 2] = wrap_angle(d[:, 2])
            ratio = float(np.median([t / p for t, p in zip(times[name], t_plain, strict=True)]))
            lines.append(
                f"| {case.name} | {case.n} | {len(case.graph.between)} | {name} | "
                f"{float(np.median(times[name])):.1f} | {ratio:.2f} | {chi2:.6g} | "
                f"{_rms(poses, case.reference)} | "
                f"{np.max(np.abs(d[:, :2])):.2g}, {np.max(np.abs(d[:, 2])):.2g} |"
            )
        print("\n".join(lines[-len(answers) :]), flush=True)
        if out is not None:  # each graph's rows as soon as they are measured
            out.write_text("\n".join(lines) + "\n")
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
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", type=Path, default=RESULTS)
    a = ap.parse_args()
    cases: list[Case] = []
    for name in a.cases.split(","):
        if name == "city10000":
            cases.append(load_city10000(a.max_poses))
        elif name:
            cases.append(load_toro(f"{name}.graph", initial="odometry"))
    text = run(cases, a.ablate, a.repeats, a.out)
    a.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
