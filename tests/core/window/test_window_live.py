"""Live window-graph refreshes (``core.window.live``): the sliding window against the full one."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import gtsam
import numpy as np
import pytest

from wsr_gtsam.config import preset
from wsr_gtsam.core.geometry import relative_pose
from wsr_gtsam.core.window import (
    LiveWindowEstimate,
    LiveWindowGraph,
    LoopMeasurement,
    WindowProblem,
    problem_from_estimator,
)
from wsr_gtsam.core.window.assemble import graph_dot_sigma, gyro_of, signed_to_edges
from wsr_gtsam.core.window.model import make_window_model
from wsr_gtsam.core.window.problem import AnchoredDots
from wsr_gtsam.core.window.summarised import SummarisedDots, union_mad, union_median
from wsr_gtsam.errors import EstimationError
from wsr_gtsam.io.log import LogReader
from wsr_gtsam.pipeline import mount_from, run_records
from wsr_gtsam.types import FloatArray

RECORDING = Path(__file__).resolve().parents[3] / "recordings" / "paper_900x1800.mcap"
W = 60  # small, so the 3-lap recording (≈ 400 keyframes) slides several times


@pytest.fixture(scope="module")
def problems() -> list[WindowProblem]:
    """The growing problem of the bundled 3-lap recording every 12 s of data from 15 s on."""
    cfg = preset("default")
    out: list[WindowProblem] = []
    with LogReader(RECORDING, cfg.topics) as reader:
        mount, _ = mount_from(cfg, reader.mount)
        est, tracker, _ = run_records([], cfg, mount)
        sensor = (float(mount.translation[0]), float(mount.translation[1]))
        t0: int | None = None
        due = 15e9
        for r in reader.records():
            est.add(r)
            t0 = r.stamp_ns if t0 is None else t0
            if r.stamp_ns - t0 >= due:
                due += 12e9
                out.append(problem_from_estimator(est, tracker.faces, sensor))
    return out


def corner_gap_m(a: LiveWindowEstimate, b: LiveWindowEstimate) -> float:
    return float(np.max(np.linalg.norm(a.shape.corners - b.shape.corners, axis=1)))


def run_both(
    problems: list[WindowProblem], sliding: LiveWindowGraph
) -> list[tuple[LiveWindowEstimate, LiveWindowEstimate]]:
    full = LiveWindowGraph(preset("default"), window_keyframes=0)
    return [(full.update(p), sliding.update(p)) for p in problems]


def test_sliding_refresh_tracks_the_full_one_with_a_bounded_graph(
    problems: list[WindowProblem],
) -> None:
    """Corners within 1 mm of the full warm refresh; variables per refresh bounded by the window.

    1 mm: the full warm refresh itself is held to 1 mm of the batch solve
    (tests/test_live.py) and the project's corner bound is 5 mm; the summary is
    the exact marginal of the linearised old part, so what differs is only its
    linearisation point and the old dots' frozen association (measured ≈ 0.2 mm).
    """
    graph = LiveWindowGraph(preset("default"), window_keyframes=W)
    pairs = run_both(problems, graph)
    assert pairs[0][1].mode == "seed" and all(b.mode == "warm" for _, b in pairs[1:])
    slid = [b for _, b in pairs if b.first_active > 0]
    assert len(slid) >= len(pairs) // 2  # it did slide, most of the drive
    # the summary moves forward with the drive
    assert pairs[-1][1].first_active > pairs[len(pairs) // 2][1].first_active > 0
    for a, b in pairs:
        assert a.n_keyframes == b.n_keyframes
        assert corner_gap_m(a, b) < 1e-3
        np.testing.assert_allclose(b.calibration, a.calibration, atol=5e-4)
    # bounded: the W kept after the last slide, up to ``slide_keyframes`` more
    # before the next, and this refresh's new ones; plus the window, calibration,
    # gyro scale, mount and the bias segments of those keyframes
    step = graph.slide_keyframes
    for _, b in pairs[1:]:
        assert b.n_keyframes - b.first_active <= W + step + b.new_keyframes
        assert b.n_variables <= W + step + b.new_keyframes + 20
    full_last, slid_last = pairs[-1]
    assert full_last.n_variables > 4 * slid_last.n_variables  # the full one grows with the drive
    assert graph.n_dropped == 0 and graph.n_resummaries == 0


def test_a_moved_estimate_re_summarises(problems: list[WindowProblem]) -> None:
    """A tiny relinearisation threshold: after each slide a full refresh, then it slides again."""
    graph = LiveWindowGraph(preset("default"), window_keyframes=W, relinearize_m=1e-7)
    pairs = run_both(problems[:10], graph)
    resum = [(a, b) for a, b in pairs if b.resummarized]
    assert graph.n_resummaries == len(resum) >= 2
    for a, b in resum:
        # everything optimised again, as the full refresh does
        assert b.first_active == 0 and b.n_variables == a.n_variables
    for a, b in pairs:
        assert corner_gap_m(a, b) < 1e-3


def test_a_late_loop_from_a_summarised_keyframe_becomes_a_prior(
    problems: list[WindowProblem],
) -> None:
    """A loop to a keyframe already summarised: a prior through its held pose, not dropped."""
    graph = LiveWindowGraph(preset("default"), window_keyframes=W)
    for p in problems[:8]:
        est = graph.update(p)
    s = 3  # long summarised
    assert graph.first_active > s
    nxt = problems[8]
    # the relative pose the current solution implies (to the newest old keyframe):
    # a loop consistent with the estimate must not move it
    ps, pe = est.poses[s], est.poses[len(est.poses) - 1]
    rel = tuple(float(v) for v in relative_pose(ps, pe))
    loop = LoopMeasurement(s, len(est.poses) - 1, rel, np.diag([1e-4, 1e-4, 1e-4]))
    with_loop = dataclasses.replace(nxt, loops=(loop,))
    got = graph.update(with_loop)
    assert got.mode == "warm" and graph.n_dropped == 0
    ref = LiveWindowGraph(preset("default"), window_keyframes=W)
    for p in problems[:8]:
        ref.update(p)
    plain = ref.update(nxt)
    assert corner_gap_m(got, plain) < 1e-3
    # a loop whose both ends are summarised and that was never seen is left out, counted
    stale = LoopMeasurement(1, 2, (0.0, 0.0, 0.0), np.eye(3) * 1e-4)
    graph.update(dataclasses.replace(problems[9], loops=(loop, stale)))
    assert graph.n_dropped == 1


def test_window_size_is_checked() -> None:
    with pytest.raises(EstimationError, match="window_keyframes"):
        LiveWindowGraph(preset("default"), window_keyframes=5)
    with pytest.raises(EstimationError, match="slide_keyframes"):
        LiveWindowGraph(preset("default"), window_keyframes=50, slide_keyframes=0)


def test_snapshots_from_the_growing_arrays_equal_the_per_scan_ones() -> None:
    """``FrameTracker.face_arrays()`` and the estimator's arrays: the same problem, frozen in time.

    A live refresh snapshots the drive from append-only arrays (``core.buffers``)
    on another thread: the problem must equal the one built from the per-scan
    face points and the records, and stay unchanged while more data arrives.
    """
    cfg = preset("default")
    with LogReader(RECORDING, cfg.topics) as reader:
        mount, _ = mount_from(cfg, reader.mount)
        est, tracker, _ = run_records([], cfg, mount)
        sensor = (float(mount.translation[0]), float(mount.translation[1]))
        h = float(mount.translation[2])
        records = reader.records()
        t0 = None
        for r in records:
            est.add(r)
            t0 = r.stamp_ns if t0 is None else t0
            if r.stamp_ns - t0 >= 20e9:
                break
        fast = problem_from_estimator(est, tracker.face_arrays(), sensor, sensor_height_m=h)
        slow = problem_from_estimator(est, tracker.faces, sensor, sensor_height_m=h)
        imu_t = np.array([m.stamp_ns for m in est.imu], dtype=np.int64)  # the records so far
        imu_w = np.array([m.yaw_rate for m in est.imu])
        frozen = {"odom": fast.odom_poses.copy(), "imu": np.asarray(fast.imu_yaw_rate).copy()}
        for r in records:  # ten more seconds arrive after the snapshot
            est.add(r)
            if r.stamp_ns - t0 >= 30e9:
                break
    np.testing.assert_array_equal(fast.key_stamps_ns, slow.key_stamps_ns)
    np.testing.assert_array_equal(fast.odom_poses, slow.odom_poses)
    np.testing.assert_array_equal(fast.imu_stamps_ns, imu_t)
    np.testing.assert_array_equal(fast.imu_yaw_rate, imu_w)
    np.testing.assert_array_equal(fast.dots.offset, slow.dots.offset)
    np.testing.assert_array_equal(fast.dots.drop, slow.dots.drop)
    np.testing.assert_array_equal(fast.dots.side, slow.dots.side)
    assert len(est.odometry().poses) > len(fast.odom_poses)  # the drive went on
    np.testing.assert_array_equal(fast.odom_poses, frozen["odom"])
    np.testing.assert_array_equal(fast.imu_yaw_rate, frozen["imu"])


def test_the_windowed_gyro_data_equals_the_whole_logs_on_the_active_part(
    problems: list[WindowProblem],
) -> None:
    """After slides, ``gyro_for`` reads a few segments of samples: same turns, segments, priors."""
    cfg = preset("default")
    graph = LiveWindowGraph(cfg, window_keyframes=W)
    for p in problems[:9]:
        graph.update(p)
    k0 = graph.first_active
    assert k0 > 0
    p = problems[9]
    got, ref = graph.gyro_for(p), gyro_of(p, cfg)
    assert got is not None and ref is not None
    np.testing.assert_allclose(got.turn[k0:], ref.turn[k0:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.dt[k0:], ref.dt[k0:], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got.segment, ref.segment)
    assert got.n_segments == ref.n_segments
    np.testing.assert_array_equal(np.asarray(got.steps), np.asarray(ref.steps))
    first = ref.segment[k0]
    want = [q for q in ref.stationary_bias if q[0] >= first]
    assert len(got.stationary_bias) == len(want)
    for a, b in zip(got.stationary_bias, want, strict=True):
        assert a[0] == b[0]
        np.testing.assert_allclose(a[1:], b[1:], rtol=1e-9)


def _synthetic_dots(rng: np.random.Generator, n: int) -> tuple[AnchoredDots, FloatArray]:
    """Dots with profile-bias bounds of both signs and none, and their signed residuals."""
    bias = rng.choice([-1.0, 0.0, 1.0], size=n) * rng.uniform(1e-3, 4e-3, size=n)
    dots = AnchoredDots(
        key=np.zeros(n, dtype=np.int64),
        offset=rng.uniform(-1.0, 1.0, size=(n, 2)),
        origin=np.zeros((n, 2)),
        side=np.ones(n, dtype=np.int8),
        stamps_ns=np.arange(n, dtype=np.int64),
        sigma=np.where(rng.random(n) < 0.5, np.nan, 1e-3),
        bias=bias,
    )
    return dots, 0.5 * bias + rng.normal(0.0, 1e-3, size=n)


def test_the_frozen_dots_statistics_equal_a_recomputation_over_all_dots() -> None:
    """σ with the frozen dots in their groups, and the residual RMS, as if all dots were given."""
    cfg = preset("default")
    wc = cfg.window
    rng = np.random.default_rng(3)
    dots, r = _synthetic_dots(rng, 3000)
    edge = rng.integers(-1, 4, size=len(dots))
    r = np.where(edge >= 0, r, np.nan)
    n_old = 2200
    old = SummarisedDots()
    xy = rng.uniform(-1.0, 1.0, size=(len(dots), 2))
    inlier = rng.random(len(dots)) < 0.8
    head = dots.select(np.arange(len(dots)) < n_old)
    old.add_statistics(xy[:n_old], edge[:n_old], r[:n_old], head.bias, inlier[:n_old], 4)
    tail = dots.select(np.arange(len(dots)) >= n_old)
    got = old.sigmas(tail, cfg, edge[n_old:], r[n_old:])
    ref = graph_dot_sigma(
        dots.range_m, dots.sigma, dots.bias, edge, wc.dot_sigma_m, wc.dot_sigma_per_m, r
    )[n_old:]
    np.testing.assert_allclose(got, ref, rtol=1e-12)
    # frozen against edge lines that then move 2 mm outward: the kept residuals follow
    lines0 = (np.array([0.0, 1.6, 3.1, -1.5]), np.array([1.0, 1.0, 1.0, 1.0]))
    a0, d0 = lines0
    e0 = np.clip(edge[:n_old], 0, None)
    r0 = xy[:n_old, 0] * np.cos(a0[e0]) + xy[:n_old, 1] * np.sin(a0[e0]) - d0[e0]
    moved = SummarisedDots()
    moved.add_statistics(xy[:n_old], edge[:n_old], r0, head.bias, inlier[:n_old], 4, lines0)
    lines1 = (a0, d0 + 2e-3)
    got1 = moved.sigmas(tail, cfg, edge[n_old:], r[n_old:], lines1)
    r_all = np.concatenate([np.where(edge[:n_old] >= 0, r0 - 2e-3, np.nan), r[n_old:]])
    ref1 = graph_dot_sigma(
        dots.range_m, dots.sigma, dots.bias, edge, wc.dot_sigma_m, wc.dot_sigma_per_m, r_all
    )[n_old:]
    np.testing.assert_allclose(got1, ref1, rtol=1e-9)
    # the pinning did act (σ below the unpinned bound on some dots)
    unpinned = graph_dot_sigma(
        dots.range_m, dots.sigma, dots.bias, edge, wc.dot_sigma_m, wc.dot_sigma_per_m
    )[n_old:]
    assert np.any(got < unpinned - 1e-6)
    # the frozen inliers' Σ residual² at another window, from the kept sums
    model = make_window_model("rectangle", 4)
    values = gtsam.Values()
    model.insert(values, np.array([[0.0, 0.0], [0.9, 0.05], [0.85, 1.85], [-0.05, 1.8]]))
    n, sq = old.residual_squares(model, values)
    use = inlier[:n_old] & (edge[:n_old] >= 0)
    res = signed_to_edges(model, values, xy[:n_old], edge[:n_old])
    for j in range(4):
        on = use & (edge[:n_old] == j)
        assert n[j] == on.sum()
        np.testing.assert_allclose(sq[j], np.sum(res[on] ** 2), rtol=1e-9)


def test_medians_of_two_sorted_parts_equal_numpys() -> None:
    rng = np.random.default_rng(5)
    for t in range(40):
        a = np.sort(rng.normal(size=int(rng.integers(0, 500))))
        b = np.sort(rng.normal(0.3, 1.0, size=int(rng.integers(1, 60))))
        if t % 4 == 0:  # ties
            a, b = np.round(a, 1), np.round(b, 1)
        u = np.concatenate([a, b])
        m = union_median(a, b)
        assert m == np.median(u)
        assert union_mad(a, b, m) == np.median(np.abs(u - m))
