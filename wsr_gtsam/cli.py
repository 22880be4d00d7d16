"""``wsr``: the command line. It formats what the library returns; the library does the work.

Exit codes: 0 success, 1 a problem with a file (the log, a configuration, an
output path: one line naming the file and what is wrong), 2 usage (a bad or
conflicting argument). ``--debug`` shows tracebacks instead.

Start-up stays light: every command imports its library (GTSAM, Rerun,
matplotlib, the drivers) when it runs, so ``wsr --help`` loads none of them.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

import typer

from wsr_gtsam import __version__
from wsr_gtsam.errors import ResultError, WarningTally, WsrError

if TYPE_CHECKING:
    from rich.console import Console

app = typer.Typer(
    name="wsr",
    help="Window-shape estimation for a window-scanning robot (factor graphs on GTSAM).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    rich_markup_mode=None,  # plain help: flags show no "<bool>" and it prints fast
)
F = TypeVar("F", bound=Callable[..., Any])
_state: dict[str, Any] = {"debug": False, "tally": None}
PRESET_NAMES = ("default", "paper")  # wsr_gtsam.config.PRESETS, without importing it
SOLVERS = ("isam2", "lm", "plain")
SUMMARY_WIDTH = 80  # summary lines wrap between items at this width (or the terminal's)


@functools.cache
def _consoles() -> tuple[Console, Console]:
    from rich.console import Console

    return Console(), Console(stderr=True)


def _out() -> Console:
    return _consoles()[0]


def _err() -> Console:
    return _consoles()[1]


def _errors(fn: F) -> F:
    """Turn library errors into one line on stderr and exit code 1 (tracebacks with --debug)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        # repeated warnings: one line per kind with its count (at the end for batch runs)
        tally = WarningTally.install(defer=fn.__name__ not in ("live", "record", "teleop"))
        _state["tally"] = tally
        try:
            return fn(*args, **kwargs)
        except WsrError as exc:
            if _state["debug"]:
                raise
            tally.flush()
            _err().print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            _err().print("interrupted")
            raise typer.Exit(130) from None
        finally:
            tally.flush()

    return wrapper  # type: ignore[return-value]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"wsr-gtsam {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    debug: Annotated[bool, typer.Option("--debug", help="show tracebacks")] = False,
    verbose: Annotated[
        int, typer.Option("--verbose", "-v", count=True, help="more log (-vv: debug)")
    ] = 0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="errors only")] = False,
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="print the version"),
    ] = False,
) -> None:
    """wsr-gtsam: estimate a window's shape from a window-scanning robot's logs."""
    _state["debug"] = debug
    level = (
        logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbose, 2)]
    )
    logging.basicConfig(
        level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )


# --------------------------------------------------------------------------- arguments


def _choice(value: str, choices: Iterable[str], option: str) -> str:
    """A usage error (exit 2) unless ``value`` is one of ``choices``."""
    names = tuple(choices)
    if value not in names:
        raise typer.BadParameter(f"{value!r}: choose {', '.join(names)}", param_hint=option)
    return value


def _file_preset(path: Path) -> str | None:
    """The ``preset`` a TOML file names, or None (load_config reports unreadable files)."""
    import tomllib

    try:
        value = tomllib.loads(path.read_text(encoding="utf-8")).get("preset")
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None
    return value if isinstance(value, str) else None


def _config(preset: str | None, config: Path | None) -> Any:
    """The preset (``--preset``, else the file's ``preset``, else default) under ``--config``.

    A file written by ``wsr optimize`` names its preset; a ``--preset`` that
    disagrees with it is a usage error naming both, never silently overridden.
    """
    from wsr_gtsam.config import load_config
    from wsr_gtsam.config import preset as make_preset

    if preset is not None:
        _choice(preset, PRESET_NAMES, "--preset")
    in_file = None if config is None else _file_preset(config)
    if preset is not None and in_file is not None and in_file != preset:
        raise typer.BadParameter(
            f"--preset {preset} conflicts with preset = {in_file!r} in {config}: "
            "drop --preset, or remove that line from the file",
            param_hint="--preset",
        )
    known = in_file if in_file in PRESET_NAMES else None  # else load_config names the file
    base = make_preset(preset or known or "default")
    return base if config is None else load_config(config, base)


def _with_topics(cfg: Any, topic: list[str] | None) -> Any:
    """``cfg`` with ``--topic NAME=TOPIC`` remaps applied (a bad remap is a usage error)."""
    if not topic:
        return cfg
    import dataclasses

    from wsr_gtsam.pipeline import remap_topics

    try:
        return dataclasses.replace(cfg, topics=remap_topics(cfg.topics, topic))
    except WsrError as exc:
        raise typer.BadParameter(str(exc).removeprefix("--topic "), param_hint="--topic") from None


def _check_out_dir(path: Path, option: str) -> None:
    """Fail before any work when the result folder cannot be created or written."""
    if path.exists() and not path.is_dir():
        raise ResultError(f"{path}: exists and is not a folder ({option})")
    parent = path
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ResultError(f"{path}: cannot create the folder, {parent} is a file ({option})")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ResultError(f"{path}: cannot write into {parent} ({option})")


def _check_out_file(path: Path, option: str, *, make_parents: bool) -> None:
    """Fail before any work when an output file cannot be written."""
    if path.is_dir():
        raise ResultError(f"{path}: is a folder, expected a file name ({option})")
    if not make_parents and not path.parent.is_dir():
        raise ResultError(f"{path}: the folder {path.parent} does not exist ({option})")
    _check_out_dir(path.parent, option)
    if path.exists() and not os.access(path, os.W_OK):
        raise ResultError(f"{path}: not writable ({option})")


class _Steps:
    """Progress on stderr with the name of the running step; silent when not a terminal.

    ``stage(name)`` shows a step (a pulsing bar); calling with a fraction (0–1)
    shows the reading of the log as a bar. It disappears when the command ends.
    """

    def __init__(self, label: str) -> None:
        self.label = label
        self.bar: Any = None
        self.task: Any = None
        self.enabled = _err().is_terminal

    def __enter__(self) -> _Steps:
        if self.enabled:
            from rich.progress import (
                BarColumn,
                Progress,
                SpinnerColumn,
                TextColumn,
                TimeElapsedColumn,
            )

            self.bar = Progress(
                SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                TimeElapsedColumn(), console=_err(), transient=True,
            )  # fmt: skip
            self.bar.start()
            self.task = self.bar.add_task(self.label, total=None)
        return self

    def stage(self, name: str) -> None:
        if self.bar is not None:
            self.bar.update(self.task, description=f"{self.label}: {name}", total=None)

    def __call__(self, fraction: float) -> None:
        if self.bar is not None:
            self.bar.update(self.task, total=1.0, completed=fraction)

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.stop()


# --------------------------------------------------------------------------- summary


def _fmt_mm(v: float | None) -> str:
    return "—" if v is None else f"{v * 1000:+.1f}"


def _wrapped(head: str, items: Iterable[str], sep: str = "  ", width: int | None = None) -> str:
    """``head`` and ``items`` on lines of at most ``width``, broken only between items."""
    w = width or min(_out().width, SUMMARY_WIDTH)
    lines, line = [], head
    for item in items:
        if len(line) + len(sep) + len(item) > w and line.strip():
            lines.append(line.rstrip())
            line = "  " + item
        else:
            line = f"{line}{sep}{item}" if line else item
    lines.append(line)
    return "\n".join(lines)


def _solver_note(result: Any) -> str:
    """What ``--solver`` decided in this run (with the window graph it only seeds that)."""
    solver = result.estimate.solver
    if result.window_graph is not None:
        return f"solver {solver}: the pose adjustment; the window graph after it is solved by LM"
    return f"solver {solver}: the pose adjustment"


def _print_summary(result: Any) -> None:
    from rich.table import Table

    out, err = _out(), _err()
    est = result.estimate
    opt = result.stages["optimized"]
    title = f"{Path(result.source).name}: preset {result.config.preset}"
    t = Table(title=title, title_justify="left", show_edge=False)
    t.add_column("stage")
    t.add_column("kind")
    t.add_column("sides (m)")
    t.add_column("± σ (mm)")
    t.add_column("rms (mm)")
    t.add_column("dots", justify="right")
    problems: list[str] = []
    for name, stage in result.stages.items():
        s = stage.shape
        if s is None:
            t.add_row(name, "—", "no window (below)", "", "", "")
            problems.append(f"{name}: no window: {stage.problem or 'no frame dots'}")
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
    for p in problems:
        out.print(p, highlight=False, soft_wrap=True)
    out.print(_solver_note(result), highlight=False, soft_wrap=True)
    if opt.shape is not None:
        corners = [f"({x:.3f}, {y:.3f})" for x, y in opt.shape.corners]
        head = "corners (odom, m, counter-clockwise):"
        out.print(_wrapped(head, corners), highlight=False, soft_wrap=True)
        h, h_std = opt.shape.heading_rad, opt.shape.heading_std_rad
        sigma = f" ± {1e3 * h_std:.1f} mrad" if math.isfinite(h_std) else ""
        out.print(f"heading of the longest side (odom): {math.degrees(h):.2f}°{sigma}")
    loops = [f"({lp.s}→{lp.e}{'' if lp.verified else ', unverified'})," for lp in est.loops]
    loops[-1:] = [loops[-1].rstrip(",")] if loops else ["none"]
    verified = sum(lp.verified for lp in est.loops)
    head = f"keyframes {est.n_keyframes}, loops {len(est.loops)} ({verified} verified):"
    out.print(_wrapped(head, loops, sep=" "), highlight=False, soft_wrap=True)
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
            f"distance ×{cal.distance_scale:.4f},",
            f"turn ×{cal.turn_scale:.4f},",
            f"curvature {cal.curvature_per_m * 1000:+.1f} mrad/m,",
        ]
        if cal.gyro_scale is not None:
            parts.append(f"gyro ×{cal.gyro_scale:.4f},")
        if cal.mount_lateral_m is not None:
            parts.append(f"mount {cal.mount_lateral_m * 1000:+.1f} mm,")
        if cal.mount_rotation_rad is not None:
            rpy = "/".join(f"{v * 1000:+.1f}" for v in cal.mount_rotation_rad)
            parts.append(f"bracket roll/pitch/yaw {rpy} mrad,")
        parts[-1] = parts[-1].rstrip(",")
        out.print(_wrapped("calibration:", parts, sep=" "), highlight=False, soft_wrap=True)
    timing = [f"{k} {v:.2f} s," for k, v in result.timings_s.items()]
    if timing:
        timing[-1] = timing[-1].rstrip(",")
    out.print(_wrapped("timings:", timing, sep=" "), highlight=False, soft_wrap=True)
    for w in result.warnings:
        err.print(f"[yellow]warning:[/] {w}", highlight=False, soft_wrap=True)
    if isinstance(_state["tally"], WarningTally):
        _state["tally"].forget(result.warnings)
    if result.paths is not None:
        out.print(f"results in {result.paths.out_dir}/", highlight=False, soft_wrap=True)


# --------------------------------------------------------------------------- commands

_TOPIC_HELP = (
    "remap a topic: NAME=TOPIC, NAME one of cmd_vel, odom, imu, scan, tf_static, "
    "ground_truth (repeatable)"
)
_SOLVER_HELP = (
    "isam2, lm or plain: how the pose adjustment is solved (paper preset: the result; "
    "default preset: the start of the window graph, which LM solves)"
)


@app.command(short_help="Re-optimise a log into a result folder.")
@_errors
def optimize(
    log: Annotated[Path, typer.Argument(help="an .mcap file or a rosbag2 directory")],
    preset: Annotated[
        str | None, typer.Option(help="default (frame-aware) or paper [default: default]")
    ] = None,
    config: Annotated[Path | None, typer.Option(help="TOML file over the preset")] = None,
    out_dir: Annotated[
        Path | None, typer.Option("--out", help="result folder (default results/LOGNAME)")
    ] = None,
    solver: Annotated[str | None, typer.Option(help=_SOLVER_HELP)] = None,
    rrd: Annotated[Path | None, typer.Option(help="also save a Rerun recording")] = None,
    topic: Annotated[list[str] | None, typer.Option(metavar="NAME=TOPIC", help=_TOPIC_HELP)] = None,
    report: Annotated[bool, typer.Option(help="write report.png")] = True,
) -> None:
    """Re-optimise a log; write the result folder (window.json, TUM, frame dots, report)."""
    from wsr_gtsam.pipeline import optimize_log

    if solver is not None:
        _choice(solver, SOLVERS, "--solver")
    cfg = _with_topics(_config(preset, config), topic)
    target = out_dir if out_dir is not None else Path("results") / log.stem
    _check_out_dir(target, "--out")
    if rrd is not None:
        _check_out_file(rrd, "--rrd", make_parents=True)
    with _Steps(f"optimizing {log.name}") as steps:
        result = optimize_log(
            log, cfg, solver=solver, out_dir=target, rrd=rrd, report=report,
            progress=steps, stage=steps.stage,
        )  # fmt: skip
    _print_summary(result)


@app.command(short_help="Simulate laps along a window frame into a log.")
@_errors
def simulate(
    out_path: Annotated[Path, typer.Argument(metavar="OUT.mcap", help="output log")],
    seed: Annotated[int, typer.Option(help="random seed (same seed, same log)")] = 0,
    window: Annotated[
        str | None, typer.Option(help="rectangle WIDTHxHEIGHT in m [default: 0.9x1.8]")
    ] = None,
    polygon: Annotated[str | None, typer.Option(help="inner outline 'x,y;x,y;...' (m)")] = None,
    laps: Annotated[int, typer.Option(min=1, help="laps along the frame")] = 3,
    direction: Annotated[str, typer.Option(help="ccw or cw")] = "ccw",
    noise: Annotated[str, typer.Option(help="ideal, paper or harsh")] = "paper",
    scene: Annotated[str, typer.Option(help="lab or facade")] = "lab",
    resolution: Annotated[
        float | None, typer.Option(help="scan resolution (deg) [default: 0.45]")
    ] = None,
    world: Annotated[
        str, typer.Option(help="default, or random: world SEED of the seeded world family")
    ] = "default",
) -> None:
    """Simulate laps along a window frame and write an MCAP log with ground truth."""
    from wsr_gtsam.errors import ConfigError
    from wsr_gtsam.sim.cli import simulate_config
    from wsr_gtsam.sim.simulate import simulate, write_simulation

    _choice(world, ("default", "random"), "--world")
    try:
        cfg = simulate_config(
            world=world, seed=seed, window=window, polygon=polygon, laps=laps,
            direction=direction, noise=noise, scene=scene, resolution_deg=resolution,
        )  # fmt: skip
    except ConfigError as exc:
        raise typer.BadParameter(str(exc)) from None
    _check_out_file(out_path, "OUT.mcap", make_parents=False)
    with _Steps(f"simulating {out_path.name}") as steps:
        steps.stage(f"{laps} lap{'s' if laps != 1 else ''}")
        sim = simulate(cfg, seed=seed)
        steps.stage("writing")
        path = write_simulation(sim, out_path)
    _out().print(f"wrote {path}", highlight=False, soft_wrap=True)


def _idle(seconds: float) -> None:
    """Sleep while serving (a seam for the tests)."""
    time.sleep(seconds)


def _wait_for_ctrl_c(uri: str) -> None:
    """Tell the user where the data is served, and keep serving until Ctrl-C."""
    _out().print(
        f"serving on {uri}: open it with `rerun {uri}` (or in the web viewer); Ctrl-C to stop",
        highlight=False,
        soft_wrap=True,
    )
    try:
        while True:
            _idle(0.5)
    except KeyboardInterrupt:
        pass


@app.command(short_help="Show a log or a result folder in Rerun.")
@_errors
def view(
    source: Annotated[Path, typer.Argument(help="a log (.mcap / rosbag2) or a result folder")],
    rrd: Annotated[Path | None, typer.Option(help="save to this .rrd instead of a viewer")] = None,
    serve: Annotated[
        bool,
        typer.Option("--serve", help="serve on 127.0.0.1 for a viewer elsewhere; prints the URL"),
    ] = False,
    preset: Annotated[
        str | None, typer.Option(help="for a log: default or paper [default: default]")
    ] = None,
    config: Annotated[Path | None, typer.Option(help="for a log: TOML over the preset")] = None,
    topic: Annotated[
        list[str] | None, typer.Option(metavar="NAME=TOPIC", help="for a log: " + _TOPIC_HELP)
    ] = None,
) -> None:
    """Show trajectories, frame dots, the window and loops in the Rerun viewer."""
    from wsr_gtsam.viz.view import view_source

    if rrd is not None and serve:
        raise typer.BadParameter("--rrd and --serve: give one, not both")
    cfg = _with_topics(_config(preset, config), topic)
    if rrd is not None:
        _check_out_file(rrd, "--rrd", make_parents=True)
    with _Steps(f"viewing {source.name}") as steps:
        path = view_source(
            source, rrd=rrd, config=cfg, serve=serve, on_serve=_wait_for_ctrl_c,
            stage=steps.stage,
        )  # fmt: skip
    if path is not None:
        _out().print(f"saved {path}", highlight=False, soft_wrap=True)
    elif not serve:
        _out().print("sent to the Rerun viewer")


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


def _pacing_note(result: Any, rate: float | None) -> str | None:
    """At ``--rate max`` the window refreshes pace with wall time, not with the data: say so."""
    if rate is not None or not result.window_refreshes:
        return None
    return (
        f"window refreshes pace with real time (each starts when the last is done): "
        f"{result.window_refreshes} over {result.data_span_s:.0f} s of data replayed in "
        f"{result.wall_s:.1f} s; replay at --rate 1 for refreshes as they come while driving"
    )


@app.command(short_help="Estimate as the messages arrive (replay or robot).")
@_errors
def live(
    replay: Annotated[Path | None, typer.Option(help="replay this log as the robot")] = None,
    rate: Annotated[str, typer.Option(help="replay speed: a factor, or 'max'")] = "1.0",
    lidar: Annotated[str | None, typer.Option(help="RPLIDAR serial port (hardware)")] = None,
    base: Annotated[str | None, typer.Option(help="Dynamixel bus serial port (hardware)")] = None,
    preset: Annotated[
        str | None, typer.Option(help="default (frame-aware) or paper [default: default]")
    ] = None,
    config: Annotated[Path | None, typer.Option(help="TOML file over the preset")] = None,
    topic: Annotated[list[str] | None, typer.Option(metavar="NAME=TOPIC", help=_TOPIC_HELP)] = None,
    out_dir: Annotated[Path | None, typer.Option("--out", help="result folder at the end")] = None,
    rrd: Annotated[Path | None, typer.Option(help="stream to this .rrd file")] = None,
    spawn: Annotated[
        bool, typer.Option("--spawn", help="stream to a spawned Rerun viewer")
    ] = False,
    serve: Annotated[
        bool, typer.Option("--serve", help="serve a Rerun viewer on 127.0.0.1 (prints the URL)")
    ] = False,
    record: Annotated[Path | None, typer.Option(help="record inputs + outputs to MCAP")] = None,
) -> None:
    """Incremental optimisation as messages arrive (Ctrl-C ends cleanly and writes results)."""
    if (replay is None) == (lidar is None and base is None):
        raise typer.BadParameter("give either --replay LOG or --lidar PORT --base PORT")
    if replay is None and (lidar is None or base is None):
        raise typer.BadParameter("hardware needs both --lidar and --base")
    rate_x = _rate(rate)
    if spawn and serve:
        raise typer.BadParameter("--spawn and --serve: give one, not both")
    cfg = _with_topics(_config(preset, config), topic)
    if out_dir is not None:
        _check_out_dir(out_dir, "--out")
    if rrd is not None:
        _check_out_file(rrd, "--rrd", make_parents=True)
    if record is not None:
        _check_out_file(record, "--record", make_parents=False)
    if spawn:
        from wsr_gtsam.viz.view import ALTERNATIVES, viewer_problem

        problem = viewer_problem()
        if problem is not None:
            raise ResultError(f"{problem}: {ALTERNATIVES}")
    from wsr_gtsam.live import HardwareSource, ReplaySource, run_live

    source: Any
    if replay is not None:
        source = ReplaySource(replay, rate_x, topics=cfg.topics)
    else:
        assert lidar is not None and base is not None
        source = HardwareSource(lidar, base)
    sink = None
    if rrd is not None or spawn or serve:
        from wsr_gtsam.viz.rerun_sink import RerunSink

        sink = RerunSink("wsr-live", save_path=rrd, spawn=spawn, serve=serve)
        if sink.serve_uri is not None and serve:
            _out().print(f"Rerun: connect a viewer to {sink.serve_uri}", highlight=False)
    label = f"live {replay.name}" if replay is not None else "live"
    try:
        with _Steps(label) as steps:
            steps.stage("replaying" if replay is not None else "driving (Ctrl-C ends)")
            result = run_live(cfg, source, sink=sink, record_path=record, out_dir=out_dir)
    finally:
        if sink is not None:
            sink.close()
    _print_summary(result.run)
    for line in result.summary_lines():
        _out().print(line, highlight=False, soft_wrap=True)
    note = _pacing_note(result, rate_x if replay is not None else 1.0)
    if note is not None:
        _out().print(note, highlight=False, soft_wrap=True)


class _BatchProgress:
    """A bar over logs (done / skipped / failed, rate, ETA) on a terminal; else a line per log."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.bar: Any = None
        if enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeRemainingColumn,
            )

            self.bar = Progress(
                TextColumn("batch"), BarColumn(), MofNCompleteColumn(),
                TextColumn("done {task.fields[done]} skipped {task.fields[skipped]} "
                           "[red]failed {task.fields[failed]}[/]  {task.fields[rate]}"),
                TimeRemainingColumn(), console=_err(), transient=True,
            )  # fmt: skip
            self.task = self.bar.add_task(
                "batch", total=total, done=0, skipped=0, failed=0, rate=""
            )
            self.bar.start()

    def __call__(self, rec: Any, counts: Any) -> None:
        if self.bar is None:
            what = rec.error if rec.status == "failed" else f"{rec.log} → {rec.folder}"
            _err().print(
                f"[{counts.finished}/{counts.total}] {rec.status}: {what}",
                highlight=False, soft_wrap=True,
            )  # fmt: skip
            return
        elapsed = max(time.perf_counter() - counts.started_s, 1e-9)
        self.bar.update(
            self.task, completed=counts.finished, done=counts.done, skipped=counts.skipped,
            failed=counts.failed, rate=f"{60 * counts.finished / elapsed:.1f} logs/min",
        )  # fmt: skip

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _print_batch(result: Any) -> None:
    """The one-screen table: failed logs first, then the others, then where the summary is."""
    from rich.table import Table

    recs = sorted(result.records, key=lambda r: r.status != "failed")
    room = max(_out().height - 10, 5)
    t = Table(title=f"{len(result.records)} logs", title_justify="left", show_edge=False)
    name_w = min(max((len(r.name) for r in recs), default=3), 24)
    for col, width in (("log", name_w), ("status", 7), ("sides mm", 13), ("σ mm", 5),
                       ("rms mm", 6), ("loops", 5), ("wall s", 6)):  # fmt: skip
        just = "left" if col in ("log", "status") else "right"
        t.add_column(col, justify=just, no_wrap=True, min_width=width)  # type: ignore[arg-type]
    room_w = max(_out().width - (name_w + 42) - 3 * 8, 20)
    t.add_column("error / note", no_wrap=True, overflow="ellipsis", max_width=room_w)
    for r in recs[:room]:
        if r.status == "failed":
            message = (r.error or "").removeprefix(f"{r.log}: ")
            t.add_row(r.name, "[red]failed[/]", "", "", "", "", "", message)
            continue
        sig = r.max_corner_std_m
        t.add_row(
            r.name,
            r.status,
            "×".join(f"{v * 1000:.1f}" for v in r.sides_m) or "—",
            "—" if sig is None else f"{sig * 1000:.1f}",
            "—" if r.rms_m is None else f"{r.rms_m * 1000:.1f}",
            f"{r.loops_verified}/{r.loops}" if r.loops is not None else "—",
            "—" if r.wall_s is None else f"{r.wall_s:.1f}",
            r.error or "",
        )
    _out().print(t)
    if len(recs) > room:
        _out().print(f"… {len(recs) - room} more in {result.summary_csv}")
    rate = 60 * len(result.records) / max(result.wall_s, 1e-9)
    _out().print(
        f"done {result.count('done')}, skipped {result.count('skipped')}, "
        f"failed {result.count('failed')} in {result.wall_s:.1f} s ({rate:.1f} logs/min, "
        f"{result.executor}, {result.jobs} jobs); summary: {result.summary_csv}, "
        f"{result.summary_parquet}, {result.summary_png}",
        highlight=False,
    )
    if result.interrupted:
        _err().print("interrupted: run the same command again to finish the rest")


@app.command(short_help="Re-optimise many logs, resumable, on a pool or Ray.")
@_errors
def batch(
    logs: Annotated[
        list[Path], typer.Argument(help="logs: files, rosbag2 folders, folders searched, globs")
    ],
    out_dir: Annotated[Path, typer.Option("--out", help="output folder: one folder per log")],
    preset: Annotated[
        str | None, typer.Option(help="default (frame-aware) or paper [default: default]")
    ] = None,
    config: Annotated[Path | None, typer.Option(help="TOML file over the preset")] = None,
    topic: Annotated[list[str] | None, typer.Option(metavar="NAME=TOPIC", help=_TOPIC_HELP)] = None,
    solver: Annotated[str | None, typer.Option(help=_SOLVER_HELP)] = None,
    jobs: Annotated[int | None, typer.Option(min=1, help="workers (default: the cores)")] = None,
    ray: Annotated[
        bool, typer.Option("--ray", help="run on Ray (a local one unless --ray-address)")
    ] = False,
    ray_address: Annotated[
        str | None,
        typer.Option(
            "--ray-address", metavar="ADDRESS", help="join this Ray cluster (auto, host:port)"
        ),
    ] = None,
    log_timeout: Annotated[
        float | None, typer.Option("--log-timeout", min=0, help="give up on a log after S s")
    ] = None,
    report: Annotated[bool, typer.Option(help="write report.png per log")] = True,
) -> None:
    """Re-optimise many logs (resumable); write a folder per log and summary.csv/.parquet/.png."""
    from wsr_gtsam.batch import find_logs, run_batch

    if solver is not None:
        _choice(solver, SOLVERS, "--solver")
    cfg = _with_topics(_config(preset, config), topic)
    _check_out_dir(out_dir, "--out")
    use_ray = ray or ray_address is not None
    n = len(find_logs(logs, exclude=out_dir))
    progress = _BatchProgress(n, enabled=_err().is_terminal)
    try:
        result = run_batch(
            logs, cfg, out_dir=out_dir, jobs=jobs, executor="ray" if use_ray else "process",
            ray_address=ray_address, solver=solver, report=report, log_timeout_s=log_timeout,
            progress=progress,
        )  # fmt: skip
    finally:
        progress.close()
    _print_batch(result)
    if result.interrupted:
        raise typer.Exit(130)
    if result.failed:
        raise typer.Exit(1)


@app.command(short_help="Rewrite a damaged or cut-off log as a complete MCAP.")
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
    _out().print(
        f"wrote {r.path}: {r.messages} messages on {r.channels} channels ({state})",
        highlight=False,
        soft_wrap=True,
    )


# --------------------------------------------------------------------------- the robot

_LEFT_ID = "Dynamixel ID of the left wheel"
_RIGHT_ID = "Dynamixel ID of the right wheel"
_BAUD = "Dynamixel bus baud rate"
_MAX_V = "speed limit (m/s)"
_MAX_OMEGA = "turn-rate limit (rad/s)"


@app.command("record", short_help="Record the robot's sensors to a log.")
@_errors
def record(
    out: Annotated[Path, typer.Argument(metavar="OUT.mcap", help="output log")],
    lidar: Annotated[str | None, typer.Option(help="RPLIDAR serial port")] = None,
    base: Annotated[
        str | None, typer.Option(help="Dynamixel bus serial port (OpenCR / U2D2)")
    ] = None,
    duration: Annotated[float | None, typer.Option(help="seconds; default: until Ctrl-C")] = None,
    keys: Annotated[
        bool, typer.Option("--teleop/--no-teleop", help="drive from the keyboard")
    ] = False,
    left_id: Annotated[int, typer.Option(help=_LEFT_ID)] = 1,
    right_id: Annotated[int, typer.Option(help=_RIGHT_ID)] = 2,
    baud: Annotated[int, typer.Option(help=_BAUD)] = 1_000_000,
    max_v: Annotated[float, typer.Option(help=_MAX_V)] = 0.22,
    max_omega: Annotated[float, typer.Option(help=_MAX_OMEGA)] = 2.84,
) -> None:
    """Record /scan, /odom, /cmd_vel and /tf_static to OUT (Ctrl-C ends it cleanly)."""
    if lidar is None and base is None:
        raise typer.BadParameter("give --lidar PORT, --base PORT or both")
    if keys and base is None:
        raise typer.BadParameter("--teleop needs --base")
    _check_out_file(out, "OUT.mcap", make_parents=False)
    from drivers.cli import base_config, record_command

    summary = record_command(
        out, lidar=lidar, base=base, duration_s=duration, keys=keys,
        config=base_config(left_id, right_id, baud, max_v, max_omega),
    )  # fmt: skip
    _out().print(
        f"{out}: {summary.duration_s:.1f} s, {summary.counts}, corrupt {summary.corrupt_packets}",
        highlight=False, soft_wrap=True,
    )  # fmt: skip
    for g in summary.gaps:
        end = "not back" if g.duration_s is None else f"{g.duration_s:.2f} s"
        _out().print(f"gap: {g.device} {end}", highlight=False, soft_wrap=True)


@app.command("teleop", short_help="Drive the robot from the keyboard.")
@_errors
def teleop(
    base: Annotated[str, typer.Option(help="Dynamixel bus serial port")],
    left_id: Annotated[int, typer.Option(help=_LEFT_ID)] = 1,
    right_id: Annotated[int, typer.Option(help=_RIGHT_ID)] = 2,
    baud: Annotated[int, typer.Option(help=_BAUD)] = 1_000_000,
    max_v: Annotated[float, typer.Option(help=_MAX_V)] = 0.22,
    max_omega: Annotated[float, typer.Option(help=_MAX_OMEGA)] = 2.84,
) -> None:
    """Drive the robot from the keyboard without recording."""
    from drivers.cli import base_config, teleop_command

    teleop_command(base, config=base_config(left_id, right_id, baud, max_v, max_omega))


if __name__ == "__main__":  # pragma: no cover
    app()
