"""Acceptance: MAVSDK (asyncio API, unmodified) treats the stub as an ArduPilot vehicle."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator
from typing import Any

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
from stub_helpers import free_udp_port, vehicle

from sitl_stub.models.fixed_wing import wrap_pi

SPEEDUP = 5.0
LAT, LON, ALT = -35.3632621, 149.1652374, 100.0


async def first(gen: AsyncIterator[Any], timeout: float = 5.0) -> Any:
    async def _first() -> Any:
        async for x in gen:
            return x
    try:
        return await asyncio.wait_for(_first(), timeout)
    finally:
        await gen.aclose()


async def until(gen: AsyncIterator[Any], cond, timeout: float = 10.0) -> Any:
    async def _until() -> Any:
        async for x in gen:
            if cond(x):
                return x
    try:
        return await asyncio.wait_for(_until(), timeout)
    finally:
        await gen.aclose()


@pytest.fixture
async def connected(start_stub):
    port = free_udp_port()
    world = start_stub({
        "speedup": SPEEDUP,
        "vehicle": [vehicle(2, port, role="follower", flavour="arducopter", model="fixed_wing",
                            mode="GUIDED", armed=False, lat=LAT, lon=LON, alt=ALT,
                            course_deg=0.0, speed=12.0, min_turn_radius=25.0)],
        "wind": {"north": 1.0, "east": 2.0},
    })
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK did not discover the stub"
        yield world, system


async def test_discovery_and_telemetry_match_the_model(connected):
    world, system = connected
    v = world.vehicle(2)
    assert await system.get_system_id() == 2
    assert (await system.autopilot_type()).name == "ARDUPILOT"
    tel = TelemetryAsync(system)
    pos = await first(tel.subscribe_position())
    assert pos.latitude_deg == pytest.approx(LAT, abs=1e-7)
    assert pos.longitude_deg == pytest.approx(LON, abs=1e-7)
    assert pos.absolute_altitude_m == pytest.approx(ALT, abs=0.01)
    assert pos.relative_altitude_m == pytest.approx(0.0, abs=0.01)
    vel = await first(tel.subscribe_velocity_ned())
    assert (vel.north_m_s, vel.east_m_s, vel.down_m_s) == (0.0, 0.0, 0.0)  # disarmed: parked
    home = await first(tel.subscribe_home())
    assert home.latitude_deg == pytest.approx(LAT, abs=1e-7)
    assert home.longitude_deg == pytest.approx(LON, abs=1e-7)
    assert await first(tel.subscribe_flight_mode()) == FlightMode.OFFBOARD  # Copter GUIDED
    assert await first(tel.subscribe_armed()) is False
    assert v.armed is False

    action = ActionAsync(system)
    await action.arm()
    assert await until(tel.subscribe_armed(), lambda a: a is True)
    assert v.armed
    # armed on the ground is not airborne (issue 13): still parked, not in the air
    assert await first(tel.subscribe_in_air()) is False
    vel = await first(tel.subscribe_velocity_ned())
    assert (vel.north_m_s, vel.east_m_s, vel.down_m_s) == (0.0, 0.0, 0.0)
    await action.takeoff()  # GUIDED + NAV_TAKEOFF: a fixed wing climbs out on its heading
    assert await until(tel.subscribe_in_air(), lambda a: a is True)
    # flying: MAVSDK's velocity is the model's ground velocity (wind included)
    vel = await until(tel.subscribe_velocity_ned(), lambda x: math.hypot(x.north_m_s,
                                                                          x.east_m_s) > 1)
    vn, ve, _ = v.velocity_ned()
    assert math.hypot(vel.north_m_s - vn, vel.east_m_s - ve) < 2.0
    pos = await first(tel.subscribe_position())
    lat, lon, alt = v.geodetic()
    assert abs(pos.latitude_deg - lat) < 1e-3 and abs(pos.longitude_deg - lon) < 1e-3
    assert pos.absolute_altitude_m == pytest.approx(alt, abs=1.0)


async def test_offboard_velocity_turn_is_rate_limited_and_settles(connected):
    world, system = connected
    v = world.vehicle(2)
    tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
    await action.arm()
    await until(tel.subscribe_armed(), lambda a: a is True)
    await action.takeoff()
    await until(tel.subscribe_in_air(), lambda a: a is True)
    # command: due east at 15 m/s ground speed (a 90 degree turn from north)
    await offboard.set_velocity_ned(VelocityNedYaw(0.0, 15.0, 0.0, 90.0))
    await offboard.start()
    assert await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)

    samples: list[tuple[float, float]] = []  # (sim time s from ATTITUDE, yaw rad)

    async def record() -> None:
        async for att in tel.subscribe_attitude_euler():
            samples.append((att.timestamp_us * 1e-6, math.radians(att.yaw_deg)))

    task = asyncio.create_task(record())
    vel = None
    try:
        # 90 deg at V/R_min (12/25 rad/s) takes >= 3.3 s sim; allow 20 s sim to settle
        vel = await until(
            tel.subscribe_velocity_ned(),
            lambda x: abs(x.north_m_s) < 0.3 and abs(x.east_m_s - 15.0) < 0.3,
            timeout=20.0 / SPEEDUP + 5.0,
        )
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    assert vel is not None
    assert v.mode == "GUIDED"
    # the heading never turned faster than V_a / R_min (coordinated-turn limit of the model)
    assert len(samples) > 10
    rates = [abs(wrap_pi(y1 - y0)) / (t1 - t0)
             for (t0, y0), (t1, y1) in zip(samples, samples[1:], strict=False) if t1 > t0]
    # airspeed stays between 12 (start) and 13.1 m/s (15 m/s east over ground in this wind)
    assert max(rates) <= 13.1 / 25.0 * 1.02
    assert max(rates) >= 0.8 * 12.0 / 25.0  # and the turn was flown at the limit
    # the settled ground course is the command (wind is compensated)
    assert math.degrees(math.atan2(vel.east_m_s, vel.north_m_s)) == pytest.approx(90.0, abs=1.5)

    # hold() leaves Offboard (ArduCopter: BRAKE/LOITER, reported as HOLD by MAVSDK)
    await action.hold()
    assert await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
    assert v.mode != "GUIDED"


async def test_copter_arm_takeoff_land_in_air(start_stub):
    """The multirotor (the ArduCopter face's default): MAVSDK arm, takeoff, land; in_air goes
    false again and the copter disarms on the ground, as ArduCopter does."""
    port = free_udp_port()
    world = start_stub({"speedup": SPEEDUP, "vehicle": [vehicle(
        1, port, flavour="arducopter", mode="GUIDED", armed=False, lat=LAT, lon=LON, alt=ALT,
        speed=0.0)]})
    v = world.vehicle(1)
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None
        tel, action = TelemetryAsync(system), ActionAsync(system)
        assert await first(tel.subscribe_in_air()) is False
        await action.arm()
        assert await until(tel.subscribe_armed(), lambda a: a is True)
        assert await first(tel.subscribe_in_air()) is False  # armed on the ground
        await action.set_takeoff_altitude(8.0)
        await action.takeoff()
        assert await until(tel.subscribe_in_air(), lambda a: a is True)
        pos = await until(tel.subscribe_position(), lambda p: p.relative_altitude_m > 7.4,
                          timeout=20.0)
        assert pos.relative_altitude_m == pytest.approx(8.0, abs=0.6)
        assert v.multirotor and not v.landed
        await action.land()
        assert await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.LAND)
        assert await until(tel.subscribe_in_air(), lambda a: a is False, timeout=30.0) is False
        assert await until(tel.subscribe_armed(), lambda a: a is False) is False
        pos = await first(tel.subscribe_position())
        assert abs(pos.relative_altitude_m) < 0.2
        assert v.landed and not v.armed


async def test_copter_offboard_velocity_and_hold_on_the_multirotor(start_stub):
    """Offboard velocity on the multirotor: the setpoint is flown at WPNAV_ACCEL, and hold()
    (BRAKE) stops it: it hovers, which the fixed wing cannot."""
    port = free_udp_port()
    world = start_stub({"speedup": SPEEDUP, "vehicle": [vehicle(
        1, port, flavour="arducopter", mode="GUIDED", armed=False, lat=LAT, lon=LON, alt=ALT,
        speed=0.0)]})
    v = world.vehicle(1)
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        await action.arm()
        await action.set_takeoff_altitude(5.0)
        await action.takeoff()
        await until(tel.subscribe_position(), lambda p: p.relative_altitude_m > 4.5, 20.0)
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 6.0, 0.0, 90.0))
        await offboard.start()
        vel = await until(tel.subscribe_velocity_ned(),
                          lambda x: abs(x.east_m_s - 6.0) < 0.05 and abs(x.north_m_s) < 0.05,
                          timeout=10.0)
        assert vel is not None and v.mode == "GUIDED"
        await action.hold()
        assert await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
        vel = await until(tel.subscribe_velocity_ned(),
                          lambda x: abs(x.east_m_s) < 0.02 and abs(x.north_m_s) < 0.02,
                          timeout=10.0)
        assert vel is not None  # stopped and hovering
        pos = await first(tel.subscribe_position())
        assert pos.relative_altitude_m == pytest.approx(5.0, abs=0.6)
