"""A leader flying an uploaded mission with a turn, followed by the companion (issue 13).

A ground station uploads a mission to the stub's ArduPlane leader over the mission protocol
(MISSION_COUNT / MISSION_REQUEST_INT / MISSION_ITEM_INT / MISSION_ACK, as MAVProxy's `wp load`
does) and sets AUTO; the leader then flies it with its L1 guidance (sitl_stub/models/
l1_control.py). The companion service follows on the velocity output. From the tlog alone: the
leader reached the turn's waypoint and turned through 90 deg, and the follower arrived and kept
the slot rotated with the leader's recorded course through the turn.

The shortest mission with a real turn: a leg east along the leader's line, a 90 deg right turn
at a waypoint whose acceptance radius equals the leader's turn radius (so the L1 arc starts at
the tangent point), a leg south, and a loiter far beyond it that is never reached. The
engagement is the demo config's (Case 2's tolerances and limits) from the paper's (30, 100) m,
the follower flying beside the leader until it starts, with t_f = 45 s and no wind (so the
leader's cruise airspeed is its ground speed, 12 m/s, as on the scripted line). The leader's
link is a TCP server (`tcpin`): the ground station and the companion are both its clients, as
behind a real vehicle's telemetry server. About 100 s of stub time at 10x: 11 s of wall time
measured on the shared machine.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.config import load
from companion.geo import LocalFrame
from companion.link.tlog import TlogReader
from companion.service.commands import free_udp_ports, stub_config_text
from companion.service.runner import Service
from sitl_stub.world import BackgroundWorld, World
from tests.service.harness import DEMO, events

from .stub_flights import _tracks, rotating_slot_errors

SPEEDUP = 10.0
ENGAGEMENT_TIME = 45.0  # s, the demo geometry's t_f,min is ~27 s
LEADER_TURN_RADIUS = 150.0  # m: 12 m/s at 4.6 deg/s (bank ~5 deg), a formation leader's turn
# m ahead of the leader at the upload: the arc (from the acceptance radius on) starts about
# 16 s after the arrival at t_f (the service starts right after the upload, and the engagement
# ~1-2 s later)
TURN_AHEAD = 880.0
LEG_SOUTH = 600.0  # m
HOLD = 45.0  # s of station keeping after the arrival: the whole turn and ~10 s after it
EPS = 0.25  # the demo config's position_tolerance
GCS_TIMEOUT = 5.0  # s (wall) for every reply of the upload


def _mission(frame: LocalFrame, alt_amsl: float, turn_at: float) -> list[tuple]:
    """MISSION_ITEM_INT fields (after target system/component) of the four items; the leader
    flies east along north = 0 of its own frame, the turn's waypoint `turn_at` m east."""

    def at(seq, command, north, east, p1=0.0, p2=0.0):
        lat, lon, _ = frame.from_ned(north, east, 0.0)
        return (seq, mavlink.MAV_FRAME_GLOBAL_INT, command, 0, 1, p1, p2, 0.0, 0.0,
                int(round(lat * 1e7)), int(round(lon * 1e7)), alt_amsl,
                mavlink.MAV_MISSION_TYPE_MISSION)

    wp, loiter = mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_UNLIM
    return [
        at(0, wp, 0.0, 0.0),  # home: ArduPilot keeps item 0 for it, uploads overwrite nothing
        at(1, wp, 0.0, turn_at, p2=LEADER_TURN_RADIUS),  # param2: acceptance radius, m
        at(2, wp, -LEG_SOUTH, turn_at),
        at(3, loiter, -10.0 * LEG_SOUTH, turn_at),
    ]


def _recv(gcs, types: tuple[str, ...], deadline: float):
    while time.monotonic() < deadline:
        m = gcs.recv_match(type=list(types), blocking=True, timeout=0.2)
        if m is not None and m.get_srcSystem() == 1:
            return m
    raise AssertionError(f"no {types} from the leader")


def upload_and_start(port: int, frame: LocalFrame, alt_amsl: float, turn_at: float) -> None:
    """The ground station's side: upload the mission, then AUTO (ArduPlane's mode 10)."""
    gcs = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255,
                                     source_component=190, autoreconnect=False)
    try:
        items = _mission(frame, alt_amsl, turn_at)
        deadline = time.monotonic() + GCS_TIMEOUT
        gcs.mav.mission_count_send(1, 1, len(items), mavlink.MAV_MISSION_TYPE_MISSION)
        while True:
            m = _recv(gcs, ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"), deadline)
            if m.get_type() == "MISSION_ACK":
                assert m.type == mavlink.MAV_MISSION_ACCEPTED, m
                break
            gcs.mav.mission_item_int_send(1, 1, *items[m.seq])
        gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                  mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 10, 0, 0, 0, 0, 0)
        deadline = time.monotonic() + GCS_TIMEOUT
        while True:
            ack = _recv(gcs, ("COMMAND_ACK",), deadline)
            if ack.command == mavlink.MAV_CMD_DO_SET_MODE:
                assert ack.result == mavlink.MAV_RESULT_ACCEPTED, ack
                break
    finally:
        gcs.close()


def _stub_toml(cfg, follower_port: int) -> str:
    """The demo's stub config with an ArduPlane leader on a TCP server (a ground station and
    the companion both connect to it) turning at LEADER_TURN_RADIUS; the follower as the demo."""
    text = stub_config_text(cfg, 0, follower_port, speedup=SPEEDUP)
    head, sep, rest = text.partition('role = "leader"\n')
    leader, sep2, tail = rest.partition("[[vehicle]]")
    leader = leader.replace('connection = "udpout:127.0.0.1:0"', 'connection = "tcpin:127.0.0.1:0"')
    assert "tcpin" in leader
    leader += f'flavour = "arduplane"\nmin_turn_radius = {LEADER_TURN_RADIUS!r}\n\n'
    return head + sep + leader + sep2 + tail


def fly_mission(tmp: Path):
    cfg0 = load_demo()
    (follower_port,) = free_udp_ports(1)
    (tmp / "stub.toml").write_text(_stub_toml(cfg0, follower_port))
    world = World.from_config(tmp / "stub.toml")
    with BackgroundWorld(world):
        leader = world.vehicle(1)
        _, port = leader.link.local_address
        # the leader's progress along its line so far (read across threads: one float)
        turn_at = leader.state.east + TURN_AHEAD
        upload_and_start(port, LocalFrame(*leader.origin), leader.origin[2], turn_at)
        m = replace(cfg0.mavlink, leader=f"tcp:127.0.0.1:{port}",
                    follower=f"udpin:127.0.0.1:{follower_port}",
                    record=str(tmp / "flight.tlog"), duration=200.0, hold_after_arrival=HOLD)
        cfg = replace(cfg0, mavlink=m)
        service = Service(cfg, install_signals=False, status=None)
        report = asyncio.run(asyncio.wait_for(service.run(), 240.0))
        reached = leader.counters["mission_items_reached"]
    return report, events(tmp), reached


def load_demo():
    """The demo's Case 2 with the follower flying beside the leader until the engagement (the
    leader's course and speed, no wind): the geometry at the start is then the same however
    long the upload takes (the demo's own start, 20 deg at 10 m/s, closes on the leader's
    line at ~9 m/s, and a slow upload on a loaded machine made it infeasible)."""
    cfg = load(DEMO)
    s = cfg.scenario
    f = replace(s.follower, initial_heading_deg=s.leader_course_deg, initial_speed=s.leader_speed)
    s = replace(s, leader_x0=30.0, leader_y0=100.0, engagement_time=ENGAGEMENT_TIME,
                wind_north=0.0, wind_east=0.0, follower=f)
    return replace(cfg, scenario=s)


def _reached_items(tlog: Path) -> list[int]:
    with TlogReader(tlog, types=["MISSION_ITEM_REACHED"]) as reader:
        return [m.seq for _, m in reader if m.get_srcSystem() == 1]


def test_follower_keeps_its_slot_through_the_uploaded_missions_turn(tmp_path):
    report, evs, reached = fly_mission(tmp_path)
    s = report.summary
    assert s["reached"], s["end_reason"]
    # the leader flew the uploaded mission: the turn's waypoint reached, in order, while the
    # companion recorded (its tlog has the leader link's MISSION_ITEM_REACHED)
    tlog = tmp_path / "flight.tlog"
    assert reached >= 1 and _reached_items(tlog)[:1] == [1], _reached_items(tlog)
    assert abs(s["engagement_time_actual"] - ENGAGEMENT_TIME) <= 0.005 * ENGAGEMENT_TIME, s
    eng = next(e for e in evs if e["kind"] == "engagement")
    arrived = eng["t0"] + s["engagement_time_actual"]
    t, d = rotating_slot_errors(tlog, evs, arrived + 1.0, arrived + HOLD)
    assert t[-1] - t[0] > HOLD - 5.0  # the whole turn is in the measurement
    # ... and the turn is in it: the leader's recorded course turned 90 deg right
    _, (tl, _, _, course), _, shift = _tracks(tlog, evs)
    inside = (tl >= t[0] + shift) & (tl <= t[-1] + shift)
    chi = np.degrees(course[inside])  # course over ground, clockwise positive
    assert abs(chi[0] - 90.0) <= 2.0 and chi.max() - chi[0] >= 85.0, (chi[0], chi.max())
    assert abs(chi[-1] - 180.0) <= 15.0, chi[-1]  # on the leg south (L1 still recapturing)
    rms, worst = float(np.sqrt(np.mean(d**2))), float(d.max())
    # the same bounds as the scripted 90 deg turn (test_stub_manoeuvre.py)
    assert rms <= 2.0 and worst <= 5.0, (rms, worst, s["slot_error_rms"], s["slot_error_max"])
