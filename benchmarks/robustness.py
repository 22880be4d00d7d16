"""Robustness of the ``default`` estimator over random worlds of the simulator's family.

For each world seed (``wsr_gtsam.sim.worlds.draw_world``: window up to 2.5 × 4 m,
1–3 laps either way from anywhere, a drawn frame profile, A2M8 scan mode, laser
height, bracket error, mixed pixels, dark frames, clutter): simulate, run the
pipeline's estimator and frame tracker, finish the pose graph and solve the
frame-aware window graph (the optimised stage of ``wsr optimize --preset
default``; the measured and EKF stages' window fits are skipped, they do not
change it). Then compare with the truth:

* sides: signed error of every side the window reports, and z = error / σ with
  the σ the window reports (``sides_std_m``);
* corners: RMS over matched corners per world, and per corner the squared
  Mahalanobis distance d² = eᵀΣ⁻¹e with the 2 × 2 covariance the graph reports
  (``corners_cov``); "beyond 3σ" for a 2-D error is d² > 11.83 (the χ²₂ quantile of
  the 1-D 3σ probability, 99.73 %), and mean z² is mean(d²)/2;
* heading: the window's turn against the truth (best-fit rotation of the matched
  corners) over the heading σ the graph reports (``heading_std_rad``).

A world passes when its sides are within 3 mm and its corners within 5 mm RMS.
A world where the estimator gives no window counts as a failure.

    python -m benchmarks.robustness [--worlds 100] [--jobs 2] [--first-seed 0] [--out FILE]

writes the markdown (default ``benchmarks/results/robustness.md``) and the rows
as JSON next to it (same name, ``.json``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from benchmarks.provenance import code_version

if TYPE_CHECKING:
    from wsr_gtsam.config import Config
    from wsr_gtsam.sim.simulate import Simulation
    from wsr_gtsam.sim.worlds import WorldParams

SIDE_BOUND_M = 0.003
CORNER_BOUND_M = 0.005
CHI2_2_3SIGMA = 11.829  # χ²₂ quantile at 0.9973 = −2 ln(1 − 0.9973)


def run_world(
    seed: int,
    config_path: Path | None = None,
    clear_view: bool = True,
    cache: Path | None = None,
) -> dict[str, Any]:
    """World ``seed`` of the family through the estimator (``evaluate_world``).

    ``config_path``: a TOML file over the ``default`` preset (as ``wsr optimize
    --config``); ``clear_view=False``: the paper robot's uncut body, which hides the
    near frame from a low laser (``WorldParams.robot``); ``cache``: a folder
    keeping each simulation, for repeated runs of the estimator on the same worlds.
    """
    from wsr_gtsam.config import default_config, load_config
    from wsr_gtsam.sim.worlds import draw_world

    config = load_config(config_path, default_config()) if config_path is not None else None
    return evaluate_world(draw_world(seed), config, clear_view=clear_view, cache=cache)


def _simulator_digest() -> str:
    """A hash of the simulator's sources: a cached simulation is reused only by the same code."""
    import hashlib

    import wsr_gtsam.sim

    h = hashlib.sha256()
    for path in sorted(Path(wsr_gtsam.sim.__file__).parent.glob("*.py")):
        h.update(path.read_bytes())
    return h.hexdigest()[:12]


def _simulate_cached(world: WorldParams, clear_view: bool, cache: Path | None) -> Simulation:
    """``simulate`` the world, or load the same simulation from ``cache`` (pickled)."""
    import pickle

    from wsr_gtsam.sim.simulate import simulate

    if cache is None:
        return simulate(world.sim_config(clear_view=clear_view), seed=world.seed)
    path = cache / f"{_simulator_digest()}_{world.seed}_{'clear' if clear_view else 'uncut'}.pkl"
    if path.exists():
        with path.open("rb") as f:
            sim: Simulation = pickle.load(f)
        return sim
    sim = simulate(world.sim_config(clear_view=clear_view), seed=world.seed)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{time.time_ns()}.tmp")
    with tmp.open("wb") as f:
        pickle.dump(sim, f, protocol=pickle.HIGHEST_PROTOCOL)
    tmp.replace(path)
    return sim


def evaluate_world(
    world: WorldParams,
    config: Config | None = None,
    *,
    clear_view: bool = True,
    cache: Path | None = None,
) -> dict[str, Any]:
    """One world through the estimator: errors, σ and z of sides, corners, heading.

    ``config`` defaults to the ``default`` preset. The simulation's seed is the world's own;
    ``cache``: a folder where the simulation is kept and reused (``_simulate_cached``).
    """
    from wsr_gtsam.config import default_config
    from wsr_gtsam.core.metrics import corner_errors, match_corners, signed_area
    from wsr_gtsam.core.window.batch import solve_for_estimator
    from wsr_gtsam.errors import WsrError
    from wsr_gtsam.pipeline import run_records

    seed = world.seed
    out: dict[str, Any] = {"seed": seed, "params": world.as_dict(), "error": ""}
    t0 = time.perf_counter()
    sim = _simulate_cached(world, clear_view, cache)
    out["duration_s"] = sim.duration_s
    out["sim_s"] = time.perf_counter() - t0
    truth = np.array(sim.truth.corners, dtype=float)
    if config is None:
        config = default_config()
    t1 = time.perf_counter()
    try:
        est, tracker, _ = run_records(sim.records, config, sim.mount)
        estimate = est.finish()
        wg = solve_for_estimator(est, tracker, estimate, config)
        sides, rms = corner_errors(wg.shape, truth)
    except WsrError as exc:
        out["error"] = f"{type(exc).__name__}: {exc}"
        out["estimate_s"] = time.perf_counter() - t1
        return out
    out["estimate_s"] = time.perf_counter() - t1
    shape = wg.shape
    out["kind"] = shape.kind
    out["side_err"] = [float(v) for v in sides]
    out["side_std"] = [float(v) for v in np.asarray(shape.sides_std_m, dtype=float)]
    out["corner_rms"] = float(rms)
    est_c = np.asarray(shape.corners, dtype=float)
    cov = np.asarray(wg.corners_cov, dtype=float)
    if signed_area(est_c) < 0:  # the graph's corners are CCW; keep the pairing if not
        est_c, cov = est_c[::-1], cov[::-1]
    tr = truth if signed_area(truth) > 0 else truth[::-1]
    if len(est_c) == len(tr):
        k, _ = match_corners(est_c, tr)
        matched = np.roll(tr, -k, axis=0)
        e = est_c - matched
        out["corner_d2"] = [
            float(ei @ np.linalg.solve(ci, ei)) for ei, ci in zip(e, cov, strict=True)
        ]
        a, b = matched - matched.mean(axis=0), est_c - est_c.mean(axis=0)
        turn = float(np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a * b)))
        out["heading_err"] = turn
        out["heading_std"] = float(shape.heading_std_rad)
    return out


def passes(r: dict[str, Any]) -> bool:
    """The world's bound: sides ≤ 3 mm and corners ≤ 5 mm RMS (no window: fails)."""
    if r["error"]:
        return False
    return max(abs(v) for v in r["side_err"]) <= SIDE_BOUND_M and r["corner_rms"] <= CORNER_BOUND_M


def _dist(values: Sequence[float], scale: float = 1e3) -> str:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if len(a) == 0:
        return "— | — | —"
    return (
        f"{scale * np.median(a):.2f} | {scale * np.percentile(a, 95):.2f} | {scale * np.max(a):.2f}"
    )


def _z_stats(z: np.ndarray, d2_threshold: float | None = None) -> str:
    """Fraction beyond 3σ and mean z² (z: 1-D normalised errors, or d² for 2-D)."""
    z = z[np.isfinite(z)]
    if len(z) == 0:
        return "— | — | 0"
    if d2_threshold is None:
        beyond, mean_z2 = float(np.mean(np.abs(z) > 3.0)), float(np.mean(z**2))
    else:  # z holds d² of 2-D errors
        beyond, mean_z2 = float(np.mean(z > d2_threshold)), float(np.mean(z) / 2.0)
    return f"{100 * beyond:.1f} % | {mean_z2:.2f} | {len(z)}"


def _describe(p: dict[str, Any]) -> str:
    bracket = max(abs(v) for v in p["bracket_error_rpy_rad"])
    edge = p["profile_top_edge"]
    if edge != "square":
        edge += f" {1e3 * p['profile_top_edge_m']:.1f}"
    bead = p["profile_bead"]
    if bead != "none":
        bead += f" {1e3 * p['profile_bead_m']:.1f}"
    frame = (
        f"dark frame (drop {p['frame_dropout_prob']:.2f})" if p["dark_frame"] else "bright frame"
    )
    jitter = math.degrees(p["angle_jitter_rad"])
    return (
        f"{p['width_m']:.2f}×{p['height_m']:.2f} m, {p['laps']} lap(s) {p['direction']}, "
        f"{p['scene']}, follow {1e3 * p['follow_distance_m']:.0f} mm; "
        f"step {p['scan_step_deg']:.2f}° @ {p['scan_hz']:.1f} Hz, jitter {jitter:.2f}°, "
        f"laser {1e3 * p['laser_height_m']:.0f} mm, bracket ≤ {math.degrees(bracket):.2f}°; "
        f"face {1e3 * p['profile_face_height_m']:.1f} mm, "
        f"top {1e3 * p['profile_top_width_m']:.0f} mm, edge {edge}, bead {bead}, "
        f"glass {1e3 * p['glass_thickness_m']:.0f} mm; mixed {p['mixed_pixel_prob']:.2f} "
        f"(beam {1e3 * p['beam_width_rad']:.1f} mrad), {frame}, "
        f"spurious {1e3 * p['spurious_return_prob']:.1f}‰, "
        f"{len(p['clutter_boxes'])} clutter box(es)"
    )


def _is(key: str, value: object) -> Callable[[dict[str, Any]], bool]:
    """A world-parameter test: ``params[key] == value``."""
    return lambda p: bool(p[key] == value)


def _breakdown(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Pass rate by a few world parameters (where failures concentrate)."""

    def rate(sel: list[dict[str, Any]]) -> str:
        if not sel:
            return "—"
        return f"{sum(passes(r) for r in sel)}/{len(sel)}"

    groups: list[tuple[str, list[tuple[str, Callable[[dict[str, Any]], bool]]]]] = [
        (
            "scan step",
            [
                ("< 0.5°", lambda p: p["scan_step_deg"] < 0.5),
                ("0.5–0.75°", lambda p: 0.5 <= p["scan_step_deg"] < 0.75),
                ("≥ 0.75°", lambda p: p["scan_step_deg"] >= 0.75),
            ],
        ),
        (
            "face height",
            [
                ("< 20 mm", lambda p: p["profile_face_height_m"] < 0.02),
                ("20–30 mm", lambda p: 0.02 <= p["profile_face_height_m"] < 0.03),
                ("≥ 30 mm", lambda p: p["profile_face_height_m"] >= 0.03),
            ],
        ),
        (
            "bracket error (largest axis)",
            [
                ("< 0.2°", lambda p: max(map(abs, p["bracket_error_rpy_rad"])) < 0.0035),
                ("0.2–0.4°", lambda p: 0.0035 <= max(map(abs, p["bracket_error_rpy_rad"])) < 0.007),
                ("≥ 0.4°", lambda p: max(map(abs, p["bracket_error_rpy_rad"])) >= 0.007),
            ],
        ),
        (
            "longer side",
            [
                ("< 2 m", lambda p: max(p["width_m"], p["height_m"]) < 2.0),
                ("2–3 m", lambda p: 2.0 <= max(p["width_m"], p["height_m"]) < 3.0),
                ("≥ 3 m", lambda p: max(p["width_m"], p["height_m"]) >= 3.0),
            ],
        ),
        (
            "laser height",
            [
                ("< 0.15 m", lambda p: p["laser_height_m"] < 0.15),
                ("0.15–0.20 m", lambda p: 0.15 <= p["laser_height_m"] < 0.2),
                ("≥ 0.20 m", lambda p: p["laser_height_m"] >= 0.2),
            ],
        ),
        ("laps", [(str(n), _is("laps", n)) for n in (1, 2, 3)]),
        ("frame", [("dark", lambda p: p["dark_frame"]), ("bright", lambda p: not p["dark_frame"])]),
        (
            "mixed pixels",
            [
                ("< 0.5", lambda p: p["mixed_pixel_prob"] < 0.5),
                ("≥ 0.5", lambda p: p["mixed_pixel_prob"] >= 0.5),
            ],
        ),
        (
            "scene",
            [("lab", lambda p: p["scene"] == "lab"), ("façade", lambda p: p["scene"] == "facade")],
        ),
        (
            "top edge",
            [(k, _is("profile_top_edge", k)) for k in ("square", "bevel", "round")],
        ),
        (
            "bead",
            [(k, _is("profile_bead", k)) for k in ("none", "sealant", "gasket")],
        ),
    ]
    lines = ["| parameter | pass rate by group |", "| --- | --- |"]
    for name, cells in groups:
        text = "; ".join(
            f"{label}: {rate([r for r in rows if f(r['params'])])}" for label, f in cells
        )
        lines.append(f"| {name} | {text} |")
    # which way the worst side errs, by the bead in the glass corner
    lines += [
        "",
        "Sign of the worst side's error in worlds over the bound (+: outward, too long), "
        "and worlds without a window by scene:",
        "",
        "| bead | over the bound: + / − | within: + / − |",
        "| --- | --- | --- |",
    ]
    for bead in ("none", "sealant", "gasket"):
        counts = {(f, sgn): 0 for f in (True, False) for sgn in ("+", "-")}
        for r in rows:
            if r["error"] or r["params"]["profile_bead"] != bead:
                continue
            e = max(r["side_err"], key=abs)
            counts[(not passes(r), "+" if e > 0 else "-")] += 1
        lines.append(
            f"| {bead} | {counts[(True, '+')]} / {counts[(True, '-')]} | "
            f"{counts[(False, '+')]} / {counts[(False, '-')]} |"
        )
    none = [r for r in rows if r["error"]]
    if none:
        by_scene = {k: sum(r["params"]["scene"] == k for r in none) for k in ("lab", "facade")}
        heights = sorted(1e3 * r["params"]["laser_height_m"] for r in none)
        lines += [
            "",
            f"No window: {by_scene['lab']} lab, {by_scene['facade']} façade; laser heights "
            f"{heights[0]:.0f}–{heights[-1]:.0f} mm (all worlds: median "
            f"{1e3 * np.median([r['params']['laser_height_m'] for r in rows]):.0f} mm).",
        ]
    return lines


def report(
    rows: Sequence[dict[str, Any]],
    seeds: Sequence[int],
    elapsed_s: float,
    code: str | None = None,
) -> str:
    """The markdown of a run: distributions, z statistics, breakdown, failures."""
    ok = [r for r in rows if not r["error"]]
    n_pass = sum(passes(r) for r in rows)
    side_abs = [abs(v) for r in ok for v in r["side_err"]]
    side_worst = [max(abs(v) for v in r["side_err"]) for r in ok]
    corner = [r["corner_rms"] for r in ok]
    z_side = np.array(
        [e / s for r in ok for e, s in zip(r["side_err"], r["side_std"], strict=True)], dtype=float
    )
    d2 = np.array([v for r in ok for v in r.get("corner_d2", [])], dtype=float)
    z_head = np.array(
        [r["heading_err"] / r["heading_std"] for r in ok if "heading_err" in r], dtype=float
    )
    sims = np.array([r["sim_s"] for r in rows])
    ests = np.array([r["estimate_s"] for r in rows])
    lines = [
        f"Worlds {seeds[0]}–{seeds[-1]} ({len(seeds)}) of `wsr_gtsam.sim.worlds.draw_world`, "
        "`default` preset (the optimised window of the frame-aware graph). "
        f"A world passes with sides ≤ {1e3 * SIDE_BOUND_M:.0f} mm and corners ≤ "
        f"{1e3 * CORNER_BOUND_M:.0f} mm RMS.",
        "",
        f"**{n_pass}/{len(rows)} worlds pass** "
        f"({100 * n_pass / max(len(rows), 1):.0f} %); {len(rows) - len(ok)} gave no window.",
        "",
        "| error (mm) | median | 95th percentile | worst |",
        "| --- | --- | --- | --- |",
        f"| every side, abs. | {_dist(side_abs)} |",
        f"| worst side per world | {_dist(side_worst)} |",
        f"| corner RMS per world | {_dist(corner)} |",
        "",
        "The σ the result reports, checked: z = error / σ (corners: d² = eᵀΣ⁻¹e of the "
        "2-D error, beyond 3σ meaning d² > 11.83, mean z² = mean d² / 2). A truthful σ "
        "gives ≈ 0.3 % beyond 3σ and mean z² ≈ 1.",
        "",
        "| quantity | beyond 3σ | mean z² | n |",
        "| --- | --- | --- | --- |",
        f"| sides | {_z_stats(z_side)} |",
        f"| corners | {_z_stats(d2, CHI2_2_3SIGMA)} |",
        f"| heading | {_z_stats(z_head)} |",
        "",
        "Where the failures are (passing worlds / worlds in the group):",
        "",
        *_breakdown(rows),
        "",
        f"Cost per world: simulation median {np.median(sims):.1f} s (worst {np.max(sims):.1f}), "
        f"estimation median {np.median(ests):.1f} s (worst {np.max(ests):.1f}); drives of "
        f"{np.median([r['duration_s'] for r in rows]):.0f} s median. The drives are "
        "the family's own (no scan rate or duration is cut for the benchmark).",
    ]
    fails = [r for r in rows if not passes(r)]
    if fails:
        lines += ["", "## Failing worlds", ""]
        for r in fails:
            if r["error"]:
                what = f"no window: {r['error'][:200]}"
            else:
                sides = ", ".join(
                    f"{1e3 * e:+.1f} (σ {1e3 * s:.1f})"
                    for e, s in zip(r["side_err"], r["side_std"], strict=True)
                )
                head = ""
                if "heading_err" in r:
                    head = (
                        f"; heading {1e3 * r['heading_err']:+.1f} mrad "
                        f"({r['heading_err'] / r['heading_std']:+.1f}σ)"
                    )
                what = f"sides {sides} mm; corners {1e3 * r['corner_rms']:.1f} mm RMS{head}"
            lines.append(
                f"- world {r['seed']} — {what}. World: {_describe(r['params'])}. "
                f"Rebuild: `wsr simulate w{r['seed']}.mcap --world random --seed {r['seed']}`."
            )
    lines += ["", f"Generated in {elapsed_s:.0f} s from code {code or code_version()}."]
    return "\n".join(lines) + "\n"


def _rerender(source: Path, out: Path, title: str) -> int:
    """The markdown of a finished run from its JSON (same tables; no new measurement)."""
    try:
        data = json.loads(source.read_text(encoding="utf-8"))
        rows, seeds = data["rows"], data["seeds"]
    except (OSError, ValueError, KeyError) as exc:
        print(f"{source}: not a robustness run ({exc})", file=sys.stderr)
        return 1
    text = report(rows, seeds, float(data.get("elapsed_s", float("nan"))), data.get("code"))
    out.write_text(f"# {title}\n\n" + text, encoding="utf-8")
    print(text)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--worlds", type=int, default=100)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/robustness.md"))
    ap.add_argument("--title", type=str, default="Robustness over random worlds")
    ap.add_argument(
        "--from-json", type=Path, default=None, help="re-render the markdown of a run's JSON"
    )
    ap.add_argument("--config", type=Path, default=None, help="a TOML file over the default preset")
    ap.add_argument(
        "--uncut-body",
        action="store_true",
        help="the paper robot's uncut body (hides the near frame from a low laser)",
    )
    ap.add_argument(
        "--seeds", type=str, default=None, help="comma list of world seeds (instead of --worlds)"
    )
    ap.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="keep each simulation here and reuse it (same simulator code only)",
    )
    a = ap.parse_args(argv)
    if a.worlds < 1 or a.jobs < 1 or a.first_seed < 0:
        ap.error("--worlds and --jobs must be ≥ 1, --first-seed ≥ 0")
    if a.from_json is not None:
        return _rerender(a.from_json, a.out, a.title)
    if a.seeds is not None:
        try:
            seeds = [int(v) for v in a.seeds.split(",") if v.strip()]
        except ValueError:
            ap.error(f"--seeds: not a comma list of integers: {a.seeds!r}")
        if not seeds or min(seeds) < 0:
            ap.error("--seeds: at least one seed, each ≥ 0")
    else:
        seeds = list(range(a.first_seed, a.first_seed + a.worlds))
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        n = len(seeds)
        for r in pool.map(run_world, seeds, [a.config] * n, [not a.uncut_body] * n, [a.cache] * n):
            rows.append(r)
            if r["error"]:
                msg = r["error"][:100]
            else:
                msg = (
                    f"side {1e3 * max(abs(v) for v in r['side_err']):5.1f} mm, "
                    f"corner {1e3 * r['corner_rms']:5.1f} mm"
                )
            print(
                f"world {r['seed']:>4}: {msg} ({r['sim_s']:.1f} + {r['estimate_s']:.1f} s)",
                file=sys.stderr,
                flush=True,
            )
    elapsed = time.perf_counter() - t0
    text = report(rows, seeds, elapsed)
    which = (
        f"--seeds {','.join(map(str, seeds))}"
        if a.seeds is not None
        else f"--worlds {a.worlds} --first-seed {a.first_seed}"
    )
    cmd = (
        f"python -m benchmarks.robustness {which} "
        f"--jobs {a.jobs}"
        + (f" --config {a.config}" if a.config is not None else "")
        + (" --uncut-body" if a.uncut_body else "")
    )
    text += f"\nCommand: `{cmd}`.\n"
    print(text)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(f"# {a.title}\n\n" + text, encoding="utf-8")
    a.out.with_suffix(".json").write_text(
        json.dumps(
            {"code": code_version(), "elapsed_s": elapsed, "seeds": seeds, "rows": rows},
            indent=1,
        )
        + "\n",
        encoding="utf-8",
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
