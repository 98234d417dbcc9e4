"""COMMAND_LONG / COMMAND_INT handling common to every flavour, as GCS_Common.cpp does it.

A flavour (flavours/) answers first for the commands whose semantics differ per autopilot;
everything else lands here. Every command addressed to the vehicle gets one COMMAND_ACK.
"""

from __future__ import annotations

import logging
import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_stub import streams
from sitl_stub.flavours.base import ACCEPTED, DENIED, FAILED, UNSUPPORTED, Command

log = logging.getLogger("sitl_stub.vehicle")

FORCE_DISARM_MAGIC = 21196.0  # GCS_Common.cpp: magic_force_disarm_value


class Commands:
    """Mixin of Vehicle: commands, mode changes, message intervals and data streams."""

    def _ack(self, m: mavlink.MAVLink_message, command: int, result: int) -> None:
        if result != ACCEPTED:
            self.counters["commands_refused"] += 1
            log.info("sysid %d: command %d -> %s", self.sysid, command,
                     mavlink.enums["MAV_RESULT"][result].name)
        self.send(self.mav.command_ack_encode(command, result, 0, 0, m.get_srcSystem(),
                                              m.get_srcComponent()))

    def _on_command_long(self, m: mavlink.MAVLink_message) -> None:
        # GCS_Common.cpp try_command_long_as_command_int(): x/y scaled by 1e7, frame GLOBAL
        def scaled(v: float) -> float:
            return v * 1e7 if math.isfinite(v) else v
        c = Command(m.command, m.param1, m.param2, m.param3, m.param4, scaled(m.param5),
                    scaled(m.param6), m.param7, mavlink.MAV_FRAME_GLOBAL, False)
        self._ack(m, m.command, self._run_guarded(c, m))

    def _on_command_int(self, m: mavlink.MAVLink_message) -> None:
        c = Command(m.command, m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y),
                    m.z, m.frame, True)
        self._ack(m, m.command, self._run_guarded(c, m))

    def _run_guarded(self, c: Command, m: mavlink.MAVLink_message) -> int:
        """Every command gets an ACK, even one that trips a bug in its handler."""
        try:
            return self.run_command(c, m)
        except Exception:  # noqa: BLE001
            self.counters["handler_errors"] += 1
            log.exception("sysid %d: command %d failed", self.sysid, c.command)
            return FAILED

    def run_command(self, c: Command, m: mavlink.MAVLink_message) -> int:
        result = self.flavour.handle_command(self, c)
        if result is not None:
            return result
        cmd = c.command
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm_disarm(c)
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            return self._set_mode_common(c.param1, c.param2)
        if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ACCEPTED if self.set_mode("RTL") else FAILED
        if cmd == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            return ACCEPTED if self.set_mode("LOITER") else FAILED
        if cmd == mavlink.MAV_CMD_MISSION_START:
            return ACCEPTED if self.set_mode("AUTO") else FAILED
        if cmd == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            if not math.isfinite(c.param1):
                return DENIED
            return ACCEPTED if self.set_mission_current(int(c.param1)) else DENIED
        if cmd == mavlink.MAV_CMD_DO_LAND_START:
            # jump_to_landing_sequence: the DO_LAND_START item of the mission, else FAILED
            for item in self.waypoints.items:
                if item.command == mavlink.MAV_CMD_DO_LAND_START and self.set_mode("AUTO"):
                    self.set_mission_current(item.seq)
                    return ACCEPTED
            self.statustext(mavlink.MAV_SEVERITY_WARNING, "Unable to start landing sequence")
            return FAILED
        if cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            self._defer(streams.HOME_POSITION)
            return ACCEPTED
        if cmd == mavlink.MAV_CMD_DO_SET_HOME:
            return self._set_home(c)
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(c.param1, c.param2)
        if cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            return self._get_message_interval(c.param1)
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            if not math.isfinite(c.param1) or int(c.param1) not in streams.REQUESTABLE:
                return FAILED  # handle_command_request_message: no such ap_message
            self._defer(int(c.param1))
            return ACCEPTED
        if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            if c.param1 != 1.0:
                return ACCEPTED
            self._defer(streams.AUTOPILOT_VERSION)
            return ACCEPTED
        # GCS_MAVLINK::handle_command_int_packet default
        return UNSUPPORTED

    def _defer(self, msg_id: int) -> None:
        """Send after the ACK, as ArduPilot queues the requested message."""
        loop = self.world.loop
        if loop is None:
            self.send_message(msg_id)
        else:
            loop.call_soon(self.send_message, msg_id)

    def _arm_disarm(self, c: Command) -> int:
        # GCS_MAVLINK::handle_command_component_arm_disarm
        if c.param1 == 1.0:
            if self.armed:
                return ACCEPTED
            forced = c.param2 == FORCE_DISARM_MAGIC
            if self.mode in self.flavour.not_armable and not forced:
                # AP_Arming_Copter::mandatory_checks: the reason goes out as STATUSTEXT
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Arm: {self.mode} mode not armable")
                return FAILED
            self.armed = True
            self._enter_mode(self.mode)
            log.info("sysid %d: armed (%s)", self.sysid,
                     "on the ground" if self.landed else "in the air")
            return ACCEPTED
        if c.param1 == 0.0:
            if not self.armed:
                return ACCEPTED
            # in the air the disarm checks refuse unless forced; on the ground it is allowed
            if not self.landed and c.param2 != FORCE_DISARM_MAGIC:
                return FAILED
            self.armed = False
            self.taking_off = None
            log.info("sysid %d: disarmed%s", self.sysid, "" if self.landed else " (forced)")
            return ACCEPTED
        return UNSUPPORTED

    def _set_mode_common(self, base_mode: float, custom_mode: float) -> int:
        # GCS_MAVLINK::_set_mode_common: only custom modes
        if not (math.isfinite(base_mode) and math.isfinite(custom_mode)):
            return UNSUPPORTED
        if int(base_mode) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            number = int(custom_mode)
            for name, num in self.flavour.mode_numbers.items():
                if num == number:
                    return ACCEPTED if self.set_mode(name) else FAILED
            known = self.flavour.all_modes.get(number)
            log.info("sysid %d: mode %s (%d) %s", self.sysid, known or "?", number,
                     "not simulated" if known else "does not exist")
            return FAILED  # set_mode() false -> MAV_RESULT_FAILED
        return UNSUPPORTED

    def _on_set_mode(self, m: mavlink.MAVLink_message) -> None:
        # GCS_MAVLINK::handle_set_mode: a COMMAND_ACK with command = MAVLINK_MSG_ID_SET_MODE (11)
        result = self._set_mode_common(m.base_mode, m.custom_mode)
        self._ack(m, mavlink.MAVLINK_MSG_ID_SET_MODE, result)

    def _set_home(self, c: Command) -> int:
        if c.param1 == 1.0:
            self.home_ned = (self.state.north, self.state.east, self.state.down)
        else:
            lat, lon = c.x * 1e-7, c.y * 1e-7
            if not (math.isfinite(lat) and math.isfinite(lon) and math.isfinite(c.z)) or \
                    abs(lat) > 90 or abs(lon) > 180:
                return DENIED
            n, e = self.local_from_global(lat, lon)
            self.home_ned = (n, e, -(c.z - self.origin[2]))
        self._defer(streams.HOME_POSITION)
        return ACCEPTED

    # message intervals and stream groups (streams.py) -----------------------------------
    def default_interval(self, mid: int) -> float | None:
        """The interval a message gets from its stream group (or its fixed rate)."""
        if mid in streams.UNGROUPED:
            return 1.0 / streams.UNGROUPED[mid]
        return streams.interval_for_rate(self.stream_rates[streams.GROUP_OF_MESSAGE[mid]])

    def _set_interval(self, mid: int, interval: float | None) -> None:
        """GCS_MAVLINK::set_ap_message_interval: None removes the message (disabled)."""
        if interval is None:
            self.intervals.pop(mid, None)
            return
        self.intervals[mid] = interval
        # a faster rate starts at once, a slower one after one new interval
        self.next_due[mid] = min(self.next_due.get(mid, self.t), self.t + interval)
        self._earliest_due = min(self._earliest_due, self.next_due[mid])

    def initialise_intervals_for_stream(self, group: str) -> None:
        """GCS_Common.cpp initialise_message_intervals_for_stream: every message of the group
        gets the group's interval, whatever SET_MESSAGE_INTERVAL set before."""
        interval = streams.interval_for_rate(self.stream_rates[group])
        for mid in streams.GROUPS[group][1]:
            self._set_interval(mid, interval)

    def set_stream_rate(self, group: str, rate_hz: float) -> None:
        """SR0_<group> (streamRates[]): store the rate and re-initialise the group's intervals.

        ArduPilot applies a changed SRx_ parameter at the next REQUEST_DATA_STREAM or reboot;
        the stub applies it at once, which is what a user setting it expects to see."""
        self.stream_rates[group] = max(rate_hz, 0.0)
        self.initialise_intervals_for_stream(group)

    def _set_message_interval(self, msg_id: float, interval_us: float) -> int:
        # GCS_MAVLINK::handle_command_set_message_interval: -1 disable, 0 default, else us
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)):
            return DENIED
        mid = int(msg_id)
        if mid not in self.next_due and mid not in streams.GROUP_OF_MESSAGE:
            return FAILED  # no ap_message for this id
        if interval_us < 0:
            self._set_interval(mid, None)
        elif interval_us == 0:
            self._set_interval(mid, self.default_interval(mid))
        else:
            self._set_interval(mid, max(interval_us * 1e-6, 0.01))  # no faster than physics
        return ACCEPTED

    def _get_message_interval(self, msg_id: float) -> int:
        if not math.isfinite(msg_id) or not 0 <= msg_id < 1 << 24:
            return DENIED
        mid = int(msg_id)
        if mid not in streams.REQUESTABLE or mid == streams.AUTOPILOT_VERSION:
            interval = 0  # not available
        else:
            iv = self.intervals.get(mid)
            interval = -1 if iv is None else int(round(iv * 1e6))
        msg = self.mav.message_interval_encode(mid, interval)
        loop = self.world.loop
        if loop is None:
            self.send(msg)
        else:
            loop.call_soon(self.send, msg)
        return ACCEPTED

    def _on_request_data_stream(self, m: mavlink.MAVLink_message) -> None:
        # GCS_Param.cpp GCS_MAVLINK::handle_request_data_stream: start_stop 0 -> rate 0,
        # 1 -> req_message_rate, anything else ignored; ALL sets every group (but PARAMS)
        if m.start_stop == 0:
            rate = 0.0
        elif m.start_stop == 1:
            rate = float(m.req_message_rate)
        else:
            return
        if m.req_stream_id == mavlink.MAV_DATA_STREAM_ALL:
            groups = list(streams.GROUPS)
        elif m.req_stream_id in streams.GROUP_OF_STREAM:
            groups = [streams.GROUP_OF_STREAM[m.req_stream_id]]
        else:
            return  # a stream the stub has no messages in (RAW_SENSORS, RC_CHANNELS ...)
        for group in groups:
            self.set_stream_rate(group, rate)
