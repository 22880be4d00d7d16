"""What a batch is made of: its tasks, their records, its progress and result; marker names."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from wsr_gtsam.config import Config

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
