"""Running a batch: the driver loop, its lock, its recovery from lost workers."""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import logging
import os
import secrets
import shutil
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

from wsr_gtsam.batch.discovery import code_version, config_key, find_logs
from wsr_gtsam.batch.executors import _PoolRunner, _RayRunner, _Runner
from wsr_gtsam.batch.records import (
    LOCK_NAME,
    TMP_PREFIX,
    BatchProgress,
    BatchResult,
    ExecutorKind,
    LogRecord,
    LogTask,
)
from wsr_gtsam.batch.summary import write_summary
from wsr_gtsam.batch.task import _tag
from wsr_gtsam.config import Config
from wsr_gtsam.errors import LogError, ResultError, WsrError

log = logging.getLogger(__package__)  # the package's one logger, "wsr_gtsam.batch"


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
        runner = _make_runner(executor, jobs, ray_address)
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


def _make_runner(
    executor: ExecutorKind | cf.Executor, jobs: int, ray_address: str | None
) -> _Runner:
    """The runner of ``run_batch``'s ``executor`` argument (see there)."""
    if isinstance(executor, cf.Executor):
        return _PoolRunner(jobs, executor)
    if executor == "ray":
        return _RayRunner(jobs if ray_address is None else None, ray_address)
    if executor == "process":
        return _PoolRunner(jobs)
    raise WsrError(f"executor {executor!r}: choose 'process' or 'ray'")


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
    import fcntl  # lazy: POSIX-only, and only the batch driver takes the lock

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
