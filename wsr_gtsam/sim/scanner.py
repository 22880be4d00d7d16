"""RPLIDAR A2M8 in the vertical mount: ray casting against the scene, one pose per ray.

The head turns while the robot moves: ray ``i`` of a scan stamped ``t`` is cast
from the true pose at ``t + i·time_increment``. Each ray leaves the laser
along its *true* angle (nominal bin + jitter) through the *true* mount (nominal
+ bracket error); the log carries the nominal mount. The robot's own body
blocks the steepest downward rays (they return inside the 0.15 m minimum range,
which the A2 reports as no return). The glass is invisible except for the rare
near-normal return.

Beyond the presets' noise the scanner can make the returns of harder worlds:
mixed pixels (a beam of finite width straddling a depth edge returns a range
between the two surfaces it covers, as a triangulation or time-of-flight
sensor averages them), a dark frame that loses more of its returns, and
spurious returns from something in front of the surface (dust, spray).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from wsr_gtsam.errors import ConfigError
from wsr_gtsam.records import Mount, Scan
from wsr_gtsam.sim.presets import NoiseParams
from wsr_gtsam.sim.robot import Box
from wsr_gtsam.sim.scene import Scene
from wsr_gtsam.types import FloatArray


@dataclass(frozen=True)
class ScannerParams:
    """Scanner settings (A2M8: 0.15–12 m, 10 Hz, 0.45° in 8 k samples/s mode)."""

    resolution_deg: float = 0.45
    rate_hz: float = 10.0
    range_min_m: float = 0.15
    range_max_m: float = 12.0

    def __post_init__(self) -> None:
        if not 0.05 <= self.resolution_deg <= 5.0:
            raise ConfigError(f"scan resolution: expected 0.05–5°, got {self.resolution_deg}")
        if self.rate_hz <= 0:
            raise ConfigError(f"scan rate: must be positive, got {self.rate_hz}")

    @property
    def n_rays(self) -> int:
        """Rays per revolution."""
        return round(360.0 / self.resolution_deg)


def rpy_matrix(roll: float, pitch: float, yaw: float) -> FloatArray:
    """R = Rz(yaw) · Ry(pitch) · Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def ray_boxes(o: FloatArray, d: FloatArray, boxes: tuple[Box, ...]) -> FloatArray:
    """Distance along each ray to the first body box (slab test), inf if none."""
    best = np.full(len(o), np.inf)
    for lo_, hi_ in boxes:
        lo, hi = np.array(lo_), np.array(hi_)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo[None, :] - o) / d
            t2 = (hi[None, :] - o) / d
        parallel = np.abs(d) < 1e-12
        inside = (o >= lo) & (o <= hi)
        t1 = np.where(parallel, np.where(inside, -np.inf, np.inf), t1)
        t2 = np.where(parallel, np.where(inside, np.inf, -np.inf), t2)
        tn = np.max(np.minimum(t1, t2), axis=1)
        tf = np.min(np.maximum(t1, t2), axis=1)
        hit = (tn <= tf) & (tf > 0)
        best = np.where(hit, np.minimum(best, np.maximum(tn, 0.0)), best)
    return best


def _mixed_pixels(
    scene: Scene,
    r: FloatArray,
    a: FloatArray,
    o: FloatArray,
    c: FloatArray,
    s: FloatArray,
    r_true: FloatArray,
    noise: NoiseParams,
    rng: np.random.Generator,
) -> FloatArray:
    """Ranges where a drawn share of the beams return a mix over their footprint (odom rays).

    The beam's two edges are cast ``beam_width_rad / 2`` to either side of its
    centre in the scan plane; where both return, the range is a uniform draw
    between the two edge ranges (between the two surfaces a beam straddles, or
    along a surface hit at a grazing angle), placed on the centre ray. Only
    beams heading down (towards the glass, where the frame is) are drawn.
    """
    pick = np.flatnonzero(rng.random(len(r)) < noise.mixed_pixel_prob)
    frac = rng.random(len(pick))
    if len(pick) == 0:
        return r
    cp, sp = c[pick], s[pick]
    edges = []
    for sign in (-0.5, 0.5):
        a2 = a[pick] + sign * noise.beam_width_rad
        db = np.column_stack([np.cos(a2), np.sin(a2), np.zeros_like(a2)]) @ r_true.T
        d2 = np.column_stack(
            [cp * db[:, 0] - sp * db[:, 1], sp * db[:, 0] + cp * db[:, 1], db[:, 2]]
        )
        down = d2[:, 2] < 0
        e = np.full(len(pick), np.inf)
        if np.any(down):
            e[down] = scene.cast(o[pick][down], d2[down])
        edges.append(e)
    ra, rb = edges
    both = np.isfinite(ra) & np.isfinite(rb) & np.isfinite(r[pick])
    out = r.copy()
    with np.errstate(invalid="ignore"):
        out[pick] = np.where(both, ra + frac * (rb - ra), r[pick])
    return out


def simulate_scans(
    scene: Scene,
    t_traj: FloatArray,
    pose_odom: FloatArray,
    scan_starts_s: FloatArray,
    start_ns: int,
    params: ScannerParams,
    mount: Mount,
    body_boxes: tuple[Box, ...],
    noise: NoiseParams,
    rng: np.random.Generator,
    batch: int = 32,
) -> list[Scan]:
    """Scans starting at ``scan_starts_s`` (s) along a true trajectory (t, (N, 3) odom poses)."""
    n = params.n_rays
    inc = 2.0 * math.pi / n
    scan_time = 1.0 / params.rate_hz
    t_inc = scan_time / n
    angles = -math.pi + inc * np.arange(n)
    r_true = rpy_matrix(*noise.mount_error_rpy_rad) @ mount.matrix()
    t_mount = np.array(mount.translation)
    theta_u = np.unwrap(pose_odom[:, 2])
    out: list[Scan] = []
    for b0 in range(0, len(scan_starts_s), batch):
        starts = scan_starts_s[b0 : b0 + batch]
        nb = len(starts)
        t = (starts[:, None] + t_inc * np.arange(n)[None, :]).ravel()
        a = np.tile(angles, nb)
        if noise.angle_jitter_rad > 0:
            a = a + noise.angle_jitter_rad * rng.standard_normal(len(a))
        d_laser = np.column_stack([np.cos(a), np.sin(a), np.zeros_like(a)])
        d_base = d_laser @ r_true.T
        o_base = np.broadcast_to(t_mount, d_base.shape)
        t_body = ray_boxes(o_base, d_base, body_boxes)
        x = np.interp(t, t_traj, pose_odom[:, 0])
        y = np.interp(t, t_traj, pose_odom[:, 1])
        th = np.interp(t, t_traj, theta_u)
        c, s = np.cos(th), np.sin(th)
        o = np.column_stack(
            [
                x + c * t_mount[0] - s * t_mount[1],
                y + s * t_mount[0] + c * t_mount[1],
                np.full_like(x, t_mount[2]),
            ]
        )
        d = np.column_stack(
            [c * d_base[:, 0] - s * d_base[:, 1], s * d_base[:, 0] + c * d_base[:, 1], d_base[:, 2]]
        )
        if noise.frame_dropout_prob > 0:
            r, on_frame = scene.cast_with_source(o, d)
        else:
            r = scene.cast(o, d)
        if noise.mixed_pixel_prob > 0 and noise.beam_width_rad > 0:
            r = _mixed_pixels(scene, r, a, o, c, s, r_true, noise, rng)
        occluded = t_body < r
        if noise.glass_return_prob > 0:
            cand = rng.random(len(r)) < noise.glass_return_prob
            if np.any(cand):
                tg = np.full(len(r), np.inf)
                tg[cand] = scene.glass_distance(o[cand], d[cand])
                use = cand & (tg < r) & ~occluded
                r = np.where(use, tg, r)
        if noise.spurious_return_prob > 0:
            # something in front of the surface: anywhere between the minimum range and it
            spur = (rng.random(len(r)) < noise.spurious_return_prob) & ~occluded
            far = np.minimum(np.where(np.isfinite(r), r, params.range_max_m), params.range_max_m)
            at = params.range_min_m + rng.random(len(r)) * np.maximum(far - params.range_min_m, 0)
            r = np.where(spur, at, r)
        sigma = noise.range_noise_m + noise.range_noise_frac * np.where(np.isfinite(r), r, 0.0)
        if np.any(sigma > 0):
            r = r + sigma * rng.standard_normal(len(r))
        if noise.range_quantum_m > 0:
            with np.errstate(invalid="ignore"):
                r = np.round(r / noise.range_quantum_m) * noise.range_quantum_m
        bad = occluded | ~np.isfinite(r) | (r < params.range_min_m) | (r > params.range_max_m)
        if noise.dropout_prob > 0:
            bad |= rng.random(len(r)) < noise.dropout_prob
        if noise.frame_dropout_prob > 0:
            bad |= on_frame & (rng.random(len(r)) < noise.frame_dropout_prob)
        r32 = np.where(bad, np.inf, r).astype(np.float32).reshape(nb, n)
        for i in range(nb):
            out.append(
                Scan(
                    stamp_ns=start_ns + round(float(starts[i]) * 1e9),
                    angle_min=-math.pi,
                    angle_increment=inc,
                    time_increment=t_inc,
                    scan_time=scan_time,
                    range_min=params.range_min_m,
                    range_max=params.range_max_m,
                    ranges=r32[i],
                )
            )
    return out
