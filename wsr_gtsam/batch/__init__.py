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

from wsr_gtsam.batch.discovery import code_version, config_key, content_hash, find_logs
from wsr_gtsam.batch.records import (
    LOCK_NAME,
    MARKER,
    PNG_MAX_PANELS,
    TIMING_KEYS,
    TMP_PREFIX,
    BatchProgress,
    BatchResult,
    ExecutorKind,
    LogRecord,
    LogTask,
    Status,
)
from wsr_gtsam.batch.run import run_batch
from wsr_gtsam.batch.summary import SUMMARY_COLUMNS, render_overview, summary_row, write_summary
from wsr_gtsam.batch.task import LogTimeout, record_from_folder, run_task

__all__ = [
    "LOCK_NAME",
    "MARKER",
    "PNG_MAX_PANELS",
    "SUMMARY_COLUMNS",
    "TIMING_KEYS",
    "TMP_PREFIX",
    "BatchProgress",
    "BatchResult",
    "ExecutorKind",
    "LogRecord",
    "LogTask",
    "LogTimeout",
    "Status",
    "code_version",
    "config_key",
    "content_hash",
    "find_logs",
    "record_from_folder",
    "render_overview",
    "run_batch",
    "run_task",
    "summary_row",
    "write_summary",
]
