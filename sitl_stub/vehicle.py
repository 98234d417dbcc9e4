"""One simulated vehicle's MAVLink face: streams, parameters, commands and modes (ArduPilot style).

The vehicle owns its dynamics state (models/fixed_wing.py), its flavour (flavours/) and one
endpoint (links.py). The world (world.py) calls `tick(t, dt)` at the physics rate of simulation
time; messages arriving from clients are handled at once, at the current simulation time.

Telemetry building/scheduling lives in telemetry.py and command handling in commands.py (mixins
of Vehicle); this file holds the state, the modes, the guided interface used by the flavours, the
receive dispatch, parameters, TIMESYNC and MAVFTP.

ArduPilot sources followed (comments cite the function):
libraries/GCS_MAVLink/GCS_Common.cpp (commands, message intervals, params, timesync, set mode),
ArduCopter/GCS_MAVLink_Copter.cpp, ArduPlane/GCS_MAVLink_Plane.cpp (see flavours/).
"""

from __future__ import annotations

import logging
import math
import struct
from collections import Counter
from dataclasses import dataclass, replace

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_stub import streams
from sitl_stub.commands import Commands
from sitl_stub.config import Turn, VehicleConfig
from sitl_stub.flavours import make_flavour
from sitl_stub.flavours.base import BEHAVIOUR
from sitl_stub.geo import LocalFrame
from sitl_stub.links import Link
from sitl_stub.mission_face import MissionFace
from sitl_stub.mission_runner import MissionRunner
from sitl_stub.models import l1_control
from sitl_stub.models import multirotor as mr
from sitl_stub.models.fixed_wing import (
    CourseReference,
    FixedWingCommand,
    FixedWingParams,
    FixedWingState,
    step,
    wrap_pi,
)
from sitl_stub.multirotor_flight import MultirotorFlight
from sitl_stub.navigation import (
    Course,
    GuidedTarget,
    Leg,
    Loiter,
    Velocity,
    air_vector_for_ground,
    orbit_course,
    velocity_command,
)
from sitl_stub.params import COMMON, COPTER, PLANE, Params
from sitl_stub.signing import configure as configure_signing
from sitl_stub.signing import key_bytes
from sitl_stub.telemetry import Telemetry
from sitl_stub.world_view import WorldView

log = logging.getLogger("sitl_stub.vehicle")

COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1
TAKEOFF_MARGIN = 0.5  # m: a take-off is complete this close to its altitude
TOUCH_DOWN = 0.05  # m above the ground: landed

FTP_NAK = 129
FTP_ERR_UNKNOWN_COMMAND, FTP_ERR_FILE_NOT_FOUND = 7, 10
FTP_OPEN_OPCODES = {3, 4, 6, 11, 12, 15}  # list dir, open RO, create, open WO, mkdir?, calc crc
FTP_HEADER = struct.Struct("<HBBBBBBI")


@dataclass(frozen=True)
class AutoPlan:
    """AUTO: the leader's line. Course changes by scripted turns, speed by a constant accel."""

    course0: float  # rad
    speed0: float  # m/s ground speed at t0
    accel: float
    t0: float
    turns: tuple[Turn, ...]

    def course(self, t: float) -> float:
        """Unwrapped course (a +270 deg turn stays a right turn)."""
        return self.course0 + sum(math.radians(x.course_change_deg) for x in self.turns
                                  if x.time <= t)

    def speed(self, t: float) -> float:
        return max(0.0, self.speed0 + self.accel * (t - self.t0))


class Vehicle(Telemetry, Commands, MissionFace, MultirotorFlight):
    def __init__(self, cfg: VehicleConfig, world: WorldView) -> None:
        self.cfg = cfg
        self.world = world
        self.sysid = cfg.sysid
        self.flavour = make_flavour(cfg.flavour)
        self.multirotor = cfg.model == "multirotor"
        self.counters: Counter[str] = Counter()
        self._reported: Counter[str] = Counter()
        # EKF origin = home = start point; LOCAL_POSITION_NED is relative to the origin
        self.origin = (cfg.lat, cfg.lon, cfg.alt)
        self.frame = LocalFrame(*self.origin)
        self.home_ned = (0.0, 0.0, 0.0)
        specs = COMMON + (COPTER if self.flavour.name == "arducopter" else PLANE)
        self.stream_rates = streams.default_group_rates(world.position_rate_hz)
        values = {
            "SYSID_THISMAV": float(cfg.sysid),
            "ARMING_CHECK": 1.0,  # AP_Arming default: all checks
            # AC_WPNav defaults (cm, cm/s, cm/s/s); a multirotor's top speed is its max_speed
            "WPNAV_SPEED": cfg.max_speed * 100.0 if self.multirotor else 1000.0,
            "WPNAV_RADIUS": 200.0,
            "WPNAV_SPEED_UP": 250.0,
            "WPNAV_SPEED_DN": 150.0,
            "WPNAV_ACCEL": 250.0,
            "LAND_SPEED": 50.0,
            "RTL_ALT": 1500.0,
            "WP_RADIUS": 90.0,  # ArduPlane default
            "NAVL1_PERIOD": 17.0,  # ArduPlane's default (AP_L1_Control's own is 20)
            "NAVL1_DAMPING": 0.75,
            "TKOFF_ALT": 50.0,
            "AIRSPEED_MIN": cfg.stall_speed,
            "AIRSPEED_MAX": cfg.max_speed,
            "AIRSPEED_CRUISE": min(max(cfg.speed, cfg.stall_speed), cfg.max_speed),
            "WP_LOITER_RAD": cfg.loiter_radius,
            "GUID_TIMEOUT": cfg.guided_timeout,
        }
        hooks = {
            "SIM_WIND_SPD": (world.wind_speed, world.set_wind_speed),
            "SIM_WIND_DIR": (world.wind_direction, world.set_wind_direction),
            "SIM_SPEEDUP": (lambda: world.speedup, world.set_speedup),
        }
        for group in self.stream_rates:
            hooks[f"SR0_{group}"] = (lambda g=group: self.stream_rates[g],
                                     lambda hz, g=group: self.set_stream_rate(g, hz))
        self.params = Params(specs, values, hooks)
        self._model_params_version = -1
        self._model_params = self.model_params()

        wn, we = world.wind
        course = math.radians(cfg.course_deg)
        heading, airspeed = air_vector_for_ground(
            cfg.speed * math.cos(course), cfg.speed * math.sin(course), wn, we
        )
        if cfg.heading_deg is not None:
            heading, airspeed = math.radians(cfg.heading_deg), cfg.speed
        p = self._model_params
        airspeed = min(max(airspeed, p.stall_speed), p.max_speed)
        self.armed = cfg.armed
        # a vehicle that starts disarmed is on the ground; armed, it flies at `alt`
        self.landed = not cfg.armed
        self.state: FixedWingState | mr.MultirotorState
        if self.multirotor:
            v = 0.0 if self.landed else cfg.speed
            h = math.radians(cfg.heading_deg) if cfg.heading_deg is not None else course
            self.state = mr.MultirotorState(0.0, 0.0, 0.0, v * math.cos(course),
                                            v * math.sin(course), 0.0, wrap_pi(h), 0.0,
                                            math.hypot(v * math.cos(course) - wn,
                                                       v * math.sin(course) - we))
        else:
            self.state = FixedWingState(0.0, 0.0, 0.0, wrap_pi(heading), airspeed)
        self.mode = cfg.mode
        self.t = 0.0
        self.auto = AutoPlan(course, cfg.speed, cfg.accel, 0.0, cfg.turns)
        self.auto_course_cmd = course
        self.alt_target = 0.0
        self.alt_rate: float | None = None
        self.target: GuidedTarget = Loiter(0.0, 0.0, self.loiter_radius())
        self.course_override: Course | None = None
        self.airspeed_override: float | None = None
        self.last_setpoint_t = 0.0
        self.landing: tuple[float, float] | None = None  # NAV_LAND point (north, east)
        self.taking_off: tuple[float, float, float] | None = None  # (north, east, altitude)
        self.runner = MissionRunner()
        self.mav = mavlink.MAVLink(None, srcSystem=cfg.sysid, srcComponent=COMPONENT)
        self.init_missions()
        self._enter_mode(self.mode, initial=True)

        self._signing_key = key_bytes(cfg.signing_key) if cfg.signing_key else None
        if self._signing_key is not None:
            configure_signing(self.mav, self._signing_key, cfg.require_signing)
        self.intervals: dict[int, float] = {}  # s; absent: disabled
        self.next_due: dict[int, float] = {}
        self._earliest_due = 0.0  # no message is due before this (emit_due skips the step)
        for msg_id, hz in streams.UNGROUPED.items():
            self.intervals[msg_id] = 1.0 / hz
            self.next_due[msg_id] = 0.0
        for group in self.stream_rates:
            self.initialise_intervals_for_stream(group)
        self._geo_cache_t = -1.0
        self._geo = (cfg.lat, cfg.lon, cfg.alt)
        self.link = Link(cfg.connection, self.handle_messages, self._parser)
        self._handlers = {
            **self._mission_handlers,
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            mavlink.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            mavlink.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            mavlink.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            mavlink.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            mavlink.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: self._on_request_data_stream,
            mavlink.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_position_target_local,
            mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._on_position_target_global,
            mavlink.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: self._on_ftp,
        }

    # ------------------------------------------------------------------ model and modes
    def _parser(self) -> mavlink.MAVLink:
        parser = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=COMPONENT)
        parser.robust_parsing = True
        if self._signing_key is not None:
            configure_signing(parser, self._signing_key, self.cfg.require_signing)
        return parser

    def model_params(self) -> FixedWingParams:
        if self.params.version == self._model_params_version:
            return self._model_params  # several calls a step: derived once per PARAM_SET
        # any finite value is stored (params.py); the model constrains what it cannot fly, as
        # ArduPlane constrains its airspeed limits where it uses them
        lo, hi = self.params["AIRSPEED_MIN"], self.params["AIRSPEED_MAX"]
        lo = min(max(lo, 0.5), 200.0)
        hi = min(max(hi, lo + 0.5), 250.0)
        self._model_params = FixedWingParams(
            min_turn_radius=self.cfg.min_turn_radius, stall_speed=lo, max_speed=hi)
        self._model_params_version = self.params.version
        return self._model_params

    def loiter_radius(self) -> float:
        return max(abs(self.params["WP_LOITER_RAD"]), 1.0)

    def loiter_direction(self) -> int:
        return -1 if self.params["WP_LOITER_RAD"] < 0 else 1  # ArduPlane: negative = ccw

    def cruise_airspeed(self) -> float:
        p = self.model_params()
        return min(max(self.params["AIRSPEED_CRUISE"], p.stall_speed), p.max_speed)

    def guided_timeout(self) -> float:
        # ModeGuided::get_timeout_ms: constrain_float(g2.guided_timeout, 0.1, 5) * 1000
        return min(max(self.params["GUID_TIMEOUT"], 0.1), 5.0)

    def mode_number(self) -> int:
        return self.flavour.mode_numbers[self.mode]

    def _enter_mode(self, mode: str, initial: bool = False) -> None:
        old = self.mode
        self.mode = mode
        # Mode::enter resets the guided overrides (ArduPlane/mode.cpp: guided_state reset)
        self.course_override = None
        self.airspeed_override = None
        self.alt_rate = None
        self.alt_target = self.state.altitude
        n, e = self.state.north, self.state.east
        behaviour = BEHAVIOUR[mode]
        if behaviour in ("GUIDED", "LOITER"):
            # ModeGuided::_enter / ModeLoiter::_enter: target = current location
            self.target = Loiter(n, e, self.loiter_radius(), self.loiter_direction())
        elif behaviour == "RTL":
            hn, he, _ = self.home_ned
            self.target = Loiter(hn, he, self.loiter_radius(), self.loiter_direction())
        elif behaviour == "LAND":
            # ModeLand::init: land here (a fixed wing circles down where it is)
            self.target = Loiter(n, e, self.loiter_radius(), self.loiter_direction())
        elif behaviour == "FBWA":
            # no pilot input: wings level, straight on, holding the altitude
            h = self.state.heading
            self.target = Leg(n, e, n + 1e5 * math.cos(h), e + 1e5 * math.sin(h))
        elif behaviour == "TAKEOFF":
            # ArduPlane ModeTakeoff: climb out on the heading to TKOFF_ALT, then loiter there
            if self.armed:
                self.takeoff_target(self.ground_altitude() + max(self.params["TKOFF_ALT"], 1.0))
        elif behaviour == "AUTO" and self.runner.active(self):
            self.landing = None
            self.runner.enter(self)  # the mission: resume or start at its first item
        elif behaviour == "AUTO" and not initial:
            # back on the schedule (course and speed as planned), turning from the current course
            vn, ve = self.state.ground_velocity(*self.world.wind)
            desired = self.auto.course(self.t)
            self.auto_course_cmd = desired + wrap_pi(math.atan2(ve, vn) - desired)
        if behaviour != "AUTO":
            self.landing = None
        if behaviour not in ("AUTO", "TAKEOFF") and old != mode:
            self.taking_off = None  # a new mode ends a GUIDED take-off where it is
        if not initial and old != mode:
            log.info("sysid %d: mode %s -> %s (custom_mode %d)", self.sysid, old, mode,
                     self.mode_number())

    def set_mode(self, mode: str) -> bool:
        if mode not in self.flavour.mode_numbers:
            return False
        if mode == self.mode:
            return True  # Copter::set_mode / Plane::set_mode: already there, nothing re-enters
        if BEHAVIOUR[mode] == "AUTO" and not self.runner.active(self) \
                and self.cfg.mode != "AUTO":
            # ModeAuto::init: no mission, no AUTO (the configured scripted line is the stub's
            # own plan for a vehicle that starts in AUTO, and stays selectable for it)
            self.statustext(mavlink.MAV_SEVERITY_WARNING, "Mode change to AUTO failed: no mission")
            return False
        self._enter_mode(mode)
        return True

    def command(self, dt: float) -> FixedWingCommand:
        """The autopilot's demand on the airframe loops for this step."""
        p = self.model_params()
        wn, we = self.world.wind
        alt = self.alt_target
        if self.alt_rate is not None:
            # GUIDED_CHANGE_ALTITUDE param3: climb no faster than the requested rate
            span = self.alt_rate / p.altitude_gain
            alt = self.state.altitude + max(-span, min(span, alt - self.state.altitude))
        if self.taking_off is not None or (self.mode == "AUTO" and self.runner.active(self)) \
                or isinstance(self.target, Leg):
            return self.mission_command(alt, p, wn, we)
        if BEHAVIOUR[self.mode] == "LAND":
            alt = self.alt_target = self.ground_altitude() - 1.0  # circle down, touch down
        if self.mode == "AUTO":
            desired = self.auto.course(self.t)
            limit = (math.radians(self.cfg.turn_rate_deg_s) if self.cfg.turn_rate_deg_s
                     else 0.8 * p.max_turn_rate(self.state.airspeed)) * dt
            self.auto_course_cmd += max(-limit, min(limit, desired - self.auto_course_cmd))
            c = self.auto_course_cmd
            speed = self.auto.speed(self.t)
            heading, _ = air_vector_for_ground(speed * math.cos(c), speed * math.sin(c), wn, we)
            # feed-forward: the first-order airspeed loop lags a ramp by 1/b_Va, so demand the
            # speed due one time constant ahead; the leader then accelerates exactly as planned
            ahead = self.auto.speed(self.t + 1.0 / p.airspeed_gain)
            _, airspeed = air_vector_for_ground(ahead * math.cos(c), ahead * math.sin(c), wn, we)
            return FixedWingCommand(heading, airspeed, alt, CourseReference.HEADING)
        if self.mode == "GUIDED":
            if self.course_override is not None:
                airspeed = self.airspeed_override or self.cruise_airspeed()
                return FixedWingCommand(self.course_override.direction, airspeed, alt,
                                        self.course_override.reference)
            target = self.target
            if isinstance(target, Velocity):
                self.alt_target -= target.down * dt
                return velocity_command(target, self.alt_target, p, wn, we)
        target = self.target
        assert isinstance(target, Loiter)
        course = orbit_course(self.state.north, self.state.east, target)
        airspeed = self.airspeed_override or self.cruise_airspeed()
        return FixedWingCommand(course, airspeed, alt, CourseReference.COURSE)

    def mission_command(self, alt: float, p: FixedWingParams, wn: float,
                        we: float) -> FixedWingCommand:
        """AUTO over a mission: legs by L1 guidance (models/l1_control.py), circles by the
        orbit field; the airspeed is DO_CHANGE_SPEED's or the cruise speed."""
        airspeed = self.airspeed_override or self.cruise_airspeed()
        target = self.target
        if self.landing is not None:
            n, e, _ = self.position_ned()
            if math.hypot(self.landing[0] - n, self.landing[1] - e) <= self.waypoint_radius():
                # on the glide: aim a metre below the ground so the touch-down is decisive
                alt = self.alt_target = self.ground_altitude() - 1.0
        if isinstance(target, Leg):
            vn, ve = self.state.ground_velocity(wn, we)
            out = l1_control.update_waypoint(
                self.state.north, self.state.east, vn, ve, target.a_north, target.a_east,
                target.b_north, target.b_east, self.params["NAVL1_PERIOD"]
                if "NAVL1_PERIOD" in self.params else l1_control.DEFAULT_PERIOD,
                self.params["NAVL1_DAMPING"] if "NAVL1_DAMPING" in self.params
                else l1_control.DEFAULT_DAMPING)
            # the heading loop (rate b_psi * error) then turns at a_lat / V
            rate = out.lateral_accel / max(self.state.airspeed, 0.1)
            return FixedWingCommand(self.state.heading + rate / p.heading_gain, airspeed, alt,
                                    CourseReference.HEADING)
        if isinstance(target, Loiter):
            course = orbit_course(self.state.north, self.state.east, target)
            return FixedWingCommand(course, airspeed, alt, CourseReference.COURSE)
        return FixedWingCommand(self.state.heading, airspeed, alt, CourseReference.HEADING)

    # mission hooks (mission_runner.py) --------------------------------------------------
    def waypoint_radius(self) -> float:
        if "WP_RADIUS" in self.params:
            return max(abs(self.params["WP_RADIUS"]), 1.0)
        return max(self.params["WPNAV_RADIUS"] * 0.01, 0.05)  # cm

    def is_fixed_wing(self) -> bool:
        return not self.multirotor

    def airborne(self) -> bool:
        return self.armed and not self.landed

    def auto_speed(self, speed: float) -> None:
        """DO_CHANGE_SPEED from the mission (airspeed, in the model's envelope)."""
        p = self.model_params()
        self.airspeed_override = min(max(speed, p.stall_speed), p.max_speed)

    def ground_altitude(self) -> float:
        """The ground is at home's altitude (model altitude above the origin)."""
        return -self.home_ned[2]

    def takeoff_target(self, altitude: float) -> None:
        """Climb to `altitude` (model altitude): a multirotor straight up, a fixed wing
        straight ahead along its heading (ArduPlane TAKEOFF: hold the runway heading)."""
        self.landed = False
        self.alt_target = altitude
        n, e, _ = self.position_ned()
        self.taking_off = (n, e, altitude)
        if not self.multirotor:
            h = self.state.heading
            self.target = Leg(n, e, n + 1e4 * math.cos(h), e + 1e4 * math.sin(h))
            p = self.model_params()
            self.state = replace(self.state, airspeed=max(self.state.airspeed,
                                                          self.cruise_airspeed(), p.stall_speed))
        log.info("sysid %d: taking off to %.1f m", self.sysid, altitude - self.ground_altitude())

    def takeoff_complete(self) -> None:
        n, e, alt = self.taking_off
        self.taking_off = None
        self.alt_target = alt
        if not (self.mode == "AUTO" and self.runner.active(self)):
            # GUIDED take-off done: hold (copter) / circle (plane) where it is
            self.target = Loiter(self.state.north, self.state.east, self.loiter_radius(),
                                 self.loiter_direction())
        log.info("sysid %d: take-off complete at %.1f m", self.sysid,
                 self.state.altitude - self.ground_altitude())

    def user_takeoff(self, altitude_above_home: float) -> int:
        """Mode::do_user_takeoff (ArduCopter): only armed, on the ground, in a mode with a
        user take-off (GUIDED); the altitude is above home."""
        from sitl_stub.flavours.base import ACCEPTED, FAILED

        if not self.armed or not self.landed or self.mode != "GUIDED":
            return FAILED
        self.takeoff_target(self.ground_altitude() + max(altitude_above_home, 1.0))
        return ACCEPTED

    def land_at(self, north: float, east: float) -> None:
        self.landing = (north, east)

    def touch_down(self) -> None:
        """On the ground: motors off, as ArduCopter's auto-disarm after landing does."""
        self.landed = True
        self.landing = None
        self.taking_off = None
        self.armed = False
        if self.multirotor:
            self.state = mr.MultirotorState(self.state.north, self.state.east,
                                            -self.ground_altitude(), 0.0, 0.0, 0.0,
                                            self.state.heading)
        else:
            self.state = FixedWingState(self.state.north, self.state.east,
                                        -self.ground_altitude(), self.state.heading,
                                        self.state.airspeed)
        log.info("sysid %d: landed and disarmed", self.sysid)
        self.statustext(mavlink.MAV_SEVERITY_INFO, "Landed, disarmed")
        if self.mode == "AUTO" and self.runner.item is not None:
            self.runner.update(self, self.t)  # the NAV_LAND item is done: report it

    def mission_finished(self) -> None:
        if self.flavour.name == "arduplane" and not self.landed:
            self.set_mode("RTL")  # exit_mission_callback: "changing mode to RTL"
        elif not self.landed:
            n, e, _ = self.position_ned()  # ArduCopter: hold where the mission ended
            self.target = Loiter(n, e, self.loiter_radius(), self.loiter_direction())

    def statustext(self, severity: int, text: str) -> None:
        """GCS::send_text: queued, so it goes out after the reply being built (the ACK)."""
        log.info("sysid %d: STATUSTEXT %s", self.sysid, text)
        msg = self.mav.statustext_encode(severity, text.encode()[:50])
        loop = self.world.loop
        if loop is None:
            self.send(msg)
        else:
            loop.call_soon(self.send, msg)

    def tick(self, t: float, dt: float) -> None:
        """Advance to simulation time t (one physics step of dt), then emit due messages."""
        self.t = t
        self.missions_update()
        if self.mode == "AUTO" and self.armed and self.runner.active(self):
            self.runner.update(self, t)
        if (self.landing is not None or BEHAVIOUR[self.mode] == "LAND") and self.airborne() \
                and self.state.altitude <= self.ground_altitude() + TOUCH_DOWN:
            self.touch_down()
        if (self.flavour.has_guided_timeout and self.mode == "GUIDED"
                and isinstance(self.target, Velocity)
                and t - self.last_setpoint_t > self.guided_timeout()):
            # ModeGuided::velaccel_control_run: setpoint older than GUID_TIMEOUT -> stop
            log.info("sysid %d: GUIDED velocity setpoint timed out after %.1f s; holding",
                     self.sysid, self.guided_timeout())
            self.counters["guided_timeouts"] += 1
            self.target = Loiter(self.state.north, self.state.east, self.loiter_radius(),
                                 self.loiter_direction())
        if self.airborne():
            wn, we = self.world.wind
            if self.multirotor:
                self.state = mr.step(self.state, self.multirotor_command(dt),
                                     self.multirotor_params(), dt, wn, we)
            else:
                self.state = step(self.state, self.command(dt), self.model_params(), dt, wn, we)
            if self.taking_off is not None and \
                    self.state.altitude >= self.taking_off[2] - TAKEOFF_MARGIN:
                self.takeoff_complete()
        self.emit_due(t)

    # ------------------------------------------------------------------ geometry
    def geodetic(self) -> tuple[float, float, float]:
        """(lat, lon, alt AMSL) of the current state, computed once per step."""
        if self._geo_cache_t != self.t:
            s = self.state
            self._geo = self.frame.to_geodetic(s.north, s.east, s.down)
            self._geo_cache_t = self.t
        return self._geo

    def local_from_global(self, lat: float, lon: float) -> tuple[float, float]:
        n, e, _ = self.frame.to_local(lat, lon, self.origin[2])
        return n, e

    def home_geodetic(self) -> tuple[float, float, float]:
        return self.frame.to_geodetic(*self.home_ned)

    def velocity_ned(self) -> tuple[float, float, float]:
        if not self.airborne():
            return 0.0, 0.0, 0.0
        vn, ve = self.state.ground_velocity(*self.world.wind)
        return vn, ve, -self.state.climb_rate

    # GuidedVehicle interface (used by flavours) -------------------------------------
    def in_guided(self) -> bool:
        return self.mode == "GUIDED"

    def heading(self) -> float:
        return self.state.heading

    def position_ned(self) -> tuple[float, float, float]:
        return self.state.north, self.state.east, self.state.down

    def altitude_from(self, alt: float, frame: str) -> float | None:
        if frame == "amsl":
            return alt - self.origin[2]
        if frame == "home":
            return alt - self.home_ned[2]  # home is -home_ned[2] m above the origin
        return None  # terrain: the stub has no terrain database

    def guided_stop(self, reason: str) -> None:
        self.counters["rejected_setpoints"] += 1
        log.debug("sysid %d: setpoint rejected (%s): stopping", self.sysid, reason)
        self.target = Loiter(self.state.north, self.state.east, self.loiter_radius(),
                             self.loiter_direction())

    def guided_velocity(self, north: float, east: float, down: float) -> None:
        self.last_setpoint_t = self.t
        if math.hypot(north, east) < 0.1 and not self.multirotor:
            # "stand still": a fixed wing cannot, so it circles here (not counted as bad input)
            if not isinstance(self.target, Loiter):
                self.target = Loiter(self.state.north, self.state.east, self.loiter_radius(),
                                     self.loiter_direction())
            return
        self.target = Velocity(north, east, down)

    def guided_goto(self, north: float, east: float, altitude: float | None,
                    radius: float | None = None, direction: int = 1) -> None:
        self.course_override = None  # DO_REPOSITION: target_heading_type = GUIDED_HEADING_NONE
        self.target = Loiter(north, east, radius or self.loiter_radius(),
                             direction if radius else self.loiter_direction())
        if altitude is not None:
            self.alt_target = altitude
        self.last_setpoint_t = self.t

    def guided_course(self, direction: float, reference: CourseReference) -> None:
        self.course_override = Course(direction, reference)

    def guided_course_clear(self) -> None:
        self.course_override = None

    def guided_airspeed(self, airspeed: float) -> bool:
        p = self.model_params()
        if not p.stall_speed <= airspeed <= p.max_speed:
            return False  # ModeGuided::handle_change_airspeed: outside the tuning envelope
        self.airspeed_override = airspeed
        return True

    def guided_altitude(self, altitude: float, rate: float | None = None) -> None:
        self.alt_target = altitude
        self.alt_rate = rate

    def change_speed(self, speed_type: int, speed: float) -> bool:
        """DO_CHANGE_SPEED: AUTO changes the line's ground speed, other modes the airspeed."""
        if speed < 0:  # -1: no change
            return True
        if self.mode == "AUTO":
            # new constant ground speed from now; the scripted turns keep their times
            self.auto = AutoPlan(self.auto.course0, speed, 0.0, self.t, self.auto.turns)
            return True
        p = self.model_params()
        if not p.stall_speed <= speed <= p.max_speed:
            return False
        self.airspeed_override = speed
        return True

    def note_ignored(self, what: str) -> None:
        self.counters["ignored_setpoints"] += 1
        log.debug("sysid %d: ignored %s", self.sysid, what)

    # ------------------------------------------------------------------ receiving
    def handle_messages(self, msgs: list[mavlink.MAVLink_message]) -> None:
        for m in msgs:
            try:
                self._handle(m)
            except Exception:  # noqa: BLE001 - bad input must never stop the vehicle
                self.counters["handler_errors"] += 1
                log.debug("sysid %d: error handling %s", self.sysid, m.get_type(), exc_info=True)

    def _handle(self, m: mavlink.MAVLink_message) -> None:
        if m.get_type() == "BAD_DATA":
            reason = getattr(m, "reason", "")
            if "CRC" in reason:
                self.counters["bad_crc"] += 1
            elif "unknown MAVLink message ID" in reason:
                self.counters["unknown_id"] += 1
            else:
                self.counters["bad_data"] += 1
            return
        self.counters["received"] += 1
        if m.get_srcSystem() == self.sysid and m.get_srcComponent() == COMPONENT:
            # Only our own (sysid, compid) is a loop: a companion computer shares the sysid
            # with another component id (ArduPilot MAVLink_routing::check_and_forward).
            self.counters["own_sysid"] += 1
            return
        target = getattr(m, "target_system", 0)
        if target not in (0, self.sysid):
            # normal on a shared link (the companion's setpoints for the follower reach the
            # leader too): MAVLink_routing::handle_targeted just does not process them here
            self.counters["other_system"] += 1
            return
        comp = getattr(m, "target_component", 0)
        if comp not in (0, COMPONENT):
            self.counters["other_component"] += 1  # for a camera, gimbal ... of this system
            return
        handler = self._handlers.get(m.get_msgId())
        if handler is None:
            self.counters["unhandled"] += 1
            return
        handler(m)

    def _on_heartbeat(self, m: mavlink.MAVLink_message) -> None:
        self.counters["gcs_heartbeats"] += 1

    def _on_timesync(self, m: mavlink.MAVLink_message) -> None:
        # GCS_MAVLINK::handle_timesync: answer requests (tc1 == 0) with our clock in ns
        if m.tc1 != 0:
            return
        now_ns = int(self.t * 1e9) + 1  # never 0: a reply with tc1 = 0 reads as a request
        if "target_system" in mavlink.MAVLink_timesync_message.fieldnames:  # newer dialects
            self.send(self.mav.timesync_encode(now_ns, m.ts1, m.get_srcSystem(),
                                               m.get_srcComponent()))
        else:
            self.send(self.mav.timesync_encode(now_ns, m.ts1))

    def _on_position_target_local(self, m: mavlink.MAVLink_message) -> None:
        self.flavour.handle_position_target_local(self, m)

    def _on_position_target_global(self, m: mavlink.MAVLink_message) -> None:
        self.flavour.handle_position_target_global(self, m)

    def _on_ftp(self, m: mavlink.MAVLink_message) -> None:
        # MAVFTP is not offered: NAK every request so MAVProxy falls back to PARAM_REQUEST_LIST
        payload = bytes(m.payload)
        if len(payload) < FTP_HEADER.size:
            self.counters["bad_ftp"] += 1
            return
        seq, session, opcode, _size, _req, _burst, _pad, _off = FTP_HEADER.unpack_from(payload)
        error = FTP_ERR_FILE_NOT_FOUND if opcode in FTP_OPEN_OPCODES else FTP_ERR_UNKNOWN_COMMAND
        reply = FTP_HEADER.pack((seq + 1) % 65536, session, FTP_NAK, 1, opcode, 0, 0, 0)
        reply = (reply + bytes([error])).ljust(251, b"\0")
        self.counters["ftp_nak"] += 1
        self.send(self.mav.file_transfer_protocol_encode(0, m.get_srcSystem(),
                                                         m.get_srcComponent(), reply))

    # parameters ---------------------------------------------------------------------
    def _param_value(self, index: int) -> mavlink.MAVLink_message:
        spec = self.params.specs[index]
        return self.mav.param_value_encode(spec.name.encode(), float(self.params[spec.name]),
                                           spec.mav_type, len(self.params), index)

    def _on_param_request_list(self, m: mavlink.MAVLink_message) -> None:
        for i in range(len(self.params)):
            self.send(self._param_value(i))

    def _on_param_request_read(self, m: mavlink.MAVLink_message) -> None:
        if m.param_index >= 0:
            if m.param_index < len(self.params):
                self.send(self._param_value(m.param_index))
            return
        name = m.param_id
        if name in self.params:
            self.send(self._param_value(self.params.index[name]))
        else:
            # GCS_Param.cpp param_io_timer: an unknown name gets no reply
            self.counters["unknown_param_reads"] += 1
            log.debug("sysid %d: PARAM_REQUEST_READ of unknown %r", self.sysid, name)

    def _on_param_set(self, m: mavlink.MAVLink_message) -> None:
        name = m.param_id
        if name not in self.params:
            self.counters["unknown_params"] += 1
            log.info("sysid %d: PARAM_SET of unknown parameter %r ignored", self.sysid, name)
            return
        if not self.params.set(name, float(m.param_value)):
            # GCS_Param.cpp handle_param_set: NaN / inf dropped, no PARAM_VALUE
            self.counters["params_refused"] += 1
            log.info("sysid %d: PARAM_SET %s = %r dropped (not finite)", self.sysid, name,
                     m.param_value)
            return
        self.send(self._param_value(self.params.index[name]))

    # ------------------------------------------------------------------ bookkeeping
    def bad_input_summary(self) -> str | None:
        """One log line of the bad-input counters, when they changed since the last call."""
        # frames for other systems / components are ordinary routing, not bad input
        keys = ("bad_crc", "unknown_id", "bad_data", "rejected_setpoints", "ignored_setpoints",
                "commands_refused", "params_refused", "unknown_params", "handler_errors",
                "bad_ftp")
        now = {k: self.counters[k] for k in keys if self.counters[k]}
        if now == {k: self._reported[k] for k in now} and len(now) == sum(
                1 for k in keys if self._reported[k]):
            return None
        self._reported = Counter(now)
        if not now:
            return None
        return f"sysid {self.sysid}: bad input " + " ".join(f"{k}={v}" for k, v in now.items())
