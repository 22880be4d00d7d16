"""Configuration from TOML: round trip, validation errors that name the key, moved keys."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from wsr_gtsam.config import (
    Config,
    as_array,
    config_from_dict,
    default_config,
    dump_config,
    load_config,
    paper_config,
)
from wsr_gtsam.errors import ConfigError, WsrError


@pytest.mark.parametrize("make", [paper_config, default_config])
def test_toml_round_trip(tmp_path: Path, make: type[Config]) -> None:
    cfg = make()
    path = dump_config(cfg, tmp_path / "config.toml")
    assert load_config(path) == cfg


def test_partial_file_overrides_only_its_keys(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('preset = "paper"\n[loops]\nV_thr = 0.2\nW = [1.0, 1.0, 0.1]\n')
    cfg = load_config(path)
    assert cfg.loops.V_thr == 0.2
    np.testing.assert_array_equal(as_array(cfg.loops.W), np.diag([1.0, 1.0, 0.1]))
    assert cfg.adjust == paper_config().adjust


def test_full_matrix_form_accepted() -> None:
    cfg = config_from_dict({"ekf": {"Q": [[2e-3, 1e-4], [1e-4, 3e-3]]}})
    assert as_array(cfg.ekf.Q)[0, 1] == 1e-4


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        ({"ekf": {"Q": [1.0, 2.0, 3.0]}}, "ekf.Q"),
        ({"ekf": {"Qx": [1.0]}}, "ekf.'Qx'"),
        ({"ekf": {"R": [1.0, -2.0, 3.0]}}, "ekf.R"),
        ({"adjust": {"S": [[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]}}, "adjust.S"),
        ({"adjust": {"K": [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}}, "adjust.K"),
        ({"loops": {"d_thr": -1.0}}, "loops.d_thr"),
        ({"loops": {"d_thr": "far"}}, "loops.d_thr"),
        ({"loops": {"gate": "maybe"}}, "loops.gate"),
        ({"adjust": {"r": [0.0, 0.0]}}, "adjust.r"),
        ({"scan": {"frame_band_m": [0.06, 0.003]}}, "scan.frame_band_m"),
        ({"ekf": 3}, "ekf"),
        ({"preset": "fast"}, "preset"),
        ({"nonsense": {}}, "'nonsense'"),
    ],
)
def test_invalid_values_name_the_key(data: dict, needle: str) -> None:
    with pytest.raises(ConfigError) as info:
        config_from_dict(data)
    assert needle in str(info.value)
    assert "\n" not in str(info.value)
    assert isinstance(info.value, WsrError)


def test_file_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[ekf\n")
    with pytest.raises(ConfigError, match=r"bad\.toml"):
        load_config(bad)
    with pytest.raises(ConfigError, match=r"missing\.toml"):
        load_config(tmp_path / "missing.toml")
    bad.write_text("[ekf]\nQ = [1.0]\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: ekf\.Q"):
        load_config(bad)


def test_a_moved_key_loads_at_its_new_place_and_a_clash_is_an_error() -> None:
    cfg = config_from_dict({"preset": "default", "window": {"loop_factors": True}})
    assert cfg.loops.frame_loop_factors is True
    cfg = config_from_dict({"preset": "default", "window": {"gyro_bias_walk": 2e-4}})
    assert cfg.ekf.gyro_bias_walk == 2e-4
    same = {"window": {"loss_scale_m": 0.02}, "shape": {"loss_scale_m": 0.02}}
    assert config_from_dict(same).shape.loss_scale_m == 0.02
    with pytest.raises(ConfigError, match=r"window.loss_scale_m is now shape.loss_scale_m"):
        config_from_dict({"window": {"loss_scale_m": 0.02}, "shape": {"loss_scale_m": 0.03}})


def test_a_removed_key_loads_only_with_the_value_the_code_still_has() -> None:
    assert config_from_dict({"window": {"summary": "quadratic"}}).window.group_by_keyframe
    with pytest.raises(ConfigError, match=r"window\.summary was removed"):
        config_from_dict({"window": {"summary": "per_dot"}})
