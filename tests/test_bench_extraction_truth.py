"""The extraction-truth benchmark's far-dot class table, from given rows."""

from __future__ import annotations

from typing import Any

import pytest

from benchmarks.extraction_truth import CLASS_MIN_DOTS, class_rows


def _edge(exact: tuple[int, float], inward: tuple[int, float]) -> dict[str, Any]:
    nan = float("nan")
    return {
        "far_classes": {
            "exact": {"n": exact[0], "mean_m": exact[1]},
            "inward": {"n": inward[0], "mean_m": inward[1]},
            "outward": {"n": 0, "mean_m": nan},
        }
    }


def test_class_table_pools_dots_and_takes_each_worlds_worst_edge() -> None:
    big = CLASS_MIN_DOTS
    rows = [
        {"edges": [_edge((big, -0.015), (100, 0.001)), _edge((big, 0.004), (100, -0.002))]},
        # an exact class below CLASS_MIN_DOTS counts in the pool but not as a world's worst
        {"edges": [_edge((big - 1, 0.030), (50, 0.0)), _edge((0, float("nan")), (50, 0.0))]},
    ]
    exact, inward, outward = class_rows(rows)
    cells = [c.strip() for c in exact.strip("|").split("|")]
    assert cells[0] == "exact" and int(cells[1]) == 3 * big - 1
    pooled = (big * -0.015 + big * 0.004 + (big - 1) * 0.030) / (3 * big - 1) * 1e3
    assert float(cells[2]) == pytest.approx(pooled, abs=0.01)
    assert cells[3].endswith("/ 15.0") and cells[4] == "1"  # world 0's edge −15 mm only
    assert [c.strip() for c in inward.strip("|").split("|")][4] == "2"
    assert "nan" in outward and outward.strip().endswith("| 0 |")
