"""Many logs at once: the library behind ``wsr batch``.

Every log is one task: hash the log's bytes, skip it when its result folder
already holds a result of the same bytes, configuration and code version, else
run :func:`wsr_gtsam.pipeline.optimize_log` into a hidden temporary folder and
rename it into place, so a result folder is either absent, the old one, or the
complete new one. Tasks run on a local :class:`~concurrent.futures.ProcessPoolExecutor`
or on a Ray cluster (the optional ``[cluster]`` extra); both run the same
function, and a task never holds more than one log. The batch then writes
``summary.csv``, ``summary.parquet`` and ``summary.png`` beside the folders.

Each result folder is what ``wsr optimize LOG --out FOLDER`` writes, plus one
hidden file, ``.wsr-batch.json``: the log's content hash, the configuration key,
the code version, and the task's timings, which is what makes a batch resumable.
Ray workers must see the logs and the output folder under the same paths as the
driver (one machine, or a shared file system).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import csv
import dataclasses
import glob
import hashlib
import io
import json
import logging
import math
import multiprocessing
import os
import resource
import secrets
import shutil
import signal
import socket
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from wsr_gtsam.config import Config, config_to_dict
from wsr_gtsam.errors import LogError, ResultError, WsrError

log = logging.getLogger(__name__)

MARKER = ".wsr-batch.json"
"""The hidden file in every batch result folder: what the result was made from."""
TMP_PREFIX = ".wsr-batch-"
"""Prefix of the temporary folders tasks write into, inside the output folder."""
LOCK_NAME = ".wsr-batch.lock"
TIMING_KEYS = ("index", "read_and_estimate", "solve", "window_graph", "shape", "write")
"""The per-stage timings of ``optimize_log`` that get a summary column each (s)."""
PNG_MAX_PANELS = 400
"""summary.png draws at most this many windows (failed ones first); the CSV has all."""

Status = Literal["done", "skipped", "failed"]
ExecutorKind = Literal["process", "ray"]


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class LogTask:
    """One log's work order: everything a worker needs, small enough to pickle."""

    log: str  # the log as the user named it (also window.json's "source")
    name: str  # the result folder's name under out_root
    out_root: str
    token: str  # this run's temporary-folder tag
    config: Config
    config_key: str
    code_version: str
    solver: str | None = None
    report: bool = True
    timeout_s: float | None = None


@dataclass
class LogRecord:
    """One log's outcome: a summary row (odom frame, m, rad, s; None where not known)."""

    log: str
    name: str
    folder: str
    status: Status
    error: str | None = None
    content_hash: str | None = None
    kind: str | None = None
    n_sides: int | None = None
    sides_m: list[float] = field(default_factory=list)
    sides_std_m: list[float | None] = field(default_factory=list)
    corners: list[list[float]] = field(default_factory=list)
    corners_std_m: list[list[float | None]] = field(default_factory=list)
    heading_rad: float | None = None
    heading_std_rad: float | None = None
    rms_m: float | None = None
    n_dots: int | None = None
    keyframes: int | None = None
    loops: int | None = None
    loops_verified: int | None = None
    distance_scale: float | None = None
    turn_scale: float | None = None
    curvature_per_m: float | None = None
    gyro_scale: float | None = None
    mount_lateral_m: float | None = None
    mount_rotation_rad: list[float | None] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)
    wall_s: float | None = None  # the task that made the result (not this run's, when skipped)
    cpu_s: float | None = None  # CPU time (user + system) of that task
    peak_rss_mb: float | None = None  # peak resident memory of the worker process so far
    worker: str | None = None  # host:pid that made the result

    @property
    def max_corner_std_m(self) -> float | None:
        """The largest 1σ of any corner coordinate (m), None without a window."""
        vals = [v for c in self.corners_std_m for v in c if v is not None]
        return max(vals) if vals else None


@dataclass
class BatchProgress:
    """Counts so far, handed to the progress callback after every finished log."""

    total: int
    done: int = 0
    skipped: int = 0
    failed: int = 0
    started_s: float = field(default_factory=time.perf_counter)

    @property
    def finished(self) -> int:
        return self.done + self.skipped + self.failed


@dataclass
class BatchResult:
    """What a batch produced: one record per finished log and the summary files."""

    out_dir: Path
    records: list[LogRecord]
    executor: str
    jobs: int
    wall_s: float
    interrupted: bool = False
    summary_csv: Path | None = None
    summary_parquet: Path | None = None
    summary_png: Path | None = None

    @property
    def failed(self) -> list[LogRecord]:
        return [r for r in self.records if r.status == "failed"]

    @property
    def ok(self) -> bool:
        """True when every log has a result (made now or already there) and none was cut off."""
        return not self.failed and not self.interrupted

    def count(self, status: Status) -> int:
        return sum(r.status == status for r in self.records)


# --------------------------------------------------------------------------- finding logs

_GLOB_CHARS = set("*?[")


def find_logs(args: Iterable[str | Path], exclude: Path | None = None) -> list[tuple[str, str]]:
    """LOGS arguments → ``(log, folder name)`` pairs, in a stable order.

    An argument is a log file, a rosbag2 directory (``metadata.yaml``), a
    directory searched recursively for both (hidden folders and ``exclude``
    left out), or a glob (``**`` allowed). A file found in a directory is named
    by its path under that directory, ``/`` written ``__``, suffix dropped;
    names that still collide get a hash of the log's path appended.
    """
    found: list[tuple[Path, str]] = []
    for arg in args:
        text = str(arg)
        p = Path(text)
        if p.exists():
            matches = [p]
        elif _GLOB_CHARS & set(text):
            # absolute patterns and ** across roots: Path.glob takes neither
            matches = [Path(m) for m in sorted(glob.glob(text, recursive=True))]  # noqa: PTH207
            if not matches:
                raise LogError(f"{text}: the pattern matches nothing")
        else:
            raise LogError(f"{text}: no such file or directory")
        for m in matches:
            if m.is_file() or _is_bag(m):
                found.append((m, m.stem if m.is_file() else m.name))
            elif m.is_dir():
                found.extend((f, _rel_name(f, m)) for f in _walk(m, exclude))
    seen: set[Path] = set()
    unique: list[tuple[Path, str]] = []
    for path, name in found:
        key = path.resolve()
        if key not in seen:
            seen.add(key)
            unique.append((path, name))
    counts: dict[str, int] = {}
    for _, name in unique:
        counts[name] = counts.get(name, 0) + 1
    out = []
    for path, name in unique:
        if counts[name] > 1:
            name = f"{name}-{hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:8]}"
        out.append((str(path), name))
    return out


def _is_bag(p: Path) -> bool:
    return p.is_dir() and (p / "metadata.yaml").is_file()


def _rel_name(f: Path, root: Path) -> str:
    rel = f.relative_to(root)
    parts = [*rel.parts[:-1], rel.stem if f.is_file() else rel.name]
    return "__".join(parts)


def _walk(root: Path, exclude: Path | None) -> Iterator[Path]:
    skip = exclude.resolve() if exclude is not None else None
    for d, dirs, files in os.walk(root):
        here = Path(d)
        keep = []
        for sub in sorted(dirs):
            sp = here / sub
            if sub.startswith(".") or (skip is not None and sp.resolve() == skip):
                continue
            if _is_bag(sp):
                yield sp
            else:
                keep.append(sub)
        dirs[:] = keep
        for f in sorted(files):
            if f.endswith(".mcap") and not f.startswith("."):
                yield here / f


# --------------------------------------------------------------------------- identity


def content_hash(path: str | Path) -> str:
    """SHA-256 of a log's bytes: the file, or every file of a directory (names and bytes)."""
    p = Path(path)
    h = hashlib.sha256()
    try:
        if p.is_dir():
            for f in sorted(x for x in p.rglob("*") if x.is_file()):
                h.update(str(f.relative_to(p)).encode() + b"\0")
                with f.open("rb") as fh:
                    h.update(hashlib.file_digest(fh, "sha256").digest())
        else:
            with p.open("rb") as fh:
                h.update(hashlib.file_digest(fh, "sha256").digest())
    except FileNotFoundError:
        raise LogError(f"{p}: no such file or directory") from None
    except OSError as exc:
        raise LogError(f"{p}: cannot read ({exc.strerror})") from None
    return h.hexdigest()


def config_key(config: Config, solver: str | None = None, report: bool = True) -> str:
    """A hash of the configuration in force and the options that change the folder."""
    doc = {"config": config_to_dict(config), "solver": solver, "report": report}
    text = json.dumps(doc, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def code_version() -> str:
    """The package version and a hash of its source files: any code change redoes logs."""
    import wsr_gtsam

    root = Path(wsr_gtsam.__file__).parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*")):
        if f.suffix in (".py", ".json", ".toml") and "__pycache__" not in f.parts:
            h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes())
    return f"{wsr_gtsam.__version__}+{h.hexdigest()[:12]}"


# --------------------------------------------------------------------------- the task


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
    from wsr_gtsam.pipeline import optimize_log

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
    from wsr_gtsam.io.results import read_window_json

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


# --------------------------------------------------------------------------- executors


def _worker_init(level: int) -> None:
    """Pool workers ignore Ctrl-C (the driver decides what stops) and log like the driver."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


class _Runner:
    """Submits tasks and yields their records as they finish (pool or Ray)."""

    name = "process"

    def submit(self, task: LogTask) -> Any:  # pragma: no cover - interface
        raise NotImplementedError

    def wait(self, handles: Sequence[Any], timeout: float | None) -> list[Any]:  # pragma: no cover
        raise NotImplementedError

    def result(self, handle: Any) -> LogRecord:  # pragma: no cover
        raise NotImplementedError

    def stop(self, handles: Sequence[Any]) -> None:  # pragma: no cover
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover
        raise NotImplementedError

    def restart(self) -> bool:
        """Replace a pool that lost a worker; False where that is not ours to do."""
        return False


def _mp_context() -> multiprocessing.context.BaseContext:
    """Workers forked from a fresh server that has imported the pipeline once.

    Not plain ``fork``: the calling process may hold threads (a progress bar,
    GTSAM's pool) that a fork would copy mid-flight. The server is started
    once per process and reused by later pools.
    """
    if "forkserver" not in multiprocessing.get_all_start_methods():  # pragma: no cover
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(
        ["wsr_gtsam.batch", "wsr_gtsam.pipeline", "wsr_gtsam.io.results", "wsr_gtsam.viz.report"]
    )
    return ctx


class _PoolRunner(_Runner):
    name = "process"

    def __init__(self, jobs: int, executor: cf.Executor | None = None) -> None:
        self.own = executor is None
        self.pool: cf.Executor = executor or cf.ProcessPoolExecutor(
            max_workers=jobs,
            mp_context=_mp_context(),
            initializer=_worker_init,
            initargs=(logging.getLogger().getEffectiveLevel(),),
        )

    def submit(self, task: LogTask) -> Any:
        return self.pool.submit(run_task, task)

    def wait(self, handles: Sequence[Any], timeout: float | None) -> list[Any]:
        done, _ = cf.wait(handles, timeout=timeout, return_when=cf.FIRST_COMPLETED)
        return list(done)

    def result(self, handle: Any) -> LogRecord:
        rec: LogRecord = handle.result()
        return rec

    def stop(self, handles: Sequence[Any]) -> None:
        for h in handles:
            h.cancel()
        if self.own and isinstance(self.pool, cf.ProcessPoolExecutor):
            # running tasks are killed; their temporary folders are removed by the driver
            for proc in list(getattr(self.pool, "_processes", {}).values()):
                with contextlib.suppress(Exception):
                    proc.terminate()
        self.pool.shutdown(wait=True, cancel_futures=True)

    def close(self) -> None:
        if self.own:
            self.pool.shutdown(wait=True)

    def restart(self) -> bool:
        if not self.own:
            return False
        jobs = getattr(self.pool, "_max_workers", 1)
        self.pool.shutdown(wait=True, cancel_futures=True)
        self.pool = cf.ProcessPoolExecutor(
            max_workers=jobs,
            mp_context=_mp_context(),
            initializer=_worker_init,
            initargs=(logging.getLogger().getEffectiveLevel(),),
        )
        return True


class _RayRunner(_Runner):
    name = "ray"

    def __init__(self, jobs: int | None, address: str | None) -> None:
        try:
            import ray
        except ImportError:
            raise WsrError(
                "--ray: ray is not installed; install the extra: pip install 'wsr-gtsam[cluster]'"
            ) from None
        self.ray = ray
        self.started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if address is None:
                kwargs["num_cpus"] = jobs
            else:
                kwargs["address"] = address
            try:
                ray.init(**kwargs)
            except Exception as exc:
                where = address or "a local Ray"
                raise WsrError(f"--ray: cannot start or join {where}: {exc}") from None
            self.started = True
        self.remote = ray.remote(num_cpus=1, max_retries=1)(run_task)

    def submit(self, task: LogTask) -> Any:
        return self.remote.remote(task)

    def wait(self, handles: Sequence[Any], timeout: float | None) -> list[Any]:
        done, _ = self.ray.wait(
            list(handles), num_returns=len(handles), timeout=timeout, fetch_local=True
        )
        return list(done)

    def result(self, handle: Any) -> LogRecord:
        rec: LogRecord = self.ray.get(handle)
        return rec

    def stop(self, handles: Sequence[Any]) -> None:
        for h in handles:
            with contextlib.suppress(Exception):
                self.ray.cancel(h, force=True)
        self.close()

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()
            self.started = False


# --------------------------------------------------------------------------- the batch


def run_batch(
    logs: Iterable[str | Path],
    config: Config,
    *,
    out_dir: str | Path,
    jobs: int | None = None,
    executor: ExecutorKind | cf.Executor = "process",
    ray_address: str | None = None,
    solver: str | None = None,
    report: bool = True,
    log_timeout_s: float | None = None,
    progress: Callable[[LogRecord, BatchProgress], None] | None = None,
) -> BatchResult:
    """Re-optimise many logs into ``out_dir/<name>/`` and write the summary files.

    ``logs`` are as for :func:`find_logs`. ``executor`` is ``"process"`` (a
    ``ProcessPoolExecutor`` of ``jobs`` workers, default the usable cores,
    replaced when a worker dies), ``"ray"`` (``ray_address`` None starts a local Ray of
    ``jobs`` CPUs, else joins that cluster) or any ``concurrent.futures``
    executor. A failing log becomes a ``failed`` record and the batch goes
    on. Ctrl-C stops the workers, removes their temporary folders, writes the
    summary of what finished and returns with ``interrupted`` set.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ResultError(f"{out}: cannot create the output folder ({exc.strerror})") from None
    pairs = find_logs(logs, exclude=out)
    if not pairs:
        raise LogError("no logs found in " + ", ".join(str(x) for x in logs))
    jobs = jobs or _cores()
    if jobs < 1:
        raise WsrError(f"--jobs {jobs}: must be at least 1")
    t0 = time.perf_counter()
    with _exclusive(out):
        _remove_stale_temporaries(out)
        token = secrets.token_hex(4)
        key = config_key(config, solver, report)
        version = code_version()
        tasks = [
            LogTask(
                log=lg,
                name=name,
                out_root=str(out),
                token=token,
                config=config,
                config_key=key,
                code_version=version,
                solver=solver,
                report=report,
                timeout_s=log_timeout_s,
            )
            for lg, name in pairs
        ]
        if isinstance(executor, cf.Executor):
            runner: _Runner = _PoolRunner(jobs, executor)
        elif executor == "ray":
            runner = _RayRunner(jobs if ray_address is None else None, ray_address)
        elif executor == "process":
            runner = _PoolRunner(jobs)
        else:
            raise WsrError(f"executor {executor!r}: choose 'process' or 'ray'")
        counts = BatchProgress(total=len(tasks))
        records: list[LogRecord] = []
        interrupted = False
        pending: dict[Any, LogTask] = {}

        def emit(rec: LogRecord) -> None:
            records.append(rec)
            _count(counts, rec)
            if progress is not None:
                progress(rec, counts)

        try:
            _drive(runner, tasks, pending, out, token, emit)
        except KeyboardInterrupt:
            interrupted = True
            log.warning("interrupted: stopping %d unfinished log(s)", len(pending))
            runner.stop(list(pending))
        else:
            runner.close()
        finally:
            for tmp in out.glob(f"{TMP_PREFIX}{token}-*"):
                shutil.rmtree(tmp, ignore_errors=True)
        order = {name: i for i, (_, name) in enumerate(pairs)}
        records.sort(key=lambda r: order[r.name])
        result = BatchResult(
            out_dir=out,
            records=records,
            executor=runner.name,
            jobs=jobs,
            wall_s=time.perf_counter() - t0,
            interrupted=interrupted,
        )
        write_summary(result)
    return result


def _drive(
    runner: _Runner,
    tasks: Sequence[LogTask],
    pending: dict[Any, LogTask],
    out: Path,
    token: str,
    emit: Callable[[LogRecord], None],
) -> None:
    """Run every task, handing each record to ``emit``; survive pool workers that die.

    A pool whose worker dies fails every unfinished future. Then the pool is
    replaced, the logs that were being optimised at the time (their temporary
    folders are left behind) are rerun one at a time, so a log that kills its
    worker is found and recorded, and the rest are resubmitted.
    """
    queue = list(tasks)
    breaks: dict[str, int] = {}
    while queue:
        pending.clear()
        pending.update({runner.submit(t): t for t in queue})
        broken: list[LogTask] = []
        while pending:
            for h in runner.wait(list(pending), timeout=0.5):
                task = pending.pop(h)
                rec = _collect(runner, h, task)
                if rec is None:
                    broken.append(task)
                else:
                    emit(rec)
        if not broken:
            return
        if not runner.restart():
            for t in broken:
                emit(_failed(t, "a worker process died; the executor cannot be restarted"))
            return
        left = _left_behind(out, token)
        for t in broken:
            breaks[t.name] = breaks.get(t.name, 0) + 1
        suspects = [t for t in broken if _tag(t.name) in left or breaks[t.name] >= 3]
        log.warning(
            "a worker process died: rerunning %d log(s) one at a time, %d more after",
            len(suspects), len(broken) - len(suspects),
        )  # fmt: skip
        for t in suspects:
            h = runner.submit(t)
            pending[h] = t
            runner.wait([h], timeout=None)
            del pending[h]
            rec = _collect(runner, h, t)
            if rec is None:
                _left_behind(out, token)
                runner.restart()
                rec = _failed(t, "the worker process died on this log (a crash or out of memory)")
            emit(rec)
        queue = [t for t in broken if t not in suspects]


def _left_behind(out: Path, token: str) -> set[str]:
    """Tags of the logs whose temporary folders a dead worker left (the folders are removed)."""
    names = set()
    for tmp in out.glob(f"{TMP_PREFIX}{token}-*"):
        tag = tmp.name.removeprefix(f"{TMP_PREFIX}{token}-").split("-", 1)[0]
        names.add(tag)
        shutil.rmtree(tmp, ignore_errors=True)
    return names


def _failed(task: LogTask, why: str) -> LogRecord:
    log.error("%s: %s", task.log, why)
    folder = str(Path(task.out_root) / task.name)
    return LogRecord(task.log, task.name, folder, "failed", error=f"{task.log}: {why}")


def _collect(runner: _Runner, handle: Any, task: LogTask) -> LogRecord | None:
    """The record of a finished task; None when a pool lost a worker under it."""
    try:
        return runner.result(handle)
    except cf.process.BrokenProcessPool:
        return None
    except Exception as exc:
        msg = " ".join(str(exc).split())[:200]
        return _failed(task, f"worker failed ({type(exc).__name__}: {msg})")


def _count(counts: BatchProgress, rec: LogRecord) -> None:
    if rec.status == "done":
        counts.done += 1
    elif rec.status == "skipped":
        counts.skipped += 1
    else:
        counts.failed += 1


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


@contextlib.contextmanager
def _exclusive(out: Path) -> Iterator[None]:
    """One batch at a time per output folder (an advisory lock file inside it)."""
    import fcntl

    with (out / LOCK_NAME).open("a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ResultError(f"{out}: another wsr batch is writing here") from None
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _remove_stale_temporaries(out: Path) -> None:
    """Temporary folders a killed batch left behind (we hold the lock, so none is live)."""
    for tmp in out.glob(f"{TMP_PREFIX}*"):
        if tmp.is_dir():
            log.info("removing %s, left by an interrupted batch", tmp)
            shutil.rmtree(tmp, ignore_errors=True)


# --------------------------------------------------------------------------- summary files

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
    import pyarrow as pa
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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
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
