"""``wsr view``: a log or a result folder into the Rerun viewer (or an ``.rrd`` file).

Three ways out: ``rrd`` saves a recording; ``serve`` hosts the data on
127.0.0.1 for a viewer started elsewhere (the URL goes to ``on_serve``);
otherwise a local viewer is spawned, or reused when one already listens on
the port. Whether a viewer can be spawned or reached is checked before any
work, so a machine without a display gets one line instead of a minute of
optimising followed by a failed connection.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from wsr_gtsam.config import Config
from wsr_gtsam.core.estimate import Estimate
from wsr_gtsam.errors import ResultError

log = logging.getLogger(__name__)

VIEWER_PORT = 9876
SPAWN_TIMEOUT_S = 10.0  # a spawned viewer that has not opened its port by then is not coming
ALTERNATIVES = "save with --rrd FILE, or use --serve and open the printed URL in a viewer"


def _estimate_from_folder(folder: object) -> Estimate:
    """An Estimate rebuilt from a result folder's TUM trajectories (keyframe-aligned)."""
    traj = folder.trajectories  # type: ignore[attr-defined]
    stamps, optimized = traj["optimized"]
    n = len(stamps)
    return Estimate(
        stamps_ns=stamps,
        measured=traj.get("measured", (stamps, optimized))[1],
        ekf=traj.get("ekf", (stamps, optimized))[1],
        optimized=optimized,
        covariances=np.full((n, 3, 3), np.nan),
    )


def viewer_problem(port: int | None = None, env: dict[str, str] | None = None) -> str | None:
    """Why no Rerun viewer can be reached on 127.0.0.1:``port`` nor spawned here; None if one can.

    A viewer already listening is always usable; spawning one needs a display
    (``DISPLAY`` or ``WAYLAND_DISPLAY`` on Linux) and the ``rerun`` binary.
    """
    from wsr_gtsam.viz.rerun_sink import LOOPBACK, _port_open, _rerun_command

    port = VIEWER_PORT if port is None else port
    if _port_open(port):
        return None
    e = os.environ if env is None else env
    if sys.platform.startswith("linux") and not (e.get("DISPLAY") or e.get("WAYLAND_DISPLAY")):
        return (
            f"no display to open the Rerun viewer (DISPLAY and WAYLAND_DISPLAY are unset) "
            f"and no viewer listens on {LOOPBACK}:{port}"
        )
    cmd = _rerun_command()
    if len(cmd) == 1 and not Path(cmd[0]).is_file():
        return f"the Rerun viewer binary {cmd[0]} is missing"
    return None


def spawn_viewer(port: int = VIEWER_PORT, timeout_s: float = SPAWN_TIMEOUT_S) -> None:
    """Start a local viewer (unless one listens on ``port``) and wait until it accepts data."""
    from wsr_gtsam.viz.rerun_sink import LOOPBACK, RerunSink, _port_open

    if _port_open(port):
        return
    proc: subprocess.Popen[bytes] = RerunSink._start_rerun([], port, wait=False)
    deadline = time.monotonic() + timeout_s
    while not _port_open(port):
        code = proc.poll()
        if code is not None:
            raise ResultError(
                f"the Rerun viewer exited at once (code {code}), no display?: {ALTERNATIVES}"
            )
        if time.monotonic() > deadline:
            raise ResultError(
                f"the Rerun viewer did not open {LOOPBACK}:{port} within {timeout_s:.0f} s: "
                f"{ALTERNATIVES}"
            )
        time.sleep(0.05)


def view_source(
    source: str | Path,
    *,
    rrd: str | Path | None = None,
    config: Config,
    serve: bool = False,
    on_serve: Callable[[str], None] | None = None,
    stage: Callable[[str], None] | None = None,
    port: int | None = None,
) -> Path | None:
    """Show ``source`` (a log, or a folder holding ``window.json``); save to ``rrd`` if given.

    With ``serve`` the data is hosted on 127.0.0.1:``port`` and ``on_serve`` is
    called with the URL while it is (it returns when the user is done).
    Returns the ``.rrd`` path when one was written, else None.
    """
    src = Path(source)
    port = VIEWER_PORT if port is None else port
    sink_kwargs: dict[str, Any]
    if rrd is not None:
        sink_kwargs = {"save_path": rrd}
    elif serve:
        sink_kwargs = {"serve": True, "port": port}
    else:
        problem = viewer_problem(port)
        if problem is not None:
            raise ResultError(f"{problem}: {ALTERNATIVES}")
        sink_kwargs = {"spawn": True, "port": port}
    step = stage or (lambda name: None)
    if src.is_dir() and (src / "window.json").is_file():
        from wsr_gtsam.io.results import read_result_folder

        step("reading")
        folder = read_result_folder(src)
        estimate = _estimate_from_folder(folder)
        payload: dict[str, Any] = {
            "dots_by_stage": {k: v.xy for k, v in folder.dots.items()},
            "shapes_by_stage": dict(folder.shapes),
            "truth_corners": folder.truth_corners,
            "truth_poses": folder.trajectories.get("truth"),
        }
    else:
        from wsr_gtsam.pipeline import optimize_log

        result = optimize_log(src, config, report=False, stage=stage)
        estimate = result.estimate
        payload = {
            "dots_by_stage": result.dots_xy(),
            "shapes_by_stage": result.shapes(),
            "truth_corners": None if result.truth is None else np.array(result.truth.corners),
            "truth_poses": result.truth_poses,
        }
    from wsr_gtsam.viz.rerun_sink import RerunSink

    if sink_kwargs.get("spawn"):
        step("starting the viewer")
        spawn_viewer(port)
    step("sending to Rerun")
    with RerunSink("wsr", **sink_kwargs) as sink:
        sink.log_result(estimate, **payload)
        if serve and on_serve is not None and sink.serve_uri is not None:
            sink.flush()
            on_serve(sink.serve_uri)
    return None if rrd is None else Path(rrd)
