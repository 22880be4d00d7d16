"""Far-face extraction at every standoff: noise-free scans across real frame profiles.

A far face seen across the glass gets a ray every ``r·step`` of height; at some
standoffs no ray lands on the in-band part of its face and the one that clears
the top edge lands on the top, up to a frame width outward. Every far-face dot
the extraction keeps must lie on the face (within 2 mm) or carry a σ that
covers its error.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.core.synthetic_scans import (
    FrameProfile,
    bead_profile,
    bevel_profile,
    box_profile,
    profile_scan,
)
from wsr_gtsam.config import ScanConfig
from wsr_gtsam.core.scan import (
    LEFT,
    FrameTop,
    frame_face_points,
    frame_face_points_reference,
    scan_points_base,
)
from wsr_gtsam.records import Mount

STANDOFFS_M = np.arange(0.5, 4.0 + 1e-9, 0.002)  # 2 mm steps
PROFILES = (box_profile(), bevel_profile(), bead_profile())
TOL_M = 0.002


def _dot_sigma(face, k: int) -> float:  # type: ignore[no-untyped-def]
    """The σ a dot carries: its own ray σ and its profile-bias bound in quadrature."""
    return float(np.hypot(face.sigma_m[k], face.bias_m[k]))


@pytest.mark.parametrize("step_deg", [0.45, 0.9])
@pytest.mark.parametrize("profile", PROFILES, ids=lambda p: p.name)
def test_every_far_face_dot_is_on_the_face_or_says_how_far_it_may_be(
    profile: FrameProfile, step_deg: float
) -> None:
    cfg, mount = ScanConfig(), Mount()
    top = FrameTop()
    bad: list[str] = []
    n_seen = n_face_rays = 0
    for i, far in enumerate(STANDOFFS_M):
        pts = scan_points_base(profile_scan(profile, float(far), step_deg=step_deg), mount)
        face = frame_face_points(pts, cfg, top.value)
        top.update(face)
        if i % 50 == 0:  # the readable reference agrees (the full check is in test_scan)
            ref = frame_face_points_reference(pts, cfg, top.value)
            np.testing.assert_array_equal(ref.xyz, face.xyz)
            np.testing.assert_array_equal(ref.sigma_m, face.sigma_m)
            np.testing.assert_array_equal(ref.bias_m, face.bias_m)
        on_far = np.flatnonzero(face.side == LEFT)
        n_seen += len(on_far) > 0
        # a ray landed on the face (or its bead) in the band, clear of the top's margin
        y, z = pts.xyz[:, 1], pts.xyz[:, 2]
        lo, z_top = cfg.frame_band_m[0], max(zz for _, zz in profile.points)
        n_face_rays += bool(
            np.any((y > far - 0.01) & (y < far + 1e-6) & (z >= lo) & (z < z_top - 0.004))
        )
        for k in on_far:
            err = abs(float(face.xyz[k, 1]) - far)
            if err > TOL_M and _dot_sigma(face, k) < err:
                bad.append(
                    f"{far:.3f} m: {err * 1e3:.1f} mm off, σ {_dot_sigma(face, k) * 1e3:.1f}"
                )
    assert not bad, f"{len(bad)} far dots off the face beyond their σ, e.g. {bad[:5]}"
    # and the far face is still seen where a ray lands on it: dropping every far
    # ray would pass the above
    assert n_seen >= 0.95 * n_face_rays > 0.3 * len(STANDOFFS_M)


@pytest.mark.parametrize("height_m", [0.17, 0.21])
@pytest.mark.parametrize(
    "profile",
    [
        box_profile(height=0.012, width=0.06),
        box_profile(),
        bevel_profile(),
        bead_profile(),
        bead_profile(height=0.035, radius=0.0035),
    ],
    ids=lambda p: f"{p.name}{max(z for _, z in p.points) * 1e3:.0f}",
)
def test_near_face_dots_are_on_the_face_or_say_how_far_they_may_be(
    profile: FrameProfile, height_m: float
) -> None:
    """The followed frame at 0.15–0.35 m: a low face gets two rays, its wide top a dozen.

    With a bead in the glass corner the lowest rays land on the bead, inward of
    the face: the dense face must be taken above it.
    """
    cfg, mount = ScanConfig(), Mount(translation=(0.0, 0.0, height_m))
    bad: list[str] = []
    n_seen = 0
    near_m = np.arange(0.15, 0.35, 0.002)
    for near in near_m:
        scan = profile_scan(profile, 1.5, near_m=float(near), step_deg=0.66, height_m=height_m)
        face = frame_face_points(scan_points_base(scan, mount), cfg)
        on_near = np.flatnonzero(face.side == -1)
        n_seen += len(on_near) > 0
        for k in on_near:
            err = abs(abs(float(face.xyz[k, 1])) - near)
            if err > TOL_M and _dot_sigma(face, k) < err:
                sig = _dot_sigma(face, k)
                bad.append(f"{near:.3f} m: {err * 1e3:.1f} mm off, σ {sig * 1e3:.1f}")
    assert not bad, f"{len(bad)} near dots off the face beyond their σ, e.g. {bad[:5]}"
    assert n_seen > 0.8 * len(near_m)


def test_a_far_point_is_bounded_by_a_top_width_only_where_its_rays_can_miss_the_face() -> None:
    """Rays r²·δ/D apart on the face: wider than the in-band face (band floor up to the near
    side's top, less the tilt allowance) → the point may be on the top (bound: the widest
    top); narrower → a ray must have hit the face (0)."""
    from wsr_gtsam.core.scan.rules import _blind_bound

    cfg = ScanConfig()
    origin = np.array([0.0, 0.0, 0.15])
    step = np.deg2rad(0.78)
    top = 0.017  # in band: 14 mm of face
    far = np.array([0.0, 2.0, 0.01])  # rays ≈ 27 mm apart there
    near = np.array([0.0, 0.5, 0.01])  # ≈ 7 mm
    assert _blind_bound(far, origin, step, top, cfg) == cfg.top_width_max_m
    assert _blind_bound(near, origin, step, top, cfg) == 0.0
    assert _blind_bound(far, origin, step, 0.04, cfg) == 0.0  # a 37 mm face: always hit
    tilted = ScanConfig(blind_tilt_rad=0.0087)  # 17 mm of the face lost to tilt at 2 m
    assert _blind_bound(far, origin, step, 0.04, tilted) == cfg.top_width_max_m
    assert _blind_bound(far, None, step, top, cfg) == 0.0  # no laser position: no geometry


def _far_pair(lateral_band_m: float, lateral_below_m: float):  # type: ignore[no-untyped-def]
    """A far side of two adjacent rays: one in the band at 12 mm, its steeper neighbour just
    below the band (1 mm), laser at 0.17 m; base_link (m)."""
    from wsr_gtsam.core.scan import ScanPoints

    xyz = np.array([[0.0, lateral_band_m, 0.012], [0.0, lateral_below_m, 0.001]])
    return ScanPoints(
        xyz=xyz,
        stamps_ns=np.arange(2, dtype=np.int64),
        ray_index=np.array([10, 11], dtype=np.int64),
        scan_stamp_ns=0,
        n_rays=2,
        origin_m=np.array([0.0, 0.0, 0.17]),
        angle_step_rad=float(np.deg2rad(0.5)),
    )


def test_a_far_ray_on_the_top_gives_way_to_its_neighbour_on_the_face() -> None:
    """A bracket's roll lowers a far face's heights by lateral × roll (2 m × 6 mrad: 12 mm),
    so a ray that cleared the top edge and landed on the top 35 mm outward reads as a face
    point well below the near side's top. Its steeper neighbour met the face just below the
    band, 35 mm nearer: beyond the pair's noise, so the two are not on one vertical face and
    the neighbour is the face. Within the noise (5 mm) the band point stays."""
    top = 0.03  # the near side's top
    cfg = ScanConfig()
    off = ScanConfig(top_landed_sigmas=float("inf"))  # the rule off: the band point is kept
    for lateral_band, cfg_, expect in (
        (2.035, cfg, 2.0),
        (2.035, off, 2.035),
        (2.005, cfg, 2.005),
    ):
        pts = _far_pair(lateral_band, 2.0)
        face = frame_face_points(pts, cfg_, top)
        ref = frame_face_points_reference(pts, cfg_, top)
        np.testing.assert_array_equal(ref.xyz, face.xyz)
        np.testing.assert_array_equal(ref.bias_m, face.bias_m)
        assert face.face_y_m[LEFT] == pytest.approx(expect)
        assert len(face) == 1 and face.y[0] == pytest.approx(expect)
    # the neighbour taken is low on the face: it carries the bead zone's bound
    face = frame_face_points(_far_pair(2.035, 2.0), cfg, top)
    assert face.bias_m[0] == pytest.approx(-cfg.bead_height_m)
