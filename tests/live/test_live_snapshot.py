"""Incremental problem snapshots (``live.snapshot``): the same problem, new dots anchored once."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from wsr_gtsam.config import preset
from wsr_gtsam.core.window import problem_of_run
from wsr_gtsam.io.log import LogReader
from wsr_gtsam.live.snapshot import ProblemSnapshots
from wsr_gtsam.pipeline import mount_from, run_records

RECORDING = Path(__file__).resolve().parents[2] / "recordings" / "paper_900x1800.mcap"


def test_a_snapshot_anchors_only_the_new_dots_and_equals_the_full_one() -> None:
    """Every 4 s of data: the incremental problem equals ``problem_of_run``, which it extends."""
    cfg = preset("default")
    with LogReader(RECORDING, cfg.topics) as reader:
        mount, _ = mount_from(cfg, reader.mount)
        est, tracker, _ = run_records([], cfg, mount)
        snaps = ProblemSnapshots(est, tracker)
        t0: int | None = None
        due, n_prev, checked = 8e9, 0, 0
        earlier = None
        for r in reader.records():
            est.add(r)
            t0 = r.stamp_ns if t0 is None else t0
            if r.stamp_ns - t0 < due:
                continue
            due += 4e9
            got = snaps.take()
            ref = problem_of_run(est, tracker)
            n = len(ref.dots)
            # only the dots received since the previous snapshot were anchored
            assert snaps.n_anchored == n - n_prev > 0
            n_prev = n
            np.testing.assert_array_equal(got.key_stamps_ns, ref.key_stamps_ns)
            np.testing.assert_array_equal(got.key_poses, ref.key_poses)
            np.testing.assert_array_equal(got.odom_poses, ref.odom_poses)
            np.testing.assert_array_equal(got.imu_yaw_rate, ref.imu_yaw_rate)
            for name in ("key", "side", "stamps_ns"):
                np.testing.assert_array_equal(getattr(got.dots, name), getattr(ref.dots, name))
            for name in ("offset", "origin", "lateral", "drop", "sigma", "bias"):
                np.testing.assert_allclose(
                    getattr(got.dots, name), getattr(ref.dots, name), rtol=0, atol=1e-12
                )
            if earlier is not None:
                # an earlier snapshot is a prefix of the newer one and did not change
                m = len(earlier[0].dots)
                np.testing.assert_array_equal(got.dots.offset[:m], earlier[1])
                assert len(earlier[0].dots.offset) == m
            earlier = (got, got.dots.offset.copy())
            checked += 1
            if r.stamp_ns - t0 >= 40e9:
                break
    assert checked >= 5
