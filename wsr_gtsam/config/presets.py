"""The two presets: ``paper`` (§6.2 of Nemoto et al. 2023, verbatim) and ``default`` (ours)."""

from __future__ import annotations

from collections.abc import Callable

from wsr_gtsam.config.schema import (
    AdjustConfig,
    Config,
    EkfConfig,
    LoopConfig,
    ScanConfig,
    WindowGraphConfig,
    diag,
)
from wsr_gtsam.errors import ConfigError


def paper_config() -> Config:
    """§6.2 of the paper, verbatim."""
    return Config(preset="paper")


def default_config() -> Config:
    """Our preset: the frame-aware estimator, noise from the robot's error model.

    Each value's source is a line below; the derivations, with the measurements
    behind them, are in ``benchmarks/results/default_preset_derivation.md``.
    """
    return Config(
        preset="default",
        # gyro-aided EKF: bias-corrected yaw rate and odometry's own speed as inputs
        ekf=EkfConfig(yaw_rate_source="gyro", speed_source="odometry"),
        adjust=AdjustConfig(
            between="odometry_model",  # eq. 19 is indefinite on a steady-state EKF
            r=(0.0, 0.0, 0.0),
            # along-track ≤ half a keyframe spacing, lateral ≈ 2 cm, heading ≈ 0.1 rad
            S=diag(0.03**2, 0.03**2, 0.1**2),
            loop_factor="auto",  # exact with built-in factors: S diagonal, r = 0
            isam2_qr=False,  # Cholesky: the odometry-model Σ is well conditioned
        ),
        # χ²(3) at 99 % instead of V_thr; the minimum held over the frame-following wiggle
        loops=LoopConfig(gate="mahalanobis", confirm_m=0.2, verify_with_frame=True),
        scan=ScanConfig(min_cluster_points=1),  # the far face: one ray per scan
        window=WindowGraphConfig(
            enabled=True, calibrate_odometry=True, use_imu=True, calibrate_mount_rotation=True
        ),
    )


PRESETS: dict[str, Callable[[], Config]] = {"paper": paper_config, "default": default_config}


def preset(name: str) -> Config:
    """The named preset (``paper`` or ``default``)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
