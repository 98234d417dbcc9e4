"""The arduplane face: GUIDED_CHANGE_HEADING / _SPEED / _ALTITUDE obeyed, velocity setpoints not,
and the ACKs ArduPlane would give (GCS_MAVLink_Plane.cpp handle_command_int_guided_slew_commands)."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from stub_helpers import angle_diff, course_deg, track, vehicle

ACCEPTED, DENIED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
FAILED, UNSUPPORTED = mavlink.MAV_RESULT_FAILED, mavlink.MAV_RESULT_UNSUPPORTED
SPEED, ALT, HEADING = (mavlink.MAV_CMD_GUIDED_CHANGE_SPEED, mavlink.MAV_CMD_GUIDED_CHANGE_ALTITUDE,
                       mavlink.MAV_CMD_GUIDED_CHANGE_HEADING)
VELOCITY_ONLY = 0b0000_1111_1100_0111


@pytest.fixture
def plane(start_stub, gcs):
    world = start_stub({"speedup": 25.0, "wind": {"north": 2.0, "east": 3.0}, "vehicle": [vehicle(
        3, gcs.port, flavour="arduplane", mode="AUTO", course_deg=0.0, speed=14.0,
        stall_speed=9.0, max_speed=25.0, alt=120.0)]})
    gcs.wait_peer(3)
    hb = gcs.recv("HEARTBEAT", 3, sysid=3)
    assert hb.type == mavlink.MAV_TYPE_FIXED_WING and hb.custom_mode == 10  # Plane AUTO
    return world


def test_guided_commands_are_refused_outside_guided(plane, gcs):
    assert gcs.command_int(3, HEADING, 0, 90) == FAILED
    assert gcs.command_int(3, SPEED, 0, 15) == FAILED
    assert gcs.command_int(3, ALT, 0, 0, 0, z=150) == FAILED


def test_change_heading_and_speed_obeyed_velocity_ignored(plane, gcs):
    v = plane.vehicle(3)
    assert gcs.set_mode(3, 15) == ACCEPTED  # Plane GUIDED = 15
    assert v.mode == "GUIDED"
    # invalid parameters: DENIED, as ArduPlane answers
    assert gcs.command_int(3, HEADING, 0, 360.0) == DENIED
    assert gcs.command_int(3, HEADING, 7, 90.0) == DENIED
    assert gcs.command_int(3, SPEED, 1, 15.0) == DENIED  # only airspeed
    assert gcs.command_int(3, SPEED, 0, 40.0) == FAILED  # above AIRSPEED_MAX
    assert gcs.command_int(3, ALT, 0, 0, 0, z=-1.0) == DENIED
    # course over ground 135 deg, airspeed 20 m/s, altitude 150 m (relative to home)
    assert gcs.command_int(3, HEADING, mavlink.HEADING_TYPE_COURSE_OVER_GROUND, 135.0) == ACCEPTED
    assert gcs.command_int(3, SPEED, mavlink.SPEED_TYPE_AIRSPEED, 20.0) == ACCEPTED
    assert gcs.command_int(3, ALT, 0, 0, 0, z=150.0,
                           frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT) == ACCEPTED
    t0 = gcs.recv("GLOBAL_POSITION_INT", 3, sysid=3).time_boot_ms / 1000
    # velocity setpoints, north at 25 m/s, in both messages: ArduPlane ignores them
    for _ in range(20):
        gcs.send(gcs.mav.set_position_target_local_ned_encode(
            0, 3, 1, mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, 0, 0, 0, 25.0, 0, 0,
            0, 0, 0, 0, 0), 3)
        gcs.send(gcs.mav.set_position_target_global_int_encode(
            0, 3, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, VELOCITY_ONLY, 0, 0, 0,
            25.0, 0, 0, 0, 0, 0, 0, 0), 3)
        gcs.collect(0.02)
    samples = track(gcs, 3, t0 + 40.0)
    last = samples[-1]
    assert angle_diff(course_deg(last), 135.0) < 1.0  # course over ground, wind compensated
    hud = gcs.recv("VFR_HUD", 3, sysid=3)
    assert hud.airspeed == pytest.approx(20.0, abs=0.2)
    assert last.relative_alt / 1000 == pytest.approx(150.0, abs=1.0)
    assert v.counters["ignored_setpoints"] >= 20

    # heading (not course) reference: the nose points at 200 deg, the track drifts with the wind
    assert gcs.command_int(3, HEADING, mavlink.HEADING_TYPE_HEADING, 200.0) == ACCEPTED
    t1 = last.time_boot_ms / 1000
    last = track(gcs, 3, t1 + 30.0)[-1]
    assert angle_diff(last.hdg / 100.0, 200.0) < 1.0
    assert angle_diff(course_deg(last), 200.0) > 3.0


def test_copter_face_does_not_know_plane_commands(start_stub, gcs):
    start_stub({"speedup": 10.0, "vehicle": [vehicle(4, gcs.port, flavour="arducopter",
                                                      mode="GUIDED")]})
    gcs.wait_peer(4)
    assert gcs.command_int(4, HEADING, 0, 90.0) == UNSUPPORTED
    assert gcs.command_int(4, SPEED, 0, 15.0) == UNSUPPORTED
