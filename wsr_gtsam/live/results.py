"""What a live run produced: latencies, drops, stalls and the batch-equivalent result."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from wsr_gtsam.core.estimate import Estimate, Loop
from wsr_gtsam.core.window import LiveWindowEstimate
from wsr_gtsam.errors import ResultError
from wsr_gtsam.pipeline import RunResult, write_outputs

LIVE_STATS_FILE = "live_stats.json"


@dataclass(frozen=True)
class LatencyStats:
    """Processing time of one kind of update (ms): count, median, p99, max."""

    n: int
    median_ms: float
    p99_ms: float
    max_ms: float

    @classmethod
    def of(cls, seconds: Iterable[float]) -> LatencyStats:
        a = np.asarray(list(seconds), dtype=float) * 1e3
        if a.size == 0:
            return cls(0, math.nan, math.nan, math.nan)
        return cls(
            int(a.size),
            float(np.median(a)),
            float(np.percentile(a, 99)),
            float(a.max()),
        )

    def as_dict(self) -> dict[str, float | int | None]:
        def num(v: float) -> float | None:
            return None if math.isnan(v) else v

        return {
            "n": self.n,
            "median_ms": num(self.median_ms),
            "p99_ms": num(self.p99_ms),
            "max_ms": num(self.max_ms),
        }


@dataclass
class LiveResult:
    """What a live run produced: the batch-equivalent result plus how the live part went.

    ``run`` is the :class:`~wsr_gtsam.pipeline.RunResult` of the batch stages
    over what was received (``run.estimate`` is the final LM estimate);
    ``live_estimate`` is the iSAM2 estimate at the end of the input.
    """

    run: RunResult
    live_estimate: Estimate | None
    keyframe_latency: LatencyStats
    loop_latency: LatencyStats
    scan_latency: LatencyStats
    wall_s: float  # first record to end of input (the final batch pass excluded)
    data_span_s: float  # stamp span of the processed records
    n_records: int
    late_dropped: dict[str, int] = field(default_factory=dict)
    invalid_dropped: int = 0
    stalls: int = 0
    longest_stall_s: float = 0.0
    max_behind_s: float = 0.0  # furthest behind the source's schedule (or its arrival)
    behind_at_end_s: float = 0.0
    max_queue_depth: int = 0
    queue_size: int = 0
    recoveries: int = 0  # iSAM2 failures recovered by a batch LM re-solve
    refreshes: int = 0
    finish_s: float = 0.0  # the final batch pass
    stopped_by: str = "end of input"
    record_path: Path | None = None
    loops_live: list[Loop] = field(default_factory=list)  # the loops iSAM2 took
    # frame-aware (window graph) refreshes while driving (``config.window.enabled``)
    window_refreshes: int = 0
    window_seeds: int = 0  # refreshes that were a batch solve of the prefix
    window_failures: int = 0  # requests that gave no window (too little data, or a failure)
    window_latency: LatencyStats = field(default_factory=lambda: LatencyStats.of(()))
    window_max_gap_s: float = math.nan  # longest stamp time between two refreshes' data
    window_first_s: float = math.nan  # stamp time of the first refresh's data since the start
    live_window: LiveWindowEstimate | None = None  # the last refresh

    @property
    def window_refresh_rate(self) -> float:
        """Frame-aware refreshes per second of data."""
        return self.window_refreshes / self.data_span_s if self.data_span_s > 0 else 0.0

    @property
    def realtime_factor(self) -> float:
        """Seconds of data processed per second of wall time."""
        return self.data_span_s / self.wall_s if self.wall_s > 0 else math.inf

    def stats_dict(self) -> dict[str, Any]:
        """Everything above as JSON-ready values (``live_stats.json``)."""
        rtf = self.realtime_factor
        return {
            "stopped_by": self.stopped_by,
            "n_records": self.n_records,
            "wall_s": self.wall_s,
            "data_span_s": self.data_span_s,
            "realtime_factor": None if math.isinf(rtf) else rtf,
            "finish_s": self.finish_s,
            "latency": {
                "keyframe": self.keyframe_latency.as_dict(),
                "loop": self.loop_latency.as_dict(),
                "scan": self.scan_latency.as_dict(),
                "window_refresh": self.window_latency.as_dict(),
            },
            "late_dropped": dict(self.late_dropped),
            "invalid_dropped": self.invalid_dropped,
            "stalls": self.stalls,
            "longest_stall_s": self.longest_stall_s,
            "max_behind_s": self.max_behind_s,
            "behind_at_end_s": self.behind_at_end_s,
            "max_queue_depth": self.max_queue_depth,
            "queue_size": self.queue_size,
            "isam2_recoveries": self.recoveries,
            "refreshes": self.refreshes,
            "window_graph": {
                "refreshes": self.window_refreshes,
                "per_s_of_data": self.window_refresh_rate,
                "seeds": self.window_seeds,
                "failures": self.window_failures,
                "latency": self.window_latency.as_dict(),
                "max_gap_s": None if math.isnan(self.window_max_gap_s) else self.window_max_gap_s,
                "first_s": None if math.isnan(self.window_first_s) else self.window_first_s,
            },
            "loops_live": [[lp.s, lp.e] for lp in self.loops_live],
            "record_path": None if self.record_path is None else str(self.record_path),
        }

    def summary_lines(self) -> list[str]:
        """A few lines for the CLI to print at the end."""

        def lat(name: str, s: LatencyStats) -> str:
            if s.n == 0:
                return f"{name}: none"
            return (
                f"{name}: {s.n} updates, median {s.median_ms:.3f} ms, "
                f"p99 {s.p99_ms:.3f} ms, max {s.max_ms:.3f} ms"
            )

        dropped = sum(self.late_dropped.values())
        return [
            f"live: {self.n_records} records, {self.data_span_s:.1f} s of data in "
            f"{self.wall_s:.2f} s ({self.realtime_factor:.1f}× real time), "
            f"stopped by {self.stopped_by}",
            lat("keyframe update", self.keyframe_latency),
            lat("loop update", self.loop_latency),
            lat("window graph refresh", self.window_latency)
            + (
                f"; {self.window_refresh_rate:.2f} per s of data, longest gap "
                f"{self.window_max_gap_s:.2f} s"
                if self.window_refreshes
                else ""
            ),
            f"behind schedule: max {self.max_behind_s:.3f} s, at the end "
            f"{self.behind_at_end_s:.3f} s; queue max {self.max_queue_depth}/{self.queue_size}",
            f"late drops {dropped}, invalid drops {self.invalid_dropped}, stalls {self.stalls}, "
            f"iSAM2 recoveries {self.recoveries}",
        ]


def write_live_result(result: LiveResult, out_dir: str | Path, *, report: bool = True) -> Path:
    """The result folder of ``wsr optimize`` for the run, plus ``live_stats.json`` beside it."""
    write_outputs(result.run, out_dir, report=report)
    path = Path(out_dir) / LIVE_STATS_FILE
    tmp = path.with_name(f".{path.name}.part")
    try:
        tmp.write_text(json.dumps(result.stats_dict(), indent=2) + "\n", encoding="utf-8")
        tmp.replace(path)
    except OSError as exc:
        raise ResultError(f"{path}: cannot write ({exc.strerror})") from None
    return path
