"""A seeded family of simulated worlds: windows, frame profiles, scanners and returns.

``draw_world(seed)`` draws one :class:`WorldParams` from the ranges of
:data:`RANGES`, each with where it comes from (a datasheet, a standard, or
"assumed" where it is an engineering guess); ``WorldParams.sim_config()``
turns it into a :class:`~wsr_gtsam.sim.simulate.SimConfig`, whose log carries
the parameters in its ground-truth notes (``world_params``, JSON) so that a
failing world can be listed and rebuilt. ``wsr simulate --world random --seed
N`` writes world N. The robot's base, gyro and operator keep the ``paper``
preset's noise; everything the laser sees is drawn.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from wsr_gtsam.errors import ConfigError
from wsr_gtsam.records import Mount
from wsr_gtsam.sim.presets import PAPER
from wsr_gtsam.sim.robot import Box, RobotGeometry
from wsr_gtsam.sim.scene import AxisBox, FrameProfile
from wsr_gtsam.sim.simulate import SimConfig
from wsr_gtsam.types import FloatArray

WORLD_FORMAT = "wsr.world/1"
_WORLD_STREAM = 0x574F524C  # a fixed tag so the world draw is independent of the noise streams


@dataclass(frozen=True)
class Range:
    """A drawn parameter's span (SI units) and where the span comes from."""

    lo: float
    hi: float
    source: str


RANGES: dict[str, Range] = {
    # --- window and drive
    "width_m": Range(0.6, 2.5, "assumed: narrowest pane lapped at 0.2 m; curtain-wall panes"),
    "height_m": Range(0.8, 4.0, "assumed: floor-to-ceiling curtain-wall panes reach ~4 m"),
    "laps": Range(1, 3, "assumed: an operator maps a window in one to three laps"),
    "follow_distance_m": Range(0.15, 0.30, "assumed: the operator's line beside the frame"),
    "start_margin_m": Range(0.25, 0.25, "assumed: start anywhere ≥ 0.25 m inside the frame"),
    # --- scanner (RPLIDAR A2M8)
    "sample_rate_hz": Range(4000, 8000, "A2M8 datasheet: 4 k (standard) or 8 k samples/s"),
    "scan_hz": Range(5.0, 15.0, "A2M8 datasheet: scan frequency adjustable 5–15 Hz"),
    "scan_step_deg": Range(0.3, 1.0, "A2M8: step = 360°·scan rate / sample rate, 0.3–1.0° kept"),
    "angle_jitter_deg": Range(0.02, 0.2, "assumed: motor ripple; paper preset 0.05°, harsh 0.2°"),
    "laser_height_m": Range(0.10, 0.25, "assumed: scanner on top of a 0.1–0.25 m tall robot"),
    "bracket_error_rad": Range(
        -0.0105, 0.0105, "assumed: hand-made bracket, σ 0.2° per axis, bent ≤ 0.6° (clipped)"
    ),
    # --- frame profile
    "face_height_m": Range(
        0.010, 0.040, "assumed: glazing beads / pressure caps of aluminium profiles"
    ),
    "top_width_m": Range(0.020, 0.060, "assumed: visible width of aluminium beads and caps"),
    "top_edge_m": Range(0.001, 0.004, "assumed: edge radius or chamfer of an extrusion"),
    "bead_m": Range(0.003, 0.008, "assumed: silicone cap bead or EPDM wedge gasket leg"),
    "glass_thickness_m": Range(0.004, 0.010, "EN 572-2 float glass: 4, 5, 6, 8, 10 mm"),
    # --- returns
    "beam_width_rad": Range(0.001, 0.005, "assumed: A2M8 datasheet gives no beam divergence"),
    "mixed_pixel_prob": Range(0.0, 1.0, "assumed: share of beams treated as straddling"),
    "dark_frame_share": Range(0.3, 0.3, "assumed: dark anodised or powder-coated frames"),
    "frame_dropout_prob": Range(0.1, 0.5, "assumed: weak returns of a dark frame"),
    "spurious_return_prob": Range(0.0, 0.003, "assumed: dust, spray or a cable in front"),
    "clutter_boxes": Range(0, 3, "assumed: buckets, tool cases on the lab floor"),
}

BRACKET_STD_RAD = math.radians(0.2)
"""σ of the bracket's error per axis (assumed: as the ``paper`` preset's hand-made bracket)."""

GLASS_THICKNESSES_M: tuple[float, ...] = (0.004, 0.005, 0.006, 0.008, 0.010)
"""EN 572-2 nominal float-glass thicknesses within the drawn span (m)."""


@dataclass(frozen=True)
class WorldParams:
    """Everything drawn for one world (SI units; window frame for poses and boxes)."""

    seed: int
    width_m: float
    height_m: float
    laps: int
    direction: str
    start: tuple[float, float, float]
    follow_distance_m: float
    scene: str
    sample_rate_hz: float
    scan_hz: float
    scan_step_deg: float
    angle_jitter_rad: float
    laser_height_m: float
    bracket_error_rpy_rad: tuple[float, float, float]
    profile: FrameProfile
    glass_thickness_m: float
    beam_width_rad: float
    mixed_pixel_prob: float
    dark_frame: bool
    frame_dropout_prob: float
    spurious_return_prob: float
    clutter_boxes: tuple[AxisBox, ...]

    @property
    def corners(self) -> tuple[tuple[float, float], ...]:
        """The inner outline (window frame, m): a W × H rectangle."""
        w, h = self.width_m, self.height_m
        return ((0.0, 0.0), (w, 0.0), (w, h), (0.0, h))

    def as_dict(self) -> dict[str, Any]:
        """The parameters as a flat JSON-ready map (what the log records)."""
        d = dataclasses.asdict(self)
        prof = d.pop("profile")
        d.update({f"profile_{k}": v for k, v in prof.items() if k != "arc_segments"})
        d["format"] = WORLD_FORMAT
        return d

    def robot(self, *, clear_view: bool = True) -> RobotGeometry:
        """The paper robot with its body kept out of the scanner's view of the near frame.

        A robot built to scan the frame beside it is built so that its own body
        does not hide that frame: every body box is cut below the ray from the
        laser (``laser_height_m`` above base_link, which sits on the glass) to the
        foot of the near face at ``follow_distance_m``, less 5 mm for the bracket's
        tilt. ``clear_view=False`` keeps the paper's board stack and chassis
        heights (cut only 10 mm below the laser): from a low laser they hide the
        near face, a robot whose scanner sees only the far side.
        """
        base = RobotGeometry()
        h, d = self.laser_height_m, self.follow_distance_m
        boxes: list[Box] = []
        for lo, hi in base.body_boxes:
            if clear_view:
                edge = max(abs(lo[1]), abs(hi[1]))
                top = min(hi[2], h * (1.0 - edge / d) - 0.005, h - 0.01)
            else:
                top = min(hi[2], h - 0.01)
            if top > lo[2]:
                boxes.append((lo, (hi[0], hi[1], top)))
        return dataclasses.replace(base, body_boxes=tuple(boxes))

    def sim_config(self, *, clear_view: bool = True) -> SimConfig:
        """The simulator configuration of this world (``clear_view``: see :meth:`robot`)."""
        noise = dataclasses.replace(
            PAPER,
            angle_jitter_rad=self.angle_jitter_rad,
            mount_error_rpy_rad=self.bracket_error_rpy_rad,
            frame_dropout_prob=self.frame_dropout_prob if self.dark_frame else 0.0,
            mixed_pixel_prob=self.mixed_pixel_prob,
            beam_width_rad=self.beam_width_rad,
            spurious_return_prob=self.spurious_return_prob,
        )
        return SimConfig(
            corners=self.corners,
            profile=self.profile,
            scene=self.scene,  # type: ignore[arg-type]
            laps=self.laps,
            direction=self.direction,  # type: ignore[arg-type]
            follow_distance_m=self.follow_distance_m,
            start=self.start,
            noise="paper",
            noise_params=noise,
            scan_hz=self.scan_hz,
            scan_resolution_deg=self.scan_step_deg,
            mount=Mount(translation=(0.0, 0.0, self.laser_height_m)),
            robot=self.robot(clear_view=clear_view),
            clutter_boxes=self.clutter_boxes,
            truth_extra=(
                ("world", "random"),
                ("world_params", json.dumps(self.as_dict(), sort_keys=True)),
            ),
        )


def _u(rng: np.random.Generator, name: str) -> float:
    r = RANGES[name]
    return float(rng.uniform(r.lo, r.hi))


def draw_world(seed: int) -> WorldParams:
    """World ``seed`` of the family (the same seed, the same world)."""
    if seed < 0:
        raise ConfigError(f"world seed: must be ≥ 0, got {seed}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, _WORLD_STREAM]))
    w, h = _u(rng, "width_m"), _u(rng, "height_m")
    laps = int(rng.integers(int(RANGES["laps"].lo), int(RANGES["laps"].hi) + 1))
    direction = "ccw" if rng.random() < 0.5 else "cw"
    follow = min(_u(rng, "follow_distance_m"), 0.5 * min(w, h) - 0.1)
    m = RANGES["start_margin_m"].lo
    start = (
        float(rng.uniform(m, w - m)),
        float(rng.uniform(m, h - m)),
        float(rng.uniform(-math.pi, math.pi)),
    )
    scene = "lab" if rng.random() < 0.5 else "facade"
    # scanner: a sample-rate mode, then a scan rate whose step is inside the kept span
    fs = RANGES["sample_rate_hz"].lo if rng.random() < 0.5 else RANGES["sample_rate_hz"].hi
    step_lo, step_hi = RANGES["scan_step_deg"].lo, RANGES["scan_step_deg"].hi
    f_lo = max(RANGES["scan_hz"].lo, step_lo * fs / 360.0)
    f_hi = min(RANGES["scan_hz"].hi, step_hi * fs / 360.0)
    scan_hz = float(rng.uniform(f_lo, f_hi))
    n_rays = round(fs / scan_hz)
    step = 360.0 / n_rays
    jitter = math.radians(_u(rng, "angle_jitter_deg")) if rng.random() < 0.5 else 0.0
    laser_h = _u(rng, "laser_height_m")
    br = RANGES["bracket_error_rad"]
    bracket = tuple(
        float(np.clip(rng.normal(0.0, BRACKET_STD_RAD), br.lo, br.hi)) for _ in range(3)
    )
    # frame profile
    face_h, top_w = _u(rng, "face_height_m"), _u(rng, "top_width_m")
    edge = ("square", "bevel", "round")[int(rng.integers(3))]
    edge_m = min(_u(rng, "top_edge_m"), 0.45 * min(face_h, top_w)) if edge != "square" else 0.0
    bead = ("none", "sealant", "gasket")[int(rng.integers(3))]
    bead_m = min(_u(rng, "bead_m"), 0.45 * face_h) if bead != "none" else 0.0
    glass = float(GLASS_THICKNESSES_M[int(rng.integers(len(GLASS_THICKNESSES_M)))])
    profile = FrameProfile(
        face_height_m=face_h,
        top_width_m=top_w,
        top_edge=edge,  # type: ignore[arg-type]
        top_edge_m=edge_m,
        bead=bead,  # type: ignore[arg-type]
        bead_m=bead_m,
        below_glass_m=glass,  # the face continues under the pane's surface over its thickness
    )
    # returns
    beam = _u(rng, "beam_width_rad")
    mixed = _u(rng, "mixed_pixel_prob")
    dark = bool(rng.random() < RANGES["dark_frame_share"].lo)
    frame_drop = _u(rng, "frame_dropout_prob")
    spurious = _u(rng, "spurious_return_prob")
    boxes: list[AxisBox] = []
    n_boxes = int(rng.integers(int(RANGES["clutter_boxes"].hi) + 1))
    for _ in range(n_boxes if scene == "lab" else 0):
        boxes.append(_clutter_box(rng, w, h, top_w))
    return WorldParams(
        seed=seed,
        width_m=w,
        height_m=h,
        laps=laps,
        direction=direction,
        start=start,
        follow_distance_m=follow,
        scene=scene,
        sample_rate_hz=float(fs),
        scan_hz=scan_hz,
        scan_step_deg=step,
        angle_jitter_rad=jitter,
        laser_height_m=laser_h,
        bracket_error_rpy_rad=(bracket[0], bracket[1], bracket[2]),
        profile=profile,
        glass_thickness_m=glass,
        beam_width_rad=beam,
        mixed_pixel_prob=mixed,
        dark_frame=dark,
        frame_dropout_prob=frame_drop,
        spurious_return_prob=spurious,
        clutter_boxes=tuple(boxes),
    )


def _clutter_box(rng: np.random.Generator, w: float, h: float, frame_w: float) -> AxisBox:
    """A box on the lab floor beside one edge, 0.1–0.6 m beyond the frame (window frame)."""
    size = rng.uniform(0.1, 0.4, 2)
    tall = float(rng.uniform(0.05, 0.5))
    gap = frame_w + float(rng.uniform(0.1, 0.6))
    edge = int(rng.integers(4))
    if edge in (0, 2):  # below y = 0 or above y = h
        cx = float(rng.uniform(0.0, w))
        cy = -gap - size[1] / 2 if edge == 0 else h + gap + size[1] / 2
    else:  # right of x = w or left of x = 0
        cy = float(rng.uniform(0.0, h))
        cx = w + gap + size[0] / 2 if edge == 1 else -gap - size[0] / 2
    lo = (cx - size[0] / 2, cy - size[1] / 2, -0.02)
    hi = (cx + size[0] / 2, cy + size[1] / 2, -0.02 + tall)
    return (
        (float(lo[0]), float(lo[1]), float(lo[2])),
        (float(hi[0]), float(hi[1]), float(hi[2])),
    )


def world_config(seed: int) -> SimConfig:
    """The simulator configuration of world ``seed``."""
    return draw_world(seed).sim_config()


def world_params_of(extra: dict[str, str]) -> dict[str, Any] | None:
    """A log's world parameters from its ground-truth notes (None for a non-family log)."""
    text = extra.get("world_params")
    if text is None:
        return None
    try:
        params = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"world_params: not JSON ({exc})") from None
    if not isinstance(params, dict):
        raise ConfigError("world_params: expected a JSON object")
    return params


def far_face_hits(
    profile: FrameProfile,
    laser_height_m: float,
    n_rays: int,
    standoff_m: float,
    band_m: tuple[float, float] = (0.003, 0.06),
) -> dict[int, FloatArray]:
    """Heights (m) where the scan's rays meet the in-band part of a face ``standoff_m`` away.

    The laser (vertical mount, no bracket error or jitter) sits ``laser_height_m``
    above the glass; its rays leave at the fixed angles −π + i·2π/n of the scan.
    The in-band part of the inner face runs from the band floor (or the bead's
    top) to the start of the top edge's bevel or rounding. Keyed by side (+1
    left, −1 right); an empty array is a blind standoff on that side: no ray
    lands on the in-band face, one ray clears the top and the next falls below
    the band.
    """
    lo = max(band_m[0], profile.bead_m)
    hi = min(profile.face_height_m - profile.top_edge_m, band_m[1])
    a = -math.pi + 2.0 * math.pi * np.arange(n_rays) / n_rays
    out: dict[int, FloatArray] = {}
    for side in (1, -1):
        # base_link direction (0, cos a, sin a): left for cos a > 0, right for cos a < 0
        dy, dz = np.cos(a), np.sin(a)
        use = (side * dy > 1e-12) & (dz < 0)
        z = laser_height_m + standoff_m * dz[use] / np.abs(dy[use])
        out[side] = np.sort(z[(z >= lo) & (z <= hi)])
    return out
