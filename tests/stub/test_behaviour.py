"""Modes and dynamics seen over MAVLink: scripted leader turn, acceleration, GUIDED timeout,
LOITER, RTL, wind. Times are simulation times read from the telemetry (time_boot_ms)."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from stub_helpers import angle_diff, course_deg, ground_speed, track, vehicle

FAST = 25.0  # speedup for these tests


def at(samples, t_s):
    """The sample closest to simulation time t_s."""
    return min(samples, key=lambda m: abs(m.time_boot_ms - t_s * 1000))


def test_leader_scripted_turn_happens_on_time(start_stub, gcs):
    start_stub({"speedup": FAST, "vehicle": [vehicle(
        1, gcs.port, role="leader", mode="AUTO", course_deg=0.0, speed=12.0,
        turns=[{"time": 10.0, "course_change_deg": 90.0}])]})
    samples = track(gcs, 1, 25.0)
    before = [m for m in samples if 1000 <= m.time_boot_ms < 10000]
    assert all(angle_diff(course_deg(m), 0.0) < 0.5 for m in before)
    assert all(abs(ground_speed(m) - 12.0) < 0.05 for m in before)
    # the turn starts at t = 10 s (within one position sample) and is rate-limited
    turning = [m for m in samples if m.time_boot_ms > 10000 and angle_diff(course_deg(m), 0) > 1]
    assert turning and turning[0].time_boot_ms <= 10300
    assert angle_diff(course_deg(at(samples, 10.5)), 0.0) < 45.0
    assert angle_diff(course_deg(at(samples, 25.0)), 90.0) < 1.0


def test_leader_acceleration_and_wind(start_stub, gcs):
    start_stub({"speedup": FAST, "wind": {"north": 3.0, "east": -2.0}, "vehicle": [vehicle(
        1, gcs.port, role="leader", mode="AUTO", course_deg=45.0, speed=12.0, accel=0.5)]})
    samples = track(gcs, 1, 10.0)
    # ground speed grows by accel along the fixed ground course, whatever the wind
    assert ground_speed(at(samples, 10.0)) == pytest.approx(17.0, abs=0.3)
    assert angle_diff(course_deg(at(samples, 10.0)), 45.0) < 0.5
    wind = gcs.recv("WIND", 5)
    assert wind.speed == pytest.approx(math.hypot(3.0, -2.0), abs=1e-3)
    # ArduPilot reports the direction the wind comes from
    assert wind.direction == pytest.approx(math.degrees(math.atan2(2.0, -3.0)), abs=0.1)
    hud = gcs.recv("VFR_HUD", 5)
    c = math.radians(45.0)  # wind triangle: air = ground - wind
    air = math.hypot(hud.groundspeed * math.cos(c) - 3.0, hud.groundspeed * math.sin(c) + 2.0)
    assert hud.airspeed == pytest.approx(air, abs=0.1)


def test_guided_timeout_stops_obeying_the_last_setpoint(start_stub, gcs):
    world = start_stub({"speedup": FAST, "vehicle": [vehicle(
        2, gcs.port, flavour="arducopter", model="fixed_wing", mode="GUIDED", course_deg=0.0,
        speed=12.0)]})
    gcs.wait_peer(2)
    mask = 0b0000_1111_1100_0111  # velocity only (ignore position, acceleration, yaw, yaw rate)
    last_sent_ms = 0
    for _ in range(60):  # setpoints for ~10 s of simulation time
        gpi = gcs.recv("GLOBAL_POSITION_INT", 2, sysid=2)
        if gpi.time_boot_ms > 10000:
            break
        gcs.send(gcs.mav.set_position_target_local_ned_encode(
            0, 2, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, 0.0, 14.0, 0.0, 0, 0, 0, 0, 0),
            2)
        last_sent_ms = gpi.time_boot_ms
        gcs.collect(0.01)
    samples = track(gcs, 2, last_sent_ms / 1000 + 8.0)
    t_last = last_sent_ms / 1000
    # obeyed until GUID_TIMEOUT (3 s) after the last setpoint ...
    holding = [m for m in samples if t_last + 0.5 <= m.time_boot_ms / 1000 <= t_last + 2.8]
    assert holding and all(angle_diff(course_deg(m), 90.0) < 2.0 for m in holding)
    # ... then it stops following it: the fixed wing circles where it was (Copter: holds)
    after = at(samples, t_last + 6.0)
    assert angle_diff(course_deg(after), 90.0) > 20.0
    assert world.vehicle(2).counters["guided_timeouts"] == 1


def test_loiter_circles_at_wp_loiter_rad(start_stub, gcs):
    world = start_stub({"speedup": FAST, "vehicle": [vehicle(
        2, gcs.port, flavour="arduplane", mode="AUTO", course_deg=0.0, speed=14.0,
        min_turn_radius=25.0)]})
    gcs.wait_peer(2)
    gcs.send(gcs.mav.param_set_encode(2, 1, b"WP_LOITER_RAD", 90.0,
                                      mavlink.MAV_PARAM_TYPE_REAL32), 2)
    assert gcs.recv("PARAM_VALUE", 3, cond=lambda p: p.param_id == "WP_LOITER_RAD").param_value \
        == 90.0
    assert gcs.set_mode(2, 12) == mavlink.MAV_RESULT_ACCEPTED  # ArduPlane LOITER
    entry = gcs.recv("LOCAL_POSITION_NED", 3, sysid=2)
    t0 = entry.time_boot_ms / 1000
    hb = gcs.recv("HEARTBEAT", 3, sysid=2)
    assert hb.custom_mode == 12
    track(gcs, 2, t0 + 60.0)  # settle onto the circle
    ring = []
    while len(ring) < 400:  # > one revolution (2 pi 90 / 14 = 40 s = 800 samples at 20 Hz)
        m = gcs.recv("LOCAL_POSITION_NED", 3, sysid=2)
        ring.append((m.x, m.y))
    ring = ring + [(m.x, m.y) for m in gcs.collect(2.0) if m.get_type() == "LOCAL_POSITION_NED"]
    cn = sum(x for x, _ in ring) / len(ring)
    ce = sum(y for _, y in ring) / len(ring)
    radii = [math.hypot(x - cn, y - ce) for x, y in ring]
    assert sum(radii) / len(radii) == pytest.approx(90.0, rel=0.08)
    assert math.hypot(cn - entry.x, ce - entry.y) < 2.5 * 90.0
    assert world.vehicle(2).mode == "LOITER"


def test_rtl_flies_home_then_loiters(start_stub, gcs):
    world = start_stub({"speedup": FAST, "vehicle": [vehicle(
        2, gcs.port, flavour="arducopter", model="fixed_wing", mode="AUTO", course_deg=30.0,
        speed=15.0)]})
    track(gcs, 2, 30.0)  # 450 m out
    assert gcs.set_mode(2, 6) == mavlink.MAV_RESULT_ACCEPTED  # ArduCopter RTL
    home = gcs.recv("HOME_POSITION", 3, sysid=2)
    assert (home.x, home.y) == (0.0, 0.0)
    dist = []
    for m in track(gcs, 2, 150.0, timeout=60):
        if m.time_boot_ms > 30500:
            dist.append(math.hypot(*world.vehicle(2).local_from_global(m.lat * 1e-7,
                                                                        m.lon * 1e-7)))
    assert dist[0] > 400.0
    assert min(dist) < 100.0  # it got home
    radius = world.vehicle(2).loiter_radius()
    tail = dist[-300:]  # the last 15 s: circling home at the loiter radius
    assert all(abs(d - radius) < 0.15 * radius for d in tail)
