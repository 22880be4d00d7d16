"""Simulator entry points: ``SimConfig`` → ``simulate`` → ``Simulation`` → ``write_simulation``.

Deterministic for a seed: every random stream (operator, base, IMU, laser) is
spawned from it, so changing e.g. the laser noise leaves the path unchanged.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from wsr_gtsam.core.model import wrap
from wsr_gtsam.errors import ConfigError
from wsr_gtsam.records import Command, Imu, Mount, Odometry, Record, TruePose, WindowTruth
from wsr_gtsam.sim.motion import Direction, DriverParams, TeleopDriver, lap_path
from wsr_gtsam.sim.presets import NOISE_PRESETS, NoiseParams, noise_preset
from wsr_gtsam.sim.robot import GRAVITY, RobotGeometry, drive, imu_samples, wheel_odometry
from wsr_gtsam.sim.scanner import ScannerParams, simulate_scans
from wsr_gtsam.sim.scene import AxisBox, FrameProfile, Scene, SceneKind, validate_polygon
from wsr_gtsam.types import FloatArray

PAPER_WINDOW: tuple[tuple[float, float], ...] = ((0.0, 0.0), (0.9, 0.0), (0.9, 1.8), (0.0, 1.8))
"""The paper's 900 × 1800 mm window (inner outline of the frame, window frame, m)."""


@dataclass(frozen=True)
class SimConfig:
    """Everything a simulation run depends on besides the seed (SI units).

    ``corners`` is the frame's inner outline in the window frame (any simple
    polygon; made counter-clockwise). ``start`` is (x, y, θ) in the window
    frame, None to start on the path. ``noise`` names a preset;
    ``noise_params`` overrides it when given. ``profile`` is the frame's
    cross-section (None: the box of ``frame_height_m`` × ``frame_width_m``);
    ``clutter_boxes`` are opaque boxes outside the frame (window frame);
    ``truth_extra`` adds entries to the log's ground-truth notes (a world's
    parameters, see ``wsr_gtsam.sim.worlds``).
    """

    corners: tuple[tuple[float, float], ...] = PAPER_WINDOW
    frame_height_m: float = 0.03
    frame_width_m: float = 0.05
    scene: SceneKind = "lab"
    laps: int = 3
    direction: Direction = "ccw"
    follow_distance_m: float = 0.20  # base_link origin to the frame's inner face
    start: tuple[float, float, float] | None = None
    overrun_m: float = 0.15
    noise: str = "paper"
    noise_params: NoiseParams | None = None
    odom_hz: float = 30.0
    cmd_hz: float = 20.0
    imu_hz: float = 100.0
    scan_hz: float = 10.0
    truth_hz: float = 30.0
    physics_hz: float = 200.0
    max_duration_s: float = 4 * 3600.0  # a drive that takes longer is an error (a stuck driver)
    scan_resolution_deg: float = 0.45
    range_min_m: float = 0.15
    range_max_m: float = 12.0
    mount: Mount = field(default_factory=Mount)
    robot: RobotGeometry = field(default_factory=RobotGeometry)
    driver: DriverParams = field(default_factory=DriverParams)
    start_ns: int = 1_700_000_000 * 10**9
    profile: FrameProfile | None = None
    clutter_boxes: tuple[AxisBox, ...] = ()
    truth_extra: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        validate_polygon(np.array(self.corners, dtype=float))
        if self.noise_params is None and self.noise not in NOISE_PRESETS:
            noise_preset(self.noise)  # raises naming the choices
        if self.scene not in ("lab", "facade"):
            raise ConfigError(f"scene: expected 'lab' or 'facade', got {self.scene!r}")
        for name in ("odom_hz", "imu_hz", "scan_hz", "truth_hz", "physics_hz"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name}: must be positive, got {getattr(self, name)}")
        if not 1.0 <= self.cmd_hz <= self.physics_hz:
            raise ConfigError(f"cmd_hz: expected 1 Hz up to physics_hz, got {self.cmd_hz}")
        if self.follow_distance_m <= self.robot.width_m / 2:
            raise ConfigError(
                f"follow_distance_m: {self.follow_distance_m} m would put the robot on the frame"
            )

    @property
    def noise_model(self) -> NoiseParams:
        """The noise in force."""
        return self.noise_params if self.noise_params is not None else noise_preset(self.noise)

    @property
    def gravity_window(self) -> tuple[float, float, float]:
        """g in the window frame: pane on the floor (lab) or vertical, +y up (façade)."""
        return (0.0, 0.0, -GRAVITY) if self.scene == "lab" else (0.0, -GRAVITY, 0.0)


@dataclass
class Simulation:
    """A simulated run: time-ordered records, the (nominal) mount and the true window."""

    records: list[Record]
    mount: Mount
    truth: WindowTruth
    config: SimConfig
    seed: int = 0

    @property
    def duration_s(self) -> float:
        """From the first to the last record (s)."""
        return (self.records[-1].stamp_ns - self.records[0].stamp_ns) * 1e-9

    def of_type(self, cls: type) -> list[Record]:
        """The records of one type, in time order."""
        return [r for r in self.records if isinstance(r, cls)]


_ORDER = {"Command": 0, "Odometry": 1, "Imu": 2, "Scan": 3, "TruePose": 4}


def _grid(duration: float, hz: float) -> FloatArray:
    return np.arange(0.0, duration + 1e-9, 1.0 / hz)


def simulate(config: SimConfig, seed: int = 0) -> Simulation:
    """Run the simulation of ``config``; the same seed gives the same records."""
    noise = config.noise_model
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4)]
    rng_driver, rng_base, rng_imu, rng_laser = streams
    corners = np.array(config.corners, dtype=float)
    path = lap_path(
        corners,
        config.follow_distance_m,
        config.direction,
        config.laps,
        config.start,
        config.overrun_m,
    )
    scene = Scene(
        corners_window=corners,
        window_from_odom=path.start,
        kind=config.scene,
        frame_height_m=config.frame_height_m,
        frame_width_m=config.frame_width_m,
        profile=config.profile,
        clutter_boxes=config.clutter_boxes,
    )
    driver = TeleopDriver(
        path,
        config.driver,
        rng_driver,
        config.cmd_hz,
        noise.operator_position_noise_m,
        noise.operator_heading_noise_rad,
        noise.operator_noise_tau_s,
    )
    traj = drive(
        path.start,
        driver,
        driver.is_done,
        config.robot,
        noise,
        rng_base,
        physics_hz=config.physics_hz,
        command_hz=config.cmd_hz,
        max_duration_s=config.max_duration_s,
    )
    # the true motion in odom (origin = first pose)
    xy = scene.window_to_odom_xy(np.column_stack([traj.x, traj.y]))
    th = traj.theta - path.start[2]
    pose_odom = np.column_stack([xy, th])
    T = float(traj.t[-1])
    ns0 = config.start_ns

    def stamp(t: float) -> int:
        return ns0 + round(t * 1e9)

    records: list[Record] = [Command(stamp(t), v, w) for t, v, w in traj.commands]
    t_odom = _grid(T, config.odom_hz)
    ox, oy, oth, ov, ow = wheel_odometry(t_odom, traj, config.robot, noise.encoder_ticks_per_rev)
    records += [
        Odometry(stamp(t), float(a), float(b), wrap(c), float(d), float(e))
        for t, a, b, c, d, e in zip(t_odom, ox, oy, oth, ov, ow, strict=True)
    ]
    t_imu = _grid(T, config.imu_hz)
    gyro, accel = imu_samples(t_imu, traj, noise, rng_imu, config.gravity_window)
    records += [
        Imu(
            stamp(t),
            (float(g[0]), float(g[1]), float(g[2])),
            (float(a[0]), float(a[1]), float(a[2])),
        )
        for t, g, a in zip(t_imu, gyro, accel, strict=True)
    ]
    t_truth = _grid(T, config.truth_hz)
    tx = np.interp(t_truth, traj.t, pose_odom[:, 0])
    ty = np.interp(t_truth, traj.t, pose_odom[:, 1])
    tth = np.interp(t_truth, traj.t, pose_odom[:, 2])
    records += [
        TruePose(stamp(t), float(a), float(b), wrap(c))
        for t, a, b, c in zip(t_truth, tx, ty, tth, strict=True)
    ]
    scanner = ScannerParams(
        config.scan_resolution_deg, config.scan_hz, config.range_min_m, config.range_max_m
    )
    starts = np.arange(0.0, T - 1.0 / config.scan_hz + 1e-9, 1.0 / config.scan_hz)
    records += simulate_scans(
        scene,
        traj.t,
        pose_odom,
        starts,
        ns0,
        scanner,
        config.mount,
        config.robot.body_boxes,
        noise,
        rng_laser,
    )
    records.sort(key=lambda r: (r.stamp_ns, _ORDER[type(r).__name__]))
    truth = WindowTruth(
        corners=tuple((float(x), float(y)) for x, y in scene.corners_odom),
        frame_height_m=scene.frame_height_m,
        extra={
            "source": "wsr_gtsam.sim",
            "seed": str(seed),
            "noise": config.noise if config.noise_params is None else "custom",
            "scene": config.scene,
            "laps": str(config.laps),
            "direction": config.direction,
            "follow_distance_m": f"{config.follow_distance_m:g}",
            "frame_width_m": f"{scene.frame_width_m:g}",
            "start_in_window": ",".join(f"{v:.6f}" for v in path.start),
            "corners_window": ";".join(f"{x:g},{y:g}" for x, y in scene.corners_window),
            "wheel_radius_error": ",".join(f"{v:g}" for v in noise.wheel_radius_error),
            "wheel_separation_error": f"{noise.wheel_separation_error:g}",
            **dict(config.truth_extra),
        },
    )
    return Simulation(records, config.mount, truth, config, seed)


def write_simulation(sim: Simulation, path: str | Path) -> Path:
    """Write a simulation as an MCAP log (tf_static, ground-truth metadata, all records)."""
    from wsr_gtsam.io.log import LogWriter  # the log module may be absent in a partial tree

    p = Path(path)
    with LogWriter(p) as w:
        w.write_mount(sim.mount, sim.config.start_ns)
        w.write_window_truth(sim.truth)
        for r in sim.records:
            w.write(r)
    return p


# --------------------------------------------------------------------------- CLI options


def parse_window(text: str) -> tuple[tuple[float, float], ...]:
    """``"WxH"`` (m) → rectangle corners (0,0), (W,0), (W,H), (0,H)."""
    try:
        w_s, h_s = text.lower().split("x")
        w, h = float(w_s), float(h_s)
    except ValueError:
        raise ConfigError(
            f"--window: expected WIDTHxHEIGHT in metres, e.g. 0.9x1.8, got {text!r}"
        ) from None
    if not (w > 0 and h > 0 and math.isfinite(w) and math.isfinite(h)):
        raise ConfigError(f"--window: width and height must be positive, got {text!r}")
    return ((0.0, 0.0), (w, 0.0), (w, h), (0.0, h))


def parse_polygon(text: str) -> tuple[tuple[float, float], ...]:
    """``"x,y;x,y;..."`` (m) → corners."""
    try:
        pts = tuple(
            (float(a), float(b))
            for a, b in (p.split(",") for p in text.strip().strip(";").split(";"))
        )
    except ValueError:
        raise ConfigError(f"--polygon: expected 'x,y;x,y;...' in metres, got {text!r}") from None
    validate_polygon(np.array(pts), "--polygon")
    return pts


def sim_config_from_options(
    *,
    window: str | None = None,
    polygon: str | None = None,
    laps: int = 3,
    direction: str = "ccw",
    noise: str = "paper",
    scene: str = "lab",
    scan_resolution_deg: float | None = None,
    follow_distance_m: float | None = None,
    start: tuple[float, float, float] | None = None,
    base: SimConfig | None = None,
) -> SimConfig:
    """The ``wsr simulate`` options → SimConfig (``window`` and ``polygon`` are exclusive)."""
    cfg = base if base is not None else SimConfig()
    if window is not None and polygon is not None:
        raise ConfigError("--window and --polygon: give one, not both")
    if direction not in ("ccw", "cw"):
        raise ConfigError(f"--direction: expected ccw or cw, got {direction!r}")
    if scene not in ("lab", "facade"):
        raise ConfigError(f"--scene: expected lab or facade, got {scene!r}")
    noise_preset(noise)
    changes: dict[str, object] = {
        "laps": laps,
        "direction": direction,
        "noise": noise,
        "noise_params": None,
        "scene": scene,
    }
    if window is not None:
        changes["corners"] = parse_window(window)
    if polygon is not None:
        changes["corners"] = parse_polygon(polygon)
    if scan_resolution_deg is not None:
        changes["scan_resolution_deg"] = scan_resolution_deg
    if follow_distance_m is not None:
        changes["follow_distance_m"] = follow_distance_m
    if start is not None:
        changes["start"] = start
    return dataclasses.replace(cfg, **changes)  # type: ignore[arg-type]
