"""The robustness benchmark's report: pass counts, distributions and z statistics of given rows."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from benchmarks.robustness import main, passes, report
from wsr_gtsam.sim.worlds import draw_world


def _row(seed: int, sides: list[float], sigma: float, corner: float, **kw: Any) -> dict[str, Any]:
    return {
        "seed": seed,
        "params": draw_world(seed).as_dict(),
        "error": kw.get("error", ""),
        "side_err": sides,
        "side_std": [sigma] * len(sides),
        "corner_rms": corner,
        "corner_d2": kw.get("d2", [1.0, 1.0, 1.0, 1.0]),
        "heading_err": 0.001,
        "heading_std": 0.001,
        "sim_s": 1.0,
        "estimate_s": 1.0,
        "duration_s": 60.0,
    }


def test_report_counts_and_z(tmp_path: Path) -> None:
    rows = [
        _row(0, [0.001, -0.002], 0.001, 0.002),  # passes; z = 1, −2
        _row(1, [0.004, 0.0], 0.001, 0.003, d2=[20.0, 1.0, 1.0, 1.0]),  # side over; z = 4
        {**_row(2, [], 0.001, 0.0), "error": "EstimationError: no window"},
    ]
    assert [passes(r) for r in rows] == [True, False, False]
    md = report(rows, [0, 1, 2], 3.0, "abc1234")
    assert "**1/3 worlds pass**" in md and "1 gave no window" in md
    # sides: z = 1, −2, 4, 0 → one beyond 3σ of four, mean z² = 21/4
    assert "| sides | 25.0 % | 5.25 | 4 |" in md
    # corners: d² 20 > 11.83 once in eight, mean d²/2 = (4 + 23) / 8 / 2
    assert "| corners | 12.5 % | 1.69 | 8 |" in md
    assert "- world 1 — sides +4.0 (σ 1.0), +0.0 (σ 1.0) mm" in md
    assert "- world 2 — no window: EstimationError: no window" in md
    assert "from code abc1234" in md
    # the markdown can be made again from a run's JSON
    src = tmp_path / "run.json"
    src.write_text(
        json.dumps({"code": "abc1234", "elapsed_s": 3.0, "seeds": [0, 1, 2], "rows": rows})
    )
    out = tmp_path / "r.md"
    assert main(["--from-json", str(src), "--out", str(out)]) == 0
    assert out.read_text().endswith(md)
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert main(["--from-json", str(bad), "--out", str(out)]) == 1


def test_simulation_cache_reuses_the_same_world(tmp_path: Path, monkeypatch: Any) -> None:
    import benchmarks.robustness as rb
    import wsr_gtsam.sim.simulate as simulate_module

    calls: list[int] = []

    def fake_simulate(config: Any, seed: int = 0) -> dict[str, Any]:
        calls.append(seed)
        return {"seed": seed, "laps": config.laps}

    monkeypatch.setattr(simulate_module, "simulate", fake_simulate)
    world = draw_world(7)
    first = rb._simulate_cached(world, True, tmp_path)
    again = rb._simulate_cached(world, True, tmp_path)
    other_body = rb._simulate_cached(world, False, tmp_path)
    assert first == again == other_body and calls == [7, 7]  # the uncut body is its own entry
    assert len(list(tmp_path.glob("*.pkl"))) == 2 and not list(tmp_path.glob("*.tmp"))
    assert rb._simulate_cached(world, True, None) == first and calls == [7, 7, 7]


def test_seed_list_is_checked(capsys: Any) -> None:
    import pytest

    for bad in ("1,x", ",", "-3"):
        with pytest.raises(SystemExit):
            main(["--seeds", bad])
    assert "--seeds" in capsys.readouterr().err
