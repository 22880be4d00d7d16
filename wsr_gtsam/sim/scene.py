"""The simulated world: a window (simple polygon) with a 3D frame, and its surroundings.

Geometry is built in the *window* frame (x, y in the glass plane, z out of the
glass, glass surface at z = 0) and placed in ``odom`` by the robot's first
pose: ``Scene.cast`` takes rays in odom 3D. The frame is a cross-section, a
:class:`FrameProfile` polyline in (outward distance from the inner outline,
height above the glass), swept along the inner outline (the polygon) with
mitred corners; without a profile it is the box of height ``frame_height_m``
and width ``frame_width_m``. Beyond it lies either the paper's lab (the window
on the floor of a room: floor just under the glass, walls, ceiling; optional
clutter boxes on the floor) or an open façade (sky outside, the building's
interior behind the glass). The glass itself is invisible to ``cast`` (and
does not refract); ``glass_distance`` says where a ray crosses the pane so the
scanner can make the occasional glass return.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from wsr_gtsam.errors import ConfigError
from wsr_gtsam.types import FloatArray

SceneKind = Literal["lab", "facade"]
TopEdge = Literal["square", "bevel", "round"]
BeadKind = Literal["none", "sealant", "gasket"]
AxisBox = tuple[tuple[float, float, float], tuple[float, float, float]]
"""An axis-aligned box (lo, hi) in the window frame (m)."""

_EPS = 1e-12


# --------------------------------------------------------------------------- polygons


def signed_area(poly: FloatArray) -> float:
    """Shoelace area (m²), positive for a counter-clockwise polygon."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _segments_intersect(a: FloatArray, b: FloatArray, c: FloatArray, d: FloatArray) -> bool:
    def orient(p: FloatArray, q: FloatArray, r: FloatArray) -> float:
        return float((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))

    o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
    return o1 * o2 < 0 and o3 * o4 < 0


def validate_polygon(corners: FloatArray, what: str = "window") -> FloatArray:
    """Check a simple polygon with straight edges; return it counter-clockwise (M, 2)."""
    poly = np.asarray(corners, dtype=float)
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
        raise ConfigError(f"{what}: need at least 3 corners (x, y), got shape {poly.shape}")
    if not np.all(np.isfinite(poly)):
        raise ConfigError(f"{what}: corners must be finite")
    edges = np.roll(poly, -1, axis=0) - poly
    if np.any(np.hypot(edges[:, 0], edges[:, 1]) < 1e-6):
        raise ConfigError(f"{what}: two consecutive corners coincide")
    m = len(poly)
    for i in range(m):
        for j in range(i + 2, m):
            if i == 0 and j == m - 1:
                continue
            if _segments_intersect(poly[i], poly[(i + 1) % m], poly[j], poly[(j + 1) % m]):
                raise ConfigError(f"{what}: edges {i} and {j} cross; the polygon is not simple")
    area = signed_area(poly)
    if abs(area) < 1e-6:
        raise ConfigError(f"{what}: polygon has no area")
    return poly if area > 0 else poly[::-1].copy()


def offset_polygon(poly: FloatArray, distance: float, what: str = "window") -> FloatArray:
    """Mitred offset of a CCW polygon: ``distance`` > 0 outward, < 0 inward (m).

    Raises ConfigError when the offset turns an edge over (the polygon is too
    small, or has a too narrow part, for that distance).
    """
    edges = np.roll(poly, -1, axis=0) - poly
    lengths = np.hypot(edges[:, 0], edges[:, 1])
    tangents = edges / lengths[:, None]
    normals = np.column_stack([tangents[:, 1], -tangents[:, 0]])  # outward for CCW
    out = np.empty_like(poly)
    m = len(poly)
    for i in range(m):
        # corner i joins edge i-1 and edge i; intersect their offset lines
        n0, n1 = normals[i - 1], normals[i]
        t0, t1 = tangents[i - 1], tangents[i]
        p0 = poly[i] + distance * n0
        p1 = poly[i] + distance * n1
        cross = t0[0] * t1[1] - t0[1] * t1[0]
        if abs(cross) < 1e-9:  # collinear edges: the offsets coincide
            out[i] = p1
            continue
        s = ((p1[0] - p0[0]) * t1[1] - (p1[1] - p0[1]) * t1[0]) / cross
        out[i] = p0 + s * t0
    new_edges = np.roll(out, -1, axis=0) - out
    if np.any(np.einsum("ij,ij->i", new_edges, edges) <= 0):
        raise ConfigError(
            f"{what}: offsetting by {distance:+.3f} m turns an edge over; "
            "the window is too small or too narrow for that distance"
        )
    return out


def points_in_polygon(xy: FloatArray, poly: FloatArray) -> npt.NDArray[np.bool_]:
    """Even-odd test of (N, 2) points against a polygon (M, 2)."""
    x, y = xy[:, 0:1], xy[:, 1:2]
    ax, ay = poly[:, 0][None, :], poly[:, 1][None, :]
    bx, by = np.roll(poly[:, 0], -1)[None, :], np.roll(poly[:, 1], -1)[None, :]
    straddle = (ay > y) != (by > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = ax + (y - ay) * (bx - ax) / (by - ay)
    crossings = straddle & (x < xc)
    return np.asarray(np.count_nonzero(crossings, axis=1) % 2 == 1)


# --------------------------------------------------------------------------- ray casting


def ray_triangles(
    origins: FloatArray, directions: FloatArray, tris: FloatArray, chunk: int = 8192
) -> FloatArray:
    """Möller–Trumbore: distance along each ray to the nearest of ``tris`` (K, 3, 3); inf if none.

    ``directions`` need not be unit; the result is in units of ``|direction|``.
    """
    n = len(origins)
    best = np.full(n, np.inf)
    if len(tris) == 0 or n == 0:
        return best
    v0 = tris[:, 0, :]
    e1 = tris[:, 1, :] - v0
    e2 = tris[:, 2, :] - v0
    for a in range(0, n, chunk):
        o = origins[a : a + chunk, None, :]
        d = directions[a : a + chunk, None, :]
        p = np.cross(d, e2[None, :, :])
        det = np.einsum("nkj,kj->nk", p, e1)
        ok = np.abs(det) > _EPS
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = o - v0[None, :, :]
        u = np.einsum("nkj,nkj->nk", s, p) * inv
        q = np.cross(s, e1[None, :, :])
        v = np.einsum("nkj,nkj->nk", d, q) * inv
        t = np.einsum("nkj,kj->nk", q, e2) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
        t = np.where(hit, t, np.inf)
        best[a : a + chunk] = t.min(axis=1)
    return best


def ray_box_exit(
    origins: FloatArray, directions: FloatArray, lo: FloatArray, hi: FloatArray
) -> FloatArray:
    """Distance at which rays starting inside the box [lo, hi] leave it (inf if never)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(directions > 0, hi[None, :], lo[None, :])
        t = (bound - origins) / directions
    t = np.where(np.abs(directions) > _EPS, t, np.inf)
    return np.asarray(t.min(axis=1))


def _quad(a: FloatArray, b: FloatArray, c: FloatArray, d: FloatArray) -> list[FloatArray]:
    return [np.stack([a, b, c]), np.stack([a, c, d])]


def _arc(
    center: tuple[float, float], radius: float, a0: float, a1: float, n: int
) -> list[tuple[float, float]]:
    """Points of a circular arc from angle a0 to a1 (rad), both ends included."""
    return [
        (center[0] + radius * math.cos(a), center[1] + radius * math.sin(a))
        for a in np.linspace(a0, a1, n + 1)
    ]


@dataclass(frozen=True)
class FrameProfile:
    """Cross-section of the window frame, swept along the inner outline (m).

    Coordinates (u, z): u outward from the inner outline (the line where the
    frame's inner face meets the glass plane), z above the glass surface. The
    inner face rises from ``below_glass_m`` under the glass plane (the frame's
    part under the pane's surface, seen through the glass) to
    ``face_height_m``; its top edge is square, bevelled (a 45° chamfer of
    ``top_edge_m``) or rounded (radius ``top_edge_m``); the top runs
    ``top_width_m`` outward, then the outer face drops to the base. In the
    glass corner an optional bead of leg ``bead_m``: ``sealant`` (a concave
    tooled fillet) or ``gasket`` (a convex rubber lip).
    """

    face_height_m: float
    top_width_m: float
    top_edge: TopEdge = "square"
    top_edge_m: float = 0.0
    bead: BeadKind = "none"
    bead_m: float = 0.0
    below_glass_m: float = 0.0
    arc_segments: int = 4

    def __post_init__(self) -> None:
        h, w = self.face_height_m, self.top_width_m
        if not (h > 0 and w > 0):
            raise ConfigError("frame profile: face height and top width must be positive")
        if self.top_edge not in ("square", "bevel", "round"):
            raise ConfigError(f"frame profile: unknown top edge {self.top_edge!r}")
        if self.bead not in ("none", "sealant", "gasket"):
            raise ConfigError(f"frame profile: unknown bead {self.bead!r}")
        if self.top_edge != "square" and not 0 < self.top_edge_m < 0.5 * min(h, w):
            raise ConfigError("frame profile: top edge size must be in (0, half the face)")
        if self.bead != "none" and not 0 < self.bead_m < 0.5 * h:
            raise ConfigError("frame profile: bead size must be in (0, half the face height)")
        if self.below_glass_m < 0 or self.arc_segments < 1:
            raise ConfigError("frame profile: below_glass_m ≥ 0 and arc_segments ≥ 1 required")

    def polyline(self, base_z_m: float) -> FloatArray:
        """The profile's vertices (K, 2) as (u, z), inner face first, outer face last.

        ``base_z_m`` is where the outer face ends (the lab floor, or the
        glass underside on a façade).
        """
        h, w, e, b, n = (
            self.face_height_m,
            self.top_width_m,
            self.top_edge_m,
            self.bead_m,
            self.arc_segments,
        )
        below = -self.below_glass_m if self.below_glass_m > 0 else 0.0
        pts: list[tuple[float, float]] = [(0.0, below)]
        if self.bead == "none":
            if self.below_glass_m > 0:
                pts.append((0.0, 0.0))
        else:
            if self.below_glass_m > 0:
                pts.append((0.0, 0.0))
            pts.append((-b, 0.0))
            if self.bead == "sealant":  # concave: centre off the face, over the glass
                pts += _arc((-b, b), b, -0.5 * math.pi, 0.0, n)[1:]
            else:  # gasket: convex lip about the glass corner
                pts += _arc((0.0, 0.0), b, math.pi, 0.5 * math.pi, n)[1:]
        if self.top_edge == "square":
            pts.append((0.0, h))
        elif self.top_edge == "bevel":
            pts += [(0.0, h - e), (e, h)]
        else:
            pts += _arc((e, h - e), e, math.pi, 0.5 * math.pi, n)
        pts += [(w, h), (w, base_z_m)]
        return np.array(pts, dtype=float)

    @property
    def top_z_m(self) -> float:
        """Highest point of the profile above the glass (m)."""
        return self.face_height_m


def ray_aabb(o: FloatArray, d: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Distance along each ray to the axis-aligned box [lo, hi] (slab test); inf if missed."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo[None, :] - o) / d
        t2 = (hi[None, :] - o) / d
    parallel = np.abs(d) < _EPS
    inside = (o >= lo) & (o <= hi)
    # a ray parallel to a slab: unbounded inside it, never entering it outside
    t1 = np.where(parallel, np.where(inside, -np.inf, np.inf), t1)
    t2 = np.where(parallel, np.inf, t2)
    tn = np.max(np.minimum(t1, t2), axis=1)
    tf = np.min(np.maximum(t1, t2), axis=1)
    hit = (tn <= tf) & (tf > 1e-9)
    return np.where(hit, np.maximum(tn, 0.0), np.inf)


@dataclass(frozen=True)
class Scene:
    """Window, frame and surroundings; the window frame placed in odom by ``window_from_odom``.

    ``corners_window`` is the inner outline (CCW, window frame, m);
    ``window_from_odom`` = (x, y, θ) of the odom origin (the robot's first
    pose) in the window frame. ``profile`` is the frame's cross-section (None:
    the box of ``frame_height_m`` × ``frame_width_m``; with a profile those two
    are set to its face height and top width); ``clutter_boxes`` are opaque
    boxes (window frame) outside the frame.
    """

    corners_window: FloatArray
    window_from_odom: tuple[float, float, float]
    kind: SceneKind = "lab"
    frame_height_m: float = 0.03
    frame_width_m: float = 0.05
    floor_z_m: float = -0.02  # lab: the pane lies on trestles 2 cm above the floor
    ceiling_z_m: float = 2.6
    room_margin_m: tuple[float, float, float, float] = (1.5, 2.0, 1.2, 1.8)  # -x, +x, -y, +y
    facade_depth_m: float = 4.5  # facade: interior back wall behind the glass
    profile: FrameProfile | None = None
    clutter_boxes: tuple[AxisBox, ...] = ()

    def __post_init__(self) -> None:
        poly = validate_polygon(self.corners_window)
        object.__setattr__(self, "corners_window", poly)
        if self.kind not in ("lab", "facade"):
            raise ConfigError(f"scene: expected 'lab' or 'facade', got {self.kind!r}")
        if self.profile is None:
            if not (self.frame_height_m > 0 and self.frame_width_m > 0):
                raise ConfigError("scene: frame height and width must be positive")
            profile = FrameProfile(self.frame_height_m, self.frame_width_m)
            object.__setattr__(self, "profile", profile)
        else:
            profile = self.profile
            object.__setattr__(self, "frame_height_m", profile.face_height_m)
            object.__setattr__(self, "frame_width_m", profile.top_width_m)
        base = self.floor_z_m if self.kind == "lab" else min(0.0, -profile.below_glass_m)
        section = profile.polyline(base)
        outer = offset_polygon(poly, profile.top_width_m, "window frame")
        object.__setattr__(self, "_outer", outer)
        object.__setattr__(self, "_section", section)
        tris = self._frame_triangles(poly, section)
        object.__setattr__(self, "_tris", tris)
        # the triangles of each outline edge (a run of the array) and their bounding box
        per_edge = len(tris) // len(poly)
        groups = []
        for i in range(len(poly)):
            g = tris[i * per_edge : (i + 1) * per_edge]
            pts = g.reshape(-1, 3)
            groups.append((g, pts.min(axis=0) - 1e-6, pts.max(axis=0) + 1e-6))
        object.__setattr__(self, "_edge_groups", groups)
        object.__setattr__(self, "_z_range", (float(section[:, 1].min()), profile.top_z_m))
        object.__setattr__(self, "_clear", self._clear_region(poly, section))

    # ------------------------------------------------------------------ geometry

    def _frame_triangles(self, inner: FloatArray, section: FloatArray) -> FloatArray:
        """Triangles of the profile ``section`` (K, 2) swept along ``inner``, edge by edge."""
        rings: list[FloatArray] = []
        offsets: dict[float, FloatArray] = {0.0: inner}
        for u, z in section:
            u = float(u)
            if u not in offsets:
                offsets[u] = offset_polygon(inner, u, "window frame")
            ring = offsets[u]
            rings.append(np.column_stack([ring, np.full(len(ring), float(z))]))
        tris: list[FloatArray] = []
        m = len(inner)
        for i in range(m):
            j = (i + 1) % m
            for k in range(len(rings) - 1):
                a, b = rings[k], rings[k + 1]
                tris += _quad(a[i], a[j], b[j], b[i])
        return np.array(tris)

    @staticmethod
    def _clear_region(inner: FloatArray, section: FloatArray) -> FloatArray | None:
        """A convex polygon inside which no frame surface lies (None if the outline is not convex).

        A ray whose stretch between the frame's top and bottom heights starts and
        ends inside it cannot meet the frame: the ray caster skips it.
        """
        edges = np.roll(inner, -1, axis=0) - inner
        turns = edges[:, 0] * np.roll(edges[:, 1], -1) - edges[:, 1] * np.roll(edges[:, 0], -1)
        if np.any(turns <= 0):
            return None
        try:
            return offset_polygon(inner, float(section[:, 0].min()) - 1e-3)
        except ConfigError:
            return None

    @property
    def section(self) -> FloatArray:
        """The frame's cross-section (K, 2) as swept: (u outward, z up), m."""
        return np.asarray(self._section)  # type: ignore[attr-defined]

    @property
    def corners_odom(self) -> FloatArray:
        """Inner outline of the frame in odom (CCW, m): the ``WindowTruth`` corners."""
        return self.window_to_odom_xy(self.corners_window)

    @property
    def outer_corners_window(self) -> FloatArray:
        """Outer outline of the frame top (window frame, m)."""
        return np.asarray(self._outer)  # type: ignore[attr-defined]

    def window_to_odom_xy(self, xy: FloatArray) -> FloatArray:
        """Points (N, 2) window frame → odom."""
        x0, y0, th = self.window_from_odom
        c, s = np.cos(th), np.sin(th)
        d = np.asarray(xy, dtype=float) - np.array([x0, y0])
        return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])

    def odom_to_window_xy(self, xy: FloatArray) -> FloatArray:
        """Points (N, 2) odom → window frame."""
        x0, y0, th = self.window_from_odom
        c, s = np.cos(th), np.sin(th)
        p = np.asarray(xy, dtype=float)
        return np.column_stack([c * p[:, 0] - s * p[:, 1] + x0, s * p[:, 0] + c * p[:, 1] + y0])

    def _to_window(
        self, origins: FloatArray, directions: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        o = np.asarray(origins, dtype=float)
        d = np.asarray(directions, dtype=float)
        if o.ndim != 2 or o.shape[1] != 3 or d.shape != o.shape:
            raise ConfigError(
                f"scene.cast: expected (N, 3) origins and directions, got {o.shape}, {d.shape}"
            )
        ow = np.column_stack([self.odom_to_window_xy(o[:, :2]), o[:, 2]])
        th = self.window_from_odom[2]
        c, s = np.cos(th), np.sin(th)
        dw = np.column_stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]])
        return ow, dw

    # ------------------------------------------------------------------ casting

    def cast(self, origins: FloatArray, directions: FloatArray) -> FloatArray:
        """Range (in units of |direction|) to the first opaque surface; inf where none.

        Rays in odom 3D, (N, 3) each. The glass is transparent here.
        """
        return self.cast_with_source(origins, directions)[0]

    def cast_with_source(
        self, origins: FloatArray, directions: FloatArray
    ) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """``cast``'s ranges and, per ray, whether the first surface hit is the frame."""
        o, d = self._to_window(origins, directions)
        t = np.full(len(o), np.inf)
        # only rays that can reach the frame's height band are tested against it
        zlo = self.floor_z_m if self.kind == "lab" else 0.0
        zlo = min(zlo, self._z_range[0])  # type: ignore[attr-defined]
        h = self.frame_height_m
        may = ~(((o[:, 2] > h) & (d[:, 2] >= 0)) | ((o[:, 2] < zlo) & (d[:, 2] <= 0)))
        clear = self._clear  # type: ignore[attr-defined]
        if clear is not None:
            # rays coming down from above the frame: skip those that cross the frame's
            # heights well inside the outline (most of a scan's downward rays)
            down = np.flatnonzero(may & (o[:, 2] > h) & (d[:, 2] < 0))
            if len(down):
                od, dd = o[down], d[down]
                t_top = (h - od[:, 2]) / dd[:, 2]
                t_bot = (zlo - od[:, 2]) / dd[:, 2]
                p_top = od[:, :2] + t_top[:, None] * dd[:, :2]
                p_bot = od[:, :2] + t_bot[:, None] * dd[:, :2]
                inside = points_in_polygon(p_top, clear) & points_in_polygon(p_bot, clear)
                may[down[inside]] = False
        if np.any(may):
            t[may] = self._frame_hits(o[may], d[may])
        rest = self._surroundings(o, d)
        return np.minimum(t, rest), t <= rest

    def _frame_hits(self, o: FloatArray, d: FloatArray) -> FloatArray:
        """Nearest frame hit per ray (an edge's triangles tested only if its box is met)."""
        t = np.full(len(o), np.inf)
        for tris, lo, hi in self._edge_groups:  # type: ignore[attr-defined]
            near = np.flatnonzero(np.isfinite(ray_aabb(o, d, lo, hi)))
            if len(near):
                t[near] = np.minimum(t[near], ray_triangles(o[near], d[near], tris))
        return t

    def _clutter(self, o: FloatArray, d: FloatArray) -> FloatArray:
        t = np.full(len(o), np.inf)
        for lo, hi in self.clutter_boxes:
            t = np.minimum(t, ray_aabb(o, d, np.array(lo, dtype=float), np.array(hi, dtype=float)))
        return t

    def _surroundings(self, o: FloatArray, d: FloatArray) -> FloatArray:
        if self.clutter_boxes:
            return np.minimum(self._room(o, d), self._clutter(o, d))
        return self._room(o, d)

    def _room(self, o: FloatArray, d: FloatArray) -> FloatArray:
        xmin, ymin = self.corners_window.min(axis=0)
        xmax, ymax = self.corners_window.max(axis=0)
        mx0, mx1, my0, my1 = self.room_margin_m
        if self.kind == "lab":
            lo = np.array([xmin - mx0, ymin - my0, self.floor_z_m])
            hi = np.array([xmax + mx1, ymax + my1, self.ceiling_z_m])
            return ray_box_exit(o, d, lo, hi)
        # façade: sky outside (no return); behind the glass the building's interior
        t = np.full(len(o), np.inf)
        down = (d[:, 2] < -_EPS) & (o[:, 2] > 0)
        if not np.any(down):
            return t
        od, dd = o[down], d[down]
        t0 = -od[:, 2] / dd[:, 2]
        p0 = od + t0[:, None] * dd
        # floor slab below the sill and ceiling slab above the head: an opaque
        # spandrel panel 5 cm behind the glass
        y_lo, y_hi = ymin - 0.6, ymax + 0.5
        spandrel = (p0[:, 1] < y_lo) | (p0[:, 1] > y_hi)
        lo = np.array([xmin - 20.0, y_lo, -self.facade_depth_m])
        hi = np.array([xmax + 20.0, y_hi, 0.0 + 1e-9])
        t_in = t0 + ray_box_exit(p0, dd, lo, hi)
        t_sp = (-0.05 - od[:, 2]) / dd[:, 2]
        t[down] = np.where(spandrel, t_sp, t_in)
        return t

    def glass_distance(self, origins: FloatArray, directions: FloatArray) -> FloatArray:
        """Range at which each ray (odom) crosses the pane inside the inner outline; inf if not."""
        o, d = self._to_window(origins, directions)
        t = np.full(len(o), np.inf)
        down = (d[:, 2] < -_EPS) & (o[:, 2] > 0)
        if np.any(down):
            t0 = -o[down, 2] / d[down, 2]
            p = o[down, :2] + t0[:, None] * d[down, :2]
            t[down] = np.where(points_in_polygon(p, self.corners_window), t0, np.inf)
        return t
