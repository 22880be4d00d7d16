"""Benchmark graphs: every solver is handed the same ``PoseGraph`` and initial estimate.

Sources:

* simulated logs (``wsr_gtsam.sim``) run through the project's ``Estimator`` up to the
  graph (EKF → keyframes → between edges → loops), for the ``paper`` and ``default``
  presets, with the true pose at every keyframe and the keyframe-anchored frame dots;
* the bundled recordings (same path);
* the public 2D pose graphs shipped inside the ``gtsam`` wheel (``w100.graph``,
  ``w10000.graph``: Olson's Manhattan worlds; ``T1_city10000_04.txt``: the City10000 set
  as GTSAM's hybrid example reads it). Their loop closures become ``BetweenEdge``s with
  non-consecutive keys; their noise (given on the Pose2 tangent) is converted to the
  covariance of the vector ``d`` that ``PoseGraph`` stores, exactly (``graph.py``: the
  GTSAM factor gets ``M Σ Mᵀ`` back).

A ``Case`` is saved to / loaded from one ``.npz`` so that solver subprocesses read the
identical numbers.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import gtsam
import numpy as np
import numpy.typing as npt

from wsr_gtsam.config import Config, preset
from wsr_gtsam.core.dots import anchor_dots
from wsr_gtsam.core.estimator import Estimator
from wsr_gtsam.core.geometry import rot
from wsr_gtsam.core.graph import BetweenEdge, LoopEdge, PoseGraph
from wsr_gtsam.core.metrics import interpolate_poses
from wsr_gtsam.core.scan import extract_faces
from wsr_gtsam.errors import EstimationError, InputError
from wsr_gtsam.records import Mount, Record, Scan, TruePose
from wsr_gtsam.types import FloatArray

if TYPE_CHECKING:
    from wsr_gtsam.sim.simulate import SimConfig

log = logging.getLogger(__name__)


@dataclass
class Case:
    """One benchmark graph with what is known about its answer.

    ``kind``: ``paper`` / ``default`` (our graphs; cost J of eq. 16) or ``public``
    (χ² of the dataset's own model). ``reference`` (N, 3) is the truth at the keyframes
    (simulated) or a published solution (City10000's bundled iSAM2 result), odom frame.
    ``dots_keyframe`` / ``dots_offset`` are frame dots anchored to keyframes (body frame,
    m) and ``truth_corners`` the true window, both only for simulated cases with scans.
    """

    name: str
    kind: str
    graph: PoseGraph
    reference: FloatArray | None = None
    reference_note: str = ""
    dots_keyframe: npt.NDArray[np.int64] | None = None
    dots_offset: FloatArray | None = None
    truth_corners: FloatArray | None = None
    meta: dict[str, str] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.graph.n

    @property
    def n_loops(self) -> int:
        """Loop terms: paper-style loops plus non-chain between edges (public graphs)."""
        return len(self.graph.loops) + sum(1 for e in self.graph.between if e.b != e.a + 1)


# --------------------------------------------------------------------------- npz round trip


def save_case(case: Case, path: str | Path) -> Path:
    """Write ``case`` to one ``.npz`` (all numbers, no pickles)."""
    g = case.graph
    nb, nl = len(g.between), len(g.loops)
    arrays: dict[str, npt.NDArray[np.generic]] = {
        "name": np.array(case.name),
        "kind": np.array(case.kind),
        "reference_note": np.array(case.reference_note),
        "meta_keys": np.array(list(case.meta.keys()), dtype=str),
        "meta_values": np.array(list(case.meta.values()), dtype=str),
        "prior_mean": g.prior_mean,
        "prior_cov": g.prior_cov,
        "initial": g.initial_array(),
        "b_ab": np.array([[e.a, e.b] for e in g.between], dtype=np.int64).reshape(nb, 2),
        "b_d": np.array([e.d for e in g.between], dtype=float).reshape(nb, 3),
        "b_sigma": np.array([e.sigma for e in g.between], dtype=float).reshape(nb, 3, 3),
        "b_floored": np.array([e.floored for e in g.between], dtype=bool),
        "l_se": np.array([[lp.s, lp.e] for lp in g.loops], dtype=np.int64).reshape(nl, 2),
        "l_r": np.array([lp.r for lp in g.loops], dtype=float).reshape(nl, 3),
        "l_S": np.array([lp.S for lp in g.loops], dtype=float).reshape(nl, 3, 3),
    }
    for key in ("reference", "dots_keyframe", "dots_offset", "truth_corners"):
        v = getattr(case, key)
        if v is not None:
            arrays[key] = np.asarray(v)
    p = Path(path)
    np.savez(p, **arrays)  # type: ignore[arg-type]
    return p


def load_case(path: str | Path) -> Case:
    """Read a ``.npz`` written by ``save_case``."""
    p = Path(path)
    try:
        z = np.load(p, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(f"{p}: not a benchmark case file ({exc})") from None
    with z:
        between = [
            BetweenEdge(int(a), int(b), d, s, bool(f))
            for (a, b), d, s, f in zip(
                z["b_ab"], z["b_d"], z["b_sigma"], z["b_floored"], strict=True
            )
        ]
        loops = [
            LoopEdge(int(s), int(e), r, S)
            for (s, e), r, S in zip(z["l_se"], z["l_r"], z["l_S"], strict=True)
        ]
        graph = PoseGraph(
            prior_mean=z["prior_mean"],
            prior_cov=z["prior_cov"],
            initial=list(z["initial"]),
            between=between,
            loops=loops,
        )
        opt = {
            k: z[k]
            for k in ("reference", "dots_keyframe", "dots_offset", "truth_corners")
            if k in z
        }
        meta = dict(zip(z["meta_keys"].tolist(), z["meta_values"].tolist(), strict=True))
        return Case(
            name=str(z["name"]),
            kind=str(z["kind"]),
            graph=graph,
            reference_note=str(z["reference_note"]),
            meta=meta,
            **opt,
        )


# --------------------------------------------------------------------------- public graphs


def _vector_sigma(d: FloatArray, tangent_cov: FloatArray) -> FloatArray:
    """Inverse of ``graph.tangent_covariance``: tangent Σ at d → Σ of the vector d."""
    M = np.eye(3)
    M[:2, :2] = rot(float(d[2])).T
    S = M.T @ tangent_cov @ M
    return 0.5 * (S + S.T)


def _chain_initial(n: int, between: list[BetweenEdge]) -> FloatArray:
    """Dead-reckoned initial estimate: compose the odometry (i → i+1) edges from x0 = 0."""
    odo = {e.a: e.d for e in between if e.b == e.a + 1}
    poses = [gtsam.Pose2()]
    for i in range(n - 1):
        d = odo.get(i)
        if d is None:
            raise InputError(f"public graph: no odometry edge {i} → {i + 1}")
        poses.append(poses[-1].compose(gtsam.Pose2(d[0], d[1], d[2])))
    return np.array([[p.x(), p.y(), p.theta()] for p in poses])


def _values_array(values: gtsam.Values, n: int) -> FloatArray:
    out = np.zeros((n, 3))
    for k in range(n):
        p = values.atPose2(k)
        out[k] = (p.x(), p.y(), p.theta())
    return out


def load_toro(name: str, *, initial: str = "file") -> Case:
    """A ``VERTEX2``/``EDGE2`` graph from the gtsam wheel (``w100.graph``, ``w10000.graph``).

    ``initial``: ``file`` (the vertices as given) or ``odometry`` (dead reckoning).
    """
    path = gtsam.findExampleDataFile(name)
    graph_g, values = gtsam.load2D(path)
    n = int(values.size())
    between: list[BetweenEdge] = []
    for i in range(graph_g.size()):
        f = graph_g.at(i)
        if not isinstance(f, gtsam.BetweenFactorPose2):
            continue
        a, b = (int(k) for k in f.keys())  # noqa: SIM118 - a GTSAM factor, not a dict
        m = f.measured()
        d = np.array([m.x(), m.y(), m.theta()])
        cov = np.asarray(f.noiseModel().covariance())  # type: ignore[attr-defined]
        if a > b:  # keep a < b: invert the measurement (and carry its covariance)
            inv = m.inverse()
            Ad = np.asarray(m.AdjointMap())
            cov = Ad @ cov @ Ad.T
            a, b, d = b, a, np.array([inv.x(), inv.y(), inv.theta()])
        between.append(BetweenEdge(a, b, d, _vector_sigma(d, cov)))
    between.sort(key=lambda e: (e.b, e.a))
    init = _values_array(values, n) if initial == "file" else _chain_initial(n, between)
    g = PoseGraph(prior_mean=init[0].copy(), prior_cov=np.eye(3) * 1e-6, initial=list(init))
    g.between = between
    return Case(name=name.removesuffix(".graph"), kind="public", graph=g, meta={"source": name})


CITY_FILE = "T1_city10000_04.txt"
CITY_REFERENCE = "ISAM2_GT_city10000.txt"
# GTSAM's City10000 example: between σ = (1/30 m, 1/30 m, 1/100 rad)
CITY_SIGMAS = (1.0 / 30.0, 1.0 / 30.0, 1.0 / 100.0)


def load_city10000(max_poses: int | None = None) -> Case:
    """City10000 as GTSAM's example reads it, first measurement of ambiguous edges.

    Reference: ``ISAM2_GT_city10000.txt`` from the wheel (a published iSAM2 solution).
    """
    path = Path(gtsam.findExampleDataFile(CITY_FILE))
    cov = np.diag(np.square(CITY_SIGMAS))
    between: list[BetweenEdge] = []
    n_ambiguous = 0
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if parts[0] != "EDGE2" or len(parts) < 9:
            raise InputError(f"{path.name}:{lineno}: expected an EDGE2 line")
        a, b, k = int(parts[1]), int(parts[3]), int(parts[5])
        n_ambiguous += k > 1
        if max_poses is not None and max(a, b) >= max_poses:
            continue
        d = np.array([float(parts[6]), float(parts[7]), float(parts[8])])
        between.append(BetweenEdge(a, b, d, _vector_sigma(d, cov)))
    n = 1 + max(e.b for e in between)
    init = _chain_initial(n, between)
    g = PoseGraph(prior_mean=init[0].copy(), prior_cov=np.eye(3) * 1e-6, initial=list(init))
    g.between = sorted(between, key=lambda e: (e.b, e.a))
    ref_path = Path(gtsam.findExampleDataFile(CITY_REFERENCE))
    ref = np.loadtxt(ref_path)[:n]
    if ref.shape[1] != 3:  # keep whatever lines have (x, y, θ); some start with an index
        ref = ref[:, -3:]
    name = "city10000" if max_poses is None else f"city10000[:{n}]"
    return Case(
        name=name,
        kind="public",
        graph=g,
        reference=ref,
        reference_note=f"{CITY_REFERENCE} (bundled iSAM2 solution)",
        meta={"source": CITY_FILE, "ambiguous_edges_first_taken": str(n_ambiguous)},
    )


# --------------------------------------------------------------------------- simulated graphs


def graph_from_records(
    records: list[Record],
    config: Config,
    mount: Mount | None,
    *,
    name: str,
    truth_corners: FloatArray | None = None,
    with_dots: bool = True,
) -> Case:
    """Run the project's ``Estimator`` over ``records`` up to the graph; keep the truth."""
    est = Estimator(config, mount)
    scans: list[Scan] = []
    truth: list[TruePose] = []
    for r in records:
        est.add(r)
        if isinstance(r, Scan):
            scans.append(r)
        elif isinstance(r, TruePose):
            truth.append(r)
    if not est.keyframes:
        raise EstimationError(f"{name}: no keyframes (no odometry)")
    kst = np.array([kf.stamp_ns for kf in est.keyframes], dtype=np.int64)
    reference = None
    if truth:
        tst = np.array([t.stamp_ns for t in truth], dtype=np.int64)
        tps = np.array([[t.x, t.y, t.theta] for t in truth])
        reference, inside = interpolate_poses(kst, tst, tps)
        if not np.all(inside):  # keyframes outside the truth span: nearest truth instead
            idx = np.clip(np.searchsorted(tst, kst[~inside]), 0, len(tst) - 1)
            reference[~inside] = tps[idx]
    dk = do = None
    if with_dots and scans and mount is not None:
        try:
            faces, _ = extract_faces(scans, mount, config.scan)
            ekf = est.ekf_states()
            dots = anchor_dots(
                faces, ekf.stamps_ns, ekf.poses, kst, np.array([kf.ekf for kf in est.keyframes])
            )
            dk, do = dots.keyframe.astype(np.int64), dots.offset
        except EstimationError as exc:
            log.warning("%s: no frame dots (%s)", name, exc)
    stats = est.stats()
    return Case(
        name=name,
        kind=config.preset,
        graph=est.graph,
        reference=reference,
        reference_note="simulator truth at the keyframe stamps" if truth else "",
        dots_keyframe=dk,
        dots_offset=do,
        truth_corners=truth_corners,
        meta={
            "preset": config.preset,
            "n_eq19_floored": str(stats["n_eq19_floored"]),
            "n_odom": str(stats["n_odom"]),
        },
    )


def _sim_config(laps: int, scans: bool) -> SimConfig:
    from wsr_gtsam.sim.simulate import SimConfig

    # one lap of the paper window takes ≈ 63 s: allow 2 min a lap (the default cap of
    # 4 h would stop a 100-lap drive at ≈ 230 laps, but say what is meant)
    cap = max(3600.0, 120.0 * laps)
    if scans:
        return SimConfig(laps=laps, max_duration_s=cap)
    return SimConfig(laps=laps, scan_hz=0.05, imu_hz=1.0, max_duration_s=cap)


def _with_keyframe_distance(cfg: Config, keyframe_distance_m: float | None) -> Config:
    from dataclasses import replace

    if keyframe_distance_m is None:
        return cfg
    return replace(cfg, keyframes=replace(cfg.keyframes, distance_m=keyframe_distance_m))


def simulated_case(
    laps: int,
    preset_name: str = "paper",
    *,
    seed: int = 0,
    keyframe_distance_m: float | None = None,
    scans: bool = True,
) -> Case:
    """A simulated log of ``laps`` laps of the paper window → graph of ``preset_name``.

    ``scans=False`` simulates the scanner and IMU at a token rate (they do not enter the
    pose graph of the solver benchmark, and ray casting dominates simulation time).
    The case's ``meta`` says how to simulate it again (``case_records``).
    """
    from wsr_gtsam.sim.simulate import simulate

    sim = simulate(_sim_config(laps, scans), seed=seed)
    cfg = _with_keyframe_distance(preset(preset_name), keyframe_distance_m)
    kd = cfg.keyframes.distance_m
    name = f"sim {preset_name} {laps} lap{'s' if laps > 1 else ''} kf {kd * 100:g} cm"
    case = graph_from_records(
        sim.records,
        cfg,
        sim.mount,
        name=name,
        truth_corners=np.array(sim.truth.corners, dtype=float),
        with_dots=scans,
    )
    case.meta.update(
        records="sim",
        laps=str(laps),
        seed=str(seed),
        scans=str(int(scans)),
        keyframe_distance_m=repr(kd),
    )
    return case


def recording_case(path: str | Path, preset_name: str = "paper") -> Case:
    """A bundled recording (``recordings/*.mcap``) → graph of ``preset_name``."""
    p = Path(path)
    records, mount, cfg, corners = _read_recording(p, preset_name)
    case = graph_from_records(
        records, cfg, mount, name=f"{p.stem} ({preset_name})", truth_corners=corners
    )
    case.meta.update(records="mcap", path=str(p.resolve()))
    return case


def _read_recording(
    p: Path, preset_name: str
) -> tuple[list[Record], Mount, Config, FloatArray | None]:
    from wsr_gtsam.io.log import LogReader
    from wsr_gtsam.pipeline import mount_from

    cfg = preset(preset_name)
    with LogReader(p, cfg.topics) as reader:
        records = list(reader.records())
        mount, _ = mount_from(cfg, reader.mount)
        wt = reader.window_truth
    corners = np.array(wt.corners, dtype=float) if wt is not None else None
    return records, mount, cfg, corners


def case_records(case: Case) -> tuple[list[Record], Mount, Config]:
    """The records, mount and configuration ``case`` was built from, made again
    (the simulator is deterministic per seed; recordings are read again)."""
    from wsr_gtsam.sim.simulate import simulate

    m = case.meta
    src = m.get("records")
    if src == "sim":
        sim = simulate(_sim_config(int(m["laps"]), m["scans"] == "1"), seed=int(m["seed"]))
        cfg = _with_keyframe_distance(preset(case.kind), float(m["keyframe_distance_m"]))
        return list(sim.records), sim.mount, cfg
    if src == "mcap":
        records, mount, cfg, _ = _read_recording(Path(m["path"]), case.kind)
        return records, mount, cfg
    raise InputError(f"{case.name}: no record source to run it again")
