"""A small exact ray-caster for the scan/dots/shape tests (independent of the simulator).

World = ``odom``: the glass is z = 0; the window's inner outline is a simple polygon
(CCW). The frame is a vertical inner face from z = 0 to ``height`` along every edge,
topped by a flat strip ``width`` wide at z = ``height`` outside the outline. Below
the glass (which the laser sees through) lies a floor at z = −0.01; a square room's
walls stand ``room_half_m`` from the window's centre (clutter in the frame band).

The robot drives a lap along the outline, ``inset`` inside it, turning in place at
the corners (frame on the right for ``ccw``, on the left for ``cw``). Each ray is
cast from the exact pose at its own instant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wsr_gtsam.records import Mount, Scan

FLOOR_Z = -0.01


def rectangle(width: float, height: float) -> np.ndarray:
    """CCW rectangle corners with the lower-left corner at the origin."""
    return np.array([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]])


def l_shape() -> np.ndarray:
    """CCW L-shaped outline: 1.2 × 1.4 m with a 0.6 × 0.7 m notch (one reflex corner)."""
    return np.array([[0.0, 0.0], [1.2, 0.0], [1.2, 0.7], [0.6, 0.7], [0.6, 1.4], [0.0, 1.4]])


def _wrap(a: np.ndarray | float) -> np.ndarray:
    return np.angle(np.exp(1j * np.asarray(a)))


def inset_polygon(corners: np.ndarray, inset: float) -> np.ndarray:
    """Offset a CCW polygon inward by ``inset`` (edges moved, neighbours intersected)."""
    n = len(corners)
    out = np.empty_like(corners)
    for i in range(n):
        p0, p1, p2 = corners[i - 1], corners[i], corners[(i + 1) % n]
        d1 = (p1 - p0) / np.linalg.norm(p1 - p0)
        d2 = (p2 - p1) / np.linalg.norm(p2 - p1)
        n1 = np.array([-d1[1], d1[0]])
        n2 = np.array([-d2[1], d2[0]])
        a = np.array([n1, n2])
        b = np.array([n1 @ p0 + inset, n2 @ p1 + inset])
        out[i] = np.linalg.solve(a, b)
    return out


@dataclass
class Trajectory:
    """Piecewise-linear (x, y, unwrapped θ) in time: straight runs and turns in place."""

    t: np.ndarray  # (K,) s, breakpoints
    poses: np.ndarray  # (K, 3) θ unwrapped

    def at(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        out = np.stack([np.interp(t, self.t, self.poses[:, j]) for j in range(3)], axis=1)
        out[:, 2] = _wrap(out[:, 2])
        return out


def lap_trajectory(
    corners: np.ndarray,
    *,
    inset: float = 0.15,
    direction: str = "ccw",
    laps: int = 1,
    v: float = 0.2,
    omega: float = 1.0,
    start_fraction: float = 0.5,
) -> Trajectory:
    """Laps along the inset outline, starting ``start_fraction`` along the first edge."""
    path = inset_polygon(corners, inset)
    if direction == "cw":
        path = path[::-1]
    n = len(path)
    start = path[0] + start_fraction * (path[1] - path[0])
    pts = [start, *[path[(i + 1) % n] for i in range(n)] * laps, start]
    # The last entry closes the lap back at the start point along edge 0.
    ts, poses = [0.0], []
    heading = float(np.arctan2(*(path[1] - path[0])[::-1]))
    poses.append([start[0], start[1], heading])
    for i in range(1, len(pts)):
        p0 = np.array(poses[-1][:2])
        p1 = pts[i]
        seg = p1 - p0
        want = float(np.arctan2(seg[1], seg[0]))
        dtheta = float(_wrap(want - heading))
        if abs(dtheta) > 1e-9:
            heading += dtheta
            ts.append(ts[-1] + abs(dtheta) / omega)
            poses.append([p0[0], p0[1], heading])
        ts.append(ts[-1] + np.linalg.norm(seg) / v)
        poses.append([p1[0], p1[1], heading])
    return Trajectory(np.array(ts), np.array(poses))


@dataclass
class SyntheticLog:
    scans: list[Scan]
    pose_stamps_ns: np.ndarray  # full-rate true poses (and every breakpoint)
    poses: np.ndarray
    corners: np.ndarray
    mount: Mount


def _point_in_polygon(q: np.ndarray, poly: np.ndarray) -> np.ndarray:
    x, y = q[:, 0], q[:, 1]
    inside = np.zeros(len(q), dtype=bool)
    n = len(poly)
    for i in range(n):
        (x0, y0), (x1, y1) = poly[i], poly[(i + 1) % n]
        cond = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= cond & (x < xc)
    return inside


def _dist_to_outline(q: np.ndarray, poly: np.ndarray) -> np.ndarray:
    d = np.full(len(q), np.inf)
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ab = b - a
        s = np.clip(((q - a) @ ab) / (ab @ ab), 0.0, 1.0)
        d = np.minimum(d, np.linalg.norm(q - (a + s[:, None] * ab), axis=1))
    return d


def cast(
    origins: np.ndarray,
    dirs: np.ndarray,
    corners: np.ndarray,
    *,
    height: float = 0.03,
    width: float = 0.05,
    room_half_m: float | None = 2.5,
) -> np.ndarray:
    """Ranges (N,) of rays (unit ``dirs``) from ``origins`` (N, 3); inf where nothing is hit."""
    best = np.full(len(origins), np.inf)
    n = len(corners)
    with np.errstate(divide="ignore", invalid="ignore"):
        for i in range(n):  # inner faces, seen from inside only
            a, b = corners[i], corners[(i + 1) % n]
            e = (b - a) / np.linalg.norm(b - a)
            nin = np.array([-e[1], e[0]])
            den = dirs[:, :2] @ nin
            t = ((a - origins[:, :2]) @ nin) / den
            q = origins + t[:, None] * dirs
            s = (q[:, :2] - a) @ e
            ok = (den < 0) & (t > 0) & (s >= 0) & (s <= np.linalg.norm(b - a))
            ok &= (q[:, 2] >= 0) & (q[:, 2] <= height)
            best = np.where(ok & (t < best), t, best)
        t = (height - origins[:, 2]) / dirs[:, 2]  # the frame's top strip
        q = origins + t[:, None] * dirs
        ok = (t > 0) & ~_point_in_polygon(q[:, :2], corners)
        ok &= _dist_to_outline(q[:, :2], corners) <= width
        best = np.where(ok & (t < best), t, best)
        t = (FLOOR_Z - origins[:, 2]) / dirs[:, 2]  # floor beneath the glass
        best = np.where((t > 0) & (t < best), t, best)
        if room_half_m is not None:
            c = corners.mean(axis=0)
            for axis in (0, 1):
                for sign in (-1.0, 1.0):
                    wall = c[axis] + sign * room_half_m
                    t = (wall - origins[:, axis]) / dirs[:, axis]
                    z = origins[:, 2] + t * dirs[:, 2]
                    ok = (t > 0) & (z >= FLOOR_Z) & (z <= 2.5)
                    best = np.where(ok & (t < best), t, best)
    return best


def synthetic_log(
    corners: np.ndarray,
    *,
    mount: Mount | None = None,
    direction: str = "ccw",
    laps: int = 1,
    inset: float = 0.15,
    n_rays: int = 360,
    scan_rate_hz: float = 10.0,
    pose_rate_hz: float = 100.0,
    height: float = 0.03,
    range_max: float = 12.0,
    room_half_m: float | None = 2.5,
    t0_ns: int = 1_700_000_000_000_000_000,
) -> SyntheticLog:
    """Scans (each ray from its exact pose) and full-rate true poses for laps of ``corners``."""
    mount = mount or Mount()
    traj = lap_trajectory(corners, inset=inset, direction=direction, laps=laps)
    duration = float(traj.t[-1])
    r_mount = mount.matrix()
    t_mount = np.asarray(mount.translation)
    scan_time = 1.0 / scan_rate_hz
    dt_ray = scan_time / n_rays
    angles = -np.pi + 2 * np.pi * np.arange(n_rays) / n_rays
    dirs_laser = np.stack([np.cos(angles), np.sin(angles), np.zeros(n_rays)], axis=1)
    dirs_base = dirs_laser @ r_mount.T
    scans: list[Scan] = []
    n_scans = int((duration - scan_time) * scan_rate_hz)
    for k in range(n_scans):
        ts = k * scan_time + dt_ray * np.arange(n_rays)
        # Ray instants rounded to integer ns exactly as scan_points_base computes them.
        stamp_ns = t0_ns + round(k * scan_time * 1e9)
        ray_ns = stamp_ns + np.round(np.arange(n_rays) * dt_ray * 1e9).astype(np.int64)
        ts = (ray_ns - t0_ns) * 1e-9
        p = traj.at(ts)
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        rot = np.zeros((n_rays, 3, 3))
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
        origins = np.einsum("nij,j->ni", rot, t_mount) + np.column_stack(
            [p[:, :2], np.zeros(n_rays)]
        )
        dirs = np.einsum("nij,nj->ni", rot, dirs_base)
        r = cast(origins, dirs, corners, height=height, room_half_m=room_half_m)
        r = np.where(r > range_max, np.inf, r)
        scans.append(
            Scan(
                stamp_ns=stamp_ns,
                angle_min=float(angles[0]),
                angle_increment=float(2 * np.pi / n_rays),
                time_increment=dt_ray,
                scan_time=scan_time,
                range_min=0.15,
                range_max=range_max,
                ranges=r.astype(np.float32),
            )
        )
    t_pose = np.union1d(np.arange(0.0, duration, 1.0 / pose_rate_hz), traj.t)
    pose_ns = t0_ns + np.round(t_pose * 1e9).astype(np.int64)
    return SyntheticLog(scans, pose_ns, traj.at((pose_ns - t0_ns) * 1e-9), corners, mount)


# --------------------------------------------------------------------------- frame profiles
# One vertical scan across two parallel frame edges, cast exactly in its 2D plane
# (base_link y lateral, z up): what the far-face extraction sees at one standoff.


@dataclass(frozen=True)
class FrameProfile:
    """Cross-section of a frame edge: a polyline of (u, z), m.

    ``u`` runs outward from the true inner face (u = 0) and ``z`` up from the
    glass (z = 0). The glass itself is transparent: a ray that meets z = 0
    inside the window gives no return.
    """

    name: str
    points: tuple[tuple[float, float], ...]


def box_profile(height: float = 0.02, width: float = 0.04) -> FrameProfile:
    """A plain rectangular frame: vertical face, flat top."""
    return FrameProfile("box", ((0.0, 0.0), (0.0, height), (width, height), (width, -0.05)))


def bevel_profile(height: float = 0.025, bevel: float = 0.008, width: float = 0.04) -> FrameProfile:
    """A face whose top edge is chamfered at 45° by ``bevel``."""
    pts = ((0.0, 0.0), (0.0, height - bevel), (bevel, height), (width, height), (width, -0.05))
    return FrameProfile("bevel", pts)


def bead_profile(height: float = 0.02, radius: float = 0.004, width: float = 0.04) -> FrameProfile:
    """A round gasket of ``radius`` on the glass at the face's foot, touching the face."""
    arc_in = [
        (-radius + radius * np.cos(t), radius + radius * np.sin(t))
        for t in np.linspace(1.5 * np.pi, 0.5 * np.pi, 13)
    ]  # from the glass over the bead's inner side to its top
    arc_up = [
        (-radius + radius * np.cos(t), radius + radius * np.sin(t))
        for t in np.linspace(0.5 * np.pi, 0.0, 7)[1:]
    ]  # from its top down to where it touches the face
    pts = (*arc_in, *arc_up, (0.0, height), (width, height), (width, -0.05))
    return FrameProfile("bead", tuple((float(u), float(z)) for u, z in pts))


def profile_scan(
    profile: FrameProfile,
    far_m: float,
    *,
    near_m: float = 0.25,
    step_deg: float = 0.45,
    height_m: float = 0.17,
    phase_rad: float = 0.0,
) -> Scan:
    """A noise-free scan (default vertical mount at ``height_m``) between two frame edges.

    The frame's inner face is ``far_m`` to the left (base_link +y) and ``near_m``
    to the right; ranges are exact, then stored as float32 like a driver's. Rays
    through the glass (z < 0) give no return.
    """
    n = round(360.0 / step_deg)
    inc = 2 * np.pi / n
    a = -np.pi + phase_rad + inc * np.arange(n)
    # default mount: laser x along base_link +y, laser y along +z
    dy, dz = np.cos(a), np.sin(a)
    best = np.full(n, np.inf)
    pts = np.asarray(profile.points, dtype=float)
    for side, face in ((1.0, far_m), (-1.0, near_m)):
        p0 = np.stack([side * (face + pts[:-1, 0]), pts[:-1, 1]], axis=1)  # (S, 2)
        p1 = np.stack([side * (face + pts[1:, 0]), pts[1:, 1]], axis=1)
        e = p1 - p0
        # origin (0, h) + t (dy, dz) = p0 + s e
        den = dy[:, None] * e[None, :, 1] - dz[:, None] * e[None, :, 0]
        wy = p0[None, :, 0] - 0.0
        wz = p0[None, :, 1] - height_m
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (wy * e[None, :, 1] - wz * e[None, :, 0]) / den
            s = (wy * dz[:, None] - wz * dy[:, None]) / den
        ok = (np.abs(den) > 1e-15) & (t > 1e-9) & (s >= 0.0) & (s <= 1.0)
        best = np.minimum(best, np.where(ok, t, np.inf).min(axis=1))
    # a ray that reaches the glass first passes it: nothing behind it within range
    best = np.where(height_m + best * dz < -1e-12, np.inf, best)
    return Scan(
        stamp_ns=0,
        angle_min=float(a[0]),
        angle_increment=float(inc),
        time_increment=0.0,
        scan_time=0.1,
        range_min=0.15,
        range_max=12.0,
        ranges=best.astype(np.float32),
    )
