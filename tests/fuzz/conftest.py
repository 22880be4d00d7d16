"""The fuzz tests' base log: one tiny simulated drive, made once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.fuzz import Base, make_base


@pytest.fixture(scope="session")
def fuzz_base(tmp_path_factory: pytest.TempPathFactory) -> Base:
    """One lap of a 0.5 × 0.5 m window with 2° scans (the fuzz campaign's base log)."""
    return make_base(Path(tmp_path_factory.mktemp("fuzz-base")))
