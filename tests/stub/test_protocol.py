"""The MAVLink face against a raw pymavlink ground station: ACKs, streams and rates, parameters,
TIMESYNC, MAVFTP NAK, ArduCopter setpoint semantics, and the udpin / tcpin endpoints."""

from __future__ import annotations

import math
import struct
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from stub_helpers import angle_diff, course_deg, free_tcp_port, free_udp_port, track, vehicle

ACCEPTED, DENIED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
FAILED, UNSUPPORTED = mavlink.MAV_RESULT_FAILED, mavlink.MAV_RESULT_UNSUPPORTED
GPI = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
VELOCITY_ONLY = 0b0000_1111_1100_0111


@pytest.fixture
def copter(start_stub, gcs):
    world = start_stub({"speedup": 10.0, "position_rate_hz": 20, "vehicle": [
        vehicle(1, gcs.port, role="leader", mode="AUTO", flavour="arducopter"),
        vehicle(2, gcs.port, flavour="arducopter", mode="GUIDED", course_deg=0.0, speed=12.0)]})
    gcs.wait_peer(1)
    gcs.wait_peer(2)
    return world


def rate_hz(gcs, sysid, mtype, seconds):
    """Messages per second of simulation time, from their time_boot_ms."""
    ms = [m.time_boot_ms for m in gcs.collect(seconds)
          if m.get_type() == mtype and m.get_srcSystem() == sysid]
    assert len(ms) >= 3, f"too few {mtype}"
    return (len(ms) - 1) / ((ms[-1] - ms[0]) / 1000.0)


def test_heartbeat_and_status_look_like_ardupilot(copter, gcs):
    hb = gcs.recv("HEARTBEAT", 3, sysid=2)
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.get_srcComponent() == 1
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == 4  # Copter GUIDED
    assert mavutil.mode_string_v10(hb) == "GUIDED"
    st = gcs.recv("SYS_STATUS", 3, sysid=2)
    for bit in (mavlink.MAV_SYS_STATUS_SENSOR_GPS, mavlink.MAV_SYS_STATUS_GEOFENCE):
        assert st.onboard_control_sensors_present & bit and st.onboard_control_sensors_health & bit
    assert st.onboard_control_sensors_enabled & mavlink.MAV_SYS_STATUS_SENSOR_GPS
    for mtype in ("GPS_RAW_INT", "LOCAL_POSITION_NED", "ATTITUDE", "VFR_HUD", "HOME_POSITION",
                  "EXTENDED_SYS_STATE", "WIND", "SYSTEM_TIME"):
        assert gcs.recv(mtype, 3, sysid=2) is not None, mtype
    ess = gcs.recv("EXTENDED_SYS_STATE", 3, sysid=2)
    assert ess.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
    # time_boot_ms and SYSTEM_TIME follow simulation time (speedup 10)
    a = gcs.recv("SYSTEM_TIME", 3, sysid=2)
    w0 = time.monotonic()
    b = gcs.recv("SYSTEM_TIME", 3, sysid=2, cond=lambda m: m.time_boot_ms >= a.time_boot_ms + 5000)
    wall = time.monotonic() - w0
    assert (b.time_unix_usec - a.time_unix_usec) / 1000 == pytest.approx(
        b.time_boot_ms - a.time_boot_ms, abs=1)
    assert 0.3 < wall < 1.0  # 5 s of simulation in ~0.5 s wall


def test_command_acks(copter, gcs):
    cl = gcs.command_long
    assert cl(2, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED  # already armed
    assert cl(2, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == FAILED  # flying: refused
    assert cl(2, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0) \
        == FAILED  # STABILIZE exists on Copter but is not simulated
    assert cl(2, mavlink.MAV_CMD_DO_SET_MODE, 0, 4) == UNSUPPORTED  # not a custom mode
    assert cl(2, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5) \
        == ACCEPTED
    assert gcs.recv("HEARTBEAT", 3, sysid=2, cond=lambda h: h.custom_mode == 5)
    # SET_MODE message: ACKed with command = 11 (GCS_MAVLINK::handle_set_mode)
    gcs.send(gcs.mav.set_mode_encode(2, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4), 2)
    assert gcs.ack(mavlink.MAVLINK_MSG_ID_SET_MODE, sysid=2) == ACCEPTED
    assert copter.vehicle(2).mode == "GUIDED"
    assert cl(2, mavlink.MAV_CMD_GET_HOME_POSITION) == ACCEPTED
    assert gcs.recv("HOME_POSITION", 2, sysid=2) is not None
    assert cl(2, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) \
        == ACCEPTED
    ver = gcs.recv("AUTOPILOT_VERSION", 2, sysid=2)
    assert ver.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert ver.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    assert cl(2, mavlink.MAV_CMD_REQUEST_MESSAGE, 9999) == FAILED
    assert cl(2, 31337) == UNSUPPORTED
    assert cl(2, mavlink.MAV_CMD_DO_CHANGE_SPEED, 0, 15.0) == ACCEPTED
    assert cl(2, mavlink.MAV_CMD_DO_CHANGE_SPEED, 0, -5.0) == FAILED
    # a command for another system is not answered by this one
    gcs.send(gcs.mav.command_long_encode(9, 1, mavlink.MAV_CMD_GET_HOME_POSITION, 0,
                                         0, 0, 0, 0, 0, 0, 0), 2)
    assert gcs.ack(mavlink.MAV_CMD_GET_HOME_POSITION, timeout=0.5, sysid=2) is None
    assert copter.vehicle(2).counters["other_system"] == 1


def test_reposition_and_rtl_commands(copter, gcs):
    v = copter.vehicle(2)
    assert gcs.set_mode(2, 5) == ACCEPTED  # LOITER
    lat, lon = -35.36, 149.17
    args = dict(x=int(lat * 1e7), y=int(lon * 1e7), z=50.0)
    assert gcs.command_int(2, mavlink.MAV_CMD_DO_REPOSITION, -1, 0, **args) == DENIED
    assert gcs.command_int(2, mavlink.MAV_CMD_DO_REPOSITION, -1,
                           mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, **args) == ACCEPTED
    assert v.mode == "GUIDED"
    n, e = v.local_from_global(lat, lon)
    assert (v.target.north, v.target.east) == pytest.approx((n, e), abs=0.05)
    assert v.alt_target == pytest.approx(50.0)
    assert gcs.command_long(2, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ACCEPTED
    assert v.mode == "RTL"


def test_message_interval_and_data_streams(copter, gcs):
    assert rate_hz(gcs, 2, "GLOBAL_POSITION_INT", 0.5) == pytest.approx(20.0, rel=0.05)
    # REQUEST_DATA_STREAM (MAVProxy style) sets a stream group rate
    gcs.send(gcs.mav.request_data_stream_encode(2, 1, mavlink.MAV_DATA_STREAM_POSITION, 5, 1), 2)
    gcs.collect(0.2)
    assert rate_hz(gcs, 2, "GLOBAL_POSITION_INT", 0.8) == pytest.approx(5.0, rel=0.1)
    # SET_MESSAGE_INTERVAL (the companion's way) sets one message ...
    assert gcs.command_long(2, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, GPI, 20000) == ACCEPTED
    gcs.collect(0.1)
    assert rate_hz(gcs, 2, "GLOBAL_POSITION_INT", 0.5) == pytest.approx(50.0, rel=0.05)
    assert gcs.command_long(2, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, GPI) == ACCEPTED
    assert gcs.recv("MESSAGE_INTERVAL", 2, sysid=2).interval_us == 20000
    # ... and a stream request for its group resets it, as ArduPilot does
    # (handle_request_data_stream -> initialise_message_intervals_for_stream)
    gcs.send(gcs.mav.request_data_stream_encode(2, 1, mavlink.MAV_DATA_STREAM_POSITION, 2, 1), 2)
    gcs.collect(0.1)
    assert rate_hz(gcs, 2, "GLOBAL_POSITION_INT", 1.0) == pytest.approx(2.0, rel=0.1)
    assert gcs.command_long(2, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, GPI) == ACCEPTED
    assert gcs.recv("MESSAGE_INTERVAL", 2, sysid=2).interval_us == 500000
    # SET_MESSAGE_INTERVAL 0: back to the group's (now 2 Hz) rate; SR0_POSITION says so
    assert gcs.command_long(2, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, GPI, 20000) == ACCEPTED
    assert gcs.command_long(2, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, GPI, 0) == ACCEPTED
    assert gcs.command_long(2, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, GPI) == ACCEPTED
    assert gcs.recv("MESSAGE_INTERVAL", 2, sysid=2).interval_us == 500000
    assert copter.vehicle(2).params["SR0_POSITION"] == 2.0
    assert gcs.command_long(2, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, GPI, -1) == ACCEPTED
    gcs.collect(0.1)
    assert not [m for m in gcs.collect(0.5) if m.get_type() == "GLOBAL_POSITION_INT"
                and m.get_srcSystem() == 2]
    assert gcs.command_long(2, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == FAILED
    # the other vehicle was not affected
    assert rate_hz(gcs, 1, "GLOBAL_POSITION_INT", 0.5) == pytest.approx(20.0, rel=0.05)


def test_parameters(copter, gcs):
    v = copter.vehicle(2)
    gcs.send(gcs.mav.param_request_list_encode(2, 1), 2)
    got = {}
    while (m := gcs.recv("PARAM_VALUE", 1, sysid=2)) is not None:
        got[m.param_id] = m
        if len(got) == m.param_count:
            break
    assert set(got) >= {"SYSID_THISMAV", "GUID_TIMEOUT", "AIRSPEED_MIN", "AIRSPEED_MAX",
                        "WP_LOITER_RAD", "SIM_WIND_SPD", "SIM_WIND_DIR", "ARMING_CHECK",
                        "SR0_POSITION", "SR0_EXTRA1", "WPNAV_SPEED"}
    assert got["ARMING_CHECK"].param_value == 1  # all checks (MAVProxy reads it at connect)
    assert got["SR0_POSITION"].param_value == 20  # the group rate the positions stream at
    assert got["SYSID_THISMAV"].param_value == 2
    assert got["SYSID_THISMAV"].param_type == mavlink.MAV_PARAM_TYPE_INT16
    assert got["GUID_TIMEOUT"].param_value == pytest.approx(3.0)

    def pset(name: str, value: float) -> float:
        gcs.send(gcs.mav.param_set_encode(2, 1, name.encode(), value,
                                          mavlink.MAV_PARAM_TYPE_REAL32), 2)
        return gcs.recv("PARAM_VALUE", 2, sysid=2, cond=lambda p: p.param_id == name).param_value

    assert pset("AIRSPEED_MAX", 22.0) == 22.0
    assert v.model_params().max_speed == 22.0  # drives the model
    # any finite value is stored, as ArduPilot's GCS_Param.cpp handle_param_set does; the
    # model constrains what it uses (ModeGuided::get_timeout_ms: GUID_TIMEOUT to 0.1..5 s)
    assert pset("GUID_TIMEOUT", 50.0) == pytest.approx(50.0)
    assert v.guided_timeout() == 5.0
    assert pset("AIRSPEED_MIN", 500.0) == pytest.approx(500.0)
    p = v.model_params()
    assert p.stall_speed < p.max_speed
    assert pset("AIRSPEED_MIN", 8.0) == pytest.approx(8.0)
    assert pset("ARMING_CHECK", 0.4) == 0.0  # an INT32: rounded, as AP_Param stores it
    # NaN / inf are dropped without a reply
    for bad in (float("nan"), float("inf")):
        gcs.send(gcs.mav.param_set_encode(2, 1, b"GUID_TIMEOUT", bad,
                                          mavlink.MAV_PARAM_TYPE_REAL32), 2)
        assert gcs.recv("PARAM_VALUE", 0.5, sysid=2,
                        cond=lambda p: p.param_id == "GUID_TIMEOUT") is None
    assert v.params["GUID_TIMEOUT"] == 50.0
    assert v.counters["params_refused"] == 2
    # SIM_WIND_* drive the world's wind (shared by every vehicle)
    assert pset("SIM_WIND_DIR", 270.0) == pytest.approx(270.0)
    assert pset("SIM_WIND_SPD", 5.0) == pytest.approx(5.0)
    assert copter.wind == pytest.approx((0.0, 5.0), abs=1e-9)  # from the west: blows east
    wind = gcs.recv("WIND", 3, sysid=1, cond=lambda w: w.speed > 4)
    assert wind.direction % 360 == pytest.approx(270.0)
    # read by name and by index; unknown names are not answered
    gcs.send(gcs.mav.param_request_read_encode(2, 1, b"WP_LOITER_RAD", -1), 2)
    assert gcs.recv("PARAM_VALUE", 2, sysid=2).param_id == "WP_LOITER_RAD"
    gcs.send(gcs.mav.param_request_read_encode(2, 1, b"", 0), 2)
    assert gcs.recv("PARAM_VALUE", 2, sysid=2).param_index == 0
    gcs.send(gcs.mav.param_request_read_encode(2, 1, b"NO_SUCH_PARAM", -1), 2)
    gcs.send(gcs.mav.param_set_encode(2, 1, b"NO_SUCH_PARAM", 1.0,
                                      mavlink.MAV_PARAM_TYPE_REAL32), 2)
    assert gcs.recv("PARAM_VALUE", 0.5, sysid=2) is None


def test_timesync_and_ftp_nak(copter, gcs):
    gcs.send(gcs.mav.timesync_encode(0, 123456789), 2)
    ts = gcs.recv("TIMESYNC", 2, sysid=2)
    assert ts.ts1 == 123456789 and ts.tc1 > 0
    sim_ns = gcs.recv("SYSTEM_TIME", 2, sysid=2).time_boot_ms * 1e6
    assert abs(ts.tc1 - sim_ns) < 3e9
    # MAVFTP OpenFileRO @PARAM/param.pck: NAK (so MAVProxy falls back to PARAM_REQUEST_LIST)
    name = b"@PARAM/param.pck"
    payload = struct.pack("<HBBBBBBI", 7, 0, 4, len(name), 0, 0, 0, 0) + name
    gcs.send(gcs.mav.file_transfer_protocol_encode(0, 2, 1, payload.ljust(251, b"\0")), 2)
    r = bytes(gcs.recv("FILE_TRANSFER_PROTOCOL", 2, sysid=2).payload)
    seq, _session, opcode, size, req_opcode = struct.unpack_from("<HBBBB", r)
    assert (seq, opcode, size, req_opcode) == (8, 129, 1, 4)


def test_copter_setpoint_semantics(copter, gcs):
    v = copter.vehicle(2)

    def local(frame, mask, vx, vy, vz=0.0, x=0.0, y=0.0, z=0.0):
        gcs.send(gcs.mav.set_position_target_local_ned_encode(
            0, 2, 1, frame, mask, x, y, z, vx, vy, vz, 0, 0, 0, 0, 0), 2)
        gcs.collect(0.05)

    local(mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, 0.0, 14.0)
    assert (v.target.north, v.target.east) == (0.0, 14.0)
    # body frame: forward 10 m/s = along the heading
    local(mavlink.MAV_FRAME_BODY_NED, VELOCITY_ONLY, 10.0, 0.0)
    h = v.state.heading
    assert v.target.north == pytest.approx(10 * math.cos(h), abs=0.5)
    for bad in (dict(vx=float("nan"), vy=0.0), dict(vx=2000.0, vy=0.0)):
        local(mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, **bad)
        assert type(v.target).__name__ == "Loiter"  # rejected: the vehicle stops (holds)
        local(mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, 0.0, 14.0)
    local(mavlink.MAV_FRAME_GLOBAL_INT, VELOCITY_ONLY, 0.0, 14.0)  # not a local frame: stop
    assert type(v.target).__name__ == "Loiter"
    assert v.counters["rejected_setpoints"] == 3
    # SET_POSITION_TARGET_GLOBAL_INT velocity is obeyed too
    gcs.send(gcs.mav.set_position_target_global_int_encode(
        0, 2, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, VELOCITY_ONLY, 0, 0, 0, -14.0, 0.0,
        0, 0, 0, 0, 0, 0), 2)
    gcs.collect(0.05)
    assert (v.target.north, v.target.east) == (-14.0, 0.0)
    # outside GUIDED setpoints are ignored
    assert gcs.set_mode(2, 5) == ACCEPTED
    local(mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, 0.0, 14.0)
    assert type(v.target).__name__ == "Loiter" and v.counters["ignored_setpoints"] == 1


def test_udpin_and_tcpin_endpoints(start_stub):
    uport, tport = free_udp_port(), free_tcp_port()
    start_stub({"speedup": 5.0, "vehicle": [
        {"sysid": 5, "connection": f"udpin:127.0.0.1:{uport}", "flavour": "arduplane"},
        {"sysid": 6, "connection": f"tcpin:127.0.0.1:{tport}"}]})
    for url, sysid in ((f"udpout:127.0.0.1:{uport}", 5), (f"tcp:127.0.0.1:{tport}", 6)):
        conn = mavutil.mavlink_connection(url, source_system=255)
        try:
            deadline = time.monotonic() + 5
            hb = None
            while hb is None and time.monotonic() < deadline:
                conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                        0, 0, 0)
                hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            assert hb is not None and hb.get_srcSystem() == sysid
            conn.mav.param_request_read_send(sysid, 1, b"SYSID_THISMAV", -1)
            p = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=3)
            assert p is not None and p.param_value == sysid
        finally:
            conn.close()


def test_follower_obeys_velocity_until_settled(copter, gcs):
    """The arducopter face on the fixed-wing model settles on a velocity command's course."""
    t0 = gcs.recv("GLOBAL_POSITION_INT", 2, sysid=2).time_boot_ms / 1000
    while True:
        gpi = gcs.recv("GLOBAL_POSITION_INT", 2, sysid=2)
        gcs.send(gcs.mav.set_position_target_local_ned_encode(
            0, 2, 1, mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, 0, 0, 0, -10.0, -10.0, 0,
            0, 0, 0, 0, 0), 2)
        if gpi.time_boot_ms / 1000 > t0 + 20:
            break
        gcs.collect(0.02)
    last = track(gcs, 2, gpi.time_boot_ms / 1000 + 0.5)[-1]
    assert angle_diff(course_deg(last), 225.0) < 1.0
    assert math.hypot(last.vx, last.vy) / 100 == pytest.approx(math.hypot(10, 10), abs=0.2)


def test_request_data_stream_all_lowers_an_explicit_interval(copter, gcs):
    """MAVProxy's REQUEST_DATA_STREAM(ALL, 4 Hz) undoes a 20 Hz SET_MESSAGE_INTERVAL, as on
    ArduPilot; a new SET_MESSAGE_INTERVAL (the companion's re-assertion) brings it back."""

    def count_over(sysid: int, window_s: float) -> int:
        """GLOBAL_POSITION_INT of sysid in `window_s` of stub time (time_boot_ms)."""
        first = gcs.recv("GLOBAL_POSITION_INT", 3, sysid=sysid)
        n = 1
        while True:
            m = gcs.recv("GLOBAL_POSITION_INT", 3, sysid=sysid)
            assert m is not None, "position stream stopped"
            if m.time_boot_ms - first.time_boot_ms > window_s * 1000:
                return n
            n += 1

    assert gcs.command_long(2, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, GPI, 50000) == ACCEPTED
    gcs.collect(0.1)
    assert 90 <= count_over(2, 5.0) <= 110  # 20 Hz
    gcs.send(gcs.mav.request_data_stream_encode(2, 1, mavlink.MAV_DATA_STREAM_ALL, 4, 1), 2)
    gcs.collect(0.1)
    assert 17 <= count_over(2, 5.0) <= 23  # 4 Hz
    assert gcs.command_long(2, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, GPI, 50000) == ACCEPTED
    gcs.collect(0.1)
    assert 90 <= count_over(2, 5.0) <= 110


def test_frames_for_another_system_are_not_bad_input(copter, gcs, caplog):
    """On a shared link the leader hears the companion's setpoints for the follower: that is
    routing, not bad input (issue 10: no WARNING for them)."""
    leader = copter.vehicle(1)
    for _ in range(5):
        gcs.send(gcs.mav.set_position_target_local_ned_encode(
            0, 2, 1, mavlink.MAV_FRAME_LOCAL_NED, VELOCITY_ONLY, 0, 0, 0, 0.0, 14.0, 0.0,
            0, 0, 0, 0, 0), 1)  # addressed to sysid 2, sent to the leader's port
    deadline = time.monotonic() + 3
    while leader.counters["other_system"] < 5 and time.monotonic() < deadline:
        gcs.collect(0.05)
    assert leader.counters["other_system"] == 5
    assert leader.bad_input_summary() is None
    with caplog.at_level("WARNING", logger="sitl_stub"):
        copter.log_bad_input()
    assert not [r for r in caplog.records if r.levelname == "WARNING"]
