"""Noise presets of the simulator: ``ideal``, ``paper``, ``harsh``.

The robot is a TurtleBot3-Burger-style base (two Dynamixel XM430-W210 with
4096-tick absolute encoders, wheel radius 0.033 m, separation 0.160 m, OpenCR
board with an MPU9250 IMU) carrying an RPLIDAR A2M8 in the vertical mount of
docs/design.md ("Laser mount"). Each value below says why it is plausible for that hardware.

* ``ideal`` — no noise and no systematic error at all: the motion, odometry,
  gyro and ranges are exact (up to float rounding). For checking geometry.
* ``paper`` — what the paper's robot plausibly suffers on a clean glass pane,
  hand-driven by keyboard tele-op. Odometry turns are ≈ 1.4 % too large (the
  effective wheel separation of rubber tyres on glass is wider than the
  nominal one, plus slip), distance is over-counted by ≈ 0.3 %, the wheel
  radii differ by 0.2 % (a curvature bias on straights), and the encoders are
  quantised to 4096 ticks/rev. On the paper's 0.9 × 1.8 m window (3 laps
  ccw, 0.2 m from the frame) raw odometry ends ≈ 0.2 rad and ≈ 16 cm off;
  clockwise laps are worse (turn and curvature errors add up).
* ``harsh`` — a worn robot on a dirty pane: bigger calibration errors,
  traction loss events, a poorly calibrated gyro, a noisier and partly blinded
  laser with a misaligned bracket, and a sloppier operator.

The presets are fixed once documented: tests and bundled recordings rely on
them. Make a variant with ``dataclasses.replace(noise_preset("paper"), ...)``.
"""

from __future__ import annotations

from dataclasses import dataclass

from wsr_gtsam.errors import ConfigError


@dataclass(frozen=True)
class NoiseParams:
    """Every noise and systematic error of the simulated robot (SI units)."""

    # --- base: systematic (true = nominal · (1 + error))
    wheel_radius_error: tuple[float, float] = (0.0, 0.0)  # (left, right), fraction
    wheel_separation_error: float = 0.0  # fraction; > 0 makes odometry over-count turns
    # --- base: random
    actuator_noise_frac: float = 0.0  # std of wheel-speed error, fraction of the speed
    actuator_noise_abs_radps: float = 0.0  # std of additive wheel-speed error (rad/s)
    actuator_noise_tau_s: float = 0.3  # correlation time of the actuator error
    slip_std: float = 0.0  # std of per-wheel longitudinal slip (fraction of wheel speed)
    slip_tau_s: float = 0.5  # correlation time of the slip
    slip_event_rate_hz: float = 0.0  # traction-loss events per second (one wheel)
    slip_event_fraction: float = 0.0  # wheel speed lost during an event
    slip_event_duration_s: float = 0.3
    encoder_ticks_per_rev: int = 0  # 0: no quantisation
    # --- IMU (MPU9250-class)
    gyro_bias_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)  # initial bias
    gyro_bias_walk: float = 0.0  # bias random walk, rad/s per √s
    gyro_noise_density: float = 0.0  # white noise, rad/s per √Hz
    gyro_scale_error: float = 0.0  # fraction on z
    accel_noise_density: float = 0.0  # m/s² per √Hz
    # --- laser (RPLIDAR A2M8)
    range_noise_m: float = 0.0  # constant part of the range std
    range_noise_frac: float = 0.0  # part of the range std proportional to range
    range_quantum_m: float = 0.0  # reporting resolution (A2 reports quarter millimetres)
    dropout_prob: float = 0.0  # a valid return lost
    glass_return_prob: float = 0.0  # a ray crossing the glass returns from it instead
    angle_jitter_rad: float = 0.0  # std of the true ray angle about its nominal bin
    mount_error_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)  # true vs nominal mount
    frame_dropout_prob: float = 0.0  # extra loss of returns from the frame (a dark frame)
    mixed_pixel_prob: float = 0.0  # a beam straddling two surfaces returns between them
    beam_width_rad: float = 0.0  # angular width of the beam in the scan plane (mixed pixels)
    spurious_return_prob: float = 0.0  # a return from something in front (dust, spray, a cable)
    # --- operator (tele-op-like driver watching the robot)
    operator_position_noise_m: float = 0.0  # std of the driver's misjudgement of the position
    operator_heading_noise_rad: float = 0.0  # ... and of the heading
    operator_noise_tau_s: float = 3.0  # the misjudgement drifts slowly


IDEAL = NoiseParams()

PAPER = NoiseParams(
    # Loaded rubber tyres roll on a radius ~0.3 % below the nominal 33 mm
    # (odometry over-counts distance by 0.3 %), and the two differ by 0.2 %
    # (tolerance of the tyres): ≈ 0.7°/m of curvature bias on straights.
    wheel_radius_error=(-0.004, -0.002),
    # Rubber tyres 18 mm wide: the contact line shifts outwards while turning
    # on smooth glass (+1.0 % effective separation); with the mean slip below
    # (~0.4 %) odometry reports turns ≈ 1.4 % larger than they are.
    wheel_separation_error=0.010,
    # XM430 velocity loop at low speed: ~2 % speed ripple, 0.02 rad/s floor.
    actuator_noise_frac=0.02,
    actuator_noise_abs_radps=0.02,
    actuator_noise_tau_s=0.3,
    # Clean glass: small random slip only.
    slip_std=0.005,
    slip_tau_s=0.5,
    encoder_ticks_per_rev=4096,  # XM430 absolute encoder, 12 bit
    # MPU9250 after OpenCR's start-up calibration: residual bias ~0.1°/s,
    # noise density 0.01°/s/√Hz, scale error ~0.3 %.
    gyro_bias_radps=(0.001, -0.0008, 0.0017),
    gyro_bias_walk=2e-5,
    gyro_noise_density=1.75e-4,
    gyro_scale_error=0.003,
    accel_noise_density=3e-3,  # 300 µg/√Hz
    # RPLIDAR A2M8 datasheet: accuracy 1 % of range below 3 m, resolution
    # ≤ 0.5 mm below 1.5 m; reports distance in quarter millimetres.
    range_noise_m=0.001,
    range_noise_frac=0.005,
    range_quantum_m=0.00025,
    dropout_prob=0.01,
    glass_return_prob=0.005,  # a clean pane returns near-normal rays now and then
    angle_jitter_rad=8.7e-4,  # 0.05°: motor speed ripple between encoder teeth
    mount_error_rpy_rad=(0.003, 0.002, -0.003),  # hand-made bracket, ~0.2°
    operator_position_noise_m=0.005,
    operator_heading_noise_rad=0.01,
    operator_noise_tau_s=3.0,
)

HARSH = NoiseParams(
    wheel_radius_error=(0.005, -0.004),  # worn, unevenly loaded tyres
    wheel_separation_error=0.03,
    actuator_noise_frac=0.05,
    actuator_noise_abs_radps=0.05,
    actuator_noise_tau_s=0.3,
    slip_std=0.02,  # wet or dusty pane
    slip_tau_s=0.5,
    slip_event_rate_hz=0.05,  # one wheel loses 25 % for 0.3 s every ~20 s
    slip_event_fraction=0.25,
    slip_event_duration_s=0.3,
    encoder_ticks_per_rev=4096,
    gyro_bias_radps=(0.004, -0.003, 0.008),  # uncalibrated: ~0.5°/s
    gyro_bias_walk=1e-4,
    gyro_noise_density=5e-4,
    gyro_scale_error=0.01,
    accel_noise_density=8e-3,
    range_noise_m=0.003,
    range_noise_frac=0.01,
    range_quantum_m=0.00025,
    dropout_prob=0.05,
    glass_return_prob=0.03,  # smeared glass scatters back
    angle_jitter_rad=3.5e-3,  # 0.2°
    mount_error_rpy_rad=(0.01, 0.008, -0.01),  # bent bracket, ~0.6°
    operator_position_noise_m=0.015,
    operator_heading_noise_rad=0.03,
    operator_noise_tau_s=3.0,
)

NOISE_PRESETS: dict[str, NoiseParams] = {"ideal": IDEAL, "paper": PAPER, "harsh": HARSH}


def noise_preset(name: str) -> NoiseParams:
    """The named noise preset (``ideal``, ``paper`` or ``harsh``)."""
    try:
        return NOISE_PRESETS[name]
    except KeyError:
        raise ConfigError(
            f"unknown noise preset {name!r}; choose one of {sorted(NOISE_PRESETS)}"
        ) from None
