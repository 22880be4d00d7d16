"""``wsr``: the command line. It formats what the library returns; the library does the work.

Exit codes: 0 success, 1 a problem with the input (one line naming the file and
what is wrong), 2 usage. ``--debug`` shows tracebacks instead.
"""

from __future__ import annotations

import functools
import logging
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.table import Table

from wsr_gtsam.errors import WarningTally, WsrError

app = typer.Typer(
    name="wsr",
    help="Window-shape estimation for a window-scanning robot (factor graphs on GTSAM).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
out = Console()
err = Console(stderr=True)
F = TypeVar("F", bound=Callable[..., Any])
_state = {"debug": False}


def _errors(fn: F) -> F:
    """Turn library errors into one line on stderr and exit code 1 (tracebacks with --debug)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        # repeated warnings: one line per kind with its count (at the end for batch runs)
        tally = WarningTally.install(defer=fn.__name__ not in ("live", "record_cmd", "teleop_cmd"))
        try:
            return fn(*args, **kwargs)
        except WsrError as exc:
            if _state["debug"]:
                raise
            tally.flush()
            err.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            err.print("interrupted")
            raise typer.Exit(130) from None
        finally:
            tally.flush()

    return wrapper  # type: ignore[return-value]


@app.callback()
def main(
    debug: Annotated[bool, typer.Option("--debug", help="show tracebacks")] = False,
    verbose: Annotated[int, typer.Option("--verbose", "-v", count=True, help="more log")] = 0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="errors only")] = False,
) -> None:
    """wsr-gtsam: estimate a window's shape from a window-scanning robot's logs."""
    _state["debug"] = debug
    level = (
        logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbose, 2)]
    )
    logging.basicConfig(
        level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )


def _config(preset: str, config: Path | None) -> Any:
    from wsr_gtsam.config import load_config
    from wsr_gtsam.config import preset as make_preset

    base = make_preset(preset)
    return base if config is None else load_config(config, base)


class _LazyProgress:
    """A progress bar that appears only once the work has taken more than a second."""

    def __init__(self, label: str, enabled: bool) -> None:
        self.label, self.enabled = label, enabled
        self.t0 = time.perf_counter()
        self.bar: Any = None
        self.task: Any = None

    def __call__(self, fraction: float) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            if time.perf_counter() - self.t0 < 1.0:
                return
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self.bar = Progress(
                TextColumn(self.label), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                TimeElapsedColumn(), console=err, transient=True,
            )  # fmt: skip
            self.bar.start()
            self.task = self.bar.add_task(self.label, total=1.0)
        self.bar.update(self.task, completed=fraction)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _fmt_mm(v: float | None) -> str:
    return "—" if v is None else f"{v * 1000:+.1f}"


def _print_summary(result: Any) -> None:
    est = result.estimate
    opt = result.stages["optimized"]
    title = f"{Path(result.source).name}: preset {result.config.preset}, solver {est.solver}"
    t = Table(title=title, title_justify="left", show_edge=False)
    t.add_column("stage")
    t.add_column("kind")
    t.add_column("sides (m)")
    t.add_column("± σ (mm)")
    t.add_column("rms (mm)")
    t.add_column("dots", justify="right")
    for name, stage in result.stages.items():
        s = stage.shape
        if s is None:
            t.add_row(name, "—", stage.problem or "no window", "", "", "")
            continue
        t.add_row(
            name,
            s.kind,
            " × ".join(f"{v:.4f}" for v in s.sides_m),
            " ".join(f"{v * 1000:.1f}" for v in s.sides_std_m),
            f"{s.rms_m * 1000:.1f}",
            str(s.n_dots),
        )
    out.print(t)
    if opt.shape is not None:
        corners = "  ".join(f"({x:.3f}, {y:.3f})" for x, y in opt.shape.corners)
        out.print(f"corners (odom, m, counter-clockwise): {corners}")
        h, h_std = opt.shape.heading_rad, opt.shape.heading_std_rad
        sigma = f" ± {1e3 * h_std:.1f} mrad" if math.isfinite(h_std) else ""
        out.print(f"heading of the longest side (odom): {math.degrees(h):.2f}°{sigma}")
    loops = ", ".join(f"({lp.s}→{lp.e})" for lp in est.loops) or "none"
    out.print(f"keyframes {est.n_keyframes}, loops {len(est.loops)}: {loops}")
    if result.truth_error:
        te = Table(title="error against the truth", title_justify="left", show_edge=False)
        te.add_column("stage")
        te.add_column("sides (mm)")
        te.add_column("corner rms (mm)")
        te.add_column("trajectory rms (mm)")
        for name, e in result.truth_error.items():
            sides = "—" if e.sides_m is None else " ".join(_fmt_mm(v) for v in e.sides_m)
            crms = "—" if e.corner_rms_m is None else f"{e.corner_rms_m * 1000:.1f}"
            trms = "—" if e.trajectory_rms_m is None else f"{e.trajectory_rms_m * 1000:.1f}"
            te.add_row(name, sides, crms, trms)
        out.print(te)
    cal = result.calibration()
    if cal is not None:
        parts = [
            f"distance ×{cal.distance_scale:.4f}",
            f"turn ×{cal.turn_scale:.4f}",
            f"curvature {cal.curvature_per_m * 1000:+.1f} mrad/m",
        ]
        if cal.gyro_scale is not None:
            parts.append(f"gyro ×{cal.gyro_scale:.4f}")
        if cal.mount_lateral_m is not None:
            parts.append(f"mount {cal.mount_lateral_m * 1000:+.1f} mm")
        if cal.mount_rotation_rad is not None:
            rpy = "/".join(f"{v * 1000:+.1f}" for v in cal.mount_rotation_rad)
            parts.append(f"bracket roll/pitch/yaw {rpy} mrad")
        out.print("calibration: " + ", ".join(parts))
    timing = ", ".join(f"{k} {v:.2f} s" for k, v in result.timings_s.items())
    out.print(f"timings: {timing}")
    for w in result.warnings:
        err.print(f"[yellow]warning:[/] {w}", highlight=False)
    if result.paths is not None:
        out.print(f"results in {result.paths.out_dir}/")


@app.command()
@_errors
def optimize(
    log: Annotated[Path, typer.Argument(help="an .mcap file or a rosbag2 directory")],
    preset: Annotated[str, typer.Option(help="default (frame-aware) or paper")] = "default",
    config: Annotated[Path | None, typer.Option(help="TOML file over the preset")] = None,
    out_dir: Annotated[
        Path | None, typer.Option("--out", help="result folder (default results/LOGNAME)")
    ] = None,
    solver: Annotated[
        str | None, typer.Option(help="isam2, lm or plain (the paper's pose adjustment)")
    ] = None,
    rrd: Annotated[Path | None, typer.Option(help="also save a Rerun recording")] = None,
    topic: Annotated[
        list[str] | None, typer.Option(help="remap a topic: NAME=TOPIC (repeatable)")
    ] = None,
    report: Annotated[bool, typer.Option(help="write report.png")] = True,
) -> None:
    """Re-optimise a log; write the result folder (window.json, TUM, frame dots, report)."""
    import dataclasses

    from wsr_gtsam.pipeline import optimize_log, remap_topics

    cfg = _config(preset, config)
    if topic:
        cfg = dataclasses.replace(cfg, topics=remap_topics(cfg.topics, topic))
    if solver is not None and solver not in ("isam2", "lm", "plain"):
        raise typer.BadParameter(f"{solver!r}: choose isam2, lm or plain", param_hint="--solver")
    target = out_dir if out_dir is not None else Path("results") / log.stem
    progress = _LazyProgress(f"optimizing {log.name}", enabled=err.is_terminal)
    try:
        result = optimize_log(
            log, cfg, solver=solver, out_dir=target, rrd=rrd, report=report, progress=progress
        )
    finally:
        progress.close()
    _print_summary(result)


@app.command()
@_errors
def simulate(
    out_path: Annotated[Path, typer.Argument(metavar="OUT.mcap", help="output log")],
    seed: Annotated[int, typer.Option(help="random seed (same seed, same log)")] = 0,
    window: Annotated[str | None, typer.Option(help="rectangle WIDTHxHEIGHT in m")] = None,
    polygon: Annotated[str | None, typer.Option(help="inner outline 'x,y;x,y;...' (m)")] = None,
    laps: Annotated[int, typer.Option(min=1)] = 3,
    direction: Annotated[str, typer.Option(help="ccw or cw")] = "ccw",
    noise: Annotated[str, typer.Option(help="ideal, paper or harsh")] = "paper",
    scene: Annotated[str, typer.Option(help="lab or facade")] = "lab",
    resolution: Annotated[float | None, typer.Option(help="scan resolution (deg)")] = None,
) -> None:
    """Simulate laps along a window frame and write an MCAP log with ground truth."""
    from wsr_gtsam.sim.cli import simulate_command

    path = simulate_command(
        out_path, seed=seed, window=window, polygon=polygon, laps=laps,
        direction=direction, noise=noise, scene=scene, resolution_deg=resolution,
    )  # fmt: skip
    out.print(f"wrote {path}")


@app.command()
@_errors
def view(
    source: Annotated[Path, typer.Argument(help="a log (.mcap / rosbag2) or a result folder")],
    rrd: Annotated[Path | None, typer.Option(help="save to this .rrd instead of a viewer")] = None,
    preset: Annotated[str, typer.Option(help="for a log: default or paper")] = "default",
    config: Annotated[Path | None, typer.Option(help="for a log: TOML over the preset")] = None,
) -> None:
    """Show trajectories, frame dots, the window and loops in the Rerun viewer."""
    from wsr_gtsam.viz.view import view_source

    path = view_source(source, rrd=rrd, config=_config(preset, config))
    out.print(f"saved {path}" if path is not None else "sent to the Rerun viewer")


def _rate(text: str) -> float | None:
    if text == "max":
        return None
    try:
        rate = float(text)
    except ValueError:
        raise typer.BadParameter(f"{text!r}: a number or 'max'", param_hint="--rate") from None
    if not rate > 0:
        raise typer.BadParameter(f"{text!r}: must be > 0", param_hint="--rate")
    return rate


@app.command()
@_errors
def live(
    replay: Annotated[Path | None, typer.Option(help="replay this log as the robot")] = None,
    rate: Annotated[str, typer.Option(help="replay speed: a factor, or 'max'")] = "1.0",
    lidar: Annotated[str | None, typer.Option(help="RPLIDAR serial port (hardware)")] = None,
    base: Annotated[str | None, typer.Option(help="Dynamixel bus serial port (hardware)")] = None,
    preset: Annotated[str, typer.Option(help="default (frame-aware) or paper")] = "default",
    config: Annotated[Path | None, typer.Option(help="TOML file over the preset")] = None,
    out_dir: Annotated[Path | None, typer.Option("--out", help="result folder at the end")] = None,
    rrd: Annotated[Path | None, typer.Option(help="stream to this .rrd file")] = None,
    spawn: Annotated[bool, typer.Option(help="stream to a spawned Rerun viewer")] = False,
    serve: Annotated[bool, typer.Option(help="serve a Rerun viewer on 127.0.0.1")] = False,
    record: Annotated[Path | None, typer.Option(help="record inputs + outputs to MCAP")] = None,
) -> None:
    """Incremental optimisation as messages arrive (Ctrl-C ends cleanly and writes results)."""
    from wsr_gtsam.live import HardwareSource, ReplaySource, run_live

    cfg = _config(preset, config)
    if (replay is None) == (lidar is None and base is None):
        raise typer.BadParameter("give either --replay LOG or --lidar PORT --base PORT")
    if replay is not None:
        source: Any = ReplaySource(replay, _rate(rate), topics=cfg.topics)
    else:
        if lidar is None or base is None:
            raise typer.BadParameter("hardware needs both --lidar and --base")
        source = HardwareSource(lidar, base)
    sink = None
    if rrd is not None or spawn or serve:
        from wsr_gtsam.viz.rerun_sink import RerunSink

        sink = RerunSink("wsr-live", save_path=rrd, spawn=spawn, serve=serve)
        if sink.serve_uri is not None and serve:
            out.print(f"Rerun: connect a viewer to {sink.serve_uri}")
    try:
        result = run_live(cfg, source, sink=sink, record_path=record, out_dir=out_dir)
    finally:
        if sink is not None:
            sink.close()
    _print_summary(result.run)
    for line in result.summary_lines():
        out.print(line, highlight=False)


@app.command()
@_errors
def repair(
    log: Annotated[Path, typer.Argument(metavar="LOG", help="a damaged or footer-less .mcap")],
    out_path: Annotated[
        Path | None, typer.Option("--out", help="FIXED.mcap (default LOG.repaired.mcap)")
    ] = None,
) -> None:
    """Write a complete MCAP (summary, footer) of what a damaged or cut-off log still holds."""
    from wsr_gtsam.io.log import repair_log

    r = repair_log(log, out_path)
    state = "; ".join(r.problems) if r.problems else "the log was whole"
    out.print(
        f"wrote {r.path}: {r.messages} messages on {r.channels} channels ({state})",
        highlight=False,
        soft_wrap=True,
    )


def _mount_optional() -> None:
    """Commands whose modules may be absent in a partial install (drivers, live)."""
    try:
        from drivers.cli import record_cmd, teleop_cmd
    except ImportError:  # pragma: no cover - drivers are part of the package
        return
    app.command("record")(_errors(record_cmd))
    app.command("teleop")(_errors(teleop_cmd))


_mount_optional()

if __name__ == "__main__":  # pragma: no cover
    app()
