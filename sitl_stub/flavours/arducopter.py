"""ArduCopter's face: QUADROTOR, Copter mode numbers, GUIDED position/velocity setpoints.

Semantics follow ArduCopter/GCS_MAVLink_Copter.cpp (handle_message_set_position_target_local_ned
/ _global_int, handle_command_int_do_reposition) and ArduCopter/mode_guided.cpp:
- setpoints are used only in GUIDED (`flightmode->in_guided_mode()`), silently ignored otherwise;
- LOCAL_NED frames 1/7/8/9 only; any other frame, FORCE_SET with acceleration, a velocity
  component that is NaN or above 1000 m/s (`sane_vel_or_acc_vector`), or a type_mask that
  selects nothing usable makes the vehicle stop (`mode_guided.init(true)`);
- a velocity target older than GUID_TIMEOUT is dropped and the vehicle stops
  (ModeGuided::velaccel_control_run: "if (millis() - update_time_ms > get_timeout_ms())").
On the fixed-wing model "stop" means: circle the current position at WP_LOITER_RAD, the
fixed-wing analogue of Copter holding position; a velocity setpoint becomes a course and
ground-speed command (navigation.velocity_command).
"""

from __future__ import annotations

import math

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_stub.flavours.base import (
    ACC_IGNORE,
    ACCEPTED,
    DENIED,
    FAILED,
    FORCE_SET,
    POS_IGNORE,
    VEL_IGNORE,
    Command,
    GuidedVehicle,
    alt_frame,
    finite,
    ignores,
)

LOCAL_FRAMES = (
    mavlink.MAV_FRAME_LOCAL_NED,
    mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
    mavlink.MAV_FRAME_BODY_NED,
    mavlink.MAV_FRAME_BODY_OFFSET_NED,
)
BODY_FRAMES = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)


def sane_vector(*components: float) -> bool:
    """GCS_MAVLINK_Copter::sane_vel_or_acc_vector: no NaN, no component above 1000."""
    return all(not math.isnan(c) and abs(c) <= 1000.0 for c in components)


def rotate_body_to_ne(x: float, y: float, heading: float) -> tuple[float, float]:
    """Copter::rotate_body_frame_to_NE: body forward/right to north/east by the yaw."""
    c, s = math.cos(heading), math.sin(heading)
    return x * c - y * s, x * s + y * c


class ArduCopter:
    name = "arducopter"
    mav_type = mavlink.MAV_TYPE_QUADROTOR
    # ArduCopter/mode.h Mode::Number (also pymavlink mavutil.mode_mapping_acm)
    mode_numbers = {"ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "CIRCLE": 7,
                    "LAND": 9, "POSHOLD": 16, "BRAKE": 17}
    # Mode::allows_arming: RTL, LAND, CIRCLE, BRAKE (and AUTO without AUTO_OPTIONS) say no
    not_armable = frozenset({"AUTO", "RTL", "LAND", "CIRCLE", "BRAKE"})
    all_modes = dict(mavutil.mode_mapping_acm)
    # GCS_MAVLINK_Copter::capabilities() (+ MAVLINK2 from GCS_MAVLINK::capabilities())
    capabilities = (
        mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
        | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
        | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    )
    has_guided_timeout = True

    def handle_position_target_local(self, v: GuidedVehicle, m: mavlink.MAVLink_message) -> None:
        if not v.in_guided():
            v.note_ignored("SET_POSITION_TARGET_LOCAL_NED outside GUIDED")
            return
        frame = m.coordinate_frame
        if frame not in LOCAL_FRAMES:
            v.guided_stop(f"SET_POSITION_TARGET_LOCAL_NED frame {frame} not supported")
            return
        mask = m.type_mask
        pos_ignore, vel_ignore = ignores(mask, POS_IGNORE), ignores(mask, VEL_IGNORE)
        acc_ignore = ignores(mask, ACC_IGNORE)
        if (mask & FORCE_SET) and not acc_ignore:
            v.guided_stop("force setpoints not supported")
            return
        heading = v.heading()
        if not pos_ignore:
            if not finite(m.x, m.y, m.z):
                v.guided_stop("position setpoint not finite")
                return
            x, y, z = m.x, m.y, m.z
            if frame in BODY_FRAMES:
                x, y = rotate_body_to_ne(x, y, heading)
            if frame != mavlink.MAV_FRAME_LOCAL_NED:  # offset frames: relative to the vehicle
                n0, e0, d0 = v.position_ned()
                x, y, z = x + n0, y + e0, z + d0
        if not vel_ignore:
            if not sane_vector(m.vx, m.vy, m.vz):
                v.guided_stop("velocity setpoint NaN or above 1000 m/s")
                return
            vx, vy = m.vx, m.vy
            if frame in BODY_FRAMES:
                vx, vy = rotate_body_to_ne(vx, vy, heading)
        if not pos_ignore:
            # position (with or without velocity feed-forward): fly there, then circle it
            v.guided_goto(x, y, -z)
        elif not vel_ignore:
            v.guided_velocity(vx, vy, m.vz)
        else:
            # acceleration-only targets have no meaning for the fixed-wing model
            v.guided_stop("no position or velocity in setpoint")

    def handle_position_target_global(self, v: GuidedVehicle, m: mavlink.MAVLink_message) -> None:
        if not v.in_guided():
            v.note_ignored("SET_POSITION_TARGET_GLOBAL_INT outside GUIDED")
            return
        mask = m.type_mask
        pos_ignore, vel_ignore = ignores(mask, POS_IGNORE), ignores(mask, VEL_IGNORE)
        if (mask & FORCE_SET) and not ignores(mask, ACC_IGNORE):
            v.guided_stop("force setpoints not supported")
            return
        target = None
        if not pos_ignore:
            kind = alt_frame(m.coordinate_frame)
            lat, lon = m.lat_int * 1e-7, m.lon_int * 1e-7
            if not (abs(lat) <= 90 and abs(lon) <= 180) or kind is None or not finite(m.alt):
                v.guided_stop("SET_POSITION_TARGET_GLOBAL_INT location or frame invalid")
                return
            altitude = v.altitude_from(m.alt, kind)
            if altitude is None:
                v.guided_stop("terrain-relative altitude not supported")
                return
            north, east = v.local_from_global(lat, lon)
            target = (north, east, altitude)
        if not vel_ignore and not sane_vector(m.vx, m.vy, m.vz):
            v.guided_stop("velocity setpoint NaN or above 1000 m/s")
            return
        if target is not None:
            v.guided_goto(*target)
        elif not vel_ignore:
            v.guided_velocity(m.vx, m.vy, m.vz)
        else:
            v.guided_stop("no position or velocity in setpoint")

    def handle_command(self, v: GuidedVehicle, c: Command) -> int | None:
        if c.command == mavlink.MAV_CMD_NAV_TAKEOFF:
            # GCS_MAVLINK_Copter::handle_MAV_CMD_NAV_TAKEOFF -> Mode::do_user_takeoff
            # (param7 metres above home; armed, landed and in GUIDED, else FAILED)
            return v.user_takeoff(c.z) if finite(c.z) else FAILED
        if c.command == mavlink.MAV_CMD_NAV_LAND:
            # handle_command_int_packet MAV_CMD_NAV_LAND: switch to LAND
            return ACCEPTED if v.set_mode("LAND") else FAILED
        if c.command == mavlink.MAV_CMD_DO_REPOSITION:
            return self._reposition(v, c)
        if c.command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            # GCS_MAVLINK_Copter::handle_MAV_CMD_DO_CHANGE_SPEED: positive speed only
            if not finite(c.param2) or c.param2 <= 0.0:
                return FAILED
            speed_type = int(c.param1) if finite(c.param1) else 0
            return ACCEPTED if v.change_speed(speed_type, c.param2) else FAILED
        return None

    def _reposition(self, v: GuidedVehicle, c: Command) -> int:
        # GCS_MAVLINK_Copter::handle_command_int_do_reposition
        change_mode = int(c.param2) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE \
            if finite(c.param2) else 0
        if not v.in_guided() and not change_mode:
            return DENIED
        lat, lon = c.x * 1e-7, c.y * 1e-7
        kind = alt_frame(c.frame)
        if not (abs(lat) <= 90 and abs(lon) <= 180) or kind is None or not finite(c.z):
            return DENIED
        altitude = v.altitude_from(c.z, kind)
        if altitude is None:
            return DENIED
        if not v.in_guided() and not v.set_mode("GUIDED"):
            return FAILED
        north, east = v.local_from_global(lat, lon)
        v.guided_goto(north, east, altitude)
        return ACCEPTED
