"""The accuracy table: the ``default`` estimator over ≥ 10 fresh seeds of every window.

For each scenario (rectangle sizes, the L-shape, one and three laps, both
directions, an offset mount, the ``harsh`` preset) and seed: simulate, run the
pipeline's estimator and frame tracker, fit the measured and EKF stages, run the
frame-aware window graph, and compare each stage with the truth (sides: max
|error| over the window's sides; corners: RMS over matched corners).

The bound: optimised sides ≤ 3 mm and corners ≤ 5 mm RMS, optimised better
than EKF, EKF no worse than measured. The NEES-style check divides each error by
the σ the graph reports: ``side z²`` is the mean of (error/σ)² over the sides,
``corner NEES`` the mean of eᵀΣ⁻¹e / 2 over the corners — both ≈ 1 when the
reported uncertainty is right, ≫ 1 when it is overconfident. ``heading z²``
is the same for the window's turn against the truth (the best-fit rotation of
the matched corners) over the heading σ the graph reports.

    .venv/bin/python -m benchmarks.accuracy_table [--seeds 10] [--jobs 2] [--out FILE]

writes the markdown table (default ``benchmarks/results/accuracy_table.md``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.provenance import code_version
from wsr_gtsam.config import Config, default_config
from wsr_gtsam.core.metrics import corner_errors, match_corners, signed_area
from wsr_gtsam.errors import WsrError
from wsr_gtsam.records import Mount
from wsr_gtsam.sim.simulate import SimConfig, simulate

RESOLUTION_DEG = 0.45  # the simulator's (and an RPLIDAR A2M8's at 10 Hz) default
L_SHAPE = ((0.0, 0.0), (1.2, 0.0), (1.2, 0.8), (0.6, 0.8), (0.6, 1.5), (0.0, 1.5))


def _rect(w: float, h: float) -> tuple[tuple[float, float], ...]:
    return ((0.0, 0.0), (w, 0.0), (w, h), (0.0, h))


@dataclass(frozen=True)
class Scenario:
    name: str
    corners: tuple[tuple[float, float], ...]
    laps: int = 3
    direction: str = "ccw"
    noise: str = "paper"
    scene: str = "lab"
    mount: Mount = dataclasses.field(default_factory=Mount)

    def sim_config(self) -> SimConfig:
        return SimConfig(
            corners=self.corners,
            laps=self.laps,
            direction=self.direction,  # type: ignore[arg-type]
            noise=self.noise,
            scene=self.scene,  # type: ignore[arg-type]
            mount=self.mount,
            scan_resolution_deg=RESOLUTION_DEG,
        )


SCENARIOS: tuple[Scenario, ...] = (
    Scenario("0.9×1.8 3 laps ccw (paper)", _rect(0.9, 1.8)),
    Scenario("0.9×1.8 1 lap cw", _rect(0.9, 1.8), laps=1, direction="cw"),
    Scenario("0.6×0.9 3 laps cw", _rect(0.6, 0.9), direction="cw"),
    Scenario("1.2×2.0 1 lap cw façade", _rect(1.2, 2.0), laps=1, direction="cw", scene="facade"),
    Scenario("2.0×3.0 1 lap ccw", _rect(2.0, 3.0), laps=1),
    Scenario("L-shape 2 laps ccw", L_SHAPE, laps=2),
    Scenario(
        "0.9×1.8 3 laps, offset mount",
        _rect(0.9, 1.8),
        mount=Mount(translation=(0.04, 0.015, 0.17)),
    ),
    Scenario("0.9×1.8 3 laps harsh", _rect(0.9, 1.8), noise="harsh"),
)


def run_one(scenario: Scenario, seed: int, config: Config) -> dict[str, Any]:
    """One simulated run through the pipeline: errors of every stage and the NEES terms."""
    from wsr_gtsam.pipeline import run_records, solve_stages

    t0 = time.perf_counter()
    sim = simulate(scenario.sim_config(), seed=seed)
    truth = np.array(sim.truth.corners, dtype=float)
    est, tracker, _ = run_records(sim.records, config, sim.mount)
    t1 = time.perf_counter()
    out: dict[str, Any] = {"scenario": scenario.name, "seed": seed, "error": ""}
    try:
        _, stages, wg, timings = solve_stages(est, tracker, config)
    except WsrError as exc:
        out["error"] = str(exc)
        return out
    out["window_s"] = timings.get("window_graph", float("nan"))
    out["run_s"] = t1 - t0
    for name, st in stages.items():
        if st.shape is None:
            out[f"{name}_side"] = out[f"{name}_corner"] = float("nan")
            continue
        try:
            sides, rms = corner_errors(st.shape, truth)
        except WsrError:
            out[f"{name}_side"] = out[f"{name}_corner"] = float("nan")
            continue
        out[f"{name}_side"] = float(np.max(np.abs(sides)))
        out[f"{name}_corner"] = rms
    if wg is not None:
        out["kind"] = wg.shape.kind
        try:
            sides, _ = corner_errors(wg.shape, truth)
        except WsrError as exc:
            out["error"] = f"optimised window: {exc}"
            return out
        out["side_z2"] = float(np.mean((np.asarray(sides) / wg.shape.sides_std_m) ** 2))
        est_c = np.asarray(wg.shape.corners, dtype=float)
        cov = wg.corners_cov
        if signed_area(est_c) < 0:  # pragma: no cover (the graph's corners are CCW)
            est_c, cov = est_c[::-1], cov[::-1]
        tr = truth if signed_area(truth) > 0 else truth[::-1]
        k, _ = match_corners(est_c, tr)
        e = est_c - np.roll(tr, -k, axis=0)
        out["corner_nees"] = float(
            np.mean([ei @ np.linalg.solve(ci, ei) / 2 for ei, ci in zip(e, cov, strict=True)])
        )
        # the window's turn against the truth (best-fit rotation of the matched corners)
        # and the σ the graph reports for its heading
        t_c = np.roll(tr, -k, axis=0)
        a, b = t_c - t_c.mean(axis=0), est_c - est_c.mean(axis=0)
        turn = float(np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a * b)))
        out["heading_err"] = turn
        out["heading_std"] = float(wg.shape.heading_std_rad)
        out["heading_z2"] = (turn / wg.shape.heading_std_rad) ** 2
    return out


def _job(args: tuple[int, int]) -> dict[str, Any]:
    si, seed = args
    return run_one(SCENARIOS[si], seed, default_config())


def table(rows: Sequence[dict[str, Any]], seeds: Sequence[int]) -> str:
    """Markdown: one line per scenario (worst and mean over seeds), the bound's verdict."""
    lines = [
        f"Seeds {seeds[0]}–{seeds[-1]} ({len(seeds)} per window), `default` preset, "
        f"simulator at {RESOLUTION_DEG}° scan resolution. "
        "Sides: max |error| over the window's sides; "
        "corners: RMS over matched corners; mm. Worst / mean over seeds. "
        'A stage whose dots no window fits ("no fit"; "—" when none does) counts as '
        "worse than any stage with a window in `opt < EKF ≤ meas.`",
        "",
        "| window | runs | measured corner | EKF corner | opt. side worst / mean | "
        "opt. corner worst / mean | opt < EKF ≤ meas. | side z² | corner NEES | heading z² | "
        "window solve s |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    all_ok = True
    for sc in SCENARIOS:
        rs = [r for r in rows if r["scenario"] == sc.name]
        good = [r for r in rs if not r["error"]]
        bad = len(rs) - len(good)

        def col(key: str, rr: list[dict[str, Any]] = good) -> np.ndarray:
            return np.array([r.get(key, np.nan) for r in rr], dtype=float)

        ms, ec = col("measured_corner"), col("ekf_corner")
        os_, oc = col("optimized_side"), col("optimized_corner")
        # a stage whose dots no window fits is worse than any that has one (NaN
        # compares false, which counted a better stage as a failure)
        ms_inf, ec_inf = np.where(np.isnan(ms), np.inf, ms), np.where(np.isnan(ec), np.inf, ec)
        order_ok = int(np.sum((oc < ec_inf) & (ec_inf <= ms_inf + 1e-4)))
        ok = bad == 0 and bool(np.all(os_ <= 0.003)) and bool(np.all(oc <= 0.005))
        all_ok &= ok

        def mm(a: np.ndarray) -> str:
            n_none = int(np.sum(~np.isfinite(a)))
            a = a[np.isfinite(a)]
            text = "—" if len(a) == 0 else f"{1e3 * np.max(a):.1f} / {1e3 * np.mean(a):.1f}"
            return text + (f" ({n_none} no fit)" if n_none and len(a) else "")

        lines.append(
            f"| {sc.name} | {len(good)}/{len(rs)} | {mm(ms)} | {mm(ec)} | {mm(os_)} | {mm(oc)} | "
            f"{order_ok}/{len(good)} | {np.nanmean(col('side_z2')):.2f} | "
            f"{np.nanmean(col('corner_nees')):.2f} | {np.nanmean(col('heading_z2')):.2f} | "
            f"{np.nanmean(col('window_s')):.2f} |" + ("" if ok else " **over the bound**")
        )
    lines += [
        "",
        f"Bound (sides ≤ 3 mm, corners ≤ 5 mm on every run): {'met' if all_ok else 'NOT met'}.",
    ]
    over = [
        r
        for r in rows
        if not r["error"]
        and (r.get("optimized_side", 0.0) > 0.003 or r.get("optimized_corner", 0.0) > 0.005)
    ]
    if over:
        lines += [
            "",
            "Runs over the bound, with the window's turn against the truth (best-fit "
            "rotation of the matched corners) and the heading σ the graph reports:",
            "",
        ] + [
            f"- {r['scenario']} seed {r['seed']}: side {1e3 * r['optimized_side']:.1f} mm, "
            f"corners {1e3 * r['optimized_corner']:.1f} mm; turned "
            f"{1e3 * r.get('heading_err', np.nan):+.1f} mrad, σ "
            f"{1e3 * r.get('heading_std', np.nan):.1f} mrad "
            f"({r.get('heading_err', np.nan) / r.get('heading_std', np.nan):+.1f}σ)"
            for r in over
        ]
    if not all_ok:
        lines += [
            "",
            "What keeps a run over, measured per seed: `benchmarks/results/harsh_limit.md` "
            '(and `benchmarks/results/window_graph_notes.md`, "What limits").',
        ]
    failures = [r for r in rows if r["error"]]
    if failures:
        lines += ["", "Runs without an answer:"] + [
            f"- {r['scenario']} seed {r['seed']}: {r['error']}" for r in failures
        ]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=100)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", type=str, default="", help="substring of scenario names")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/accuracy_table.md"))
    a = ap.parse_args(argv)
    seeds = list(range(a.first_seed, a.first_seed + a.seeds))
    jobs = [
        (si, s) for si, sc in enumerate(SCENARIOS) if a.only in sc.name for s in seeds
    ]  # fmt: skip
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        for r in pool.map(_job, jobs):
            rows.append(r)
            side = 1e3 * r.get("optimized_side", np.nan)
            corner = 1e3 * r.get("optimized_corner", np.nan)
            print(
                f"{r['scenario']:<32} seed {r['seed']:>4}: side {side:5.2f} mm, "
                f"corner {corner:5.2f} mm "
                f"(EKF {1e3 * r.get('ekf_corner', np.nan):6.1f}) {r['error']}",
                file=sys.stderr,
                flush=True,
            )
    text = table(rows, seeds)
    cmd = f"python -m benchmarks.accuracy_table --seeds {a.seeds} --first-seed {a.first_seed}"
    text += (
        f"\nGenerated by `{cmd}` in {time.perf_counter() - t0:.0f} s from code {code_version()}.\n"
    )
    print(text)
    if not a.only:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text("# Accuracy of the frame-aware estimator\n\n" + text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
