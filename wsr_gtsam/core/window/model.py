"""The window's variables in the graph: a rectangle ``(W, S)`` or one line per edge.

A rectangle is a ``Pose2`` ``W`` (centre, heading of its first edge pair) plus a
``Vector2`` ``S = (a, b)`` of side lengths along W's x and y, so its right
angles are exact; any other window is one ``Vector2 (α_j, d_j)`` per edge with
outward normal ``n_j = (cos α_j, sin α_j)``: a point on the edge satisfies
``n_j·p = d_j`` (inside: ``n_j·p < d_j``). Also the graph's variable keys
(docs/design.md, The window graph).
"""

from __future__ import annotations

import gtsam
import numpy as np

from wsr_gtsam.core.geometry import rot, wrap_angle
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.types import BoolArray, FloatArray, IntArray

X = gtsam.symbol_shorthand.X
L = gtsam.symbol_shorthand.L
B = gtsam.symbol_shorthand.B
# per edge: the far-face offset F_j (m, along the edge's outward normal) shared by its
# far dots that may lie off the face (docs/design.md, The window graph)
F = gtsam.symbol_shorthand.F
KEY_W = gtsam.symbol("w", 0)
KEY_S = gtsam.symbol("s", 0)
KEY_C = gtsam.symbol("c", 0)
KEY_G = gtsam.symbol("g", 0)  # gyro scale (multiplier on the integrated yaw rate)
KEY_M = gtsam.symbol("m", 0)  # lateral offset of the scan plane at frame height (m, base_link y)
# the laser's mount rotation error (roll, pitch, yaw about base_link x, y, z; rad)
KEY_R = gtsam.symbol("r", 0)

# Rectangle edges in W's frame, counter-clockwise from corner (−a/2, −b/2):
# outward normal angle and which side length (0 → a, 1 → b) sets its distance.
RECT_NORMAL_ANGLE = np.array([-np.pi / 2, 0.0, np.pi / 2, np.pi])
RECT_SIDE_INDEX = np.array([1, 0, 1, 0])
RECT_CORNER_SIGN = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


def key_dim(key: int) -> int:
    """Tangent dimension of a window-graph variable."""
    ch = chr(gtsam.Symbol(key).chr())
    dims = {"x": 3, "w": 3, "c": 3, "s": 2, "l": 2, "b": 1, "g": 1, "m": 1, "r": 3, "f": 1}
    return dims[ch]


def factor_keys(factor: gtsam.NonlinearFactor | gtsam.GaussianFactor) -> tuple[int, ...]:
    """A factor's keys (GTSAM's ``keys()`` is a list, not a dict view)."""
    return tuple(int(q) for q in factor.keys())  # noqa: SIM118


def copy_value(dst: gtsam.Values, src: gtsam.Values, key: int) -> None:
    """Insert ``src``'s value of ``key`` into ``dst`` (the window graph's Pose2 / vector kinds)."""
    if chr(gtsam.Symbol(key).chr()) in "xw":
        dst.insert(key, src.atPose2(key))
    else:
        dst.insert(key, src.atVector(key))


class WindowModel:
    """Window variables in the graph; maps values → lines (n_j, d_j) and corners."""

    kind: str
    n_edges: int

    def insert(self, values: gtsam.Values, corners: FloatArray) -> None:
        raise NotImplementedError

    def lines(self, values: gtsam.Values) -> tuple[FloatArray, FloatArray]:
        """Outward normal angles α (M,) and distances d (M,) in odom."""
        raise NotImplementedError

    def corners(self, values: gtsam.Values) -> FloatArray:
        """(M, 2) counter-clockwise; corner j starts edge j."""
        alpha, d = self.lines(values)
        return _intersections(alpha, d)

    def dot_keys(self, j: int) -> list[int]:
        raise NotImplementedError

    def z_and_jacobian(
        self, values: gtsam.Values, kx: int, j: int, want_j: bool
    ) -> tuple[FloatArray, list[FloatArray]]:
        """z = (n·t − d, R(θ)ᵀn) of edge j at keyframe kx, and ∂z/∂(pose, window vars)."""
        raise NotImplementedError

    def corner_covariances(self, values: gtsam.Values, marginals: gtsam.Marginals) -> FloatArray:
        raise NotImplementedError


FAR_CLASS_M = 0.2  # width of a far-face standoff class (m of range from the laser)
FAR_RANGE_CLASSES = 25  # range classes: 0 … 5 m (the last takes anything farther)
FAR_CLASSES = 2 * FAR_RANGE_CLASSES  # per edge: outward bounds, then inward ones


def far_class(range_m: FloatArray, inward: BoolArray | None = None) -> IntArray:
    """Standoff class of each far dot by its range (m): ``FAR_CLASS_M`` wide bins.

    A blind standoff's bias is set by where the ray grid falls on the face, which
    moves with the standoff: dots seen from one standoff share it, dots seen from
    another have their own. Dots bounded ``inward`` (a bead, the glass corner)
    have classes of their own (``FAR_RANGE_CLASSES`` on).
    """
    c = np.floor(np.asarray(range_m, dtype=float) / FAR_CLASS_M)
    c = np.clip(c, 0, FAR_RANGE_CLASSES - 1).astype(np.int64)
    if inward is not None:
        c = c + FAR_RANGE_CLASSES * np.asarray(inward, dtype=np.int64)
    return np.asarray(c, dtype=np.int64)


def far_key(j: int, c: int) -> int:
    """Key of edge j's far-face offset for standoff class c."""
    return int(F(j * FAR_CLASSES + c))


def insert_far_offsets(values: gtsam.Values, n_edges: int) -> None:
    """Start every edge's far-face offsets F_jc at 0 (m): the far face where the near face is."""
    for j in range(n_edges):
        for c in range(FAR_CLASSES):
            values.insert(far_key(j, c), np.zeros(1))


def far_offsets_of(values: gtsam.Values, edge_of: IntArray, cls: IntArray) -> FloatArray:
    """Each dot's far-face offset F_jc (m, + outward) at its edge and class; 0 where none."""
    out = np.zeros(len(edge_of))
    for i, (j, c) in enumerate(zip(edge_of, cls, strict=True)):
        if j >= 0 and c >= 0 and values.exists(far_key(int(j), int(c))):
            out[i] = float(values.atVector(far_key(int(j), int(c)))[0])
    return out


def meet(a1: float, d1: float, a2: float, d2: float) -> FloatArray:
    """Intersection of the lines n(a1)·p = d1 and n(a2)·p = d2."""
    A = np.array([[np.cos(a1), np.sin(a1)], [np.cos(a2), np.sin(a2)]])
    if abs(np.linalg.det(A)) < 1e-9:
        raise EstimationError("window edges are parallel: no corner between them")
    return np.asarray(np.linalg.solve(A, np.array([d1, d2])), dtype=float)


def _intersections(alpha: FloatArray, d: FloatArray) -> FloatArray:
    m = len(alpha)
    out = np.empty((m, 2))
    for j in range(m):
        i = (j - 1) % m
        A = np.array([[np.cos(alpha[i]), np.sin(alpha[i])], [np.cos(alpha[j]), np.sin(alpha[j])]])
        det = np.linalg.det(A)
        if abs(det) < 1e-9:
            raise EstimationError(f"window edges {i} and {j} are parallel: no corner between them")
        out[j] = np.linalg.solve(A, np.array([d[i], d[j]]))
    return out


def _pose_z(pose: gtsam.Pose2, alpha: float, d: float) -> tuple[FloatArray, FloatArray]:
    """z and ∂z/∂(pose tangent) for a line (α, d)."""
    t = pose.translation()
    th = pose.theta()
    n = np.array([np.cos(alpha), np.sin(alpha)])
    ca, sa = np.cos(alpha - th), np.sin(alpha - th)
    z = np.array([n @ t - d, ca, sa])
    Jx = np.array([[ca, sa, 0.0], [0.0, 0.0, sa], [0.0, 0.0, -ca]])
    return z, Jx


class RectangleModel(WindowModel):
    """W (Pose2: centre, heading of side a) + S = (a, b): exact right angles."""

    kind = "rectangle"
    n_edges = 4

    def insert(self, values: gtsam.Values, corners: FloatArray) -> None:
        c = np.asarray(corners, dtype=float)
        if c.shape != (4, 2):
            raise EstimationError(f"rectangle: need 4 initial corners, got {c.shape}")
        e0 = c[1] - c[0]
        phi = float(np.arctan2(e0[1], e0[0]))
        a = 0.5 * (np.linalg.norm(c[1] - c[0]) + np.linalg.norm(c[2] - c[3]))
        b = 0.5 * (np.linalg.norm(c[2] - c[1]) + np.linalg.norm(c[3] - c[0]))
        ctr = c.mean(axis=0)
        values.insert(KEY_W, gtsam.Pose2(float(ctr[0]), float(ctr[1]), phi))
        values.insert(KEY_S, np.array([a, b]))
        insert_far_offsets(values, self.n_edges)

    def lines(self, values: gtsam.Values) -> tuple[FloatArray, FloatArray]:
        w = values.atPose2(KEY_W)
        s = values.atVector(KEY_S)
        ctr = w.translation()
        alpha = w.theta() + RECT_NORMAL_ANGLE
        n = np.stack([np.cos(alpha), np.sin(alpha)], axis=1)
        d = n @ ctr + 0.5 * s[RECT_SIDE_INDEX]
        return wrap_angle(alpha), d

    def dot_keys(self, j: int) -> list[int]:
        return [KEY_W, KEY_S]

    def z_and_jacobian(
        self, values: gtsam.Values, kx: int, j: int, want_j: bool
    ) -> tuple[FloatArray, list[FloatArray]]:
        pose = values.atPose2(kx)
        w = values.atPose2(KEY_W)
        s = values.atVector(KEY_S)
        ctr = w.translation()
        alpha = w.theta() + RECT_NORMAL_ANGLE[j]
        n = np.array([np.cos(alpha), np.sin(alpha)])
        d = float(n @ ctr + 0.5 * s[RECT_SIDE_INDEX[j]])
        z, Jx = _pose_z(pose, alpha, d)
        if not want_j:
            return z, []
        th = pose.theta()
        t = pose.translation()
        nw = np.array([np.cos(RECT_NORMAL_ANGLE[j]), np.sin(RECT_NORMAL_ANGLE[j])])
        nperp = np.array([-n[1], n[0]])
        Jw = np.zeros((3, 3))
        Jw[0, :2] = -nw  # ∂/∂ centre in W's tangent: −nᵀR(φ)
        Jw[0, 2] = nperp @ (t - ctr)
        Jw[1, 2] = -np.sin(alpha - th)
        Jw[2, 2] = np.cos(alpha - th)
        Js = np.zeros((3, 2))
        Js[0, RECT_SIDE_INDEX[j]] = -0.5
        return z, [Jx, Jw, Js]

    def corner_covariances(self, values: gtsam.Values, marginals: gtsam.Marginals) -> FloatArray:
        w = values.atPose2(KEY_W)
        s = values.atVector(KEY_S)
        R = rot(w.theta())
        keys = gtsam.KeyVector([KEY_W, KEY_S])
        P = marginals.jointMarginalCovariance(keys).fullMatrix()
        out = np.empty((4, 2, 2))
        for i, sg in enumerate(RECT_CORNER_SIGN):
            q = 0.5 * sg * s
            J = np.zeros((2, 5))
            J[:, :2] = R
            J[:, 2] = R @ np.array([-q[1], q[0]])
            J[:, 3] = R @ np.array([0.5 * sg[0], 0.0])
            J[:, 4] = R @ np.array([0.0, 0.5 * sg[1]])
            out[i] = J @ P @ J.T
        return out


class PolygonModel(WindowModel):
    """One line (α_j, d_j) per edge; corners are intersections of consecutive lines."""

    kind = "polygon"

    def __init__(self, n_edges: int) -> None:
        if n_edges < 3:
            raise EstimationError(f"polygon: need ≥ 3 edges, got {n_edges}")
        self.n_edges = n_edges

    def insert(self, values: gtsam.Values, corners: FloatArray) -> None:
        c = np.asarray(corners, dtype=float)
        for j in range(self.n_edges):
            e = c[(j + 1) % self.n_edges] - c[j]
            n = np.array([e[1], -e[0]]) / np.linalg.norm(e)  # outward for CCW corners
            values.insert(L(j), np.array([np.arctan2(n[1], n[0]), float(n @ c[j])]))
        insert_far_offsets(values, self.n_edges)

    def lines(self, values: gtsam.Values) -> tuple[FloatArray, FloatArray]:
        v = np.array([values.atVector(L(j)) for j in range(self.n_edges)])
        return wrap_angle(v[:, 0]), v[:, 1]

    def dot_keys(self, j: int) -> list[int]:
        return [L(j)]

    def z_and_jacobian(
        self, values: gtsam.Values, kx: int, j: int, want_j: bool
    ) -> tuple[FloatArray, list[FloatArray]]:
        pose = values.atPose2(kx)
        alpha, d = values.atVector(L(j))
        z, Jx = _pose_z(pose, float(alpha), float(d))
        if not want_j:
            return z, []
        th = pose.theta()
        t = pose.translation()
        Jl = np.zeros((3, 2))
        Jl[0, 0] = -np.sin(alpha) * t[0] + np.cos(alpha) * t[1]
        Jl[0, 1] = -1.0
        Jl[1, 0] = -np.sin(alpha - th)
        Jl[2, 0] = np.cos(alpha - th)
        return z, [Jx, Jl]

    def corner_covariances(self, values: gtsam.Values, marginals: gtsam.Marginals) -> FloatArray:
        alpha, d = self.lines(values)
        m = self.n_edges
        out = np.empty((m, 2, 2))
        for j in range(m):
            i = (j - 1) % m
            keys = gtsam.KeyVector([L(i), L(j)])
            P = marginals.jointMarginalCovariance(keys).fullMatrix()
            x0 = np.array([alpha[i], d[i], alpha[j], d[j]])

            def corner(x: FloatArray) -> FloatArray:
                return meet(x[0], x[1], x[2], x[3])

            J = np.zeros((2, 4))
            for q in range(4):
                h = 1e-6
                dx = np.zeros(4)
                dx[q] = h
                J[:, q] = (corner(x0 + dx) - corner(x0 - dx)) / (2 * h)
            out[j] = J @ P @ J.T
        return out


def make_window_model(kind: str, n_corners: int) -> WindowModel:
    """The model of a window of ``kind`` (``rectangle``: 4 corners, else a polygon)."""
    if kind == "rectangle":
        if n_corners != 4:
            raise EstimationError(f"rectangle window with {n_corners} corners")
        return RectangleModel()
    return PolygonModel(n_corners)


def poses_of(values: gtsam.Values, n: int) -> FloatArray:
    """Keyframes 0 … n−1 as an (n, 3) array (odom, m, rad)."""
    out = np.empty((n, 3))
    for k in range(n):
        p = values.atPose2(X(k))
        out[k] = (p.x(), p.y(), p.theta())
    return out


def mount_lateral_of(values: gtsam.Values) -> float:
    """The scan plane's lateral offset (m; 0 when not estimated)."""
    return float(values.atVector(KEY_M)[0]) if values.exists(KEY_M) else 0.0


def mount_rotation_of(values: gtsam.Values) -> FloatArray | None:
    """The mount rotation error (roll, pitch, yaw; rad), None when not estimated."""
    return np.asarray(values.atVector(KEY_R), dtype=float) if values.exists(KEY_R) else None
