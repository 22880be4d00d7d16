"""Which code a benchmark ran from, for the results it writes."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def code_version() -> str:
    """The commit the code ran from (``-dirty``: uncommitted library or benchmark
    changes), or ``WSR_BENCH_CODE`` when run from an exported snapshot without git."""
    env = os.environ.get("WSR_BENCH_CODE")
    if env:
        return env
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "wsr_gtsam", "benchmarks"],
            cwd=ROOT,
            capture_output=True,
            text=True,
        ).stdout.strip()
    except OSError:
        return "unknown"
    return (sha + ("-dirty" if dirty else "")) if sha else "unknown"
