"""The one typed configuration: ``schema.py`` (sections), ``presets.py``, ``loading.py`` (TOML)."""

from wsr_gtsam.config.loading import config_from_dict, config_to_dict, dump_config, load_config
from wsr_gtsam.config.presets import PRESETS, default_config, paper_config, preset
from wsr_gtsam.config.schema import (
    AdjustConfig,
    Config,
    EkfConfig,
    InputConfig,
    KeyframeConfig,
    LoopConfig,
    Matrix,
    PresetName,
    ScanConfig,
    ShapeConfig,
    TopicsConfig,
    WindowGraphConfig,
    as_array,
    diag,
)

__all__ = [
    "PRESETS",
    "AdjustConfig",
    "Config",
    "EkfConfig",
    "InputConfig",
    "KeyframeConfig",
    "LoopConfig",
    "Matrix",
    "PresetName",
    "ScanConfig",
    "ShapeConfig",
    "TopicsConfig",
    "WindowGraphConfig",
    "as_array",
    "config_from_dict",
    "config_to_dict",
    "default_config",
    "diag",
    "dump_config",
    "load_config",
    "paper_config",
    "preset",
]
