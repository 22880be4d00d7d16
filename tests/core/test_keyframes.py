"""The keyframe selector on floats takes the same keyframes as its numpy form did."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from wsr_gtsam.config import preset
from wsr_gtsam.config.schema import KeyframeConfig
from wsr_gtsam.core.geometry import wrap
from wsr_gtsam.core.keyframes import KeyframeSelector


def _numpy_decisions(c: KeyframeConfig, stamps: list[int], poses: np.ndarray) -> list[bool]:
    """The selector as it was written on numpy arrays (the reference)."""
    out, last, last_t = [], None, 0
    for t, pose in zip(stamps, poses, strict=True):
        if last is None:
            take = True
        else:
            dist = float(np.hypot(pose[0] - last[0], pose[1] - last[1]))
            turn = abs(wrap(float(pose[2]) - float(last[2])))
            take = dist >= c.distance_m or turn >= c.heading_rad
            if not take and (t - last_t) * 1e-9 >= c.interval_s:
                take = dist >= c.min_motion_m or turn >= c.min_turn_rad
        if take:
            last, last_t = np.array(pose, dtype=float), t
        out.append(take)
    return out


@settings(max_examples=60, deadline=None)
@given(
    steps=st.lists(
        st.tuples(
            st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(-0.3, 0.3),
            st.integers(1, 2_000_000_000),
        ),
        min_size=1,
        max_size=80,
    ),
    name=st.sampled_from(["default", "paper"]),
)  # fmt: skip
def test_float_selector_takes_the_numpy_selectors_keyframes(
    steps: list[tuple[float, float, float, int]], name: str
) -> None:
    c = preset(name).keyframes
    d = np.array([s[:3] for s in steps])
    poses = np.cumsum(d, axis=0)
    stamps = np.cumsum([s[3] for s in steps]).tolist()
    sel = KeyframeSelector(c)
    # lists (as the estimator passes them) and arrays give the same decisions
    got = [sel.offer(t, p) for t, p in zip(stamps, poses.tolist(), strict=True)]
    sel2 = KeyframeSelector(c)
    got2 = [sel2.offer(t, p) for t, p in zip(stamps, poses, strict=True)]
    want = _numpy_decisions(c, stamps, poses)
    assert got == want == got2
    assert got[0]
