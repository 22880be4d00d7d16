"""Where tasks run: a local process pool, or a Ray cluster (the optional ``[cluster]`` extra)."""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import logging
import multiprocessing
import signal
from collections.abc import Sequence
from typing import Any

from wsr_gtsam.batch.records import (
    LogRecord,
    LogTask,
)
from wsr_gtsam.batch.task import run_task
from wsr_gtsam.errors import WsrError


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
            import ray  # lazy: Ray is the optional [cluster] extra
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
