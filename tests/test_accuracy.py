"""The accuracy bound on the bundled paper recording: the ``default`` estimator end to end.

``recordings/paper_900x1800.mcap``: the paper's 0.9 × 1.8 m window, three laps,
``paper`` noise (seed 0). With ``default``: both sides within 3 mm, corners within
5 mm RMS, the optimised stage better than the EKF stage, and the EKF stage no
worse than the measured one (within 5 %: the two differ by well under a
millimetre of fit noise on ~120 mm, as the EKF is a ~1 s smoothing of odometry).
The table over many seeds and windows is ``benchmarks/accuracy_table.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from wsr_gtsam.config import default_config

RECORDING = Path(__file__).resolve().parents[1] / "recordings" / "paper_900x1800.mcap"


@pytest.fixture(scope="module")
def result():  # type: ignore[no-untyped-def]
    if not RECORDING.exists():
        pytest.fail(f"bundled recording missing: {RECORDING.name}")
    from wsr_gtsam.pipeline import optimize_log

    return optimize_log(RECORDING, default_config(), report=False)


def test_sides_within_3_mm(result) -> None:  # type: ignore[no-untyped-def]
    err = result.truth_error["optimized"]
    assert err.sides_m is not None, err.note
    assert max(abs(s) for s in err.sides_m) <= 0.003


def test_corners_within_5_mm_rms(result) -> None:  # type: ignore[no-untyped-def]
    err = result.truth_error["optimized"]
    assert err.corner_rms_m is not None, err.note
    assert err.corner_rms_m <= 0.005


def test_stages_improve(result) -> None:  # type: ignore[no-untyped-def]
    te = result.truth_error
    meas, ekf, opt = (te[s].corner_rms_m for s in ("measured", "ekf", "optimized"))
    assert None not in (meas, ekf, opt)
    assert opt < ekf
    assert ekf <= 1.05 * meas
    assert te["optimized"].trajectory_rms_m < te["ekf"].trajectory_rms_m


def test_reported_uncertainty_is_finite_and_plausible(result) -> None:  # type: ignore[no-untyped-def]
    wg = result.window_graph
    assert wg is not None and wg.shape.kind == "rectangle"
    assert np.all(np.isfinite(wg.shape.sides_std_m)) and np.all(wg.shape.sides_std_m > 0)
    assert np.all(wg.shape.corners_std_m < 0.02)
    # calibration: the simulated odometry over-counts turns (~1.4 %), the estimate sees it
    assert 0.97 < wg.calibration[1] < 0.995
