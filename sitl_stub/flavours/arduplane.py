"""ArduPlane's face: FIXED_WING, Plane mode numbers (GUIDED = 15), heading/speed/altitude commands.

Semantics follow ArduPlane/GCS_MAVLink_Plane.cpp and ArduPlane/mode_guided.cpp:
- MAV_CMD_GUIDED_CHANGE_SPEED / _ALTITUDE / _HEADING (43000-43002) are COMMAND_INT commands
  valid only in GUIDED (else FAILED); speed type must be airspeed (else DENIED) and the speed
  inside [AIRSPEED_MIN, AIRSPEED_MAX] (ModeGuided::handle_change_airspeed, else FAILED);
  altitude z of -1 or 0 is DENIED, so is a frame without an altitude meaning; heading must be in
  [0, 360) (else DENIED), param1 HEADING_TYPE_COURSE_OVER_GROUND / _HEADING / _DEFAULT (the last
  returns to normal navigation). They never time out (ModeGuided::update has no timeout for them).
- COMMAND_LONG carries the same commands: GCS_Common converts it to COMMAND_INT
  (try_command_long_as_command_int), so the stub accepts both.
- SET_POSITION_TARGET_LOCAL_NED: only in GUIDED and only MAV_FRAME_LOCAL_OFFSET_NED, and only z
  is used (an altitude offset); SET_POSITION_TARGET_GLOBAL_INT: only the altitude. Velocity
  fields are ignored in both, exactly as handle_set_position_target_* ignore them.
- DO_REPOSITION: location sanity else DENIED; switches to GUIDED when the CHANGE_MODE flag is set
  or already in GUIDED (else FAILED); param3 > 0 is the loiter radius, param4 != 0 ccw.
- DO_CHANGE_SPEED only in GUIDED or AUTO (else FAILED).
"""

from __future__ import annotations

import math

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_stub.flavours.base import (
    ACCEPTED,
    DENIED,
    FAILED,
    Z_IGNORE,
    Command,
    GuidedVehicle,
    alt_frame,
    finite,
)
from sitl_stub.models.fixed_wing import CourseReference, wrap_pi


class ArduPlane:
    name = "arduplane"
    mav_type = mavlink.MAV_TYPE_FIXED_WING
    # ArduPlane/defines.h / mode.h Mode::Number (also pymavlink mavutil.mode_mapping_apm)
    mode_numbers = {"AUTO": 10, "GUIDED": 15, "LOITER": 12, "RTL": 11, "CIRCLE": 1, "FBWA": 5,
                    "TAKEOFF": 13}
    not_armable: frozenset[str] = frozenset()  # ArduPlane arms in any mode
    all_modes = dict(mavutil.mode_mapping_apm)
    # GCS_MAVLINK_Plane::capabilities() (+ MAVLINK2 from GCS_MAVLINK::capabilities())
    capabilities = (
        mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
        | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
        | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
        | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    )
    has_guided_timeout = False

    def handle_position_target_local(self, v: GuidedVehicle, m: mavlink.MAVLink_message) -> None:
        if v.mode != "GUIDED":
            v.note_ignored("SET_POSITION_TARGET_LOCAL_NED outside GUIDED")
            return
        if m.coordinate_frame != mavlink.MAV_FRAME_LOCAL_OFFSET_NED:
            v.note_ignored("SET_POSITION_TARGET_LOCAL_NED frame other than LOCAL_OFFSET_NED")
            return
        if not finite(m.z):
            v.note_ignored("SET_POSITION_TARGET_LOCAL_NED z not finite")
            return
        # "just do altitude for now": next_WP_loc.alt += -z; the velocity fields are not read
        _, _, down = v.position_ned()
        v.guided_altitude(-(down + m.z))

    def handle_position_target_global(self, v: GuidedVehicle, m: mavlink.MAVLink_message) -> None:
        if v.mode != "GUIDED":
            v.note_ignored("SET_POSITION_TARGET_GLOBAL_INT outside GUIDED")
            return
        kind = alt_frame(m.coordinate_frame)
        if kind is None:
            v.note_ignored("Invalid coord frame in SET_POSTION_TARGET_GLOBAL_INT")
            return
        if m.type_mask & Z_IGNORE:
            v.note_ignored("SET_POSITION_TARGET_GLOBAL_INT: velocity is not used by ArduPlane")
            return
        altitude = v.altitude_from(m.alt, kind) if finite(m.alt) else None
        if altitude is None:
            v.note_ignored("SET_POSITION_TARGET_GLOBAL_INT altitude unusable")
            return
        v.guided_altitude(altitude)

    def handle_command(self, v: GuidedVehicle, c: Command) -> int | None:
        cmd = c.command
        if cmd == mavlink.MAV_CMD_GUIDED_CHANGE_SPEED:
            if v.mode != "GUIDED":
                return FAILED
            if not finite(c.param1) or int(c.param1) != mavlink.SPEED_TYPE_AIRSPEED:
                return DENIED
            if not finite(c.param2):
                return FAILED
            return ACCEPTED if v.guided_airspeed(c.param2) else FAILED
        if cmd == mavlink.MAV_CMD_GUIDED_CHANGE_ALTITUDE:
            if v.mode != "GUIDED":
                return FAILED
            z = c.z
            if not finite(z) or z in (-1.0, 0.0):
                return DENIED
            frame = c.frame
            kind = alt_frame(frame)
            altitude = v.altitude_from(z, kind) if kind is not None else None
            if altitude is None:
                return DENIED
            rate = abs(c.param3) if finite(c.param3) and c.param3 != 0.0 else None
            v.guided_altitude(altitude, rate)
            return ACCEPTED
        if cmd == mavlink.MAV_CMD_GUIDED_CHANGE_HEADING:
            if v.mode != "GUIDED":
                return FAILED
            if not finite(c.param2) or c.param2 < 0.0 or c.param2 >= 360.0:
                return DENIED
            kind = int(c.param1) if finite(c.param1) else -1
            direction = wrap_pi(math.radians(c.param2))
            if kind == mavlink.HEADING_TYPE_COURSE_OVER_GROUND:
                v.guided_course(direction, CourseReference.COURSE)
            elif kind == mavlink.HEADING_TYPE_HEADING:
                v.guided_course(direction, CourseReference.HEADING)
            elif kind == 2:  # HEADING_TYPE_DEFAULT: back to normal GUIDED navigation
                v.guided_course_clear()
            else:
                return DENIED
            return ACCEPTED
        if cmd == mavlink.MAV_CMD_DO_REPOSITION:
            return self._reposition(v, c)
        if cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if v.mode not in ("GUIDED", "AUTO"):
                return FAILED
            if not finite(c.param1, c.param2):
                return FAILED
            return ACCEPTED if v.change_speed(int(c.param1), c.param2) else FAILED
        if cmd == mavlink.MAV_CMD_DO_CHANGE_ALTITUDE:
            kind = alt_frame(int(c.param2)) if finite(c.param2) else None
            altitude = v.altitude_from(c.param1, kind) if kind and finite(c.param1) else None
            if altitude is None:
                return DENIED
            v.guided_altitude(altitude)
            return ACCEPTED
        return None

    def _reposition(self, v: GuidedVehicle, c: Command) -> int:
        # GCS_MAVLINK_Plane::handle_command_int_do_reposition
        lat, lon = c.x * 1e-7, c.y * 1e-7
        kind = alt_frame(c.frame)
        if not (abs(lat) <= 90 and abs(lon) <= 180) or kind is None or not finite(c.z):
            return DENIED
        altitude = v.altitude_from(c.z, kind)
        if altitude is None:
            return DENIED
        flags = int(c.param2) if finite(c.param2) else 0
        change_mode = flags & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if not change_mode and v.mode != "GUIDED":
            return FAILED
        if v.mode != "GUIDED" and not v.set_mode("GUIDED"):
            return FAILED
        ccw = finite(c.param4) and c.param4 != 0.0
        radius = c.param3 if finite(c.param3) and c.param3 > 0 else None
        north, east = v.local_from_global(lat, lon)
        v.guided_goto(north, east, altitude, radius, -1 if ccw else 1)
        return ACCEPTED

