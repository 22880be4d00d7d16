"""``summary.csv``, ``summary.parquet`` and ``summary.png`` of a batch."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from wsr_gtsam.batch.records import (
    PNG_MAX_PANELS,
    TIMING_KEYS,
    BatchResult,
    LogRecord,
)
from wsr_gtsam.errors import ResultError

SUMMARY_COLUMNS: tuple[str, ...] = (
    "log", "name", "folder", "content_hash", "status", "error",
    "kind", "n_sides", "sides_m", "sides_std_m", "corners", "corners_std_m",
    "max_corner_std_m", "heading_rad", "heading_std_rad",
    "rms_m", "n_dots", "keyframes", "loops", "loops_verified",
    "distance_scale", "turn_scale", "curvature_per_m", "gyro_scale", "mount_lateral_m",
    "mount_rotation_rad",
    *(f"t_{k}_s" for k in TIMING_KEYS),
    "wall_s", "cpu_s", "peak_rss_mb", "worker",
)  # fmt: skip
"""summary.csv / summary.parquet columns, in order (lists are JSON text in the CSV)."""
_LIST_COLUMNS = {
    "sides_m",
    "sides_std_m",
    "corners",
    "corners_std_m",
    "mount_rotation_rad",
}


def summary_row(rec: LogRecord) -> dict[str, Any]:
    """One record as the summary's columns (lists kept as lists)."""
    d = dataclasses.asdict(rec)
    row = {c: d.get(c) for c in SUMMARY_COLUMNS}
    row["max_corner_std_m"] = rec.max_corner_std_m
    for k in TIMING_KEYS:
        row[f"t_{k}_s"] = rec.timings_s.get(k)
    return row


def write_summary(result: BatchResult) -> None:
    """summary.csv, summary.parquet and summary.png, each replaced atomically."""
    rows = [summary_row(r) for r in result.records]
    out = result.out_dir
    result.summary_csv = _atomic(out / "summary.csv", lambda p: _write_csv(p, rows))
    result.summary_parquet = _atomic(out / "summary.parquet", lambda p: _write_parquet(p, rows))
    result.summary_png = _atomic(out / "summary.png", lambda p: render_overview(p, result.records))


def _atomic(path: Path, writer: Callable[[Path], object]) -> Path:
    tmp = path.with_name(f".{path.name}.partial")
    try:
        writer(tmp)
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ResultError(f"{path}: cannot write ({exc.strerror})") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow(
            {
                k: (json.dumps(v) if k in _LIST_COLUMNS else ("" if v is None else v))
                for k, v in row.items()
            }
        )
    path.write_text(buf.getvalue(), encoding="utf-8")


def _write_parquet(path: Path, rows: list[dict[str, Any]]) -> None:
    import pyarrow as pa  # lazy: a heavy import, needed only for summary.parquet
    import pyarrow.parquet as pq

    f64, i64, s = pa.float64(), pa.int64(), pa.string()
    types: dict[str, Any] = {c: f64 for c in SUMMARY_COLUMNS}
    for c in ("log", "name", "folder", "content_hash", "status", "error", "kind", "worker"):
        types[c] = s
    for c in ("n_sides", "n_dots", "keyframes", "loops", "loops_verified"):
        types[c] = i64
    for c in ("sides_m", "sides_std_m", "mount_rotation_rad"):
        types[c] = pa.list_(f64)
    for c in ("corners", "corners_std_m"):
        types[c] = pa.list_(pa.list_(f64))
    schema = pa.schema([(c, types[c]) for c in SUMMARY_COLUMNS])
    table = pa.Table.from_pylist(rows, schema=schema)
    pq.write_table(table, path)


def render_overview(path: Path, records: Sequence[LogRecord]) -> Path:
    """summary.png: every window to one scale in a grid, labelled, coloured by corner σ.

    Failed logs come first, drawn as a red panel with their error; at most
    ``PNG_MAX_PANELS`` panels.
    """
    import matplotlib  # lazy: a heavy import, needed only for summary.png

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after use("Agg"): pyplot fixes the backend on import
    from matplotlib import cm, colors

    ordered = sorted(records, key=lambda r: r.status != "failed")[:PNG_MAX_PANELS]
    n = max(len(ordered), 1)
    ncols = math.ceil(math.sqrt(n))
    nrows = math.ceil(n / ncols)
    cell = min(2.0, 18.0 / ncols)
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(ncols * cell + 1.2, nrows * cell + 0.6), squeeze=False
    )
    spans = [
        max(max(c[0] for c in r.corners) - min(c[0] for c in r.corners),
            max(c[1] for c in r.corners) - min(c[1] for c in r.corners))
        for r in ordered if r.corners
    ]  # fmt: skip
    half = 0.55 * (max(spans) if spans else 1.0)
    sigmas = [r.max_corner_std_m * 1e3 for r in ordered if r.max_corner_std_m is not None]
    lo, hi = (min(sigmas), max(sigmas)) if sigmas else (0.0, 1.0)
    norm = colors.Normalize(vmin=lo if hi > lo else 0.0, vmax=hi if hi > 0 else 1.0)
    cmap = matplotlib.colormaps["viridis"]
    fontsize = max(4.0, min(7.0, 7.0 * cell / 2.0))
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_aspect("equal")
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
    for ax, r in zip(axes.flat, ordered, strict=False):
        if r.corners:
            xs = [c[0] for c in r.corners]
            ys = [c[1] for c in r.corners]
            cx, cy = sum(xs) / len(xs), sum(ys) / len(ys)
            sig = r.max_corner_std_m
            color = cmap(norm(sig * 1e3)) if sig is not None else "grey"
            ax.fill(
                [x - cx for x in xs], [y - cy for y in ys], facecolor=color, alpha=0.35,
                edgecolor=color, linewidth=1.2,
            )  # fmt: skip
            sides = "×".join(f"{v * 1e3:.0f}" for v in r.sides_m[:4])
            ax.set_title(f"{r.name}\n{sides} mm", fontsize=fontsize)
        else:
            ax.set_facecolor("#fde0dd")
            text = (r.error or r.status).removeprefix(f"{r.log}: ")[:60]
            ax.text(0, 0, "\n".join(_wrap(text, 20)), ha="center", va="center",
                    fontsize=fontsize * 0.8, color="darkred")  # fmt: skip
            ax.set_title(f"{r.name}\n{r.status}", fontsize=fontsize, color="darkred")
    title = f"{len(records)} logs, one scale: the panel is {2 * half:.2f} m wide"
    if len(records) > len(ordered):
        title += f" (first {len(ordered)} drawn)"
    fig.suptitle(title, fontsize=9)
    sm = cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=axes.ravel().tolist(), shrink=0.6, label="largest corner 1σ (mm)")
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)
    return path


def _wrap(text: str, width: int) -> list[str]:
    words, lines, cur = text.split(), [], ""
    for w in words:
        if cur and len(cur) + 1 + len(w) > width:
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}".strip()
    if cur:
        lines.append(cur)
    return lines[:4]
