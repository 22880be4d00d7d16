"""Frame-dot extraction against the truth: each dot's offset from the true inner face.

For each world seed (``wsr_gtsam.sim.worlds.draw_world``, the simulation cached as
``benchmarks.robustness`` does): run the frame tracker over the scans, place every
dot through the *true* pose at its ray instant (so only the extraction's error is
left), and measure its signed distance to the true inner outline (+ outward,
into the frame). Per world and edge, the near dots (lateral ≤ ``window.far_side_m``)
and the far dots (across the window) give:

* bias: the σ-weighted mean offset of the dots within 50 mm of the outline (a
  systematic error the graph sees as a shifted edge);
* gross: the share of dots more than 50 mm off (returns beyond the frame: walls,
  clutter, the room's floor), which the graph must reject by association;
* per profile-bias class of the far dots (``FacePoints.bias_m``: *exact* 0, *inward* < 0
  the bead zone, *outward* > 0 a top edge or a blind standoff), the count and mean offset
  within 50 mm: a class the graph trusts that sits off the face shows here.

    python -m benchmarks.extraction_truth [--worlds 100] [--first-seed 0] [--seeds a,b]
        [--cache DIR] [--set scan.KNOB=VALUE ...] [--out FILE]

writes the markdown and the rows as JSON next to it (same name, ``.json``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.provenance import code_version

GROSS_M = 0.05
FAR_CLASSES = ("exact", "inward", "outward")
CLASS_MIN_DOTS = 20  # an edge's class counts toward the worst-edge figures from this many dots


def outline_offsets(xy: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (m, + outward) of each point to the nearest edge of a polygon, and its edge.

    Edge ``i`` runs from corner ``i`` to ``i + 1`` of the outline taken counter-clockwise.
    """
    c = np.asarray(corners, dtype=float)
    area = 0.5 * float(np.sum(c[:, 0] * np.roll(c[:, 1], -1) - np.roll(c[:, 0], -1) * c[:, 1]))
    if area < 0:
        c = c[::-1]
    best = np.full(len(xy), np.inf)
    signed = np.zeros(len(xy))
    edge = np.zeros(len(xy), dtype=np.int64)
    for i in range(len(c)):
        a, b = c[i], c[(i + 1) % len(c)]
        length = float(np.linalg.norm(b - a))
        u = (b - a) / length
        rel = xy - a
        t = np.clip(rel @ u, 0.0, length)
        dist = np.linalg.norm(xy - (a + np.outer(t, u)), axis=1)
        s = rel @ np.array([u[1], -u[0]])  # outward normal of a CCW outline
        closer = dist < best
        best[closer], signed[closer], edge[closer] = dist[closer], s[closer], i
    return signed, edge


def measure_world(seed: int, overrides: dict[str, float], cache: Path | None) -> dict[str, Any]:
    """One world's dots against its truth: per edge, near and far bias and gross share (m)."""
    from benchmarks.robustness import _simulate_cached
    from wsr_gtsam.config import default_config
    from wsr_gtsam.core.dots import interpolate_poses
    from wsr_gtsam.core.frames import FrameTracker
    from wsr_gtsam.core.geometry import compose_points
    from wsr_gtsam.core.scan import face_bias
    from wsr_gtsam.records import Scan, TruePose
    from wsr_gtsam.sim.worlds import draw_world

    world = draw_world(seed)
    sim = _simulate_cached(world, True, cache)
    config = default_config()
    scan_cfg = dataclasses.replace(config.scan, **overrides)
    tracker = FrameTracker(sim.mount, scan_cfg)
    truth = [r for r in sim.records if isinstance(r, TruePose)]
    for r in sim.records:
        if isinstance(r, Scan):
            tracker(r)
    st = np.array([p.stamp_ns for p in truth], dtype=np.int64)
    ps = np.array([[p.x, p.y, p.theta] for p in truth])
    xy, lateral, sigma, bound = [], [], [], []
    for f in tracker.faces:
        xy.append(compose_points(interpolate_poses(st, ps, f.stamps_ns), f.xy))
        lateral.append(np.abs(f.y))
        sigma.append(np.asarray(f.sigma_m, dtype=float))
        bound.append(face_bias(f))
    out: dict[str, Any] = {"seed": seed, "params": world.as_dict(), "edges": []}
    if not xy:
        return out
    pts, lat, sig = np.concatenate(xy), np.concatenate(lateral), np.concatenate(sigma)
    bnd = np.concatenate(bound)
    classes = {"exact": bnd == 0, "inward": bnd < 0, "outward": bnd > 0}
    off, edge = outline_offsets(pts, np.array(sim.truth.corners, dtype=float))
    far = lat > config.window.far_side_m
    for e in range(len(sim.truth.corners)):
        row: dict[str, Any] = {"edge": e}
        for name, sel in (("near", ~far), ("far", far)):
            on = edge == e
            m = on & sel
            ok = m & (np.abs(off) <= GROSS_M)
            w = 1.0 / np.maximum(sig[ok], 1e-3) ** 2
            row[name] = {
                "n": int(m.sum()),
                "bias_m": float(np.average(off[ok], weights=w)) if ok.any() else float("nan"),
                "gross": float(np.mean(np.abs(off[m]) > GROSS_M)) if m.any() else float("nan"),
                "lateral_m": float(np.median(lat[m])) if m.any() else float("nan"),
            }
        near_face = (edge == e) & far & (np.abs(off) <= GROSS_M)
        row["far_classes"] = {
            name: {
                "n": int((near_face & sel).sum()),
                "mean_m": float(np.mean(off[near_face & sel]))
                if (near_face & sel).any()
                else float("nan"),
            }
            for name, sel in classes.items()
        }
        out["edges"].append(row)
    return out


def _worst(rows: Sequence[dict[str, Any]], key: str, what: str) -> list[float]:
    """Per world, the largest |value| of ``what`` over its edges' ``key`` (near/far) groups."""
    vals = []
    for r in rows:
        v = [abs(e[key][what]) for e in r["edges"] if e[key]["n"] >= 10]
        v = [x for x in v if np.isfinite(x)]
        if v:
            vals.append(max(v))
    return vals


def class_rows(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Markdown rows of the far dots by profile-bias class: dots, pooled mean offset, and per
    world the edge (≥ ``CLASS_MIN_DOTS`` of the class) whose mean offset is largest in size."""
    out = []
    for name in FAR_CLASSES:
        n_all, total, worst = 0, 0.0, []
        for r in rows:
            per_edge = [e["far_classes"][name] for e in r["edges"] if "far_classes" in e]
            for c in per_edge:
                if c["n"]:
                    n_all += c["n"]
                    total += c["n"] * c["mean_m"]
            big = [abs(c["mean_m"]) for c in per_edge if c["n"] >= CLASS_MIN_DOTS]
            if big:
                worst.append(max(big))
        w = np.asarray(worst) * 1e3
        q = np.percentile(w, [50, 90]) if len(w) else [np.nan, np.nan]
        pooled = total / n_all * 1e3 if n_all else float("nan")
        mx = w.max() if len(w) else float("nan")
        out.append(
            f"| {name} | {n_all} | {pooled:+.2f} | {q[0]:.2f} / {q[1]:.2f} / {mx:.1f} | {len(w)} |"
        )
    return out


def report(rows: Sequence[dict[str, Any]], title: str, command: str) -> str:
    """Markdown: the distribution over worlds of the worst edge bias, near and far, and gross."""

    def dist(v: Sequence[float], scale: float, fmt: str) -> str:
        a = np.asarray(v, dtype=float) * scale
        q = np.percentile(a, [50, 90]) if len(a) else [np.nan, np.nan]
        mx = a.max() if len(a) else np.nan
        return f"{q[0]:{fmt}} | {q[1]:{fmt}} | {mx:{fmt}} | {len(a)}"

    lines = [
        f"# {title}",
        "",
        f"`{command}` (code {code_version()})",
        "",
        "Dots placed by the true poses, offset from the true inner outline (+ outward).",
        "Per world the worst edge: |bias| of its dots within 50 mm, and the share beyond.",
        "",
        "| per world, worst edge | median | 90th percentile | worst | worlds |",
        "| --- | --- | --- | --- | --- |",
        f"| near bias (mm) | {dist(_worst(rows, 'near', 'bias_m'), 1e3, '.2f')} |",
        f"| far bias (mm) | {dist(_worst(rows, 'far', 'bias_m'), 1e3, '.2f')} |",
        f"| far gross share | {dist(_worst(rows, 'far', 'gross'), 1.0, '.3f')} |",
        "",
        "Far dots within 50 mm by profile-bias class (exact: no bound, trusted most; inward:",
        "the bead zone; outward: a top edge or a blind standoff):",
        "",
        "| class | dots | pooled mean (mm) | worst edge per world, median / 90th / max (mm) "
        "| worlds |",
        "| --- | --- | --- | --- | --- |",
        *class_rows(rows),
        "",
        "| world | near bias per edge (mm) | far bias per edge (mm) | far gross share |",
        "| --- | --- | --- | --- |",
    ]

    def cells(r: dict[str, Any], key: str, what: str, scale: float, fmt: str) -> str:
        return " ".join(
            f"{e[key][what] * scale:{fmt}}" if e[key]["n"] >= 10 else "—" for e in r["edges"]
        )

    for r in rows:
        lines.append(
            f"| {r['seed']} | {cells(r, 'near', 'bias_m', 1e3, '+.1f')} | "
            f"{cells(r, 'far', 'bias_m', 1e3, '+.1f')} | {cells(r, 'far', 'gross', 1.0, '.2f')} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worlds", type=int, default=100)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--seeds", type=str, default=None, help="a list of world seeds: 3,17,28")
    ap.add_argument("--cache", type=Path, default=None, help="folder of cached simulations")
    ap.add_argument("--set", action="append", default=[], help="scan.KNOB=VALUE (float)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/extraction_truth.md"))
    ap.add_argument("--title", type=str, default="Frame-dot extraction against the truth")
    a = ap.parse_args(argv)
    seeds = (
        [int(s) for s in a.seeds.split(",")]
        if a.seeds
        else list(range(a.first_seed, a.first_seed + a.worlds))
    )
    overrides: dict[str, float] = {}
    for item in a.set:
        key, _, value = item.partition("=")
        overrides[key.removeprefix("scan.")] = float(value)
    rows = [measure_world(s, overrides, a.cache) for s in seeds]
    command = "python -m benchmarks.extraction_truth " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(report(rows, a.title, command))
    a.out.with_suffix(".json").write_text(
        json.dumps({"code": code_version(), "rows": rows}, indent=1, allow_nan=True)
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
