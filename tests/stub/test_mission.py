"""The mission protocol against a raw ground station, and AUTO flying the mission: upload,
download, clear, set current, fence / rally stored; waypoints reached in order."""

from __future__ import annotations

import math

import pymap3d
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from stub_helpers import vehicle

LAT, LON, ALT = -35.3632621, 149.1652374, 100.0
FRAME = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
WP = mavlink.MAV_CMD_NAV_WAYPOINT


def geo(north: float, east: float) -> tuple[int, int]:
    lat, lon, _ = pymap3d.ned2geodetic(north, east, 0.0, LAT, LON, ALT)
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def item(seq: int, command: int, north: float = 0.0, east: float = 0.0, alt: float = 0.0,
         p1: float = 0.0, p2: float = 0.0, p3: float = 0.0, mission_type: int = 0,
         here: bool = False) -> tuple:
    x, y = (0, 0) if here else geo(north, east)
    return (seq, FRAME, command, 0, 1, p1, p2, p3, 0.0, x, y, alt, mission_type)


def upload(gcs, sysid: int, items: list[tuple], mission_type: int = 0) -> int:
    """The client side of an upload; returns the final MISSION_ACK type."""
    gcs.send(gcs.mav.mission_count_encode(sysid, 1, len(items), mission_type), sysid)
    while True:
        m = gcs.recv(None, 3, sysid=sysid, cond=lambda m: m.get_type() in (
            "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"))
        assert m is not None, "no request or ack"
        if m.get_type() == "MISSION_ACK":
            assert m.mission_type == mission_type
            return m.type
        gcs.send(gcs.mav.mission_item_int_encode(sysid, 1, *items[m.seq]), sysid)


def download(gcs, sysid: int, mission_type: int = 0) -> list:
    gcs.send(gcs.mav.mission_request_list_encode(sysid, 1, mission_type), sysid)
    count = gcs.recv("MISSION_COUNT", 3, sysid=sysid)
    assert count is not None and count.mission_type == mission_type
    out = []
    for seq in range(count.count):
        gcs.send(gcs.mav.mission_request_int_encode(sysid, 1, seq, mission_type), sysid)
        m = gcs.recv("MISSION_ITEM_INT", 3, sysid=sysid, cond=lambda m, s=seq: m.seq == s)
        assert m is not None, f"no item {seq}"
        out.append(m)
    gcs.send(gcs.mav.mission_ack_encode(sysid, 1, 0, mission_type), sysid)
    return out


@pytest.fixture
def plane(start_stub, gcs):
    world = start_stub({"speedup": 25.0, "vehicle": [vehicle(
        1, gcs.port, flavour="arduplane", mode="LOITER", lat=LAT, lon=LON, alt=ALT,
        course_deg=0.0, speed=15.0)]})
    gcs.wait_peer(1)
    return world


def test_home_is_item_0_and_an_empty_mission_counts_one(plane, gcs):
    items = download(gcs, 1)
    assert len(items) == 1
    home = items[0]
    assert (home.x, home.y) == (int(round(LAT * 1e7)), int(round(LON * 1e7)))
    assert home.z == pytest.approx(ALT)
    for mission_type in (mavlink.MAV_MISSION_TYPE_FENCE, mavlink.MAV_MISSION_TYPE_RALLY):
        assert download(gcs, 1, mission_type) == []
    cur = gcs.recv("MISSION_CURRENT", 3, sysid=1)
    assert cur.total == 0 and cur.mission_state == mavlink.MISSION_STATE_NO_MISSION


def test_upload_download_clear_and_set_current(plane, gcs):
    plan = [item(0, WP), item(1, WP, 300, 0, 40), item(2, mavlink.MAV_CMD_DO_CHANGE_SPEED,
                                                       p1=0, p2=18, here=True),
            item(3, WP, 300, 300, 50, p2=15), item(4, mavlink.MAV_CMD_NAV_LOITER_TURNS,
                                                   0, 300, 60, p1=2, p3=-80)]
    assert upload(gcs, 1, plan) == mavlink.MAV_MISSION_ACCEPTED
    got = download(gcs, 1)
    assert len(got) == 5
    for sent, back in zip(plan[1:], got[1:], strict=True):
        assert (back.seq, back.command, back.x, back.y) == (sent[0], sent[2], sent[9], sent[10])
        assert back.z == pytest.approx(sent[11]) and back.param3 == pytest.approx(sent[7])
    assert got[0].x == int(round(LAT * 1e7))  # item 0 reads back as home, not the upload
    # a request beyond the end: the count again, then MAV_MISSION_ERROR
    gcs.send(gcs.mav.mission_request_int_encode(1, 1, 9, 0), 1)
    assert gcs.recv("MISSION_COUNT", 3, sysid=1).count == 5
    assert gcs.recv("MISSION_ACK", 3, sysid=1).type == mavlink.MAV_MISSION_ERROR
    # set current: MISSION_CURRENT answers
    gcs.send(gcs.mav.mission_set_current_encode(1, 1, 3), 1)
    assert gcs.recv("MISSION_CURRENT", 3, sysid=1, cond=lambda m: m.seq == 3).total == 4
    # fence and rally are stored apart from the mission
    fence = [item(0, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, 0, 0, 0, p1=500,
                  mission_type=1)]
    assert upload(gcs, 1, fence, 1) == mavlink.MAV_MISSION_ACCEPTED
    rally = [item(0, mavlink.MAV_CMD_NAV_RALLY_POINT, 100, 100, 30, mission_type=2)]
    assert upload(gcs, 1, rally, 2) == mavlink.MAV_MISSION_ACCEPTED
    assert [m.command for m in download(gcs, 1, 1)] == [mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION]
    assert [m.command for m in download(gcs, 1, 2)] == [mavlink.MAV_CMD_NAV_RALLY_POINT]
    assert len(download(gcs, 1)) == 5
    # clear the mission only: home stays
    gcs.send(gcs.mav.mission_clear_all_encode(1, 1, 0), 1)
    assert gcs.recv("MISSION_ACK", 3, sysid=1).type == mavlink.MAV_MISSION_ACCEPTED
    assert len(download(gcs, 1)) == 1
    assert len(download(gcs, 1, 2)) == 1


def test_upload_protocol_errors(plane, gcs):
    v = plane.vehicle(1)
    # out of sequence: INVALID_SEQUENCE, and the upload goes on
    gcs.send(gcs.mav.mission_count_encode(1, 1, 2, 0), 1)
    assert gcs.recv("MISSION_REQUEST_INT", 3, sysid=1).seq == 0
    gcs.send(gcs.mav.mission_item_int_encode(1, 1, *item(1, WP, 10, 10, 10)), 1)
    assert gcs.recv("MISSION_ACK", 3, sysid=1).type == mavlink.MAV_MISSION_INVALID_SEQUENCE
    # another client meanwhile: DENIED
    other = gcs.mav.srcSystem
    gcs.mav.srcSystem = 254
    gcs.send(gcs.mav.mission_count_encode(1, 1, 3, 0), 1)
    assert gcs.recv("MISSION_ACK", 3, sysid=1).type == mavlink.MAV_MISSION_DENIED
    gcs.mav.srcSystem = other
    # the first client stops answering: requests are re-sent, then the upload is cancelled
    # (8 s wall, ArduPilot's upload_timeout_ms); the mission is unchanged
    resent = gcs.recv("MISSION_REQUEST_INT", 3, sysid=1)
    assert resent is not None and resent.seq == 0
    ack = gcs.recv("MISSION_ACK", 12, sysid=1)
    assert ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert v.waypoints.count() == 1
    # a frame the mission library does not know
    gcs.send(gcs.mav.mission_count_encode(1, 1, 1, 0), 1)
    gcs.recv("MISSION_REQUEST_INT", 3, sysid=1)
    bad = list(item(0, WP))
    bad[1] = 99
    gcs.send(gcs.mav.mission_item_int_encode(1, 1, *bad), 1)
    assert gcs.recv("MISSION_ACK", 3, sysid=1).type == mavlink.MAV_MISSION_UNSUPPORTED_FRAME


def test_auto_flies_the_waypoints_in_order(plane, gcs):
    """A square with turns: each waypoint reached (MISSION_ITEM_REACHED in order), passing
    close to it, then LOITER_TURNS, then the mission completes and ArduPlane goes to RTL."""
    v = plane.vehicle(1)
    corners = [(400, 0), (400, 400), (0, 400)]
    plan = [item(0, WP)] + [item(i + 1, WP, n, e, 20) for i, (n, e) in enumerate(corners)]
    plan.append(item(4, mavlink.MAV_CMD_NAV_LOITER_TURNS, 0, 0, 20, p1=1, p3=70))
    assert upload(gcs, 1, plan) == mavlink.MAV_MISSION_ACCEPTED
    assert gcs.set_mode(1, 10) == mavlink.MAV_RESULT_ACCEPTED  # ArduPlane AUTO
    reached: list[int] = []
    track: dict[int, list[tuple[float, float]]] = {2: [], 3: []}  # positions on legs 2, 3
    currents = []
    deadline_sim_s = 400.0
    while len(reached) < 4:
        m = gcs.recv(None, 5, sysid=1, cond=lambda m: m.get_type() in (
            "MISSION_ITEM_REACHED", "LOCAL_POSITION_NED", "MISSION_CURRENT"))
        assert m is not None
        if m.get_type() == "MISSION_ITEM_REACHED":
            reached.append(m.seq)
        elif m.get_type() == "MISSION_CURRENT":
            if not currents or currents[-1] != m.seq:
                currents.append(m.seq)
        else:
            assert m.time_boot_ms < deadline_sim_s * 1000, f"reached only {reached}"
            if v.waypoints.current in track:
                track[v.waypoints.current].append((m.x, m.y))
    assert reached == [1, 2, 3, 4]
    assert currents[:4] == [1, 2, 3, 4]
    # the L1 follower captures each corner-to-corner leg and holds it: from half way along,
    # the track is on the line (cross-track error), and it never overshoots far outside
    for seq, points in track.items():
        (an, ae), (bn, be) = corners[seq - 2], corners[seq - 1]
        length = math.hypot(bn - an, be - ae)
        un, ue = (bn - an) / length, (be - ae) / length
        errors = [abs((n - an) * ue - (e - ae) * un) for n, e in points
                  if (n - an) * un + (e - ae) * ue > 0.5 * length]
        assert errors and max(errors) < 3.0, (seq, max(errors))
        # the turn comes from the right of the leg (a right-hand square): little overshoot
        # to its left (L1 damping 0.75)
        overshoot = max((n - an) * ue - (e - ae) * un for n, e in points)
        assert overshoot < 15.0, (seq, overshoot)
    assert gcs.recv("HEARTBEAT", 5, sysid=1, cond=lambda h: h.custom_mode == 11) is not None
    assert v.runner.finished and v.mode == "RTL"
    assert v.counters["mission_items_reached"] == 4


def test_auto_without_a_mission_is_refused(start_stub, gcs):
    start_stub({"speedup": 10.0, "vehicle": [vehicle(1, gcs.port, flavour="arducopter",
                                                     mode="GUIDED")]})
    gcs.wait_peer(1)
    assert gcs.set_mode(1, 3) == mavlink.MAV_RESULT_FAILED  # ModeAuto::init: no mission
    text = gcs.recv("STATUSTEXT", 3, sysid=1)
    assert text is not None and "AUTO" in text.text
    assert gcs.command_long(1, mavlink.MAV_CMD_MISSION_START) == mavlink.MAV_RESULT_FAILED
    hb = gcs.recv("HEARTBEAT", 3, sysid=1)
    assert hb.custom_mode == 4  # still GUIDED


def test_plane_takeoff_mode_loiter_time_jump_and_rtl_items(start_stub, gcs):
    """ArduPlane from the ground: TAKEOFF mode climbs out to TKOFF_ALT; then a mission with a
    DO_JUMP (repeat 1), LOITER_TIME and an RTL item, flown in this order."""
    world = start_stub({"speedup": 25.0, "vehicle": [vehicle(
        1, gcs.port, flavour="arduplane", mode="GUIDED", armed=False, lat=LAT, lon=LON,
        alt=ALT, course_deg=0.0, speed=15.0)]})
    gcs.wait_peer(1)
    v = world.vehicle(1)
    assert gcs.command_long(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == \
        mavlink.MAV_RESULT_ACCEPTED
    assert v.landed and gcs.recv("EXTENDED_SYS_STATE", 3, sysid=1).landed_state == 1
    assert gcs.set_mode(1, 13) == mavlink.MAV_RESULT_ACCEPTED  # TAKEOFF
    while True:
        m = gcs.recv("GLOBAL_POSITION_INT", 3, sysid=1)
        assert m is not None and m.time_boot_ms < 200_000
        if v.taking_off is None and not v.landed:
            break
    assert v.state.altitude == pytest.approx(50.0, abs=0.6)  # TKOFF_ALT
    plan = [item(0, WP), item(1, WP, 300, 0, 50), item(2, WP, 300, 300, 50),
            item(3, mavlink.MAV_CMD_DO_JUMP, p1=1, p2=1, here=True),
            item(4, mavlink.MAV_CMD_NAV_LOITER_TIME, 0, 300, 50, p1=20, p3=70),
            item(5, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, here=True)]
    assert upload(gcs, 1, plan) == mavlink.MAV_MISSION_ACCEPTED
    assert gcs.set_mode(1, 10) == mavlink.MAV_RESULT_ACCEPTED
    reached, loiter_start = [], None
    while len(reached) < 6:
        m = gcs.recv(None, 5, sysid=1, cond=lambda m: m.get_type() in (
            "MISSION_ITEM_REACHED", "GLOBAL_POSITION_INT"))
        assert m is not None
        if m.get_type() == "MISSION_ITEM_REACHED":
            reached.append((m.seq, v.t))
        else:
            assert m.time_boot_ms < 900_000, reached
        if v.runner.loiter_since is not None and loiter_start is None \
                and v.waypoints.current == 4:
            loiter_start = v.runner.loiter_since
    assert [s for s, _ in reached] == [1, 2, 1, 2, 4, 5]  # the jump once, then on
    t_loiter_done = reached[4][1]
    assert loiter_start is not None and t_loiter_done - loiter_start >= 20.0
    # mission complete: ArduPlane switches to RTL (11)
    assert gcs.recv("HEARTBEAT", 5, sysid=1, cond=lambda h: h.custom_mode == 11) is not None
    assert v.runner.finished
