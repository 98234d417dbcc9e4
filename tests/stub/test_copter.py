"""The ArduCopter face on the multirotor model: on the ground until a take-off, arming checks
with their STATUSTEXT, GUIDED take-off, hover, LAND, EXTENDED_SYS_STATE, a copter mission."""

from __future__ import annotations

import math

import pymap3d
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from stub_helpers import vehicle

ACCEPTED, FAILED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_FAILED
LAT, LON, ALT = -35.3632621, 149.1652374, 100.0
ON_GROUND, IN_AIR = mavlink.MAV_LANDED_STATE_ON_GROUND, mavlink.MAV_LANDED_STATE_IN_AIR
TAKEOFF, LANDING = mavlink.MAV_LANDED_STATE_TAKEOFF, mavlink.MAV_LANDED_STATE_LANDING
VELOCITY_ONLY = 0b0000_1111_1100_0111


@pytest.fixture
def copter(start_stub, gcs):
    world = start_stub({"speedup": 20.0, "wind": {"north": 3.0, "east": -2.0}, "vehicle": [
        vehicle(1, gcs.port, flavour="arducopter", mode="GUIDED", armed=False, lat=LAT,
                lon=LON, alt=ALT, course_deg=0.0, speed=0.0)]})
    gcs.wait_peer(1)
    return world


def landed_state(gcs) -> int:
    return gcs.recv("EXTENDED_SYS_STATE", 5, sysid=1).landed_state


def rel_alt(m) -> float:
    return m.relative_alt / 1000.0


def test_takeoff_hover_and_land(copter, gcs):
    v = copter.vehicle(1)
    assert v.multirotor  # the ArduCopter face's default model
    assert landed_state(gcs) == ON_GROUND
    # arming checks: a mode that is not armable is refused, with the reason as STATUSTEXT
    assert gcs.set_mode(1, 6) == ACCEPTED  # RTL
    assert gcs.command_long(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == FAILED
    text = gcs.recv("STATUSTEXT", 3, sysid=1)
    assert text is not None and "not armable" in text.text and "RTL" in text.text
    assert gcs.set_mode(1, 4) == ACCEPTED  # GUIDED
    # no take-off while disarmed
    assert gcs.command_long(1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20) == FAILED
    assert gcs.command_long(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    # armed on the ground is not airborne
    gcs.collect(0.3)
    gpi = gcs.recv("GLOBAL_POSITION_INT", 3, sysid=1)
    assert (gpi.vx, gpi.vy, gpi.vz) == (0, 0, 0) and abs(rel_alt(gpi)) < 0.01
    assert landed_state(gcs) == ON_GROUND
    assert gcs.command_long(1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20) == ACCEPTED
    assert gcs.command_long(1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 30) == FAILED
    states, climb, drift = set(), 0.0, 0.0
    while True:
        m = gcs.recv(None, 5, sysid=1, cond=lambda m: m.get_type() in (
            "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT"))
        assert m is not None
        if m.get_type() == "EXTENDED_SYS_STATE":
            states.add(m.landed_state)
            if m.landed_state == IN_AIR:
                break
        else:
            climb = max(climb, -m.vz / 100.0)
            n, e, _ = pymap3d.geodetic2ned(m.lat * 1e-7, m.lon * 1e-7, ALT, LAT, LON, ALT)
            drift = max(drift, math.hypot(n, e))
    assert TAKEOFF in states
    assert climb <= 2.5 + 0.01  # WPNAV_SPEED_UP
    assert drift < 0.5  # straight up, in 3.6 m/s of wind
    assert v.state.altitude == pytest.approx(20.0, abs=0.6)
    # it hovers: a few seconds later it is still over the same point, at the same height
    t0 = gcs.recv("GLOBAL_POSITION_INT", 3, sysid=1).time_boot_ms
    while (m := gcs.recv("GLOBAL_POSITION_INT", 3, sysid=1)).time_boot_ms < t0 + 10000:
        pass
    n, e, _ = pymap3d.geodetic2ned(m.lat * 1e-7, m.lon * 1e-7, ALT, LAT, LON, ALT)
    assert math.hypot(n, e) < 0.5 and rel_alt(m) == pytest.approx(20.0, abs=0.6)
    assert math.hypot(m.vx, m.vy) <= 5  # cm/s
    assert gcs.command_long(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == FAILED  # flying
    # NAV_LAND: LAND mode, descent, touch down, disarmed
    assert gcs.command_long(1, mavlink.MAV_CMD_NAV_LAND) == ACCEPTED
    assert gcs.recv("HEARTBEAT", 3, sysid=1, cond=lambda h: h.custom_mode == 9) is not None
    assert landed_state(gcs) == LANDING
    hb = gcs.recv("HEARTBEAT", 30, sysid=1,
                  cond=lambda h: not h.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb is not None
    assert landed_state(gcs) == ON_GROUND
    gpi = gcs.recv("GLOBAL_POSITION_INT", 3, sysid=1)
    assert abs(rel_alt(gpi)) < 0.1 and (gpi.vx, gpi.vy, gpi.vz) == (0, 0, 0)
    assert v.landed and not v.armed


def test_velocity_setpoints_then_stop_and_hover(start_stub, gcs):
    world = start_stub({"speedup": 20.0, "vehicle": [vehicle(
        1, gcs.port, flavour="arducopter", mode="GUIDED", course_deg=0.0, speed=0.0)]})
    gcs.wait_peer(1)
    v = world.vehicle(1)

    def setpoint(vn: float, ve: float) -> None:
        gcs.send(gcs.mav.set_position_target_local_ned_encode(
            0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, 0, 0, 0, vn, ve, 0,
            0, 0, 0, 0, 0), 1)

    t0 = gcs.recv("GLOBAL_POSITION_INT", 3, sysid=1).time_boot_ms
    accel = 0.0
    last = None
    while True:  # 8 s of 6 m/s east, then 8 s of "stand still"
        m = gcs.recv("GLOBAL_POSITION_INT", 3, sysid=1)
        t = (m.time_boot_ms - t0) / 1000.0
        setpoint(0.0, 6.0) if t < 8.0 else setpoint(0.0, 0.0)
        if last is not None and m.time_boot_ms > last.time_boot_ms:
            dt = (m.time_boot_ms - last.time_boot_ms) / 1000.0
            accel = max(accel, math.hypot(m.vx - last.vx, m.vy - last.vy) / 100.0 / dt)
        last = m
        if 7.5 < t < 8.0:
            assert m.vy == pytest.approx(600, abs=5)  # settled on the setpoint
        if t > 16.0:
            break
    assert math.hypot(m.vx, m.vy) < 5  # stopped: a multirotor can hover
    assert accel <= 2.5 * 1.1 + 0.5  # WPNAV_ACCEL, with the 1 cm/s resolution of the field
    assert v.mode == "GUIDED" and v.counters["rejected_setpoints"] == 0


def test_copter_mission_takeoff_waypoints_land(start_stub, gcs):
    """AUTO on the multirotor: TAKEOFF, two waypoints (reached within WPNAV_RADIUS), LAND at a
    point; MISSION_ITEM_REACHED in order; the copter lands there and disarms."""
    import test_mission as tm

    world = start_stub({"speedup": 25.0, "vehicle": [vehicle(
        1, gcs.port, flavour="arducopter", mode="GUIDED", armed=False, lat=LAT, lon=LON,
        alt=ALT, course_deg=0.0, speed=0.0)]})
    gcs.wait_peer(1)
    v = world.vehicle(1)
    plan = [tm.item(0, 16), tm.item(1, mavlink.MAV_CMD_NAV_TAKEOFF, alt=15, here=True),
            tm.item(2, 16, 100, 0, 15), tm.item(3, 16, 100, 100, 25),
            tm.item(4, mavlink.MAV_CMD_NAV_LAND, 0, 100, 0)]
    assert tm.upload(gcs, 1, plan) == mavlink.MAV_MISSION_ACCEPTED
    assert gcs.set_mode(1, 3) == ACCEPTED  # AUTO (not armable: arm in GUIDED first)
    assert gcs.command_long(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == FAILED
    assert gcs.set_mode(1, 4) == ACCEPTED
    assert gcs.command_long(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert gcs.set_mode(1, 3) == ACCEPTED
    reached, closest = [], {2: math.inf, 3: math.inf}
    corners = {2: (100.0, 0.0), 3: (100.0, 100.0)}
    while len(reached) < 4:
        m = gcs.recv(None, 5, sysid=1, cond=lambda m: m.get_type() in (
            "MISSION_ITEM_REACHED", "LOCAL_POSITION_NED"))
        assert m is not None, reached
        assert m.get_type() != "LOCAL_POSITION_NED" or m.time_boot_ms < 200_000, reached
        if m.get_type() == "MISSION_ITEM_REACHED":
            reached.append(m.seq)
        else:
            for seq, (n, e) in corners.items():
                closest[seq] = min(closest[seq], math.hypot(m.x - n, m.y - e))
    assert reached == [1, 2, 3, 4]
    # each waypoint passed within WPNAV_RADIUS (200 cm), give or take one 20 Hz sample
    assert all(d <= 2.3 for d in closest.values()), closest
    assert v.landed and not v.armed
    n, e, _ = v.position_ned()
    assert math.hypot(n - 0.0, e - 100.0) < 1.0 and abs(v.state.altitude) < 0.1


def test_modes_the_stub_used_to_refuse(start_stub, gcs):
    """ArduCopter ALT_HOLD / POSHOLD (no sticks: hold position) and ArduPlane FBWA (wings
    level, straight on, altitude held) are accepted and flown."""
    world = start_stub({"speedup": 20.0, "vehicle": [
        vehicle(1, gcs.port, flavour="arducopter", mode="GUIDED", speed=5.0, course_deg=0.0),
        vehicle(2, gcs.port, flavour="arduplane", mode="LOITER", speed=15.0)]})
    gcs.wait_peer(1)
    gcs.wait_peer(2)
    for custom in (2, 16):  # ALT_HOLD, POSHOLD
        assert gcs.set_mode(1, custom) == ACCEPTED
        assert gcs.recv("HEARTBEAT", 3, sysid=1, cond=lambda h, c=custom: h.custom_mode == c)
    t0 = gcs.recv("GLOBAL_POSITION_INT", 3, sysid=1).time_boot_ms
    m = gcs.recv("GLOBAL_POSITION_INT", 10, sysid=1,
                 cond=lambda m: m.time_boot_ms > t0 + 10000)
    assert math.hypot(m.vx, m.vy) <= 2  # cm/s: stopped and holding
    assert gcs.set_mode(2, 5) == ACCEPTED  # FBWA
    p = world.vehicle(2)
    h0 = p.state.heading
    t0 = gcs.recv("GLOBAL_POSITION_INT", 3, sysid=2).time_boot_ms
    gcs.recv("GLOBAL_POSITION_INT", 10, sysid=2, cond=lambda m: m.time_boot_ms > t0 + 10000)
    assert abs(math.remainder(p.state.heading - h0, 2 * math.pi)) < math.radians(45)
    assert abs(p.state.turn_rate) < 0.01  # straight on after the roll-out
