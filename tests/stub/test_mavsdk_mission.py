"""Acceptance: MAVSDK (asyncio API, unmodified) uploads a mission to the stub, downloads it back,
starts it and follows its progress to the end, as it would with ArduPilot (home is item 0)."""

from __future__ import annotations

import asyncio

import pymap3d
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
from stub_helpers import free_udp_port, vehicle

LAT, LON, ALT = -35.3632621, 149.1652374, 100.0


def waypoint(north: float, east: float, alt: float, speed: float) -> MissionItem:
    lat, lon, _ = pymap3d.ned2geodetic(north, east, 0.0, LAT, LON, ALT)
    return MissionItem(
        latitude_deg=float(lat), longitude_deg=float(lon), relative_altitude_m=alt,
        speed_m_s=speed, is_fly_through=True, gimbal_pitch_deg=float("nan"),
        gimbal_yaw_deg=float("nan"), camera_action=MissionItem.CameraAction.NONE,
        loiter_time_s=float("nan"), camera_photo_interval_s=float("nan"),
        acceptance_radius_m=30.0, yaw_deg=float("nan"), camera_photo_distance_m=float("nan"),
        vehicle_action=MissionItem.VehicleAction.NONE)


@pytest.fixture
async def plane(start_stub):
    port = free_udp_port()
    world = start_stub({"speedup": 20.0, "vehicle": [vehicle(
        1, port, flavour="arduplane", mode="LOITER", lat=LAT, lon=LON, alt=ALT,
        course_deg=0.0, speed=15.0)]})
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK did not discover the stub"
        yield world, system


async def test_upload_download_start_and_progress_to_the_end(plane):
    world, system = plane
    v = world.vehicle(1)
    mission = MissionAsync(system)
    corners = [(300.0, 0.0, 40.0), (300.0, 300.0, 40.0), (0.0, 300.0, 50.0)]
    # ArduPilot keeps home as item 0 and ignores an uploaded item 0 (AP_Mission reads index 0
    # back as home); MAVSDK 4 does not insert one, so an ArduPilot user puts a placeholder first
    items = [waypoint(0.0, 0.0, 0.0, 16.0)] + [waypoint(n, e, alt, 16.0) for n, e, alt in corners]
    await asyncio.wait_for(mission.upload_mission(MissionPlan(items)), 20)
    nav = [it for it in v.waypoints.items if it.command == 16]
    assert len(nav) == len(corners)
    for it, sent in zip(nav, items[1:], strict=True):
        assert it.lat == pytest.approx(sent.latitude_deg, abs=1e-7)
        assert it.lon == pytest.approx(sent.longitude_deg, abs=1e-7)
        assert it.z == pytest.approx(sent.relative_altitude_m)
    # MAVSDK turns speed_m_s into DO_CHANGE_SPEED items, stored with them
    assert any(it.command == 178 and it.param2 == 16.0 for it in v.waypoints.items)
    # download: ArduPilot returns home in MAV_FRAME_GLOBAL, which the Mission plugin refuses
    # ("Waypoint frame 0 not supported"), so ArduPilot users download with MissionRaw
    back = await asyncio.wait_for(MissionRawAsync(system).download_mission(), 20)
    assert len(back) == v.waypoints.count()
    assert (back[0].frame, back[0].x) == (0, round(LAT * 1e7))  # home, absolute altitude
    assert back[0].z == pytest.approx(ALT)
    got_nav = [it for it in back if it.command == 16][1:]
    for sent, got in zip(items[1:], got_nav, strict=True):
        assert got.x == round(sent.latitude_deg * 1e7) and got.y == round(sent.longitude_deg * 1e7)
        assert got.z == pytest.approx(sent.relative_altitude_m)
        assert got.frame == 3  # MAV_FRAME_GLOBAL_RELATIVE_ALT, as ArduPilot gives it back
    await mission.start_mission()
    seen: list[tuple[int, int]] = []

    async def progress() -> None:
        async for p in mission.subscribe_mission_progress():
            if not seen or seen[-1] != (p.current, p.total):
                seen.append((p.current, p.total))
            if p.total and p.current == p.total:
                return

    await asyncio.wait_for(progress(), 60)
    assert seen[-1] == (len(items), len(items))
    currents = [c for c, _ in seen]
    assert currents == sorted(currents)  # progress only ever moves forward
    assert await mission.is_mission_finished()
    assert v.counters["mission_items_reached"] == len(corners)
    assert v.mode == "RTL"  # ArduPlane after the last item
