from __future__ import annotations

import dataclasses
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m2

from companion.link.telemetry import (
    CommandAck,
    PositionSample,
    StatusText,
    TelemetryDecoder,
    VehicleStatus,
    WindSample,
)

MAV = m2.MAVLink(None, srcSystem=1, srcComponent=1)


def wire(msg: m2.MAVLink_message, sysid: int = 1, compid: int = 1) -> m2.MAVLink_message:
    """Pack with a given source and decode back, as if received."""
    mav = m2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return m2.MAVLink(None).decode(bytearray(msg.pack(mav)))


def gpi(**kw: int) -> m2.MAVLink_message:
    f = dict(time_boot_ms=123456, lat=-353621474, lon=1491651746, alt=584070,
             relative_alt=20070, vx=1234, vy=-567, vz=89, hdg=27000)
    f.update(kw)
    return wire(m2.MAVLink_global_position_int_message(**f))


def test_global_position_int() -> None:
    d = TelemetryDecoder()
    s = d.decode(gpi(), receive_time=5.5)
    assert isinstance(s, PositionSample)
    assert s.sysid == 1 and s.source == "GLOBAL_POSITION_INT"
    assert s.time_boot_s == pytest.approx(123.456) and s.receive_time == 5.5
    assert s.lat == pytest.approx(-35.3621474) and s.lon == pytest.approx(149.1651746)
    assert s.alt_msl == pytest.approx(584.07) and s.relative_alt == pytest.approx(20.07)
    assert (s.vn, s.ve, s.vd) == pytest.approx((12.34, -5.67, 0.89))
    assert s.heading_deg == pytest.approx(270.0)
    assert all(type(getattr(s, f)) in (float, int, str) for f in
               ("lat", "lon", "alt_msl", "vn", "ve", "vd", "time_boot_s"))
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.lat = 0.0  # type: ignore[misc]
    assert d.accepted["GLOBAL_POSITION_INT"] == 1
    assert d.last_time_boot_s[1] == pytest.approx(123.456)


def test_heading_unknown_is_none() -> None:
    s = TelemetryDecoder().decode(gpi(hdg=65535), 0.0)
    assert isinstance(s, PositionSample) and s.heading_deg is None


@pytest.mark.parametrize(
    ("kw", "reason"),
    [
        (dict(lat=910000000), "lat_out_of_range"),
        (dict(lon=-1810000000), "lon_out_of_range"),
        (dict(lat=0, lon=0), "no_position"),
        (dict(alt=-2_000_000), "alt_out_of_range"),
        (dict(hdg=40000), "heading_out_of_range"),
    ],
)
def test_gpi_rejections(kw: dict[str, int], reason: str) -> None:
    d = TelemetryDecoder()
    assert d.decode(gpi(**kw), 0.0) is None
    assert d.rejected == {reason: 1}


def _follow_target(caps: int = 0b1011, vel: tuple[float, ...] = (3.0, 4.0, -0.5),
                   lat: int = -353621474) -> m2.MAVLink_message:
    yaw = math.radians(90.0)
    q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    return wire(m2.MAVLink_follow_target_message(
        timestamp=77000, est_capabilities=caps, lat=lat, lon=1491651746, alt=600.5,
        vel=list(vel), acc=[0.0, 0.0, 0.0], attitude_q=q, rates=[0.0, 0.0, 0.0],
        position_cov=[0.0, 0.0, 0.0], custom_state=0), sysid=3)


def test_follow_target() -> None:
    d = TelemetryDecoder()
    s = d.decode(_follow_target(), 1.0)
    assert isinstance(s, PositionSample) and s.source == "FOLLOW_TARGET" and s.sysid == 3
    assert s.time_boot_s == pytest.approx(77.0) and s.relative_alt is None
    assert s.alt_msl == pytest.approx(600.5)
    assert (s.vn, s.ve, s.vd) == pytest.approx((3.0, 4.0, -0.5))
    assert s.heading_deg == pytest.approx(90.0)


@pytest.mark.parametrize(
    ("ft", "reason"),
    [
        (dict(caps=0b0010), "follow_target_no_position"),
        (dict(caps=0b0001), "follow_target_no_velocity"),
        (dict(vel=(float("nan"), 0.0, 0.0)), "non_finite"),
        (dict(vel=(float("inf"), 0.0, 0.0)), "non_finite"),
        (dict(vel=(400.0, 0.0, 0.0)), "speed_out_of_range"),
        (dict(lat=-950000000), "lat_out_of_range"),
    ],
)
def test_follow_target_rejections(ft: dict, reason: str) -> None:
    d = TelemetryDecoder()
    assert d.decode(_follow_target(**ft), 0.0) is None
    assert d.rejected == {reason: 1}


@pytest.mark.parametrize(
    ("mav_type", "custom_mode", "name"),
    [
        (m2.MAV_TYPE_FIXED_WING, 15, "GUIDED"),
        (m2.MAV_TYPE_FIXED_WING, 10, "AUTO"),
        (m2.MAV_TYPE_QUADROTOR, 4, "GUIDED"),
        (m2.MAV_TYPE_QUADROTOR, 5, "LOITER"),
        (m2.MAV_TYPE_QUADROTOR, 200, "Mode(200)"),
    ],
)
def test_heartbeat_mode_names(mav_type: int, custom_mode: int, name: str) -> None:
    d = TelemetryDecoder()
    d.decode(gpi(), 0.0)  # sets the vehicle time for sysid 1
    base = m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m2.MAV_MODE_FLAG_SAFETY_ARMED
    s = d.decode(wire(m2.MAVLink_heartbeat_message(mav_type, m2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                   base, custom_mode, 4, 3)), 2.0)
    assert isinstance(s, VehicleStatus)
    assert s.mode == name and s.armed and s.type == mav_type and s.custom_mode == custom_mode
    assert s.time_boot_s == pytest.approx(123.456)


def test_heartbeat_disarmed_and_non_autopilot_ignored() -> None:
    d = TelemetryDecoder()
    s = d.decode(wire(m2.MAVLink_heartbeat_message(1, 3, 1, 0, 3, 3)), 0.0)
    assert isinstance(s, VehicleStatus) and not s.armed and s.mode == "MANUAL"
    assert s.time_boot_s is None
    assert d.decode(wire(m2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), sysid=255), 0.0) is None
    assert d.ignored["HEARTBEAT_non_autopilot"] == 1


@pytest.mark.parametrize(
    ("direction", "vn", "ve"),
    [(0.0, -5.0, 0.0), (90.0, 0.0, -5.0), (180.0, 5.0, 0.0), (-90.0, 0.0, 5.0)],
)
def test_wind_direction_is_from(direction: float, vn: float, ve: float) -> None:
    # a wind FROM the north (0 deg) moves the air mass south (vn < 0)
    s = TelemetryDecoder().decode(wire(m2.MAVLink_wind_message(direction, 5.0, 0.3)), 0.0)
    assert isinstance(s, WindSample)
    assert (s.air_vn, s.air_ve) == pytest.approx((vn, ve), abs=1e-6)
    assert s.direction_from_deg == direction and s.speed_z == pytest.approx(0.3)


def test_wind_matches_ardupilot_formula() -> None:
    # ArduPilot: direction = degrees(atan2(-wind.y, -wind.x)) for air-mass velocity wind
    wx, wy = 3.0, -4.0
    direction = math.degrees(math.atan2(-wy, -wx))
    s = TelemetryDecoder().decode(wire(m2.MAVLink_wind_message(direction, 5.0, 0.0)), 0.0)
    assert isinstance(s, WindSample)
    assert (s.air_vn, s.air_ve) == pytest.approx((wx, wy), abs=1e-5)


def test_wind_rejects_nan() -> None:
    d = TelemetryDecoder()
    assert d.decode(wire(m2.MAVLink_wind_message(float("nan"), 5.0, 0.0)), 0.0) is None
    assert d.rejected == {"non_finite": 1}


def test_command_ack_and_statustext() -> None:
    d = TelemetryDecoder()
    a = d.decode(wire(m2.MAVLink_command_ack_message(176, 0, 0, 0, 2, 191)), 1.0)
    assert isinstance(a, CommandAck)
    assert (a.command, a.result, a.result_name, a.target_system, a.target_component) == (
        176, 0, "MAV_RESULT_ACCEPTED", 2, 191)
    t = d.decode(wire(m2.MAVLink_statustext_message(4, b"Mode change failed", 0, 0)), 1.0)
    assert isinstance(t, StatusText) and t.text == "Mode change failed" and t.severity == 4


def test_unsupported_type_counted() -> None:
    d = TelemetryDecoder()
    assert d.decode(wire(m2.MAVLink_attitude_message(5000, 0, 0, 0, 0, 0, 0)), 0.0) is None
    assert d.ignored["ATTITUDE"] == 1 and d.last_time_boot_s[1] == 5.0
