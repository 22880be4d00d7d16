"""Loops verified and measured by the window frame.

Algorithm 1 ends a loop where the robot comes back near its start and then
assumes the offset ``r`` between the two poses. Here a loop candidate ``(s, e)``
is *measured* instead: the frame dots seen around ``x_s`` and around ``x_e`` —
each set in its own keyframe's frame, placed by the locally accurate initial
(EKF) poses — are aligned by 2D point-to-line ICP, which gives the pose of
``e`` seen from ``s`` and its covariance. A candidate whose dots do not align
is rejected. The along-edge offset on a straight edge is not observable from
the dots; there the EKF's relative pose fills in, with its (large) covariance.

``find_frame_loops`` also finds loops Algorithm 1 misses — one big lap whose
drift keeps ``V`` above ``V_thr``: the return to the start is searched with a
gate that grows with the distance driven, then verified by alignment.

Pure math: no files, no ROS messages, no Rerun.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from wsr_gtsam.config.schema import Config
from wsr_gtsam.core.estimate import Loop
from wsr_gtsam.core.geometry import compose_points, relative_pose, to_local, wrap_angle
from wsr_gtsam.core.window.problem import LoopMeasurement, WindowProblem
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.types import FloatArray

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Alignment:
    """Result of aligning a moving cloud onto a reference cloud (2D, m, rad)."""

    pose: FloatArray  # (3,) T with ref ≈ T ⊕ mov
    covariance: FloatArray  # (3, 3) in (x, y, θ) of T
    rms_m: float  # RMS point-to-line distance of the inliers
    inlier_fraction: float
    n_pairs: int
    iterations: int
    converged: bool


def normals(points: FloatArray, radius_m: float = 0.03, min_neighbours: int = 4) -> FloatArray:
    """Unit normal of the local line through each point (PCA of its neighbours); NaN if too few.

    A point's neighbours are the points within ``radius_m``, itself included;
    every neighbourhood's scatter matrix is summed from the pairs at once and
    all are decomposed in one batched ``eigh``.
    """
    n = len(points)
    out = np.full_like(points, np.nan)
    if n == 0:
        return out
    pairs = cKDTree(points).query_pairs(radius_m, output_type="ndarray")
    own = np.arange(n)
    centre = np.concatenate([own, pairs[:, 0], pairs[:, 1]])
    member = np.concatenate([own, pairs[:, 1], pairs[:, 0]])
    size = np.bincount(centre, minlength=n)
    mean = (
        np.stack([np.bincount(centre, points[member, d], minlength=n) for d in range(2)], axis=1)
        / size[:, None]
    )
    q = points[member] - mean[centre]
    sxx, sxy, syy = (
        np.bincount(centre, w, minlength=n) for w in (q[:, 0] ** 2, q[:, 0] * q[:, 1], q[:, 1] ** 2)
    )
    scatter = np.stack([np.stack([sxx, sxy], axis=1), np.stack([sxy, syy], axis=1)], axis=1)
    ok = size >= min_neighbours
    lam, vec = np.linalg.eigh(scatter[ok])
    line = (lam[:, 1] > 0) & (lam[:, 0] <= 0.1 * lam[:, 1])  # else a corner or scatter
    out[np.flatnonzero(ok)[line]] = vec[line, :, 0]
    return out


def align(
    ref: FloatArray,
    mov: FloatArray,
    init: FloatArray,
    *,
    sigma_m: float,
    prior_cov: FloatArray,
    max_pair_m: float = 0.05,
    iterations: int = 30,
) -> Alignment:
    """Point-to-line ICP: T minimising Σ (n_i·(T⊕m_i − r_i))² + prior on T around ``init``.

    ``prior_cov`` (3×3) regularises directions the dots do not constrain (along a
    straight edge); the covariance returned is the inverse of the Gauss–Newton
    information with the dots' σ and that prior.
    """
    if len(ref) < 5 or len(mov) < 5:
        raise EstimationError(f"frame loop: too few dots to align ({len(ref)} and {len(mov)})")
    nrm = normals(ref)
    good = np.all(np.isfinite(nrm), axis=1)
    if good.sum() < 5:
        raise EstimationError("frame loop: the reference dots form no lines to align to")
    ref, nrm = ref[good], nrm[good]
    tree = cKDTree(ref)
    T = np.asarray(init, dtype=float).copy()
    P_inv = np.linalg.inv(prior_cov)
    converged = False
    H = P_inv
    it = 0
    r = np.zeros(0)
    inl = np.zeros(len(mov), dtype=bool)
    reach_m = float(np.max(np.linalg.norm(mov, axis=1)))  # lever arm of a rotation step
    seen: set[int] = set()
    for it in range(1, iterations + 1):  # noqa: B007 (the count is reported)
        m = compose_points(T, mov)
        dist, idx = tree.query(m)
        inl = dist < max_pair_m
        if inl.sum() < 5:
            raise EstimationError("frame loop: the two dot sets do not overlap")
        n = nrm[idx[inl]]
        r = np.einsum("ij,ij->i", n, m[inl] - ref[idx[inl]])
        # Cauchy weights: a few wrong pairs (corners, clutter) must not pull T
        w = 1.0 / (1.0 + (r / (2 * sigma_m)) ** 2)
        c, s = np.cos(T[2]), np.sin(T[2])
        mv = mov[inl]
        dm_dth = np.stack([-s * mv[:, 0] - c * mv[:, 1], c * mv[:, 0] - s * mv[:, 1]], axis=1)
        J = np.column_stack([n[:, 0], n[:, 1], np.einsum("ij,ij->i", n, dm_dth)])
        Jw = J * (w / sigma_m**2)[:, None]
        dT = T - init
        dT[2] = wrap_angle(dT[2])
        H = J.T @ Jw + P_inv
        g = Jw.T @ r + P_inv @ dT
        step = -np.linalg.solve(H, g)
        T = T + step
        T[2] = float(wrap_angle(T[2]))
        # converged when no dot moves by more than a small fraction of its noise;
        # nearest-neighbour pairs can also flip back and forth between two sets
        # (a 2-cycle of a few µm), which is converged for any use of the result
        moved_m = float(np.linalg.norm(step[:2]) + abs(step[2]) * reach_m)
        pairs = hash((inl.tobytes(), idx[inl].tobytes()))
        if moved_m < 0.05 * sigma_m or (pairs in seen and moved_m < sigma_m):
            converged = True
            break
        seen.add(pairs)
    rms = float(np.sqrt(np.mean(r**2))) if len(r) else float("inf")
    return Alignment(T, np.linalg.inv(H), rms, float(inl.mean()), int(inl.sum()), it, converged)


def local_cloud(problem: WindowProblem, k: int, radius_m: float) -> FloatArray:
    """Dots of the keyframes within ``radius_m`` of path around k, in k's frame (initial poses)."""
    poses = np.asarray(problem.key_poses, dtype=float)
    step = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(step)])
    near = np.flatnonzero(np.abs(cum - cum[k]) <= radius_m)
    dots = problem.dots
    sel = np.isin(dots.key, near)
    if not np.any(sel):
        return np.zeros((0, 2))
    world = compose_points(poses[dots.key[sel]], dots.offset[sel])  # dots.world, these only
    return to_local(poses[k], world)


def measure_loop(problem: WindowProblem, s: int, e: int, config: Config) -> LoopMeasurement | None:
    """Measure candidate (s, e) by aligning its dots; None if they do not align."""
    wc, lc = config.window, config.loops
    poses = np.asarray(problem.key_poses, dtype=float)
    ref = local_cloud(problem, s, lc.frame_radius_m)
    mov = local_cloud(problem, e, lc.frame_radius_m)
    init = relative_pose(poses[s], poses[e])
    # the EKF's relative pose after a whole loop is only as good as its drift
    path = float(np.sum(np.linalg.norm(np.diff(poses[s : e + 1, :2], axis=0), axis=1)))
    sig_xy = 0.02 + lc.frame_drift_per_m * path
    sig_th = 0.02 + lc.frame_drift_per_m * path
    prior = np.diag([sig_xy**2, sig_xy**2, sig_th**2])
    try:
        a = align(ref, mov, init, sigma_m=wc.dot_sigma_m, prior_cov=prior)
    except EstimationError as exc:
        log.info("loop (%d, %d) rejected: %s", s, e, exc)
        return None
    if a.rms_m > lc.frame_max_rms_m or a.inlier_fraction < lc.frame_min_inliers:
        log.info(
            "loop (%d, %d) rejected: rms %.4f m, %.0f %% paired",
            s, e, a.rms_m, 100 * a.inlier_fraction,
        )  # fmt: skip
        return None
    # dots within one cloud share the local pose errors: inflate the pure-noise covariance
    cov = a.covariance * lc.frame_cov_inflation + np.diag([1e-6, 1e-6, 1e-6])
    return LoopMeasurement(s, e, (float(a.pose[0]), float(a.pose[1]), float(a.pose[2])), cov)


def measure_loops(
    problem: WindowProblem, loops: Sequence[Loop], config: Config
) -> list[LoopMeasurement]:
    """Measure the detector's loops (objects with ``s``, ``e``); find loops if it found none."""
    cands = [(int(lp.s), int(lp.e)) for lp in loops]
    if not cands:
        cands = find_loop_candidates(problem, config)
    out = []
    for s, e in cands:
        m = measure_loop(problem, s, e, config)
        if m is not None:
            out.append(m)
    return out


def find_loop_candidates(problem: WindowProblem, config: Config) -> list[tuple[int, int]]:
    """Returns to the start of each lap, gated by a distance that grows with the path driven.

    Like Algorithm 1 (after ``d_thr``, the first local minimum of the distance to
    ``x_s``, then the next loop starts), but the threshold is
    ``frame_gate_m + frame_drift_per_m·path`` on ``√V`` (W of §6.2 scaled to
    metres), so a single big lap with a large drift still closes.
    """
    lc = config.loops
    poses = np.asarray(problem.key_poses, dtype=float)
    step = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(step)])
    out: list[tuple[int, int]] = []
    s = 0
    t = s + 2
    while t < len(poses):
        path = cum[t - 1] - cum[s]
        if path > max(lc.d_thr, 1.0):
            # V of eq. 15 with the paper's W ratio (3, 3, 0.5), as a distance in m
            d = poses[t - 2 : t + 1] - poses[s]
            V = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2 + wrap_angle(d[:, 2]) ** 2 / 6.0)
            gate = lc.frame_gate_m + lc.frame_drift_per_m * path
            if V[1] < V[0] and V[1] < V[2] and V[1] < gate:
                out.append((s, t - 1))
                s = t
                t = s + 2
                continue
        t += 1
    return out
