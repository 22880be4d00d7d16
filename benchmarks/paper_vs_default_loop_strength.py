"""How strongly does the loop term act, `paper` vs `default`?

For each preset, on a simulated 3-lap run of the paper's 0.90 × 1.80 m window
(scans dropped: only the core pose graph), prints

* eq. 19 edges floored (indefinite) out of all between edges,
* loop information (1 / largest eigenvalue of S) vs. chain information
  (1 / largest eigenvalue of the covariance of x_e given x_s, compounded along
  the between edges of the first loop) and their ratio,
* the largest pose change the loop closure makes (optimised − EKF),
* RMS position error vs. truth of odometry, EKF and optimised keyframes.

Run: ``.venv/bin/python -m benchmarks.paper_vs_default_loop_strength [--laps N] [--seed S]``
"""

from __future__ import annotations

import argparse

import numpy as np

from wsr_gtsam.config import preset
from wsr_gtsam.core.estimator import Estimator
from wsr_gtsam.core.model import compose_jacobians
from wsr_gtsam.records import Scan, TruePose
from wsr_gtsam.sim.simulate import SimConfig, simulate


def _truth_at(truth: list[TruePose], stamps: np.ndarray) -> np.ndarray:
    ts = np.array([t.stamp_ns for t in truth], dtype=np.int64)
    xy = np.array([[t.x, t.y] for t in truth])
    return np.column_stack([np.interp(stamps, ts, xy[:, 0]), np.interp(stamps, ts, xy[:, 1])])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--laps", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sim = simulate(SimConfig(laps=args.laps), seed=args.seed)
    records = [r for r in sim.records if not isinstance(r, Scan)]
    for name in ("paper", "default"):
        est = Estimator(preset(name), sim.mount)
        for r in records:
            est.add(r)
        e = est.finish("lm")
        g = est.graph
        print(
            f"[{name}] {e.n_keyframes} keyframes, {len(e.loops)} loops, "
            f"eq. 19 floored on {est.stats()['n_eq19_floored']}/{len(g.between)} edges"
        )
        if g.loops:
            lp = g.loops[0]
            P = np.zeros((3, 3))
            for edge in g.between[lp.s : lp.e]:
                Jx, Jd = compose_jacobians(g.initial[edge.a], edge.d)
                P = Jx @ P @ Jx.T + Jd @ edge.sigma @ Jd.T
            chain = 1.0 / np.max(np.linalg.eigvalsh(P))
            loop = 1.0 / np.max(np.linalg.eigvalsh(lp.S))
            print(
                f"  loop information {loop:.3g} vs chain information {chain:.3g} "
                f"(ratio {loop / chain:.2e})"
            )
        d = e.optimized - e.ekf
        change_mm = 1000 * np.max(np.hypot(d[:, 0], d[:, 1]))
        print(f"  max pose change from loop closure: {change_mm:.3f} mm")
        if est.truth:
            t = _truth_at(est.truth, e.stamps_ns)
            for stage in ("measured", "ekf", "optimized"):
                p = getattr(e, stage)
                rms = np.sqrt(np.mean(np.sum((p[:, :2] - t) ** 2, axis=1)))
                print(f"  RMS position error {stage:>9}: {1000 * rms:.1f} mm")


if __name__ == "__main__":
    main()
