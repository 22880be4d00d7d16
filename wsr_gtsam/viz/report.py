"""``report.png``: the paper's Figures 11–14 in one fixed-size image (matplotlib Agg, no pyplot).

Top row, Figure 11 (a) measurement, (b) pose estimation (EKF), (c) loop
closure (optimised): the keyframe trajectory as a line, the frame dots of that
stage, the window fitted to them (dashed), the loops and, in simulation, the
true window (black); then (d) the millimetres those panels cannot show: each
optimised (and EKF) frame dot's signed distance to the optimised window, along
the outline from its first corner, with the true window's offset from it.
Bottom row, Figures 12–14: x, y and heading θ over time for the three stages
(and the truth). θ is unwrapped so that laps read as a ramp, as in the paper's
Figure 14. odom frame, metres, radians, seconds from the first keyframe.

The axes of (a)–(c) are set by the trajectories and the windows, and by the
frame dots only within their 1st–99th percentiles, so a few stray dots metres
away cannot shrink the window to a corner of the panel. At most
``MAX_PLOTTED_DOTS`` dots per stage and ``MAX_PLOTTED_TRUTH`` true poses are
drawn, and the percentiles are those of the dots drawn (even subsamples, taken
once by ``plotted``: the files keep every dot and pose).

The image is always ``REPORT_SIZE_PX`` pixels (no tight bounding box), so
tools and tests can rely on its size.
"""

from __future__ import annotations

import textwrap
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes

# a bare Figure renders through Agg without pyplot: no display, no global backend switch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from wsr_gtsam.core.estimate import Estimate
from wsr_gtsam.core.metrics import STAGES, WindowShapeLike, outline_residuals
from wsr_gtsam.errors import ResultError
from wsr_gtsam.viz.subsample import MAX_PLOTTED_DOTS, MAX_PLOTTED_TRUTH, plotted

__all__ = [
    "MAX_PLOTTED_DOTS",
    "MAX_PLOTTED_TRUTH",
    "ReportDraft",
    "blank_report",
    "build_report",
    "plotted",
    "render_report",
]

FIGSIZE_IN = (16.0, 10.0)
DPI = 100
REPORT_SIZE_PX = (int(FIGSIZE_IN[0] * DPI), int(FIGSIZE_IN[1] * DPI))  # (width, height)
TICKS = 6  # at most this many labelled ticks per axis: ticks are most of the drawing time
PNG_COMPRESSION = 3  # zlib level: a fraction of the default's time for a slightly larger file
REASON_WIDTH = 40  # characters per line of a stage's "no window" reason under its title
REASON_LINES = 3
# titles at the top edge, where matplotlib would put them: a given height spares it the
# search for decorations above each panel (a bounding box of the whole axes per draw)
TITLE_Y = 1.0
LOOP_COLOR = "#9467bd"
WINDOW_COLOR = "#ff7f0e"

STAGE_COLORS: dict[str, str] = {
    "measured": "#d62728",
    "ekf": "#1f77b4",
    "optimized": "#2ca02c",
    "truth": "#1e1e1e",
}
PANEL_TITLES: dict[str, str] = {
    "measured": "(a) measurement",
    "ekf": "(b) pose estimation (EKF)",
    "optimized": "(c) loop closure (optimised)",
}


def _closed(c: npt.ArrayLike) -> np.ndarray:
    a = np.asarray(c, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2 or len(a) < 3:
        raise ResultError(f"report: window corners must be (M ≥ 3, 2), got shape {a.shape}")
    return np.vstack([a, a[:1]])


def _reason(text: str) -> str:
    """A failure reason on at most ``REASON_LINES`` lines, cut only between words."""
    lines = textwrap.wrap(text, REASON_WIDTH, break_long_words=False)
    if len(lines) > REASON_LINES:
        lines = lines[:REASON_LINES]
        lines[-1] = textwrap.shorten(lines[-1] + " …", REASON_WIDTH, placeholder=" …")
        if not lines[-1].endswith("…"):
            lines[-1] += " …"
    return "\n".join(lines)


def _shape_text(shape: WindowShapeLike | str | None) -> str:
    if shape is None:
        return "no window"
    if isinstance(shape, str):
        return _reason(shape)
    sides = " × ".join(f"{1000 * s:.1f}" for s in np.asarray(shape.sides_m).ravel())
    return _reason(f"{shape.kind}: {sides} mm, rms {1000 * shape.rms_m:.1f} mm")


def _extent(
    estimate: Estimate,
    stage_dots: Mapping[str, np.ndarray],
    shapes: Mapping[str, WindowShapeLike | str | None],
    truth_c: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of (a)–(c): trajectories, windows, and the 1st–99th percentile of the dots."""
    pts = [np.asarray(getattr(estimate, s))[:, :2] for s in STAGES]
    pts += [
        np.asarray(sh.corners, dtype=float)
        for sh in shapes.values()
        if sh is not None and not isinstance(sh, str)
    ]
    if truth_c is not None:
        pts.append(truth_c)
    for xy in stage_dots.values():
        if len(xy):
            pts.append(np.percentile(xy, [1.0, 99.0], axis=0))
    pts = [p for p in pts if len(p)]
    allp = np.vstack(pts) if pts else np.zeros((1, 2))
    return allp.min(axis=0), allp.max(axis=0)


def _is_shape(shape: object) -> bool:
    return shape is not None and not isinstance(shape, str)


def _residual_panel(
    ax: object,
    stage_dots: Mapping[str, np.ndarray],
    shapes: Mapping[str, WindowShapeLike | str | None],
    truth_c: np.ndarray | None,
) -> None:
    """(d): the dots' signed distance (mm, + outside) to the optimised window along its outline."""
    from matplotlib.axes import Axes

    assert isinstance(ax, Axes)
    ref = shapes.get("optimized")
    ax.set_title(
        "(d) distance to the optimised window\n(+ outside the frame's inner edge)",
        fontsize=9,
        y=TITLE_Y,
    )
    ax.set_xlabel("along the outline from corner 0 (m)")
    ax.set_ylabel("distance (mm)")
    ax.grid(True, lw=0.3)
    if not _is_shape(ref):
        ax.text(0.5, 0.5, "no optimised window", ha="center", va="center", transform=ax.transAxes)
        return
    corners = np.asarray(ref.corners, dtype=float)  # type: ignore[union-attr]
    spread: list[np.ndarray] = []
    for stage in ("ekf", "optimized"):
        xy = stage_dots.get(stage, np.zeros((0, 2)))
        if not len(xy):
            continue
        pos, d = outline_residuals(xy, corners)
        ax.scatter(
            pos, 1000 * d, s=2, color=STAGE_COLORS[stage], alpha=0.4, linewidths=0,
            label=f"{stage} dots",
        )  # fmt: skip
        spread.append(1000 * d)
    if truth_c is not None:
        perim = np.concatenate(
            [np.linspace(truth_c[i], truth_c[i + 1], 50) for i in range(len(truth_c) - 1)]
        )
        pos, d = outline_residuals(perim, corners)
        order = np.argsort(pos)
        ax.plot(
            pos[order], 1000 * d[order], color=STAGE_COLORS["truth"], lw=1.0, label="true window"
        )
        spread.append(1000 * d)
    length = float(np.sum(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)))
    edges = np.concatenate(
        [[0.0], np.cumsum(np.linalg.norm(np.diff(_closed(corners), axis=0), axis=1))]
    )
    for e in edges[1:-1]:
        ax.axvline(e, color="#999999", lw=0.6, ls=":")
    ax.axhline(0.0, color=WINDOW_COLOR, lw=1.0, ls="--")
    if spread:
        v = np.concatenate(spread)
        lim = max(5.0, float(np.percentile(np.abs(v), 98)) * 1.3)
        ax.set_ylim(-lim, lim)
    ax.set_xlim(0.0, length)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=7, markerscale=3)


def blank_report() -> tuple[Figure, list[Axes]]:
    """The report's figure and its seven empty panels, (a)–(d) then Figures 12–14.

    Creating the axes is about a sixth of drawing a report: the report process makes
    them while it waits for its data (``build_report(..., blank=...)``)."""
    fig = Figure(figsize=FIGSIZE_IN, dpi=DPI)
    FigureCanvasAgg(fig)
    # top: (a)–(c) three columns each, (d) three; bottom: Figures 12–14, four columns each
    grid = fig.add_gridspec(2, 12, height_ratios=[1.5, 1.0], hspace=0.32, wspace=1.2)
    axes = [fig.add_subplot(grid[0, 3 * col : 3 * col + 3]) for col in range(3)]
    axes.append(fig.add_subplot(grid[0, 9:12]))
    axes += [fig.add_subplot(grid[1, 4 * col : 4 * col + 4]) for col in range(3)]
    return fig, axes


def _check_poses(estimate: Estimate) -> None:
    n = estimate.n_keyframes
    for stage in STAGES:
        p = np.asarray(getattr(estimate, stage))
        if p.shape != (n, 3):
            raise ResultError(f"report: {stage} poses must be ({n}, 3), got {p.shape}")


def _plan_panels(
    axes: list[Axes],
    estimate: Estimate,
    dots: Mapping[str, np.ndarray],
    shapes: Mapping[str, WindowShapeLike | str | None],
    truth_c: np.ndarray | None,
    *,
    residual: bool = True,
) -> None:
    """Figure 11 (a)–(c) and, with ``residual``, the residual panel (d) on the first four
    axes."""
    n = estimate.n_keyframes
    stage_dots = {st: dots.get(st, np.zeros((0, 2))) for st in STAGES}
    # Figure 11: a common extent for the three panels so they compare by eye
    lo, hi = _extent(estimate, stage_dots, shapes, truth_c)
    pad = 0.08 * max(float(np.max(hi - lo)), 0.1)
    for col, stage in enumerate(STAGES):
        ax = axes[col]
        color = STAGE_COLORS[stage]
        xy = stage_dots[stage]
        if len(xy):
            ax.scatter(
                xy[:, 0], xy[:, 1], s=2, color=color, alpha=0.5, linewidths=0, label="frame dots"
            )
        traj = np.asarray(getattr(estimate, stage))
        ax.plot(traj[:, 0], traj[:, 1], color=color, lw=1.2, label="trajectory")
        shape = shapes.get(stage)
        if shape is not None and not isinstance(shape, str):
            c = _closed(shape.corners)
            ax.plot(c[:, 0], c[:, 1], "--", color=WINDOW_COLOR, lw=1.4, label="fitted window")
        if truth_c is not None:
            ax.plot(
                truth_c[:, 0],
                truth_c[:, 1],
                color=STAGE_COLORS["truth"],
                lw=0.9,
                label="true window",
            )
        if stage == "optimized":
            label: str | None = f"loops ({len(estimate.loops)})"
            for lp in estimate.loops:
                if 0 <= lp.s < n and 0 <= lp.e < n:
                    seg = traj[[lp.s, lp.e], :2]
                    ax.plot(
                        seg[:, 0], seg[:, 1], color=LOOP_COLOR, lw=2.0, marker="o", ms=3,
                        label=label,
                    )  # fmt: skip
                    label = None
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_aspect("equal", adjustable="box")
        ax.set_title(f"{PANEL_TITLES[stage]}\n{_shape_text(shape)}", fontsize=9, y=TITLE_Y)
        ax.set_xlabel("x (m)")
        if col == 0:
            ax.set_ylabel("y (m)")
        ax.grid(True, lw=0.3)
        ax.legend(loc="upper right", fontsize=7, markerscale=3)
    _ticks(axes[:3])
    if residual:
        _residual_panel(axes[3], stage_dots, shapes, truth_c)
        _ticks(axes[3:4])


def _time_panels(
    axes: list[Axes], estimate: Estimate, truth_poses: tuple[np.ndarray, np.ndarray] | None
) -> None:
    """Figures 12–14 (x, y, θ over time) on the last three axes."""
    n = estimate.n_keyframes
    t0 = int(estimate.stamps_ns[0]) if n else 0
    t = (np.asarray(estimate.stamps_ns, dtype=np.int64) - t0) / 1e9
    truth_t: np.ndarray | None = None
    truth_p: np.ndarray | None = None
    if truth_poses is not None:
        truth_t = (np.asarray(truth_poses[0], dtype=np.int64) - t0) / 1e9
        truth_p = np.asarray(truth_poses[1], dtype=float)
        if truth_p.shape != (len(truth_t), 3):
            raise ResultError(
                f"report: true poses must be ({len(truth_t)}, 3), got {truth_p.shape}"
            )
    series = [
        ("x (m)", 0, "Fig. 12  x position"),
        ("y (m)", 1, "Fig. 13  y position"),
        ("θ (rad)", 2, "Fig. 14  heading"),
    ]
    for col, (ylabel, k, ttl) in enumerate(series):
        ax = axes[4 + col]
        for stage in STAGES:
            v = np.asarray(getattr(estimate, stage))[:, k]
            ax.plot(
                t, np.unwrap(v) if k == 2 else v, color=STAGE_COLORS[stage], lw=1.0, label=stage
            )
        if truth_t is not None and truth_p is not None:
            v = truth_p[:, k]
            ax.plot(
                truth_t,
                np.unwrap(v) if k == 2 else v,
                color=STAGE_COLORS["truth"],
                lw=0.8,
                ls=":",
                label="truth",
            )
        ax.set_title(ttl, fontsize=10, y=TITLE_Y)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(ylabel)
        ax.grid(True, lw=0.3)
        ax.legend(loc="upper left", fontsize=7)
    _ticks(axes[4:])


def _ticks(axes: list[Axes]) -> None:
    for ax in axes:
        ax.xaxis.set_major_locator(MaxNLocator(TICKS))
        ax.yaxis.set_major_locator(MaxNLocator(TICKS))


def _suptitle(fig: Figure, estimate: Estimate, title: str | None) -> None:
    n, loops = estimate.n_keyframes, len(estimate.loops)
    fig.suptitle(
        title or f"wsr-gtsam: {n} keyframes, {loops} loop{'s' if loops != 1 else ''}", fontsize=13
    )


def build_report(
    estimate: Estimate,
    *,
    dots_by_stage: Mapping[str, object] | None = None,
    shapes_by_stage: Mapping[str, WindowShapeLike | str | None] | None = None,
    truth_corners: npt.ArrayLike | None = None,
    truth_poses: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
    title: str | None = None,
    blank: tuple[Figure, list[Axes]] | None = None,
) -> Figure:
    """The report figure. ``dots_by_stage`` values are (N, 2) arrays or objects with ``.xy``;
    ``blank`` is an unused ``blank_report()`` to draw on (a new one by default)."""
    _check_poses(estimate)
    dots, truth = plotted(dots_by_stage, truth_poses)
    fig, axes = blank if blank is not None else blank_report()
    truth_c = None if truth_corners is None else _closed(truth_corners)
    _plan_panels(axes, estimate, dots, shapes_by_stage or {}, truth_c)
    _time_panels(axes, estimate, truth)
    _suptitle(fig, estimate, title)
    return fig


class ReportDraft:
    """``report.png`` drawn in two steps: Figures 12–14 as soon as the poses are final,
    the panels that show the fitted windows once those exist (``finish``). With
    ``early_residual``, the residual panel (d), which shows only ``optimized_shape``,
    is drawn in the first step too; ``finish`` must then be given that same shape.

    The panels do not overlap, and each is drawn onto the same Agg buffer as
    ``savefig`` would draw it, so the image is ``render_report``'s, pixel for pixel
    (its PNG written by the same ``imsave`` call)."""

    def __init__(
        self,
        estimate: Estimate,
        *,
        dots_by_stage: Mapping[str, object] | None = None,
        truth_corners: npt.ArrayLike | None = None,
        truth_poses: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
        title: str | None = None,
        optimized_shape: WindowShapeLike | str | None = None,
        early_residual: bool = False,
        blank: tuple[Figure, list[Axes]] | None = None,
    ) -> None:
        _check_poses(estimate)
        self._estimate = estimate
        self._early_residual = early_residual
        self._dots, truth = plotted(dots_by_stage, truth_poses)
        self._truth_c = None if truth_corners is None else _closed(truth_corners)
        self._title = title
        self._fig, self._axes = blank if blank is not None else blank_report()
        _time_panels(self._axes, estimate, truth)
        canvas = self._fig.canvas
        assert isinstance(canvas, FigureCanvasAgg)
        self._renderer = canvas.get_renderer()
        self._renderer.clear()
        self._fig.patch.draw(self._renderer)
        if early_residual:  # (d) shows the optimised window only: drawn now when it is final
            stage_dots = {st: self._dots.get(st, np.zeros((0, 2))) for st in STAGES}
            shapes = {"optimized": optimized_shape}
            _residual_panel(self._axes[3], stage_dots, shapes, self._truth_c)
            _ticks(self._axes[3:4])
        for ax in self._axes[3:] if early_residual else self._axes[4:]:
            ax.draw(self._renderer)

    def finish(
        self, path: str | Path, shapes_by_stage: Mapping[str, WindowShapeLike | str | None]
    ) -> Path:
        """Draw the window panels and the title and write the PNG to ``path``."""
        import matplotlib.image

        fig = self._fig
        early = self._early_residual
        _plan_panels(
            self._axes, self._estimate, self._dots, shapes_by_stage, self._truth_c,
            residual=not early,
        )  # fmt: skip
        _suptitle(fig, self._estimate, self._title)
        for ax in self._axes[:3] if early else self._axes[:4]:
            ax.draw(self._renderer)
        for text in fig.texts:
            text.draw(self._renderer)
        p = Path(path)
        try:
            matplotlib.image.imsave(
                p, self._renderer.buffer_rgba(), format="png", origin="upper", dpi=fig.dpi,
                pil_kwargs={"compress_level": PNG_COMPRESSION},
            )  # fmt: skip
        except OSError as exc:
            raise ResultError(f"{p}: cannot write the report ({exc.strerror})") from None
        return p


def render_report(
    path: str | Path,
    estimate: Estimate,
    *,
    dots_by_stage: Mapping[str, object] | None = None,
    shapes_by_stage: Mapping[str, WindowShapeLike | str | None] | None = None,
    truth_corners: npt.ArrayLike | None = None,
    truth_poses: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
    title: str | None = None,
    blank: tuple[Figure, list[Axes]] | None = None,
) -> Path:
    """Write ``report.png`` (exactly ``REPORT_SIZE_PX``) and return its path (``blank``:
    as for ``build_report``)."""
    p = Path(path)
    fig = build_report(
        estimate,
        dots_by_stage=dots_by_stage,
        shapes_by_stage=shapes_by_stage,
        truth_corners=truth_corners,
        truth_poses=truth_poses,
        title=title,
        blank=blank,
    )
    try:
        # no bbox_inches="tight": keep the size fixed
        fig.savefig(p, dpi=DPI, format="png", pil_kwargs={"compress_level": PNG_COMPRESSION})
    except OSError as exc:
        raise ResultError(f"{p}: cannot write the report ({exc.strerror})") from None
    return p
