"""Telemetry the vehicle streams: one builder per message, ArduPilot's field conventions.

Builders are named `_msg_<id>` so the scheduler (`emit_due`) and MAV_CMD_REQUEST_MESSAGE find
them by message id. Conventions from libraries/GCS_MAVLink/GCS_Common.cpp (send_heartbeat,
send_sys_status, send_global_position_int, send_vfr_hud, send_home_position, send_wind ...).
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

GRAVITY = 9.80665
# a version MAVSDK and MAVProxy print: 4.5.7 official (AP_Common/AP_FWVersion encoding)
FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (7 << 8) | mavlink.FIRMWARE_VERSION_TYPE_OFFICIAL
SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
)


def _sat(value: float, lo: int, hi: int) -> int:
    """An integer field saturated to its type (a 1e6 m/s SIM_WIND_SPD must not crash packing;
    found by tests/stub/test_fuzz.py)."""
    if not math.isfinite(value):
        return hi if value > 0 else lo
    return int(max(lo, min(hi, value)))


def i16(v: float) -> int:
    return _sat(v, -32768, 32767)


def u16(v: float) -> int:
    return _sat(v, 0, 65535)


def i32(v: float) -> int:
    return _sat(v, -(2**31), 2**31 - 1)


def _deg100(rad: float) -> int:
    return int(round(math.degrees(rad) % 360.0 * 100)) % 36000


class Telemetry:
    """Mixin of Vehicle: scheduling and building of the streamed messages."""

    # ------------------------------------------------------------------ sending
    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def send(self, msg: mavlink.MAVLink_message) -> None:
        self.link.send(self.pack(msg))

    def emit_due(self, t: float) -> None:
        """The messages due at this step, sent together: one datagram per step (up to the
        datagram size), as ArduPilot's UDP port flushes what a loop wrote. Replies (ACKs,
        parameters, mission items) still go out on their own, at once."""
        if t + 1e-9 < self._earliest_due:
            return  # nothing due at this step (most steps: positions are 20 Hz, physics 100)
        batch: list[bytes] = []
        earliest = math.inf
        for msg_id, due in self.next_due.items():
            if due <= t + 1e-9:
                interval = self.intervals.get(msg_id)
                if interval is None:
                    continue
                build = getattr(self, f"_msg_{msg_id}", None)
                if build is not None:
                    batch.append(self.pack(build()))
                nxt = due + interval
                due = self.next_due[msg_id] = nxt if nxt > t else t + interval
            if msg_id in self.intervals and due < earliest:
                earliest = due
        self._earliest_due = earliest
        if batch:
            self.link.send_batch(batch)

    def time_boot_ms(self) -> int:
        return int(self.t * 1000) & 0xFFFFFFFF

    def time_unix_usec(self) -> int:
        return int((self.world.epoch + self.t) * 1e6)

    def send_message(self, msg_id: int) -> bool:
        build = getattr(self, f"_msg_{msg_id}", None)
        if build is None:
            return False
        self.send(build())
        return True

    def _msg_0(self) -> mavlink.MAVLink_message:  # HEARTBEAT
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return self.mav.heartbeat_encode(self.flavour.mav_type, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                         base, self.mode_number(), status)

    def _msg_1(self) -> mavlink.MAVLink_message:  # SYS_STATUS
        # GCS_MAVLINK::send_sys_status: the fence is present and healthy (not breached) but
        # not enabled; motor outputs are enabled while armed
        motors = mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        present = SENSORS | motors | mavlink.MAV_SYS_STATUS_GEOFENCE \
            | mavlink.MAV_SYS_STATUS_PREARM_CHECK
        enabled = SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK | (motors if self.armed else 0)
        health = present
        return self.mav.sys_status_encode(present, enabled, health, 200, 12600, 1000, 90,
                                          0, 0, 0, 0, 0, 0)

    def _msg_24(self) -> mavlink.MAVLink_message:  # GPS_RAW_INT
        lat, lon, alt = self.geodetic()
        vn, ve, _ = self.velocity_ned()
        return self.mav.gps_raw_int_encode(
            self.time_unix_usec(), mavlink.GPS_FIX_TYPE_3D_FIX, i32(lat * 1e7), i32(lon * 1e7),
            i32(alt * 1000), 121, 200, u16(math.hypot(vn, ve) * 100),
            _deg100(math.atan2(ve, vn)), 12)

    def _msg_33(self) -> mavlink.MAVLink_message:  # GLOBAL_POSITION_INT
        lat, lon, alt = self.geodetic()
        vn, ve, vd = self.velocity_ned()
        rel = (alt - self.origin[2]) + self.home_ned[2]
        return self.mav.global_position_int_encode(
            self.time_boot_ms(), i32(lat * 1e7), i32(lon * 1e7), i32(alt * 1000),
            i32(rel * 1000), i16(vn * 100), i16(ve * 100), i16(vd * 100),
            _deg100(self.state.heading))

    def _msg_32(self) -> mavlink.MAVLink_message:  # LOCAL_POSITION_NED
        s = self.state
        vn, ve, vd = self.velocity_ned()
        return self.mav.local_position_ned_encode(self.time_boot_ms(), s.north, s.east, s.down,
                                                  vn, ve, vd)

    def _msg_30(self) -> mavlink.MAVLink_message:  # ATTITUDE
        s = self.state
        flying = self.airborne()
        rate = s.turn_rate if flying else 0.0
        v = max(s.airspeed, 0.1)
        roll = math.atan(v * rate / GRAVITY) if flying else 0.0  # coordinated turn
        pitch = math.atan2(s.climb_rate, v) if flying else 0.0
        return self.mav.attitude_encode(self.time_boot_ms(), roll, pitch, s.heading, 0.0, 0.0,
                                        rate)

    def _msg_74(self) -> mavlink.MAVLink_message:  # VFR_HUD
        vn, ve, vd = self.velocity_ned()
        _, _, alt = self.geodetic()
        airspeed = self.state.airspeed if self.airborne() else 0.0
        heading = i16(math.degrees(self.state.heading) % 360.0)
        throttle = u16(min(100, 20 + 60 * airspeed / self.model_params().max_speed)) \
            if self.airborne() else 0
        return self.mav.vfr_hud_encode(airspeed, math.hypot(vn, ve), heading, throttle, alt, -vd)

    def _msg_242(self) -> mavlink.MAVLink_message:  # HOME_POSITION
        lat, lon, alt = self.home_geodetic()
        x, y, z = self.home_ned
        return self.mav.home_position_encode(i32(lat * 1e7), i32(lon * 1e7), i32(alt * 1000),
                                             x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                             self.time_unix_usec())

    def _msg_245(self) -> mavlink.MAVLink_message:  # EXTENDED_SYS_STATE
        # GCS_MAVLINK_Copter::send_extended_sys_state / AP_Vehicle landed state
        if self.landed or not self.armed:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif self.taking_off is not None:
            landed = mavlink.MAV_LANDED_STATE_TAKEOFF
        elif self.landing is not None or self.mode == "LAND":
            landed = mavlink.MAV_LANDED_STATE_LANDING
        else:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR
        return self.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)

    def _msg_168(self) -> mavlink.MAVLink_message:  # WIND
        # GCS_MAVLINK::send_wind: direction the wind comes from, degrees(atan2(-we, -wn))
        wn, we = self.world.wind
        return self.mav.wind_encode(math.degrees(math.atan2(-we, -wn)), math.hypot(wn, we), 0.0)

    def _msg_2(self) -> mavlink.MAVLink_message:  # SYSTEM_TIME
        return self.mav.system_time_encode(self.time_unix_usec(), self.time_boot_ms())

    def _msg_42(self) -> mavlink.MAVLink_message:  # MISSION_CURRENT
        return self.mission_current_message()

    def _msg_148(self) -> mavlink.MAVLink_message:  # AUTOPILOT_VERSION
        return self.mav.autopilot_version_encode(
            self.flavour.capabilities, FLIGHT_SW_VERSION, 0, 0, 0, b"sitlstub", b"\0" * 8,
            b"\0" * 8, 0, 0, self.sysid)
