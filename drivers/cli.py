"""The bodies of ``wsr record`` and ``wsr teleop``: options → a recording (no printing).

The ``wsr`` command line (``wsr_gtsam.cli``) declares the options, checks them
and formats the returned summary; these functions only turn them into driver
calls, so the hardware stack is imported only when one of them runs.
"""

from __future__ import annotations

from pathlib import Path

from drivers.base import BaseConfig
from drivers.recorder import RecordingSummary
from drivers.recorder import record as record_fn
from drivers.teleop import teleop as teleop_fn


def base_config(
    left_id: int = 1,
    right_id: int = 2,
    baud: int = 1_000_000,
    max_v: float = 0.22,
    max_omega: float = 2.84,
) -> BaseConfig:
    """The base driver's settings from the command line's wheel IDs, baud rate and limits."""
    return BaseConfig(
        left_id=left_id, right_id=right_id, baudrate=baud, max_v=max_v, max_omega=max_omega
    )


def record_command(
    out: Path,
    *,
    lidar: str | None,
    base: str | None,
    duration_s: float | None,
    keys: bool,
    config: BaseConfig,
) -> RecordingSummary:
    """Record to ``out`` (from the keyboard when ``keys``) until ``duration_s`` or Ctrl-C."""
    if keys:
        if base is None:
            raise ValueError("driving from the keyboard needs the base's port")
        summary = teleop_fn(
            base, lidar_port=lidar, out_path=out, base_config=config, duration_s=duration_s
        )
        assert summary is not None  # an out_path always gives a summary
        return summary
    return record_fn(lidar, base, out, duration_s, base_config=config)


def teleop_command(base: str, *, config: BaseConfig) -> None:
    """Drive the robot from the keyboard without recording."""
    teleop_fn(base, base_config=config)
