"""Far points classified by their ray's height: noisy scans at one constant standoff.

A far return's range noise moves it along its ray, laterally by ``δr·cos φ`` and
in height by ``−δr·sin φ``. At a constant standoff one ray meets the far face at
the same height every scan; a height threshold on the noisy point (the band's
floor, the bead zone's bound, the cut below the frame's top) then splits that
ray's cloud by its range noise: the dots above the cut lie inward of the face,
those below outward. Classified
by the height the ray has at the face, each class is unbiased. A noise-free
scan cannot show it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tests.core.synthetic_scans import box_profile, profile_scan
from wsr_gtsam.config import ScanConfig
from wsr_gtsam.core.scan import (
    LEFT,
    FrameTop,
    face_bias,
    frame_face_points,
    frame_face_points_reference,
    scan_points_base,
)
from wsr_gtsam.records import Mount

FAR_M = 1.85
HEIGHT_M = 0.17  # the laser's, base_link z
STEP_DEG = 0.45
RANGE_SIGMA_M = 0.010
N_SCANS = 300


def _phase_for(landing_m: float) -> float:
    """Scan phase (rad) that puts one ray onto the far face at height ``landing_m``."""
    inc = 2 * math.pi / round(360.0 / STEP_DEG)
    a = -math.atan2(HEIGHT_M - landing_m, FAR_M)
    return (a + math.pi) % inc


# 0.0230: its steeper neighbour lands at 8.5 mm (just over the bead bound), and it
# ~0.6 mm under the cut below the top the near face shows (≈ 27.6 mm, less 4 mm)
@pytest.mark.parametrize(
    "landing_m",
    [0.0075, 0.0035, 0.0230],
    ids=[
        "just-under-the-bead-bound",
        "just-over-the-band-floor",
        "just-over-the-bead-bound-and-under-the-top-cut",
    ],
)
def test_far_classes_are_unbiased_when_a_ray_lands_at_a_threshold(landing_m: float) -> None:
    cfg, mount = ScanConfig(), Mount()
    clean = profile_scan(
        box_profile(height=0.03),
        FAR_M,
        step_deg=STEP_DEG,
        height_m=HEIGHT_M,
        phase_rad=_phase_for(landing_m),
    )
    rng = np.random.default_rng(7)
    top = FrameTop(cfg)
    offsets: dict[str, list[float]] = {"exact": [], "bead": [], "top edge": []}
    for _ in range(N_SCANS):
        r = np.asarray(clean.ranges, dtype=np.float64)
        noisy = r + rng.normal(0.0, RANGE_SIGMA_M, len(r))
        scan = dataclasses.replace(clean, ranges=noisy.astype(np.float32))
        pts = scan_points_base(scan, mount)
        face = frame_face_points(pts, cfg, top.value, top.bead_offset_m, top.far_face_m)
        ref = frame_face_points_reference(pts, cfg, top.value, top.bead_offset_m, top.far_face_m)
        np.testing.assert_array_equal(ref.xyz, face.xyz)
        np.testing.assert_array_equal(ref.bias_m, face.bias_m)
        top.update(face)
        bias = face_bias(face)
        for k in np.flatnonzero((face.side == LEFT) & (np.abs(face.xyz[:, 1] - FAR_M) < 0.05)):
            b = float(bias[k])
            name = "exact" if b == 0.0 else ("bead" if b < 0.0 else "top edge")
            offsets[name].append(float(face.xyz[k, 1]) - FAR_M)
    n_far = sum(len(v) for v in offsets.values())
    assert n_far >= 0.8 * N_SCANS, "the far face's ray is kept in most scans"
    # the ray's own range noise projected on |y|: σ_r·cos φ; a class's mean within 4 SE
    sig_y = RANGE_SIGMA_M * math.cos(math.atan2(HEIGHT_M - landing_m, FAR_M))
    for name, v in offsets.items():
        if len(v) >= 10:
            mean = float(np.mean(v))
            tol = 4.0 * sig_y / math.sqrt(len(v))
            assert abs(mean) <= tol, f"{name}: {len(v)} dots, mean {mean * 1e3:+.1f} mm"
