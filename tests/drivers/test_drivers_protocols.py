"""Pure parts: protocol encodings (against the vendors' libraries), kinematics, scan conversion."""

from __future__ import annotations

import dataclasses
import math

import dynamixel_sdk as dxl
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from rplidar import _process_scan

from drivers.base import WheelOdometry, body_twist, tick_delta, to_int32, wheel_rates
from drivers.emulators.dynamixel import crc16, make_packet, stuff, unstuff
from drivers.emulators.rplidar import descriptor, encode_measure
from drivers.emulators.world import World
from drivers.lidar import measures_to_scan
from wsr_gtsam.errors import ConfigError, DeviceError
from wsr_gtsam.sim.motion import lap_path
from wsr_gtsam.sim.presets import noise_preset
from wsr_gtsam.sim.scene import Scene as SimScene
from wsr_gtsam.sim.simulate import SimConfig


@given(st.binary(max_size=64))
def test_crc16_matches_robotis_sdk(data: bytes) -> None:
    ph = dxl.Protocol2PacketHandler()
    assert crc16(data) == ph.updateCRC(0, list(data), len(data))


@given(st.binary(max_size=64))
def test_byte_stuffing_round_trips(data: bytes) -> None:
    stuffed = stuff(data)
    assert unstuff(stuffed) == data
    assert b"\xff\xff\xfd\xfd" in stuffed or b"\xff\xff\xfd" not in data


def test_status_packet_parses_with_the_sdk_framing() -> None:
    pkt = make_packet(1, 0x55, bytes([0, 0x06, 0x04, 46]))
    assert pkt[:4] == b"\xff\xff\xfd\x00"
    assert int.from_bytes(pkt[5:7], "little") == len(pkt) - 7
    assert crc16(pkt[:-2]) == int.from_bytes(pkt[-2:], "little")


@given(
    st.booleans(),
    st.integers(0, 63),
    st.floats(0, 359.98, allow_nan=False),
    st.floats(0, 16000, allow_nan=False),
)
def test_measure_packet_decodes_with_rplidar_library(
    new: bool, quality: int, angle: float, dist: float
) -> None:
    got_new, got_q, got_angle, got_dist = _process_scan(encode_measure(new, quality, angle, dist))
    assert got_new == new and got_q == quality
    assert abs((got_angle - angle + 180) % 360 - 180) <= 1 / 128 + 1e-9
    assert abs(got_dist - dist) <= 0.125 + 1e-9


def test_descriptor_layout() -> None:
    assert descriptor(5, False, 0x81) == bytes([0xA5, 0x5A, 5, 0, 0, 0x40, 0x81])
    assert descriptor(20, True, 0x04) == bytes([0xA5, 0x5A, 20, 0, 0, 0, 0x04])


@given(st.floats(-0.5, 0.5), st.floats(-5, 5))
def test_wheel_rates_invert_body_twist(v: float, omega: float) -> None:
    wl, wr = wheel_rates(v, omega, 0.033, 0.16)
    v2, w2 = body_twist(wl, wr, 0.033, 0.16)
    assert v2 == pytest.approx(v, abs=1e-12) and w2 == pytest.approx(omega, abs=1e-12)


@given(st.integers(-(2**31), 2**31 - 1), st.integers(-(2**30), 2**30))
def test_tick_delta_survives_the_int32_wrap(start: int, delta: int) -> None:
    after = to_int32((start + delta) % 2**32)
    assert tick_delta(start, after) == delta


def test_wheel_odometry_straight_then_quarter_turn_across_wrap() -> None:
    odo = WheelOdometry(radius=0.033, separation=0.16)
    start = 2**31 - 100  # both counters wrap during the motion
    odo.update(0, start, start)
    ticks_per_m = 4096 / (2 * math.pi * 0.033)
    d = round(0.5 * ticks_per_m)
    o = odo.update(1_000_000_000, to_int32((start + d) % 2**32), to_int32((start + d) % 2**32))
    assert o.x == pytest.approx(0.5, abs=1e-3) and o.y == pytest.approx(0.0, abs=1e-9)
    assert o.v == pytest.approx(0.5, abs=1e-3)
    arc = round((math.pi / 2) * 0.08 * ticks_per_m)  # spin in place by +90°
    o = odo.update(
        2_000_000_000,
        to_int32((start + d - arc) % 2**32),
        to_int32((start + d + arc) % 2**32),
    )
    assert o.theta == pytest.approx(math.pi / 2, abs=2e-3)
    assert o.x == pytest.approx(0.5, abs=1e-3)
    assert o.omega == pytest.approx(math.pi / 2, abs=2e-3)


def test_measures_to_scan_converts_units_and_direction() -> None:
    n = 4
    angles_cw = np.array([0.0, 90.0, 180.0, 270.0])
    dist = np.array([1000.0, 0.0, 250.0, 2000.0])
    stamps = np.array([0, 25, 50, 75]) * 1_000_000
    scan = measures_to_scan(angles_cw, dist, np.full(n, 47), stamps, 100_000_000, 0.15, 12.0)
    assert scan.stamp_ns == 0 and scan.scan_time == pytest.approx(0.1)
    assert scan.time_increment == pytest.approx(0.025)
    assert np.allclose(scan.angles, [0, -np.pi / 2, -np.pi, -3 * np.pi / 2])  # clockwise → ROS
    assert scan.ranges[0] == pytest.approx(1.0) and np.isinf(scan.ranges[1])
    assert scan.ranges[2] == pytest.approx(0.25)
    with pytest.raises(DeviceError):
        measures_to_scan(angles_cw[:1], dist[:1], np.ones(1), stamps[:1], 1, 0.15, 12.0)


def test_measures_to_scan_fits_the_angle_line_to_every_measure() -> None:
    """The first measure of a revolution is the first past 0°: always late in its slot.

    A scan anchored on it turns all its rays by that lateness; the least-squares
    line through every measured angle does not.
    """
    n, step = 200, 1.8
    rng = np.random.default_rng(3)
    angles_cw = np.arange(n) * step + rng.uniform(-0.36, 0.36, n)
    angles_cw[0] = 0.3  # just past 0°, as the device reports a new revolution
    stamps = np.arange(n) * 500_000
    scan = measures_to_scan(
        angles_cw, np.full(n, 500.0), np.full(n, 47), stamps, n * 500_000, 0.15, 12.0
    )
    # the rays' angles scatter about the line by the jitter, not about a turned line
    err = scan.angles + np.radians(angles_cw)
    assert abs(np.mean(err[1:])) < 3e-4  # rad; anchored on measure 0: −3.2 mrad
    assert scan.angle_increment == pytest.approx(-np.radians(step), rel=1e-3)


def _laser_angle(dy: float, dz: float) -> float:
    """ROS laser angle of a ray going (dy, dz) in base_link with the default mount."""
    return math.atan2(dz, dy)  # laser x = base_link +y, laser y = base_link +z


def test_world_casts_through_the_simulators_scene() -> None:
    window = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    world = World(window, (0.5, 0.3, 0.0), noise="ideal")
    assert isinstance(world.scene, SimScene)  # no geometry of its own
    rays = np.array(
        [
            _laser_angle(-0.3, -0.155),  # reaches y = 0 at z = 0.015: on the inner face
            _laser_angle(-0.3, -0.5),  # steep: blocked by the robot's own board stack
            _laser_angle(-1.0, 0.5),  # over the frame onto the lab's wall 1.2 m beyond
        ]
    )
    r = world.cast_laser(rays)
    assert r[0] == pytest.approx(math.hypot(0.3, 0.155), rel=1e-9)
    assert np.isinf(r[1])
    assert r[2] == pytest.approx(1.5 * math.sqrt(1.25), rel=1e-9)
    facade = World(window, (0.5, 0.3, 0.0), kind="facade")
    assert np.isinf(facade.cast_laser(rays[2:]))[0]  # sky outside a façade
    assert world.truth().corners == ((-0.5, -0.3), (0.5, -0.3), (0.5, 0.7), (-0.5, 0.7))
    with pytest.raises(ConfigError, match="not inside"):
        World(window, (1.5, 0.3, 0.0))


def test_world_robot_has_the_true_geometry_and_the_encoders_the_nominal() -> None:
    noise = dataclasses.replace(noise_preset("ideal"), wheel_separation_error=0.1)
    world = World(
        np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]), (1.0, 1.0, 0.0), noise=noise
    )
    rate = 2.0  # rad/s: turn in place, left wheel back, right forward
    for _ in range(200):
        wl, wr = world.step(0.005, -rate, rate)
    s = world.state()
    assert wr == pytest.approx(rate, rel=1e-3) and wl == pytest.approx(-rate, rel=1e-3)  # lag over
    r, b = world.robot.wheel_radius_m, world.robot.wheel_separation_m
    encoder_turn = (s.phi_right - s.phi_left) * r / b  # what nominal odometry reports
    assert s.theta == pytest.approx(encoder_turn / 1.1, rel=1e-9)  # wider true separation
    assert (s.x, s.y) == pytest.approx((1.0, 1.0), abs=1e-9)
    assert world.step(0.0, 1.0, 1.0) == (0.0, 0.0)


def test_world_from_a_simulator_configuration() -> None:
    cfg = SimConfig(
        corners=((0.0, 0.0), (0.6, 0.0), (0.6, 0.5), (0.0, 0.5)), noise="harsh", scene="facade"
    )
    world = World.from_sim(cfg)
    start = lap_path(np.array(cfg.corners), cfg.follow_distance_m, cfg.direction, 1).start
    assert world.start == pytest.approx(start)
    assert world.noise == noise_preset("harsh") and world.scene.kind == "facade"
    assert world.pose_odom() == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)  # odom = first pose
    # harsh: wheels 0.5 % / -0.4 % off their radius, separation 3 % wider than nominal
    assert world.true_radius_m == pytest.approx((0.033 * 1.005, 0.033 * 0.996))
    assert world.true_separation_m == pytest.approx(0.160 * 1.03)
