"""The seeded world family: determinism, drawn ranges, frame-profile geometry, returns."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from wsr_gtsam.cli import app
from wsr_gtsam.errors import ConfigError
from wsr_gtsam.io.log import LogReader
from wsr_gtsam.records import Mount, Scan
from wsr_gtsam.sim.presets import IDEAL
from wsr_gtsam.sim.robot import RobotGeometry
from wsr_gtsam.sim.scanner import ScannerParams, simulate_scans
from wsr_gtsam.sim.scene import FrameProfile, Scene
from wsr_gtsam.sim.simulate import SimConfig
from wsr_gtsam.sim.worlds import (
    GLASS_THICKNESSES_M,
    RANGES,
    draw_world,
    world_config,
    world_params_of,
)

RECT = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0], [0.0, 2.0]])


def _ray(o: tuple[float, float, float], d: tuple[float, float, float]) -> tuple[np.ndarray, ...]:
    return np.array([o], dtype=float), np.array([d], dtype=float)


# --------------------------------------------------------------------------- the draw


def test_same_seed_same_world_and_different_seeds_differ() -> None:
    assert draw_world(7) == draw_world(7)
    assert world_config(7) == world_config(7)
    assert draw_world(7) != draw_world(8)
    with pytest.raises(ConfigError, match="seed"):
        draw_world(-1)


def test_drawn_parameters_stay_inside_their_ranges() -> None:
    def inside(name: str, v: float) -> bool:
        r = RANGES[name]
        return r.lo - 1e-12 <= v <= r.hi + 1e-12

    seen_edges, seen_beads, scenes, jitter_off, dark = set(), set(), set(), 0, 0
    for seed in range(60):
        w = draw_world(seed)
        p = w.profile
        assert inside("width_m", w.width_m) and inside("height_m", w.height_m)
        assert 1 <= w.laps <= 3 and w.direction in ("ccw", "cw")
        assert inside("scan_step_deg", w.scan_step_deg) and inside("scan_hz", w.scan_hz)
        assert w.sample_rate_hz in (4000.0, 8000.0)
        # a mode of the scanner: rays per second at the sample rate
        assert abs(w.scan_hz * 360.0 / w.scan_step_deg - w.sample_rate_hz) < 0.5 * w.scan_hz
        assert inside("laser_height_m", w.laser_height_m)
        assert all(inside("bracket_error_rad", v) for v in w.bracket_error_rpy_rad)
        assert inside("face_height_m", p.face_height_m) and inside("top_width_m", p.top_width_m)
        assert w.glass_thickness_m in GLASS_THICKNESSES_M
        assert p.below_glass_m == w.glass_thickness_m
        assert 0.0 <= w.mixed_pixel_prob <= 1.0 and inside("beam_width_rad", w.beam_width_rad)
        assert inside("spurious_return_prob", w.spurious_return_prob)
        assert w.scene == "lab" or not w.clutter_boxes
        m = RANGES["start_margin_m"].lo
        assert m <= w.start[0] <= w.width_m - m and m <= w.start[1] <= w.height_m - m
        if w.angle_jitter_rad == 0.0:
            jitter_off += 1
        else:
            assert inside("angle_jitter_deg", math.degrees(w.angle_jitter_rad))
        dark += w.dark_frame
        seen_edges.add(p.top_edge)
        seen_beads.add(p.bead)
        scenes.add(w.scene)
    # every kind is drawn, and both with and without jitter
    assert seen_edges == {"square", "bevel", "round"}
    assert seen_beads == {"none", "sealant", "gasket"}
    assert scenes == {"lab", "facade"}
    assert 0 < jitter_off < 60 and 0 < dark < 60


def test_every_range_says_where_it_comes_from() -> None:
    for name, r in RANGES.items():
        assert r.lo <= r.hi, name
        assert r.source.strip(), name


def test_world_parameters_are_recorded_in_the_log(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``wsr simulate --world random`` writes the world's parameters into the log's notes."""
    w = draw_world(11)

    def small(seed: int) -> SimConfig:  # world 11 on a small window, to keep the test quick
        assert seed == 11
        cfg = dataclasses.replace(
            w.sim_config(), corners=((0.0, 0.0), (0.6, 0.0), (0.6, 0.8), (0.0, 0.8))
        )
        return dataclasses.replace(cfg, laps=1, follow_distance_m=0.2, start=None)

    monkeypatch.setattr("wsr_gtsam.sim.cli.world_config", small)
    path = tmp_path / "w.mcap"
    res = CliRunner().invoke(app, ["simulate", str(path), "--world", "random", "--seed", "11"])
    assert res.exit_code == 0, res.output
    with LogReader(path) as r:
        truth = r.window_truth
    assert truth is not None
    params = world_params_of(truth.extra)
    assert params is not None
    assert params == json.loads(json.dumps(w.as_dict()))
    assert params["profile_face_height_m"] == pytest.approx(truth.frame_height_m)
    assert truth.extra["world"] == "random"
    assert world_params_of({}) is None
    with pytest.raises(ConfigError, match="JSON"):
        world_params_of({"world_params": "{"})


def test_random_world_refuses_shape_options(tmp_path: Path) -> None:
    out = tmp_path / "x.mcap"
    res = CliRunner().invoke(app, ["simulate", str(out), "--world", "random", "--window", "1x1"])
    assert res.exit_code == 2 and "--world random" in res.output
    res = CliRunner().invoke(app, ["simulate", str(out), "--world", "bogus"])
    assert res.exit_code == 2 and "choose default, random" in res.output
    assert not out.exists()


# --------------------------------------------------------------------------- profile geometry


def test_box_profile_is_the_old_box() -> None:
    a = Scene(RECT, (0.5, 0.2, 0.0), frame_height_m=0.03, frame_width_m=0.05)
    b = Scene(RECT, (0.5, 0.2, 0.0), profile=FrameProfile(0.03, 0.05))
    assert np.array_equal(a._tris, b._tris)  # type: ignore[attr-defined]
    assert a.section.tolist() == [[0.0, 0.0], [0.0, 0.03], [0.05, 0.03], [0.05, -0.02]]


def test_ray_onto_profile_hits_where_expected() -> None:
    prof = FrameProfile(
        0.03, 0.05, top_edge="round", top_edge_m=0.004, bead="sealant", bead_m=0.005,
        below_glass_m=0.006,
    )  # fmt: skip
    # window frame = odom (origin at a corner, no turn); edge y = 0, frame outward at y < 0
    scene = Scene(RECT, (0.0, 0.0, 0.0), profile=prof)
    # horizontal ray at mid-face height: the face, at y = 0
    r = scene.cast(*_ray((0.5, 0.3, 0.015), (0.0, -1.0, 0.0)))[0]
    assert r == pytest.approx(0.3, abs=1e-12)
    # just above the bead's end (z = 5.2 mm) still on the face
    assert scene.cast(*_ray((0.5, 0.3, 0.0052), (0.0, -1.0, 0.0)))[0] == pytest.approx(0.3)
    # a concave sealant fillet over the glass: its height at u = −b/2 (y = +b/2)
    b = 0.005
    z_arc = b - math.sqrt(b**2 - (b / 2) ** 2)  # centre (−b, b), point at u = −b/2
    r = scene.cast(*_ray((0.5, b / 2, 0.1), (0.0, 0.0, -1.0)))[0]
    assert 0.1 - r == pytest.approx(z_arc, abs=2e-4)  # on the chord of the 4-segment arc
    # straight down onto the rounded top edge at u = e: the top (z = h)
    e = 0.004
    r = scene.cast(*_ray((0.5, -e, 0.1), (0.0, 0.0, -1.0)))[0]
    assert 0.1 - r == pytest.approx(0.03, abs=1e-9)
    # at u = e/2 the rounding is lower than the top
    r = scene.cast(*_ray((0.5, -e / 2, 0.1), (0.0, 0.0, -1.0)))[0]
    assert 0.03 - 0.001 < 0.1 - r < 0.03
    # through the (invisible) glass: the face continues below the glass plane
    r = scene.cast(*_ray((0.5, 0.3, -0.003), (0.0, -1.0, 0.0)))[0]
    assert r == pytest.approx(0.3, abs=1e-12)
    # below the face's foot the ray runs under the frame to its outer face (down to the floor)
    r = scene.cast(*_ray((0.5, 0.3, -0.008), (0.0, -1.0, 0.0)))[0]
    assert r == pytest.approx(0.35, abs=1e-12)


def test_bevelled_top_and_grazing_ray_from_afar() -> None:
    prof = FrameProfile(0.02, 0.04, top_edge="bevel", top_edge_m=0.003)
    scene = Scene(RECT, (0.0, 0.0, 0.0), kind="facade", profile=prof)
    # straight down onto the bevel halfway along it: z = h − e/2
    r = scene.cast(*_ray((0.5, -0.0015, 0.1), (0.0, 0.0, -1.0)))[0]
    assert 0.1 - r == pytest.approx(0.02 - 0.0015, abs=1e-9)
    # a ray from 2 m across the window aimed just over the top edge lands on the top
    o = (0.5, 2.0 - 0.2, 0.17)
    target = np.array([0.5, -0.01, 0.0201])
    d = target - np.array(o)
    r = scene.cast(*_ray(o, tuple(d)))[0]
    p = np.array(o) + r * d
    assert p[2] == pytest.approx(0.02, abs=1e-9) and -0.04 < p[1] < -0.003


def test_profile_validation() -> None:
    with pytest.raises(ConfigError, match="positive"):
        FrameProfile(0.0, 0.05)
    with pytest.raises(ConfigError, match="top edge"):
        FrameProfile(0.01, 0.05, top_edge="bevel", top_edge_m=0.006)
    with pytest.raises(ConfigError, match="bead"):
        FrameProfile(0.01, 0.05, bead="gasket", bead_m=0.006)


# --------------------------------------------------------------------------- returns


def _diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a − b where both are finite, else 0."""
    both = np.isfinite(a) & np.isfinite(b)
    return np.where(both, np.where(both, a, 0.0) - np.where(both, b, 0.0), 0.0)


def _scan_once(scene: Scene, noise: object, res_deg: float = 0.45) -> np.ndarray:
    mount = Mount(translation=(0.0, 0.0, 0.17))
    rng = np.random.default_rng(0)
    t = np.array([0.0, 10.0])
    pose = np.zeros((2, 3))
    scans: list[Scan] = simulate_scans(
        scene, t, pose, np.array([0.0]), 0, ScannerParams(res_deg), mount,
        RobotGeometry().body_boxes, noise, rng,  # type: ignore[arg-type]
    )  # fmt: skip
    return scans[0].ranges.astype(float)


def test_mixed_pixels_lie_between_the_two_surfaces() -> None:
    # robot 0.3 m from edge y = 0 (heading +x: the scan plane is the y–z plane)
    scene = Scene(RECT, (0.5, 0.3, 0.0), profile=FrameProfile(0.03, 0.05))
    clean = _scan_once(scene, IDEAL)
    wide = 0.05  # a very wide beam: every footprint straddles a lot
    mixed = _scan_once(scene, dataclasses.replace(IDEAL, mixed_pixel_prob=1.0, beam_width_rad=wide))
    n = len(clean)
    inc = 2 * math.pi / n
    changed = np.flatnonzero(
        np.isfinite(clean) & np.isfinite(mixed) & (np.abs(_diff(mixed, clean)) > 1e-4)
    )
    assert len(changed) > 10
    mount = Mount(translation=(0.0, 0.0, 0.17))
    rot = mount.matrix()
    for i in changed:
        a = -math.pi + inc * i
        lo_hi = []
        for s in (-0.5, 0.5):
            dl = np.array([math.cos(a + s * wide), math.sin(a + s * wide), 0.0])
            lo_hi.append(scene.cast(np.array([[0.0, 0.0, 0.17]]), (rot @ dl)[None, :])[0])
        lo, hi = min(lo_hi), max(lo_hi)
        assert lo - 1e-6 <= mixed[i] <= hi + 1e-6


def test_dark_frame_loses_more_frame_returns_and_clutter_comes_in_front() -> None:
    scene = Scene(RECT, (0.5, 0.3, 0.0), profile=FrameProfile(0.03, 0.05))
    clean = _scan_once(scene, IDEAL, 0.25)
    dark = _scan_once(scene, dataclasses.replace(IDEAL, frame_dropout_prob=0.5), 0.25)
    n = len(clean)
    inc = 2 * math.pi / n
    rot = Mount(translation=(0.0, 0.0, 0.17)).matrix()
    a = -math.pi + inc * np.arange(n)
    d = np.column_stack([np.cos(a), np.sin(a), np.zeros(n)]) @ rot.T
    _, on_frame = scene.cast_with_source(np.tile([0.0, 0.0, 0.17], (n, 1)), d)
    ok = np.isfinite(clean)
    lost_frame = np.mean(~np.isfinite(dark[on_frame & ok]))
    lost_rest = np.mean(~np.isfinite(dark[~on_frame & ok]))
    assert on_frame.sum() > 20
    assert 0.25 < lost_frame < 0.75 and lost_rest == 0.0
    spur = _scan_once(scene, dataclasses.replace(IDEAL, spurious_return_prob=0.5), 0.25)
    moved = ok & np.isfinite(spur) & (np.abs(_diff(spur, clean)) > 1e-6)
    assert moved.sum() > 50
    assert np.all(spur[moved] <= clean[moved] + 1e-6)  # always in front of the surface


def test_clutter_boxes_are_opaque() -> None:
    box = ((0.3, -0.8, -0.02), (0.7, -0.5, 0.3))
    scene = Scene(RECT, (0.0, 0.0, 0.0), clutter_boxes=(box,))
    r = scene.cast(*_ray((0.5, 0.3, 0.2), (0.0, -1.0, 0.0)))[0]
    assert r == pytest.approx(0.8, abs=1e-12)  # the box's near side at y = −0.5
    assert scene.cast(*_ray((0.2, 0.3, 0.2), (0.0, -1.0, 0.0)))[0] > 1.0  # beside it: the wall
