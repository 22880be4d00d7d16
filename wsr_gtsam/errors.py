"""The project's exceptions: one base class, so callers catch ``WsrError``; and the
tally that folds repeated warnings into one line each for the command line."""

from __future__ import annotations

import collections
import logging
import re
from collections.abc import Iterable


class WsrError(Exception):
    """Base of every error this library raises on purpose.

    The message is one line, names the offending file/key/message, and is fit
    to show a user as is (the CLI prints it and exits with code 1).
    """


class ConfigError(WsrError):
    """A configuration file or value is invalid (names the key)."""


class LogError(WsrError):
    """A log cannot be read or written (names the file and the problem)."""


class InputError(WsrError):
    """A message is unusable: NaN, a stamp going backwards, ... (names message and stamp)."""


class EstimationError(WsrError):
    """The estimator cannot produce an answer from the data it got (says what is missing)."""


class DeviceError(WsrError):
    """A hardware device is absent, silent or speaks nonsense (names the port)."""


class ResultError(WsrError):
    """A result file (window.json, TUM, frame_dots.csv, ...) is invalid or cannot be written."""


class WarningTally(logging.Filter):
    """A logging filter for a command's stderr handlers: repeated warnings become one line.

    Each kind of warning (its logger and its text with the numbers taken out) is
    counted. With ``defer`` (batch commands) nothing is shown until :meth:`flush`,
    which writes one line per kind, with ``[×N]`` when it came N > 1 times; without
    it (long-running commands) the first of each kind shows at once and the flush
    adds one line per kind that repeated, with the count. Errors and lower levels
    pass through untouched.
    """

    _NUMBER = re.compile(r"[-+]?\d[\d.,:e+-]*")

    def __init__(self, *, defer: bool = True) -> None:
        super().__init__("wsr-warning-tally")
        self.defer = defer
        self.first: dict[tuple[str, str], logging.LogRecord] = {}
        self.counts: collections.Counter[tuple[str, str]] = collections.Counter()
        self._handlers: list[logging.Handler] = []
        self._flushing = False

    @classmethod
    def install(cls, *, defer: bool = True) -> WarningTally:
        """Attach a new tally to every handler of the root logger (removing older ones)."""
        tally = cls(defer=defer)
        for h in logging.getLogger().handlers:
            for f in list(h.filters):
                if isinstance(f, WarningTally):
                    h.removeFilter(f)
            h.addFilter(tally)
            tally._handlers.append(h)
        return tally

    def filter(self, record: logging.LogRecord) -> bool:
        if self._flushing or record.levelno != logging.WARNING:
            return True
        seen = record.__dict__.get("_wsr_tally")
        if seen is not None:  # the same record at another handler: the same answer
            return bool(seen)
        kind = (record.name, self._NUMBER.sub("#", record.getMessage()))
        self.counts[kind] += 1
        show = kind not in self.first and not self.defer
        self.first.setdefault(kind, record)
        record.__dict__["_wsr_tally"] = show
        return show

    def forget(self, messages: Iterable[str]) -> None:
        """Drop tallied warnings whose text is one of ``messages`` (already shown another way).

        A command that prints a result's own warnings calls this so that the
        same text, also logged by the library, is not written twice.
        """
        shown = set(messages)
        for kind in [k for k, rec in self.first.items() if rec.getMessage() in shown]:
            del self.first[kind]
            del self.counts[kind]

    def flush(self) -> None:
        """Write the tallied lines (once) and detach from the handlers."""
        if self._flushing:
            return
        self._flushing = True
        try:
            for kind, rec in self.first.items():
                n = self.counts[kind]
                if not self.defer and n == 1:
                    continue
                line = logging.makeLogRecord({**rec.__dict__, "_wsr_tally": None})
                line.msg = rec.getMessage() + (f" [×{n}]" if n > 1 else "")
                line.args = None
                for h in self._handlers:
                    if line.levelno >= h.level:
                        h.handle(line)
        finally:
            for h in self._handlers:
                h.removeFilter(self)
            self.first.clear()
            self.counts.clear()
