"""Speed of the window-graph factor layouts.

On the bundled paper recording (0.9 × 1.8 m, three laps), the same joint problem
solved with each layout of the face-dot factors (the "stacked" and "per_dot"
forms measured in ``benchmarks/results/window_factor_options.md`` were removed
from the code; the exact quadratic summary is the one kept):

* ``quadratic`` — one 3-row CustomFactor per (keyframe, edge): the exact
  quadratic summary ``zᵀMz`` of its dots, Cauchy IRLS weights per dot;
* ``quadratic, grouped`` — the quadratic summaries and the odometry edges of
  ``window.factor_block_keyframes`` consecutive keyframes in one vectorised
  CustomFactor (``window.group_by_keyframe``; 16, the default, and other block
  sizes — 1 is one factor per keyframe).

Also the per-linearisation cost of a Python ``CustomFactor`` against a built-in
``BetweenFactorPose2``, and the live-mode refresh: the time of one update of
the window after one more second of driving (the last stage of the batch
growth, warm-started).

    .venv/bin/python -m benchmarks.window_factor_options [--out FILE]

writes ``benchmarks/results/window_factor_options.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path

import gtsam
import numpy as np

from wsr_gtsam.config import default_config
from wsr_gtsam.core import window as wg
from wsr_gtsam.core.metrics import corner_errors
from wsr_gtsam.core.window import factors as wf
from wsr_gtsam.core.window import model as wm

RECORDING = Path(__file__).resolve().parents[1] / "recordings" / "paper_900x1800.mcap"


def load_problem() -> tuple[wg.WindowProblem, np.ndarray]:
    """The window problem of the bundled recording and its true corners."""
    from wsr_gtsam.io.log import LogReader
    from wsr_gtsam.pipeline import run_records

    cfg = default_config()
    with LogReader(RECORDING, cfg.topics) as rd:
        mount = rd.mount or wg_default_mount()
        est, tracker, _ = run_records(rd.records(), cfg, mount)
        truth = rd.window_truth
    assert truth is not None
    est.finish("lm")
    prob = wg.problem_from_estimator(est, tracker.faces, tuple(mount.translation[:2]))
    return prob, np.array(truth.corners, dtype=float)


def wg_default_mount():  # type: ignore[no-untyped-def]
    from wsr_gtsam.records import Mount

    return Mount()


def time_solve(
    prob: wg.WindowProblem,
    truth: np.ndarray,
    repeats: int,
    grouped: bool = False,
    block: int = 1,
) -> dict:
    cfg = default_config()
    wc = dataclasses.replace(
        cfg.window,
        group_by_keyframe=grouped,
        factor_block_keyframes=block,
    )
    cfg = dataclasses.replace(cfg, window=wc)
    best = np.inf
    res = None
    for _ in range(repeats):
        t = time.perf_counter()
        res = wg.solve_window_graph(prob, cfg)
        best = min(best, time.perf_counter() - t)
    assert res is not None
    sides, rms = corner_errors(res.shape, truth)
    return {
        "summary": "quadratic" + (f", grouped, {block} keyframes per factor" if grouped else ""),
        "time_s": best,
        "factors": int(res.stats["factors"]),
        "iterations": int(res.stats["iterations"]),
        "side_mm": 1e3 * max(abs(s) for s in sides),
        "corner_mm": 1e3 * rms,
    }


def time_linearize(n: int = 2000) -> tuple[float, float]:
    """µs per linearisation: a quadratic-summary CustomFactor vs a BetweenFactorPose2."""
    v = gtsam.Values()
    v.insert(wm.X(0), gtsam.Pose2(0.1, 0.2, 0.3))
    v.insert(wm.X(1), gtsam.Pose2(0.15, 0.2, 0.3))
    v.insert(wm.KEY_W, gtsam.Pose2(0.0, 0.5, 0.01))
    v.insert(wm.KEY_S, np.array([0.9, 1.8]))
    rows = wf.summary_rows(np.random.default_rng(0).normal(size=(20, 2)), np.ones(20))
    cf = wf.dot_summary_factor(wm.RectangleModel(), wm.X(0), 1, rows)
    bf = gtsam.BetweenFactorPose2(
        wm.X(0), wm.X(1), gtsam.Pose2(0.05, 0, 0), gtsam.noiseModel.Isotropic.Sigma(3, 0.01)
    )
    out = []
    for f in (cf, bf):
        t = time.perf_counter()
        for _ in range(n):
            f.linearize(v)
        out.append(1e6 * (time.perf_counter() - t) / n)
    return out[0], out[1]


def time_live_refresh(prob: wg.WindowProblem) -> tuple[float, int]:
    """Seconds to refresh the window after one more second of driving (warm start, LM).

    The prefix problem up to the last second is solved once; then the keyframes
    of one more second are added and the whole graph re-solved from the previous
    answer in one association round — what a live refresh does.
    """
    cfg = default_config()
    one_round = dataclasses.replace(
        cfg, window=dataclasses.replace(cfg.window, rounds=1, stage_m=0)
    )
    t_end = prob.key_stamps_ns[-1] - 10**9
    n = int(np.searchsorted(prob.key_stamps_ns, t_end))
    keep = prob.dots.key < n
    sub = wg.WindowProblem(
        prob.key_stamps_ns[:n], prob.key_poses[:n], prob.odom_stamps_ns, prob.odom_poses,
        prob.dots.select(keep), prob.imu_stamps_ns, prob.imu_yaw_rate,
    )  # fmt: skip
    first = wg.solve_window_graph(sub, cfg)
    # the new second's keyframes start from the previous answer carried by the EKF increments
    init = prob.key_poses.copy()
    init[:n] = first.poses
    for k in range(n, len(init)):
        a, b = gtsam.Pose2(*prob.key_poses[k - 1]), gtsam.Pose2(*prob.key_poses[k])
        nxt = gtsam.Pose2(*init[k - 1]).compose(a.between(b))
        init[k] = (nxt.x(), nxt.y(), nxt.theta())
    full = dataclasses.replace(prob, key_poses=init)
    t = time.perf_counter()
    wg.solve_window_graph(
        full, one_round, initial_kind=first.shape.kind, initial_corners=first.shape.corners
    )
    return time.perf_counter() - t, len(prob.key_stamps_ns) - n


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/window_factor_options.md"))
    a = ap.parse_args(argv)
    prob, truth = load_problem()
    default_block = default_config().window.factor_block_keyframes
    blocks = [default_block] + [b for b in (1, 4, 8, 32) if b != default_block]
    rows = [time_solve(prob, truth, a.repeats, True, b) for b in blocks]
    rows += [time_solve(prob, truth, a.repeats)]
    cf_us, bf_us = time_linearize()
    live_s, live_k = time_live_refresh(prob)
    lines = [
        "# Window-graph factor layouts",
        "",
        f"Bundled `paper_900x1800.mcap`: {len(prob.key_stamps_ns)} keyframes, "
        f"{len(prob.dots)} face dots. Best of {a.repeats} runs of the whole batch solve "
        "(growing stages, association rounds, marginals); 2-core machine shared with "
        "other jobs, so absolute times are pessimistic.",
        "",
        "| dot factors | factors | LM iterations | solve s | side err mm | corner RMS mm |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['summary']} | {r['factors']} | {r['iterations']} | {r['time_s']:.2f} | "
            f"{r['side_mm']:.2f} | {r['corner_mm']:.2f} |"
        )
    lines += [
        "",
        f"One linearisation: quadratic-summary CustomFactor {cf_us:.0f} µs, "
        f"built-in BetweenFactorPose2 {bf_us:.1f} µs ({cf_us / bf_us:.0f}×).",
        "",
        f"Live refresh (window + all keyframes re-solved after one more second, "
        f"{live_k} new keyframes, warm start, one round): {live_s:.2f} s.",
        "",
        "Chosen: `quadratic` — exact (the same cost as one factor per dot with the "
        "same weights), and its factor count follows the keyframes, not the dots — "
        f"grouped with the odometry edges, {default_block} keyframes per factor, "
        "evaluated as array operations over the block: GTSAM's Python call-out and "
        "a small factor's own numpy work cost about the same per call whatever the "
        "factor's size, so fewer, bigger factors; past ~16 keyframes the dense blocks "
        "make the sparse solve and the marginals slower again.",
        "",
        "Generated by `python -m benchmarks.window_factor_options`.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
