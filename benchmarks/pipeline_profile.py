"""Where the pipeline spends its time on one recording, and what the fast paths bought.

For a bundled recording (default: the paper one) and a preset this prints:

* the time split of ``wsr optimize``: read/decode, EKF, scans → faces, graph/iSAM2
  (keyframes, between edges, loop detection, iSAM2 updates), the rest of the
  estimator's per-record work, the final solve, the window graph (default preset)
  and the shape stage — each the median over ``--repeat`` runs;
* the replay real-time factor of ``wsr live --rate max`` (inline, as the CLI runs
  it) and with a reader thread (how a paced or hardware source is read);
* before/after ratios measured in the same run on the same inputs: the rosbags
  decode path against the direct CDR decoders, the numpy EKF steps
  (``ekf_predict``/``ekf_update``) against the hand-expanded ones, and the numpy
  scan functions (``*_reference``) against the fast ones.

Machines here are shared and noisy: quote ratios from one run, not absolute
times across runs. ``python -m benchmarks.pipeline_profile [--preset default]``.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from wsr_gtsam.config import Config, as_array, preset
from wsr_gtsam.core.ekf import ekf_predict, ekf_update, predict_flat, update_flat
from wsr_gtsam.core.estimator import Estimator
from wsr_gtsam.core.frames import FrameTracker
from wsr_gtsam.core.scan import (
    frame_face_points,
    frame_face_points_reference,
    scan_points_base,
    scan_points_base_reference,
)
from wsr_gtsam.io.log import LogReader
from wsr_gtsam.live import LiveRunner, RecordsSource, ReplaySource
from wsr_gtsam.pipeline import mount_from, solve_stages
from wsr_gtsam.records import Mount, Scan

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_LOG = ROOT / "recordings" / "paper_900x1800.mcap"


def _timed(fn: Callable[..., Any], acc: list[float]) -> Callable[..., Any]:
    """``fn`` that adds its wall time (s) to ``acc[0]``."""

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[0] += time.perf_counter() - t

    return wrapper


def pipeline_split(path: Path, cfg: Config) -> dict[str, float]:
    """Seconds per stage of one ``wsr optimize``-like pass (no output files)."""
    out: dict[str, float] = {}
    t = time.perf_counter()
    reader = LogReader(path, cfg.topics)
    out["open + index"] = time.perf_counter() - t
    t = time.perf_counter()
    records = list(reader.records())
    out["read/decode"] = time.perf_counter() - t
    mount, _ = mount_from(cfg, reader.mount)
    est = Estimator(cfg, mount)
    tracker = FrameTracker(mount, cfg.scan)
    ekf_t, scan_t, graph_t = [0.0], [0.0], [0.0]
    est.ekf.step = _timed(est.ekf.step, ekf_t)  # type: ignore[method-assign]
    est._add_keyframe = _timed(est._add_keyframe, graph_t)  # type: ignore[method-assign]
    est.set_scan_handler(_timed(tracker, scan_t))
    t = time.perf_counter()
    for rec in records:
        est.add(rec)
    total = time.perf_counter() - t
    # scans are handled inside odometry records, keyframes too: report them apart
    out["EKF"] = ekf_t[0]
    out["scans → faces"] = scan_t[0]
    out["graph/iSAM2"] = graph_t[0]
    out["estimator rest"] = total - ekf_t[0] - scan_t[0] - graph_t[0]
    _, _, _, timings = solve_stages(est, tracker, cfg)
    out["final solve"] = timings.get("solve", 0.0)
    if "window_graph" in timings:
        out["window graph"] = timings["window_graph"]
    out["shape"] = timings.get("shape", 0.0)
    return out


class _Threaded(RecordsSource):
    """The replayed records through a reader thread (not ``inline``), as a paced source is."""


def replay_factor(path: Path, cfg: Config, *, threaded: bool) -> tuple[float, float]:
    """(real-time factor, wall s) of a ``--rate max`` replay up to the final batch stages."""
    src: Any = ReplaySource(path, None, topics=cfg.topics)
    if threaded:
        src = _Threaded(src.reader.records(), None, name=str(path), mount=src.mount)
    runner = LiveRunner(cfg, src)
    spans: list[float] = []

    def finish(wall_s: float, *_: Any) -> None:
        spans.append(wall_s)

    runner._finish = finish  # type: ignore[method-assign,assignment]
    runner.run()
    span_s = ((runner._last_stamp or 0) - (runner._first_stamp or 0)) * 1e-9
    return span_s / spans[0], spans[0]


def _time(fn: Callable[[], object], repeat: int) -> float:
    runs = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t)
    return statistics.median(runs)


def ratios(path: Path, cfg: Config, repeat: int) -> list[tuple[str, float, float]]:
    """(what, reference s, fast s) on identical inputs."""
    out = []
    reader = LogReader(path, cfg.topics)
    out.append(
        (
            "decode: rosbags → direct CDR",
            _time(lambda: sum(1 for _ in reader.records_reference()), repeat),
            _time(lambda: sum(1 for _ in reader.records()), repeat),
        )
    )
    records = list(reader.records())
    mount: Mount = mount_from(cfg, reader.mount)[0]
    scans = [r for r in records if isinstance(r, Scan)]
    pts = [scan_points_base(s, mount) for s in scans]
    out.append(
        (
            "scan_points_base",
            _time(lambda: [scan_points_base_reference(s, mount) for s in scans], repeat),
            _time(lambda: [scan_points_base(s, mount) for s in scans], repeat),
        )
    )
    out.append(
        (
            "frame_face_points",
            _time(lambda: [frame_face_points_reference(p, cfg.scan) for p in pts], repeat),
            _time(lambda: [frame_face_points(p, cfg.scan) for p in pts], repeat),
        )
    )
    # EKF steps on the recording's own states: predict over 1/30 s, update with odometry
    est = Estimator(cfg, mount)
    for rec in records:
        if not isinstance(rec, Scan):
            est.add(rec)
    s, odo = est.ekf_states(), est.odometry()
    Q, R = as_array(cfg.ekf.Q), as_array(cfg.ekf.R)
    steps = [
        (s.poses[i], s.covariances[i], odo.twists[i], odo.poses[i]) for i in range(len(s.poses))
    ]
    dt = 1.0 / 30.0
    q, r = Q.ravel().tolist(), R.ravel().tolist()

    def reference() -> None:
        for x, P, u, y in steps:
            xp, Pp = ekf_predict(x, P, u, dt, Q)
            ekf_update(xp, Pp, y, R)

    flat = [
        (x.tolist(), P.ravel().tolist(), float(u[0]), float(u[1]), y.tolist())
        for x, P, u, y in steps
    ]

    def fast() -> None:
        for x, P, v, w, y in flat:
            xp, Pp = predict_flat(x, P, v, w, dt, q)
            update_flat(xp, Pp, y, r)

    out.append(("EKF predict + update", _time(reference, repeat), _time(fast, repeat)))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", nargs="?", type=Path, default=DEFAULT_LOG)
    ap.add_argument("--preset", default="paper", choices=["paper", "default"])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    cfg = preset(args.preset)
    path: Path = args.log

    splits = [pipeline_split(path, cfg) for _ in range(args.repeat)]
    span = LogReader(path, cfg.topics).summary().duration_s
    print(f"# pipeline profile: {path.name}, preset {args.preset}, {span:.1f} s of data")
    print(f"(median of {args.repeat}; shared machine: compare within this run)\n")
    print("| stage | s | share |\n| --- | ---: | ---: |")
    med = {k: statistics.median(sp[k] for sp in splits) for k in splits[0]}
    total = sum(med.values())
    for k, v in med.items():
        print(f"| {k} | {v:.3f} | {100 * v / total:.0f} % |")
    print(f"| **total** | {total:.3f} | |\n")

    inline = [replay_factor(path, cfg, threaded=False) for _ in range(args.repeat)]
    thread = [replay_factor(path, cfg, threaded=True) for _ in range(args.repeat)]
    f_in = statistics.median(f for f, _ in inline)
    f_th = statistics.median(f for f, _ in thread)
    print("| replay --rate max | real-time factor | wall s |\n| --- | ---: | ---: |")
    w_in = statistics.median(w for _, w in inline)
    print(f"| inline (the CLI's replay) | {f_in:.0f}× | {w_in:.3f} |")
    print(f"| reader thread | {f_th:.0f}× | {statistics.median(w for _, w in thread):.3f} |\n")

    print("| same inputs | reference s | fast s | speed-up |\n| --- | ---: | ---: | ---: |")
    for what, ref, fast in ratios(path, cfg, args.repeat):
        print(f"| {what} | {ref:.3f} | {fast:.3f} | {ref / fast:.1f}× |")


if __name__ == "__main__":
    main()
