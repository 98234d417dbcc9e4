"""Mixin of Vehicle: the MISSION_* messages routed to the protocol of their mission type.

GCS_MAVLINK::handle_common_mission_message (GCS_Common.cpp) picks the MissionItemProtocol of
the message's mission_type; MISSION_SET_CURRENT / MAV_CMD_DO_SET_MISSION_CURRENT move the
mission's current item (AP_Mission::set_current_cmd) and answer with MISSION_CURRENT.
"""

from __future__ import annotations

import logging

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl_stub import mission as mp

log = logging.getLogger("sitl_stub.vehicle")


class MissionFace:
    """Mixin of Vehicle (needs self.mav, self.send, self.world, self.sysid, self.runner)."""

    def init_missions(self) -> None:
        self.waypoints = mp.WaypointStore(self.home_geodetic)
        self.missions = {
            mp.MISSION: mp.MissionProtocol(self.waypoints, self.mav, self._mission_changed),
            mp.FENCE: mp.MissionProtocol(mp.FenceStore(), self.mav),
            mp.RALLY: mp.MissionProtocol(mp.RallyStore(), self.mav),
        }
        self._mission_handlers = {
            mavlink.MAVLINK_MSG_ID_MISSION_COUNT: self._on_mission_count,
            mavlink.MAVLINK_MSG_ID_MISSION_ITEM_INT: self._on_mission_item,
            mavlink.MAVLINK_MSG_ID_MISSION_ITEM: self._on_mission_item,
            mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_mission_request_list,
            mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_INT: self._on_mission_request,
            mavlink.MAVLINK_MSG_ID_MISSION_REQUEST: self._on_mission_request,
            mavlink.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self._on_mission_clear_all,
            mavlink.MAVLINK_MSG_ID_MISSION_SET_CURRENT: self._on_mission_set_current,
            mavlink.MAVLINK_MSG_ID_MISSION_ACK: lambda m: None,  # end of a download
        }

    def _protocol(self, m: mavlink.MAVLink_message) -> mp.MissionProtocol | None:
        proto = self.missions.get(getattr(m, "mission_type", mp.MISSION))
        if proto is None:
            self.counters["unknown_mission_type"] += 1
        return proto

    def _send_all(self, replies: list[mavlink.MAVLink_message]) -> None:
        for r in replies:
            self.send(r)

    def missions_update(self) -> None:
        """Protocol timeouts, on the wall clock (see mission.py)."""
        for proto in self.missions.values():
            if proto.receiving:
                self._send_all(proto.update(self.world.wall_time()))

    def _on_mission_count(self, m: mavlink.MAVLink_message) -> None:
        if (proto := self._protocol(m)) is not None:
            self._send_all(proto.handle_count(m, self.world.wall_time()))

    def _on_mission_item(self, m: mavlink.MAVLink_message) -> None:
        if (proto := self._protocol(m)) is not None:
            self._send_all(proto.handle_item(m, self.world.wall_time()))

    def _on_mission_request_list(self, m: mavlink.MAVLink_message) -> None:
        if (proto := self._protocol(m)) is not None:
            self._send_all(proto.handle_request_list(m))

    def _on_mission_request(self, m: mavlink.MAVLink_message) -> None:
        if (proto := self._protocol(m)) is not None:
            self._send_all(proto.handle_request(m, self.waypoints.current))

    def _on_mission_clear_all(self, m: mavlink.MAVLink_message) -> None:
        if getattr(m, "mission_type", mp.MISSION) == mp.ALL:
            if any(p.receiving for p in self.missions.values()):
                result = mp.ERROR
            else:
                for p in self.missions.values():
                    p.store.clear()
                self._mission_changed()
                result = mp.ACCEPTED
            self.send(self.mav.mission_ack_encode(m.get_srcSystem(), m.get_srcComponent(),
                                                  result, mp.ALL))
            return
        if (proto := self._protocol(m)) is not None:
            self._send_all(proto.handle_clear_all(m))

    def _on_mission_set_current(self, m: mavlink.MAVLink_message) -> None:
        # GCS_MAVLINK::handle_mission_set_current: no ACK; MISSION_CURRENT tells the result
        self.set_mission_current(m.seq)
        self.send(self.mission_current_message())

    def set_mission_current(self, seq: int) -> bool:
        """AP_Mission::set_current_cmd: a stored item (1 .. n-1) becomes current."""
        if not 1 <= seq < self.waypoints.count():
            return False
        self.runner.jump_to(self, seq)
        return True

    def _mission_changed(self) -> None:
        """A new mission (or none): AUTO restarts it from its first item."""
        log.info("sysid %d: mission now has %d items (home + %d)", self.sysid,
                 self.waypoints.count(), self.waypoints.count() - 1)
        self.runner.reset(self)

    def mission_current_message(self) -> mavlink.MAVLink_message:
        # MISSION_CURRENT: seq, total (items without home, as ArduPilot 4.4+ reports
        # num_commands() - 1), mission_state, mission_mode (1 while AUTO runs it)
        total = self.waypoints.count() - 1
        if total <= 0:
            state = mavlink.MISSION_STATE_NO_MISSION
        elif self.runner.finished:
            state = mavlink.MISSION_STATE_COMPLETE
        elif self.mode == "AUTO" and self.waypoints.current > 0:
            state = mavlink.MISSION_STATE_ACTIVE
        else:
            state = mavlink.MISSION_STATE_NOT_STARTED
        mission_mode = 1 if self.mode == "AUTO" and total > 0 else 0
        return self.mav.mission_current_encode(self.waypoints.current, total, state,
                                               mission_mode)
