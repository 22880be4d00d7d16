"""A fixed 60-case sample of the fuzz campaign (``benchmarks/fuzz.py``) through ``wsr
optimize``: no traceback, hang, crash, partial output or confident wrong window, and
every error a single line naming the file."""

from __future__ import annotations

from pathlib import Path

import benchmarks.fuzz as fz

SAMPLE = 60


def test_fuzz_sample(fuzz_base: fz.Base, tmp_path: Path) -> None:
    cases = fz.make_cases(fuzz_base, tmp_path / "cases", SAMPLE, seed=0)
    assert {c.family for c in cases} == {"byte", "semantic"}
    outcomes = list(fz.run_cases(cases, tmp_path, fuzz_base.corners, jobs=2))
    bad = [
        f"{o.case.index} {o.case.kind} ({o.case.preset}): {o.outcome} {o.detail} {o.error_line}"
        for o in outcomes
        if o.outcome not in ("ok", "clean error")
    ]
    assert not bad, "\n" + fz.table(outcomes) + "\n" + "\n".join(bad)
    errors = [o for o in outcomes if o.outcome == "clean error"]
    assert errors and all(o.case.path.name in o.error_line for o in errors)
    assert any(o.outcome == "ok" for o in outcomes)
