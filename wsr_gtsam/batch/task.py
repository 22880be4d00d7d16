"""One log's task, run in a worker: skip it, or optimise it into a temporary folder and
install that atomically; the summary row of a finished folder.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import resource
import shutil
import signal
import socket
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from wsr_gtsam.batch.discovery import content_hash
from wsr_gtsam.batch.records import (
    MARKER,
    TMP_PREFIX,
    LogRecord,
    LogTask,
    Status,
)
from wsr_gtsam.errors import ResultError, WsrError

log = logging.getLogger(__package__)  # the package's one logger, "wsr_gtsam.batch"


class LogTimeout(BaseException):
    """Raised inside a task by its alarm; a BaseException so no ``except Exception`` eats it."""


def run_task(task: LogTask) -> LogRecord:
    """Do one log (in a worker process): skip, or optimise and install its folder atomically."""
    t0, c0 = time.perf_counter(), time.process_time()
    final = Path(task.out_root) / task.name
    rec = LogRecord(log=task.log, name=task.name, folder=str(final), status="failed")
    with _alarm(task.timeout_s):
        try:
            digest = content_hash(task.log)
            rec.content_hash = digest
            marker = _read_marker(final)
            if marker is not None and (
                marker.get("content_hash") == digest
                and marker.get("config_key") == task.config_key
                and marker.get("code_version") == task.code_version
                and (final / "window.json").is_file()
            ):
                rec = record_from_folder(final, task.log, task.name, status="skipped")
                rec.content_hash = digest
                return rec
            timings = _optimize_into(task, final, digest, t0, c0)
            rec = record_from_folder(final, task.log, task.name, status="done")
            rec.timings_s = timings
            return rec
        except LogTimeout:
            rec.error = f"{task.log}: timed out after {task.timeout_s:g} s"
        except WsrError as exc:
            rec.error = _one_line(str(exc), task.log)
        except Exception as exc:  # a bug must not stop the batch; it is logged with its trace
            log.exception("%s: internal error", task.log)
            rec.error = _one_line(f"internal error: {type(exc).__name__}: {exc}", task.log)
    rec.wall_s = time.perf_counter() - t0
    rec.cpu_s = time.process_time() - c0
    rec.peak_rss_mb = _peak_rss_mb()
    rec.worker = _worker_id()
    return rec


def _optimize_into(
    task: LogTask, final: Path, digest: str, t0: float, c0: float
) -> dict[str, float]:
    """optimize_log into a temporary folder, then rename it over ``final``."""
    from wsr_gtsam.pipeline import optimize_log  # lazy: GTSAM loads in the worker, not the driver

    if final.exists() and not (final / MARKER).is_file():
        raise ResultError(f"{final}: exists and is not a wsr batch result; move it away")
    tmp = Path(tempfile.mkdtemp(prefix=_tmp_prefix(task), dir=task.out_root))
    try:
        stage = tmp / "result"
        result = optimize_log(
            task.log, task.config, solver=task.solver, out_dir=stage, report=task.report
        )
        marker = {
            "log": task.log,
            "content_hash": digest,
            "config_key": task.config_key,
            "code_version": task.code_version,
            "timings_s": result.timings_s,
            "wall_s": time.perf_counter() - t0,
            "cpu_s": time.process_time() - c0,
            "peak_rss_mb": _peak_rss_mb(),
            "worker": _worker_id(),
            "finished_unix_s": time.time(),
        }
        (stage / MARKER).write_text(json.dumps(marker, indent=2) + "\n", encoding="utf-8")
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():
            final.rename(tmp / "old")  # the old result goes with the temporary folder
        stage.rename(final)
        return dict(result.timings_s)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _tmp_prefix(task: LogTask) -> str:
    """``.wsr-batch-<run>-<log tag>-``: a folder left by a dead worker names its log."""
    return f"{TMP_PREFIX}{task.token}-{_tag(task.name)}-"


def _tag(name: str) -> str:
    return hashlib.sha256(name.encode()).hexdigest()[:10]


@contextlib.contextmanager
def _alarm(seconds: float | None) -> Iterator[None]:
    """Raise LogTimeout in this (main) thread after ``seconds``; no-op where signals cannot."""
    usable = (
        seconds is not None
        and seconds > 0
        and hasattr(signal, "setitimer")
        and threading.current_thread() is threading.main_thread()
    )
    if not usable:
        yield
        return

    def fire(signum: int, frame: Any) -> None:
        raise LogTimeout

    previous = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, float(seconds or 0))
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _one_line(msg: str, log_name: str) -> str:
    line = " ".join(msg.split())
    return line if log_name in line or Path(log_name).name in line else f"{log_name}: {line}"


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _read_marker(folder: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads((folder / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def record_from_folder(folder: Path, log_path: str, name: str, status: Status) -> LogRecord:
    """The summary row of a finished result folder (window.json and the batch marker)."""
    from wsr_gtsam.io.results import read_window_json  # lazy: io.results pulls in the core

    doc = read_window_json(folder / "window.json")
    marker = _read_marker(folder) or {}
    rec = LogRecord(log=log_path, name=name, folder=str(folder), status=status)
    rec.content_hash = marker.get("content_hash")
    rec.timings_s = {k: float(v) for k, v in (marker.get("timings_s") or {}).items()}
    rec.wall_s = marker.get("wall_s")
    rec.cpu_s = marker.get("cpu_s")
    rec.peak_rss_mb = marker.get("peak_rss_mb")
    rec.worker = marker.get("worker")
    shape = doc.get("shape") or {}
    if shape.get("kind") is not None:
        rec.kind = shape["kind"]
        rec.corners = [list(c) for c in shape["corners"]]
        rec.n_sides = len(rec.corners)
        rec.sides_m = list(shape["sides_m"])
        rec.sides_std_m = list(shape["sides_std_m"])
        rec.corners_std_m = [list(c) for c in shape["corners_std_m"]]
        rec.heading_rad = shape.get("heading_rad")
        rec.heading_std_rad = shape.get("heading_std_rad")
        rec.rms_m = shape.get("rms_m")
        rec.n_dots = shape.get("n_dots")
    else:
        rec.error = shape.get("error")
    rec.keyframes = doc.get("keyframes")
    loops = doc.get("loops") or []
    rec.loops = len(loops)
    rec.loops_verified = sum(bool(lp.get("verified")) for lp in loops)
    cal = doc.get("calibration")
    if cal is not None:

        def value(key: str) -> float | None:
            e = cal.get(key)
            return None if e is None else e.get("value")

        rec.distance_scale = value("distance_scale")
        rec.turn_scale = value("turn_scale")
        rec.curvature_per_m = value("curvature_per_m")
        rec.gyro_scale = value("gyro_scale")
        rec.mount_lateral_m = value("mount_lateral_m")
        rot = cal.get("mount_rotation_rad")
        rec.mount_rotation_rad = [] if rot is None else [e.get("value") for e in rot]
    return rec
