"""AUTO flies the stored mission: which item is current, what it asks of the airframe, when it
is done. The protocol (mission.py) only stores items; this module flies them.

After ArduPilot's AP_Mission (advance to the next navigation command, executing the DO_ commands
on the way; DO_JUMP with a repeat count) and the vehicles' verify_* functions:

- NAV_WAYPOINT: reached inside the acceptance radius (param2; 0: WP_RADIUS for ArduPlane,
  WPNAV_RADIUS for ArduCopter), or, for a fixed wing, once past the finish line through the
  waypoint square to the leg (ArduPlane verify_nav_wp: `past_interval_finish_line`). Latitude and
  longitude 0 mean "here" (AP_Mission: the current location).
- NAV_LOITER_UNLIM: circle (copter: hold) forever. NAV_LOITER_TURNS: param1 turns once on the
  circle. NAV_LOITER_TIME: param1 seconds once on the circle. Radius param3 (sign: direction;
  0: WP_LOITER_RAD).
- NAV_RETURN_TO_LAUNCH: home, then loiter there (the mission is then complete).
- NAV_TAKEOFF: climb to the item's altitude; NAV_LAND: to the location (0, 0: here), descend,
  touch down, disarm (ArduCopter disarms after landing; ArduPlane's stub lands the same way).
- DO_CHANGE_SPEED: param2 m/s (-1: no change) from now on; DO_JUMP: param1 target, param2
  repeats (-1: for ever).
- after the last item: ArduCopter holds where it is (still AUTO), ArduPlane goes to RTL
  (ArduPlane `exit_mission_callback`: "Mission complete, changing mode to RTL").

Each reached navigation item is reported with MISSION_ITEM_REACHED and the new current item with
MISSION_CURRENT, as GCS_MAVLINK::send_mission_item_reached_message / MSG_CURRENT_WAYPOINT do.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_stub.mission import MissionItem, WaypointStore
from sitl_stub.navigation import GuidedTarget, Leg, Loiter

log = logging.getLogger("sitl_stub.mission")


class _Altitude(Protocol):
    @property
    def altitude(self) -> float: ...


class Vehicle(Protocol):
    """What the runner reads and sets of the vehicle flying the mission (vehicle.Vehicle
    satisfies it; a structural type, so that this module does not import vehicle.py, which
    owns the runner: no import cycle)."""

    sysid: int
    mode: str
    armed: bool
    landed: bool
    mav: mavlink.MAVLink
    counters: Counter[str]
    waypoints: WaypointStore
    home_ned: tuple[float, float, float]
    target: GuidedTarget
    alt_target: float

    @property
    def state(self) -> _Altitude: ...

    def send(self, msg: mavlink.MAVLink_message) -> None: ...

    def statustext(self, severity: int, text: str) -> None: ...

    def mission_current_message(self) -> mavlink.MAVLink_message: ...

    def mission_finished(self) -> None: ...

    def position_ned(self) -> tuple[float, float, float]: ...

    def local_from_global(self, lat: float, lon: float) -> tuple[float, float]: ...

    def altitude_from(self, alt: float, frame: str) -> float | None: ...

    def loiter_radius(self) -> float: ...

    def loiter_direction(self) -> int: ...

    def waypoint_radius(self) -> float: ...

    def is_fixed_wing(self) -> bool: ...

    def auto_speed(self, speed: float) -> None: ...

    def takeoff_target(self, altitude: float) -> None: ...

    def land_at(self, north: float, east: float) -> None: ...

NAV_WAYPOINT = mavlink.MAV_CMD_NAV_WAYPOINT
NAV_LOITER_UNLIM = mavlink.MAV_CMD_NAV_LOITER_UNLIM
NAV_LOITER_TURNS = mavlink.MAV_CMD_NAV_LOITER_TURNS
NAV_LOITER_TIME = mavlink.MAV_CMD_NAV_LOITER_TIME
NAV_RTL = mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH
NAV_LAND = mavlink.MAV_CMD_NAV_LAND
NAV_TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
DO_CHANGE_SPEED = mavlink.MAV_CMD_DO_CHANGE_SPEED
DO_JUMP = mavlink.MAV_CMD_DO_JUMP
# AP_Mission::is_nav_cmd: every id below MAV_CMD_NAV_LAST (95) is a navigation command
NAV_LAST = mavlink.MAV_CMD_NAV_LAST
LOITERS = (NAV_LOITER_UNLIM, NAV_LOITER_TURNS, NAV_LOITER_TIME)
ON_CIRCLE = 1.25  # "on the loiter circle": within 25 % of the radius


@dataclass
class MissionRunner:
    """The running state of AUTO over the mission (one per vehicle)."""

    finished: bool = False
    prev: tuple[float, float] | None = None  # start of the current leg (north, east)
    item: MissionItem | None = None  # the navigation item being flown
    target: tuple[float, float, float] | None = None  # its (north, east, altitude)
    loiter_since: float | None = None  # when the circle was reached
    loiter_angle: float = 0.0  # rad flown around the circle since then
    last_bearing: float | None = None
    jumps: dict[int, int] = field(default_factory=dict)  # DO_JUMP seq -> times done
    speed: float | None = None  # DO_CHANGE_SPEED, m/s

    # starting / restarting ---------------------------------------------------------------
    def reset(self, v: Vehicle) -> None:
        v.waypoints.current = 0
        self.finished = False
        self.item = self.target = self.prev = None
        self.jumps = {}

    def active(self, v: Vehicle) -> bool:
        return v.waypoints.count() > 1

    def jump_to(self, v: Vehicle, seq: int) -> None:
        """MISSION_SET_CURRENT: fly item `seq` next (from where the vehicle is)."""
        self.finished = False
        self.prev = None
        if v.mode == "AUTO":
            self._advance(v, seq)
        else:
            v.waypoints.current = seq
            self.item = None

    def enter(self, v: Vehicle) -> None:
        """Mode AUTO entered: resume the current item, or start at the first. Disarmed, the
        mission waits for the arming (ArduCopter's auto_armed)."""
        self.prev = None
        if not v.armed:
            self.item = None
            return
        if self.finished or v.waypoints.current == 0:
            self.finished = False
            self.jumps = {}
            self._advance(v, 1)
        else:
            self._advance(v, v.waypoints.current)

    # every physics step in AUTO ----------------------------------------------------------
    def update(self, v: Vehicle, t: float) -> None:
        if self.item is None:
            if not self.finished:
                self.enter(v)
            return
        if self._verify(v, t):
            seq = v.waypoints.current
            v.send(v.mav.mission_item_reached_encode(seq))
            log.info("sysid %d: mission item %d reached", v.sysid, seq)
            v.counters["mission_items_reached"] += 1
            self.prev = (self.target[0], self.target[1]) if self.target else None
            self._advance(v, seq + 1)

    # advancing ---------------------------------------------------------------------------
    def _advance(self, v: Vehicle, seq: int) -> None:
        count = v.waypoints.count()
        guard = 0
        while seq < count and guard < 10 * count:
            guard += 1
            item = v.waypoints.get(seq)
            assert item is not None
            if item.command < NAV_LAST:
                v.waypoints.current = seq
                self._start(v, item)
                v.send(v.mission_current_message())
                return
            seq = self._do_command(v, item, seq)
        self._complete(v)

    def _do_command(self, v: Vehicle, item: MissionItem, seq: int) -> int:
        """Execute a DO_ / CONDITION_ item at once; the next seq to look at."""
        if item.command == DO_CHANGE_SPEED and item.param2 > 0:
            self.speed = item.param2
            v.auto_speed(item.param2)
        elif item.command == DO_JUMP:
            target, repeats = int(item.param1), int(item.param2)
            done = self.jumps.get(seq, 0)
            if 1 <= target < v.waypoints.count() and (repeats < 0 or done < repeats):
                self.jumps[seq] = done + 1
                return target
        return seq + 1

    def _complete(self, v: Vehicle) -> None:
        self.finished = True
        self.item = None
        v.counters["missions_completed"] += 1
        log.info("sysid %d: mission complete", v.sysid)
        v.statustext(mavlink.MAV_SEVERITY_INFO, "Mission complete")
        v.send(v.mission_current_message())
        v.mission_finished()

    def _location(self, v: Vehicle, item: MissionItem) -> tuple[float, float, float]:
        """(north, east, altitude above the origin) of an item; 0/0 and 0 alt mean "here"."""
        n, e, d = v.position_ned()
        if item.x != 0 or item.y != 0:
            n, e = v.local_from_global(item.lat, item.lon)
        alt = -d
        if item.z != 0 or item.command in (NAV_TAKEOFF,):
            frame = {mavlink.MAV_FRAME_GLOBAL: "amsl", mavlink.MAV_FRAME_GLOBAL_INT: "amsl"}.get(
                item.frame, "home")
            resolved = v.altitude_from(item.z, frame)
            if resolved is not None:
                alt = resolved
        return n, e, alt

    def _start(self, v: Vehicle, item: MissionItem) -> None:
        self.item = item
        self.loiter_since = None
        self.loiter_angle = 0.0
        self.last_bearing = None
        n0, e0, _ = v.position_ned()
        if self.prev is None:
            self.prev = (n0, e0)
        cmd = item.command
        if cmd == NAV_RTL:
            hn, he, hd = v.home_ned
            self.target = (hn, he, v.state.altitude)
            v.target = Loiter(hn, he, v.loiter_radius(), v.loiter_direction())
        elif cmd == NAV_TAKEOFF:
            n, e, alt = self._location(v, item)
            self.target = (n0, e0, alt)
            v.takeoff_target(alt)
        else:
            self.target = self._location(v, item)
            n, e, alt = self.target
            if cmd in LOITERS:
                radius = abs(item.param3) or v.loiter_radius()
                direction = -1 if item.param3 < 0 else 1
                v.target = Loiter(n, e, radius, direction)
            else:
                v.target = Leg(self.prev[0], self.prev[1], n, e)
            v.alt_target = alt
            if cmd == NAV_LAND:
                v.land_at(n, e)
        log.info("sysid %d: mission item %d: command %d", v.sysid, item.seq, cmd)

    # verifying ---------------------------------------------------------------------------
    def _verify(self, v: Vehicle, t: float) -> bool:
        item, target = self.item, self.target
        assert item is not None and target is not None
        n, e, _ = v.position_ned()
        dist = math.hypot(target[0] - n, target[1] - e)
        cmd = item.command
        if cmd == NAV_WAYPOINT:
            radius = item.param2 if item.param2 > 0 else v.waypoint_radius()
            if dist <= radius:
                return True
            if v.is_fixed_wing() and self.prev is not None:
                return _past_finish_line(self.prev, (target[0], target[1]), (n, e))
            return False
        if cmd == NAV_TAKEOFF:
            return v.state.altitude >= target[2] - 1.0
        if cmd == NAV_LAND:
            return v.landed
        if cmd == NAV_RTL:
            return dist <= max(v.loiter_radius(), v.waypoint_radius()) * ON_CIRCLE
        if cmd in LOITERS:
            loiter = v.target
            radius = loiter.radius if isinstance(loiter, Loiter) else v.loiter_radius()
            if self.loiter_since is None:
                if dist <= max(radius, v.waypoint_radius()) * ON_CIRCLE:
                    self.loiter_since = t
                    self.last_bearing = math.atan2(e - target[1], n - target[0])
                return False
            bearing = math.atan2(e - target[1], n - target[0])
            if self.last_bearing is not None:
                step = math.remainder(bearing - self.last_bearing, 2 * math.pi)
                self.loiter_angle += abs(step)
            self.last_bearing = bearing
            if cmd == NAV_LOITER_TURNS:
                return self.loiter_angle >= 2 * math.pi * max(item.param1, 0.0)
            if cmd == NAV_LOITER_TIME:
                return t - self.loiter_since >= max(item.param1, 0.0)
            return False  # LOITER_UNLIM
        return True  # a navigation command the stub does not fly: skip it


def _past_finish_line(a: tuple[float, float], b: tuple[float, float],
                      p: tuple[float, float]) -> bool:
    """Location::past_interval_finish_line: beyond the line through B square to A -> B."""
    abn, abe = b[0] - a[0], b[1] - a[1]
    if abn == 0 and abe == 0:
        return False
    return (p[0] - b[0]) * abn + (p[1] - b[1]) * abe > 0
