"""The live runner's two hand-overs between threads: records in, window refreshes out."""

from __future__ import annotations

import collections
import logging
import threading
import time
from typing import Any

from wsr_gtsam.core.window import LiveWindowEstimate, LiveWindowGraph, WindowProblem
from wsr_gtsam.errors import WsrError

log = logging.getLogger(__name__)

END = object()
"""The reader's end-of-input marker in the hand-off."""


class Handoff:
    """Bounded hand-over from the reader thread to the main loop, taken in bulk.

    A ``queue.Queue`` wakes the blocked reader on every ``get``: at hundreds of
    records per millisecond that passes the GIL back and forth per record, and
    each numpy call that releases the GIL in the estimator then waits out the
    reader's time slice. Here the main loop takes everything buffered at once
    and the reader is woken only when it waits for room (once per take), or the
    main loop only when it waits for data. Nothing waits in the reader that the
    main loop could already take, so there is no added latency.
    """

    def __init__(self, maxsize: int) -> None:
        self.maxsize = maxsize
        self._buf: collections.deque[Any] = collections.deque()
        self._cond = threading.Condition(threading.Lock())
        self._reader_waits = False
        self._taker_waits = False

    def put(self, item: Any, timeout: float) -> bool:
        """Append ``item``; waits up to ``timeout`` s for room, False if there was none."""
        with self._cond:
            if len(self._buf) >= self.maxsize:
                self._reader_waits = True
                self._cond.wait(timeout)
                self._reader_waits = False
                if len(self._buf) >= self.maxsize:
                    return False
            self._buf.append(item)
            if self._taker_waits:
                self._cond.notify_all()
            return True

    def take_all(self, timeout: float) -> list[Any]:
        """Everything buffered (oldest first); waits up to ``timeout`` s when empty."""
        with self._cond:
            if not self._buf:
                self._taker_waits = True
                self._cond.wait(timeout)
                self._taker_waits = False
            items = list(self._buf)
            self._buf.clear()
            if items and self._reader_waits:
                self._cond.notify_all()
            return items

    def empty(self) -> bool:
        return not self._buf


class WindowWorker:
    """Runs :class:`LiveWindowGraph` refreshes, on its own thread or inline (``threaded=False``).

    One refresh at a time: ``submit`` only when ``idle``; results (estimate or
    the reason there is none, with the request's wall time and data stamp) are
    taken by the main loop with ``take``, which publishes them. GTSAM's sparse
    algebra releases the GIL; the CustomFactor callbacks do not, so the main
    loop and the refresh share one core's worth of Python.
    """

    def __init__(self, graph: LiveWindowGraph, *, threaded: bool) -> None:
        self.graph = graph
        self._cond = threading.Condition(threading.Lock())
        self._job: tuple[WindowProblem, float, int] | None = None
        self._busy = False
        self._closed = False
        self.ready = False  # results wait in ``take`` (read without the lock: a hint)
        self._results: list[tuple[LiveWindowEstimate | None, str | None, float, int]] = []
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._loop, name="wsr-live-window", daemon=True)
            self._thread.start()

    def idle(self) -> bool:
        return not self._busy and self._job is None and not self._closed

    def submit(self, problem: WindowProblem, t_request: float, stamp: int) -> None:
        """Refresh over ``problem`` (a ``WindowProblem``); ``t_request``: monotonic s."""
        if self._thread is None:
            self._run((problem, t_request, stamp))
            return
        with self._cond:
            self._job = (problem, t_request, stamp)
            self._cond.notify_all()

    def take(self) -> list[tuple[LiveWindowEstimate | None, str | None, float, int]]:
        """Finished refreshes: (estimate or None, why none, latency s, data stamp ns)."""
        with self._cond:
            out, self._results = self._results, []
            self.ready = False
        return out

    def close(self) -> None:
        """Finish the refresh in progress (if any) and end the thread."""
        with self._cond:
            self._closed = True
            self._job = None
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def _loop(self) -> None:
        while True:
            with self._cond:
                while self._job is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                job, self._job = self._job, None
                self._busy = True
            assert job is not None
            self._run(job)

    def _run(self, job: tuple[WindowProblem, float, int]) -> None:
        problem, t_request, stamp = job
        est: LiveWindowEstimate | None = None
        why: str | None = None
        try:
            est = self.graph.update(problem)
        except WsrError as exc:
            why = str(exc)
        except Exception as exc:  # GTSAM raised: counted, the next request seeds afresh
            why = f"{type(exc).__name__}: {exc}"
            self.graph.reset()
        latency = time.monotonic() - t_request
        with self._cond:
            self._results.append((est, why, latency, stamp))
            self._busy = False
            self.ready = True
