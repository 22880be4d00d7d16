"""The presets: ``paper`` is §6.2 verbatim, ``default`` the frame-aware estimator."""

from __future__ import annotations

import numpy as np

from wsr_gtsam.config import as_array, default_config, paper_config, preset


def test_paper_preset_is_section_6_2_verbatim() -> None:
    cfg = paper_config()
    np.testing.assert_array_equal(as_array(cfg.ekf.P0), np.diag([1e-3] * 3))
    np.testing.assert_array_equal(as_array(cfg.ekf.Q), np.diag([1e-3] * 2))
    np.testing.assert_array_equal(as_array(cfg.ekf.R), np.diag([1e-3] * 3))
    assert cfg.loops.d_thr == 1.0
    assert cfg.loops.V_thr == 0.05
    np.testing.assert_array_equal(as_array(cfg.loops.W), np.diag([3.0, 3.0, 0.5]))
    assert cfg.adjust.r == (0.0, 0.0, 0.262)
    np.testing.assert_array_equal(as_array(cfg.adjust.S), np.diag([10.0] * 3))
    np.testing.assert_array_equal(as_array(cfg.adjust.K), np.diag([1e-6] * 3))
    assert cfg.loops.gate == "fixed"
    assert not cfg.window.enabled


def test_default_preset_differs_from_paper() -> None:
    assert default_config() != paper_config()
    assert default_config().preset == "default"
    assert preset("default") == default_config()
