"""The stage ordering, EKF part: the ``default`` EKF stage against raw odometry.

For each scenario and seed: simulate, run the pipeline's estimator and frame
tracker (``run_records``), then ``solve_stages`` with the window graph off (the
slow joint solve plays no part in the EKF stage), and compare the measured and
EKF stages with the truth (``truth_error``): corner RMS of the window fitted to
each stage's frame dots, and RMS position / heading error of the keyframes.

    .venv/bin/python -m benchmarks.ekf_stage_table [--seeds 10] [--first-seed 200] [--jobs 2]

writes the markdown table (default ``benchmarks/results/ekf_stage_table.md``).

    .venv/bin/python -m benchmarks.ekf_stage_table --diagnose --only "2.0×3.0" [--jobs 1]

prints, per seed, the counterfactuals behind the analysis in that file: the
same seed simulated with the gyro's scale error and/or its bias removed (every
random stream unchanged, ``sim.simulate``; with the bias removed the filter is
told it is zero), and the frame dots placed by the true heading with the
odometry's step lengths. These use the truth and are analysis only, never an
estimator.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import logging
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.accuracy_table import SCENARIOS as _ALL
from benchmarks.accuracy_table import Scenario
from wsr_gtsam.config import Config, default_config
from wsr_gtsam.core.frames import place
from wsr_gtsam.core.geometry import wrap
from wsr_gtsam.core.metrics import truth_error
from wsr_gtsam.core.shape import fit_window
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.records import TruePose
from wsr_gtsam.sim.simulate import simulate

_NAMES = (
    "0.9×1.8 3 laps ccw (paper)",
    "2.0×3.0 1 lap ccw",
    "0.9×1.8 3 laps, offset mount",
    "0.9×1.8 3 laps harsh",
)
SCENARIOS: tuple[Scenario, ...] = tuple(s for s in _ALL if s.name in _NAMES)


def ekf_config(ekf_set: Sequence[str] = ()) -> Config:
    """``default`` with the window graph off: the measured and EKF stages only.

    ``ekf_set``: ``field=value`` overrides of the ``ekf`` section (Python literals), for
    the noise-model experiments in the results file.
    """
    c = default_config()
    changes = {}
    for item in ekf_set:
        key, _, value = item.partition("=")
        changes[key.strip()] = ast.literal_eval(value.strip())
    return dataclasses.replace(
        c,
        window=dataclasses.replace(c.window, enabled=False),
        ekf=dataclasses.replace(c.ekf, **changes),
    )


def run_one(scenario: Scenario, seed: int, config: Config) -> dict[str, Any]:
    """One simulated run: corner RMS (m), trajectory RMS (m), heading RMS (rad) per stage."""
    from wsr_gtsam.pipeline import run_records, solve_stages

    sim = simulate(scenario.sim_config(), seed=seed)
    truth = [r for r in sim.records if isinstance(r, TruePose)]
    tt = np.array([r.stamp_ns for r in truth], dtype=np.int64)
    tp = np.array([[r.x, r.y, r.theta] for r in truth], dtype=float)
    est, tracker, _ = run_records(sim.records, config, sim.mount)
    estimate, stages, _, _ = solve_stages(est, tracker, config)
    errs = truth_error(
        {n: s.shape for n, s in stages.items()},
        np.array(sim.truth.corners, dtype=float),
        estimate.stamps_ns,
        {"measured": estimate.measured, "ekf": estimate.ekf},
        tt,
        tp,
        stages=("measured", "ekf"),
    )
    out: dict[str, Any] = {"scenario": scenario.name, "seed": seed}
    for name, e in errs.items():
        out[f"{name}_corner"] = np.nan if e.corner_rms_m is None else e.corner_rms_m
        out[f"{name}_traj"] = np.nan if e.trajectory_rms_m is None else e.trajectory_rms_m
        out[f"{name}_head"] = np.nan if e.heading_rms_rad is None else e.heading_rms_rad
    out["gyro_bias"] = float(estimate.stats.get("ekf_gyro_bias_radps", np.nan))
    return out


def _truth_arrays(records: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
    truth = [r for r in records if isinstance(r, TruePose)]
    tt = np.array([r.stamp_ns for r in truth], dtype=np.int64)
    tp = np.array([[r.x, r.y, r.theta] for r in truth], dtype=float)
    return tt, tp


def _corner_rms(
    tracker: Any,
    stamps_ns: np.ndarray,
    poses: np.ndarray,
    kf_stamps_ns: np.ndarray,
    config: Config,
    corners: np.ndarray,
) -> float:
    """Corner RMS (m) of the window fitted to the dots placed by a full-rate pose source."""
    kp = poses[np.searchsorted(stamps_ns, kf_stamps_ns)]
    dots = tracker.anchor(stamps_ns, poses, kf_stamps_ns, kp)
    try:
        shape = fit_window(place(dots, kp), config.shape, order=dots.stamps_ns)
    except EstimationError:
        return float("nan")
    e = truth_error({"s": shape}, corners, kf_stamps_ns, {"s": kp}, stages=("s",))["s"]
    return float("nan") if e.corner_rms_m is None else e.corner_rms_m


def diagnose_one(scenario: Scenario, seed: int, config: Config) -> dict[str, Any]:
    """Counterfactuals of one seed (module docstring): corner RMS (m), end heading errors (rad)."""
    from wsr_gtsam.pipeline import run_records, solve_stages

    sc = scenario.sim_config()
    noise = sc.noise_model
    out: dict[str, Any] = {"scenario": scenario.name, "seed": seed}
    no_bias = {"gyro_bias_radps": (0.0, 0.0, 0.0), "gyro_bias_walk": 0.0}
    variants: dict[str, dict[str, Any]] = {
        "base": {},
        "no_scale": {"gyro_scale_error": 0.0},
        "no_bias": no_bias,
        "ideal_gyro": {"gyro_scale_error": 0.0, **no_bias},
    }
    for name, change in variants.items():
        sim = simulate(
            dataclasses.replace(sc, noise_params=dataclasses.replace(noise, **change)), seed=seed
        )
        cfg = config
        if "gyro_bias_walk" in change:  # the filter is told the bias: zero, not walking
            cfg = dataclasses.replace(
                config,
                ekf=dataclasses.replace(config.ekf, gyro_bias_prior_sigma=1e-9, gyro_bias_walk=0.0),
            )
        est, tracker, _ = run_records(sim.records, cfg, sim.mount)
        estimate, stages, _, _ = solve_stages(est, tracker, cfg)
        tt, tp = _truth_arrays(sim.records)
        corners = np.array(sim.truth.corners, dtype=float)
        errs = truth_error(
            {n: s.shape for n, s in stages.items()},
            corners,
            estimate.stamps_ns,
            {"measured": estimate.measured, "ekf": estimate.ekf},
            tt,
            tp,
            stages=("measured", "ekf"),
        )
        ce = errs["ekf"].corner_rms_m
        out[f"{name}_ekf_corner"] = np.nan if ce is None else ce
        if name != "base":
            continue
        cm = errs["measured"].corner_rms_m
        out["measured_corner"] = np.nan if cm is None else cm
        th_true = np.interp(estimate.stamps_ns[-1], tt, np.unwrap(tp[:, 2]))
        out["measured_end_heading"] = wrap(float(estimate.measured[-1, 2] - th_true))
        out["ekf_end_heading"] = wrap(float(estimate.ekf[-1, 2] - th_true))
        out["gyro_bias"] = float(estimate.stats.get("ekf_gyro_bias_radps", np.nan))
        # the true heading with the odometry's step lengths: what a perfect gyro leaves
        odo = est.odometry()
        st, op = odo.stamps_ns, odo.poses
        th = np.interp(st, tt, np.unwrap(tp[:, 2]))
        ds = np.hypot(np.diff(op[:, 0]), np.diff(op[:, 1]))
        mid = th[:-1] + 0.5 * np.diff(th)
        x = op[0, 0] + np.concatenate([[0.0], np.cumsum(ds * np.cos(mid))])
        y = op[0, 1] + np.concatenate([[0.0], np.cumsum(ds * np.sin(mid))])
        poses = np.column_stack([x, y, th])
        out["true_heading_corner"] = _corner_rms(
            tracker, st, poses, estimate.stamps_ns, config, corners
        )
    return out


def _diagnose_job(args: tuple[int, int, tuple[str, ...]]) -> dict[str, Any]:
    si, seed, ekf_set = args
    logging.disable(logging.WARNING)
    return diagnose_one(SCENARIOS[si], seed, ekf_config(ekf_set))


def diagnosis(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown: per seed, the counterfactual corner RMS (mm) and end heading errors (mrad)."""
    lines = [
        "| window | seed | measured | EKF | EKF, no gyro scale error | EKF, bias known | "
        "EKF, ideal gyro | true heading, odometry steps | end heading odo. / EKF (mrad) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        m = r["measured_corner"]

        def mm(key: str, r: dict[str, Any] = r, m: float = m) -> str:
            v = r[key]
            if not np.isfinite(v):
                return "—"
            return f"**{1e3 * v:.1f}**" if v > m + 1e-4 else f"{1e3 * v:.1f}"

        lines.append(
            f"| {r['scenario']} | {r['seed']} | {1e3 * m:.1f} | {mm('base_ekf_corner')} | "
            f"{mm('no_scale_ekf_corner')} | {mm('no_bias_ekf_corner')} | "
            f"{mm('ideal_gyro_ekf_corner')} | {mm('true_heading_corner')} | "
            f"{1e3 * r['measured_end_heading']:+.0f} / {1e3 * r['ekf_end_heading']:+.0f} |"
        )
    keys = (
        "base_ekf_corner",
        "no_scale_ekf_corner",
        "no_bias_ekf_corner",
        "ideal_gyro_ekf_corner",
        "true_heading_corner",
    )
    for name in dict.fromkeys(r["scenario"] for r in rows):
        rs = [r for r in rows if r["scenario"] == name]
        m = np.array([r["measured_corner"] for r in rs])
        cells = []
        for k in keys:
            v = np.array([r[k] for r in rs])
            ok = int(np.sum(np.isfinite(v) & ((v <= m + 1e-4) | ~np.isfinite(m))))
            cells.append(f"{ok}/{len(rs)}, mean {1e3 * np.nanmean(v):.1f}")
        lines.append(
            f"| {name} | ≤ measured | mean {1e3 * np.nanmean(m):.1f} | "
            + " | ".join(cells)
            + " | |"
        )
    return "\n".join(lines) + "\n"


def _job(args: tuple[int, int, tuple[str, ...]]) -> dict[str, Any]:
    si, seed, ekf_set = args
    logging.disable(logging.WARNING)  # a stage without a window is a table entry, not news
    return run_one(SCENARIOS[si], seed, ekf_config(ekf_set))


def table(rows: Sequence[dict[str, Any]], seeds: Sequence[int]) -> str:
    """Markdown: one line per scenario, worst / mean over seeds, and the ordering counts."""
    lines = [
        f"Seeds {seeds[0]}–{seeds[-1]} ({len(seeds)} per window), `default` preset with the "
        "window graph off. Corner: RMS over matched corners of the window fitted to the "
        "stage's frame dots; trajectory: RMS position error of the keyframes; heading: RMS "
        "heading error of the keyframes. mm / mrad, worst / mean over seeds. A measured "
        "corner of — : no window could be matched to the truth from raw odometry (it is "
        "then counted as beaten).",
        "",
        "| window | measured corner | EKF corner | EKF ≤ meas. (corner) | measured traj. | "
        "EKF traj. | EKF ≤ meas. (traj.) | measured heading | EKF heading |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for sc in SCENARIOS:
        rs = [r for r in rows if r["scenario"] == sc.name]

        def col(key: str, rr: list[dict[str, Any]] = rs) -> np.ndarray:
            return np.array([r[key] for r in rr], dtype=float)

        def fmt(a: np.ndarray) -> str:
            a = a[np.isfinite(a)]
            return "—" if len(a) == 0 else f"{1e3 * np.max(a):.1f} / {1e3 * np.mean(a):.1f}"

        mc, ec = col("measured_corner"), col("ekf_corner")
        mt, et = col("measured_traj"), col("ekf_traj")
        corner_ok = int(np.sum(np.isfinite(ec) & ((ec <= mc + 1e-4) | ~np.isfinite(mc))))
        traj_ok = int(np.sum(et <= mt + 1e-4))
        lines.append(
            f"| {sc.name} | {fmt(mc)} | {fmt(ec)} | {corner_ok}/{len(rs)} | {fmt(mt)} | "
            f"{fmt(et)} | {traj_ok}/{len(rs)} | {fmt(col('measured_head'))} | "
            f"{fmt(col('ekf_head'))} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=200)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", type=str, default="", help="substring of scenario names")
    ap.add_argument("--out", type=str, default="benchmarks/results/ekf_stage_table.md")
    ap.add_argument(
        "--diagnose", action="store_true", help="print the per-seed counterfactuals (truth-aided)"
    )
    ap.add_argument(
        "--ekf-set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override an ekf config field (repeatable); the table is then printed, not written",
    )
    a = ap.parse_args(argv)
    seeds = list(range(a.first_seed, a.first_seed + a.seeds))
    ekf_set = tuple(a.ekf_set)
    jobs = [(si, s, ekf_set) for si, sc in enumerate(SCENARIOS) if a.only in sc.name for s in seeds]
    t0 = time.perf_counter()
    if a.diagnose:
        with ProcessPoolExecutor(max_workers=a.jobs) as pool:
            diag = list(pool.map(_diagnose_job, jobs))
        only = f' --only "{a.only}"' if a.only else ""
        cmd = (
            f"python -m benchmarks.ekf_stage_table --diagnose --seeds {a.seeds} "
            f"--first-seed {a.first_seed}{only}"
        )
        print(diagnosis(diag) + f"\nGenerated by `{cmd}` in {time.perf_counter() - t0:.0f} s.")
        return 0
    rows: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        for r in pool.map(_job, jobs):
            rows.append(r)
            print(
                f"{r['scenario']:<32} seed {r['seed']:>4}: corner measured "
                f"{1e3 * r['measured_corner']:6.1f} EKF {1e3 * r['ekf_corner']:6.1f} mm, traj. "
                f"measured {1e3 * r['measured_traj']:6.1f} EKF {1e3 * r['ekf_traj']:6.1f} mm",
                file=sys.stderr,
                flush=True,
            )
    text = table(rows, seeds)
    cmd = f"python -m benchmarks.ekf_stage_table --seeds {a.seeds} --first-seed {a.first_seed}"
    cmd += f' --only "{a.only}"' if a.only else ""
    cmd += "".join(f' --ekf-set "{e}"' for e in ekf_set)
    text += f"\nGenerated by `{cmd}` in {time.perf_counter() - t0:.0f} s.\n"
    print(text)
    if not a.only and not ekf_set:
        Path(a.out).write_text("# EKF stage against raw odometry\n\n" + text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
