"""The mission item protocol, as ArduPilot speaks it: one protocol, one item store per type.

After ArduPilot libraries/GCS_MAVLink/MissionItemProtocol.cpp (the upload/download state
machine and its timeouts, shared by every type) and MissionItemProtocol_Waypoints.cpp /
_Fence.cpp / _Rally.cpp (what each type stores). Sans-I/O: the handlers take a decoded message
and the time, and return the messages to send; the vehicle owns the socket and the clock. Flying
the stored items is not here (see autopilot.py).

- Upload: MISSION_COUNT -> MISSION_REQUEST_INT seq 0 .. n-1 (one at a time, re-sent after 1 s
  without an answer) -> MISSION_ITEM_INT (or MISSION_ITEM) each -> MISSION_ACK. An item out of
  sequence gets MAV_MISSION_INVALID_SEQUENCE and the upload goes on; an upload from another
  client while one runs gets MAV_MISSION_DENIED; 8 s without an item cancels the upload
  (MAV_MISSION_OPERATION_CANCELLED, `upload_timeout_ms`). The stub keeps the old items until the
  upload completes (ArduPilot writes waypoints in place as they arrive, fences into a staging
  buffer); only a failed upload can tell the difference.
- Download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT -> MISSION_ITEM_INT
  (MISSION_REQUEST -> MISSION_ITEM); a seq beyond the end -> MISSION_COUNT again and
  MAV_MISSION_ERROR (`get_item`: "try to educate the GCS on the actual size").
- Waypoints: item 0 is home, always (AP_Mission: index 0 reads back the current home; an
  uploaded item 0 is accepted and not used); clearing leaves home, so an empty mission counts 1.
  Fence and rally items are stored and returned only.

The timeouts are between the stub and a real client, so they run on the wall clock the vehicle
passes in, not on simulation time (at 20x, 8 s of simulation time is 0.4 s for MAVProxy).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

from pymavlink.dialects.v20 import ardupilotmega as mavlink

MISSION = mavlink.MAV_MISSION_TYPE_MISSION
FENCE = mavlink.MAV_MISSION_TYPE_FENCE
RALLY = mavlink.MAV_MISSION_TYPE_RALLY
ALL = mavlink.MAV_MISSION_TYPE_ALL

ACCEPTED = mavlink.MAV_MISSION_ACCEPTED
ERROR = mavlink.MAV_MISSION_ERROR
DENIED = mavlink.MAV_MISSION_DENIED
NO_SPACE = mavlink.MAV_MISSION_NO_SPACE
INVALID_SEQUENCE = mavlink.MAV_MISSION_INVALID_SEQUENCE
CANCELLED = mavlink.MAV_MISSION_OPERATION_CANCELLED
UNSUPPORTED_FRAME = mavlink.MAV_MISSION_UNSUPPORTED_FRAME

UPLOAD_TIMEOUT = 8.0  # s wall, MissionItemProtocol upload_timeout_ms
REQUEST_RESEND = 1.0  # s wall, wp_recv_timeout_ms (1000 + stream slowdown)
MAX_ITEMS = 700  # AP_Mission num_commands_max on a board with 16 KiB of mission storage

# frames whose x / y are latitude / longitude (MISSION_ITEM carries degrees, _INT degE7)
GLOBAL_FRAMES = {
    mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
}
KNOWN_FRAMES = GLOBAL_FRAMES | {mavlink.MAV_FRAME_MISSION, mavlink.MAV_FRAME_LOCAL_NED}
PLAIN_FRAME = {
    mavlink.MAV_FRAME_GLOBAL_INT: mavlink.MAV_FRAME_GLOBAL,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
}


@dataclass(frozen=True)
class MissionItem:
    """One stored item, in MISSION_ITEM_INT form (x, y in degE7 for global frames)."""

    seq: int
    frame: int
    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    autocontinue: int = 1
    mission_type: int = MISSION

    @property
    def lat(self) -> float:
        return self.x * 1e-7

    @property
    def lon(self) -> float:
        return self.y * 1e-7

    @property
    def has_location(self) -> bool:
        return self.frame in GLOBAL_FRAMES and (self.x != 0 or self.y != 0)


def item_from_message(m: mavlink.MAVLink_message) -> MissionItem | int:
    """A MISSION_ITEM_INT or MISSION_ITEM as a MissionItem, or the MAV_MISSION_RESULT refusing it.

    AP_Mission::convert_MISSION_ITEM_to_MISSION_ITEM_INT scales a MISSION_ITEM's global x / y
    by 1e7; frames the mission library does not know are MAV_MISSION_UNSUPPORTED_FRAME.
    """
    if m.frame not in KNOWN_FRAMES:
        return UNSUPPORTED_FRAME
    params = (m.param1, m.param2, m.param3, m.param4, m.z)
    if m.get_type() == "MISSION_ITEM":
        if m.frame in GLOBAL_FRAMES:
            if not (math.isfinite(m.x) and math.isfinite(m.y)) or abs(m.x) > 90 \
                    or abs(m.y) > 180:
                return mavlink.MAV_MISSION_INVALID_PARAM5_X
            x, y = int(round(m.x * 1e7)), int(round(m.y * 1e7))
        else:
            if not (math.isfinite(m.x) and math.isfinite(m.y)) or abs(m.x) > 2e9 \
                    or abs(m.y) > 2e9:
                return mavlink.MAV_MISSION_INVALID_PARAM5_X
            x, y = int(m.x), int(m.y)
    else:
        x, y = int(m.x), int(m.y)
        if m.frame in GLOBAL_FRAMES and (abs(x) > 900_000_000 or abs(y) > 1_800_000_000):
            return mavlink.MAV_MISSION_INVALID_PARAM5_X
    # only a navigation command's location needs a finite altitude (MAVSDK sends NaN z for
    # DO_CHANGE_SPEED, which ArduPilot accepts: AP_Mission reads z for locations only)
    if m.command < mavlink.MAV_CMD_NAV_LAST and m.frame in GLOBAL_FRAMES \
            and not math.isfinite(m.z):
        return mavlink.MAV_MISSION_INVALID_PARAM7
    # AP_Mission keeps a Location (absolute / relative / terrain flags), and gives it back in
    # the plain frames: *_INT frames read back as MAV_FRAME_GLOBAL, _RELATIVE_ALT, _TERRAIN_ALT
    frame = PLAIN_FRAME.get(m.frame, m.frame)
    return MissionItem(m.seq, frame, m.command, *params[:4], x, y, float(m.z),
                       1 if m.autocontinue else 0, getattr(m, "mission_type", MISSION))


class ItemStore:
    """What one mission type keeps (MissionItemProtocol_Fence / _Rally: stored only)."""

    mission_type = MISSION
    max_items = MAX_ITEMS

    def __init__(self) -> None:
        self.items: list[MissionItem] = []

    def count(self) -> int:
        return len(self.items)

    def get(self, seq: int) -> MissionItem | None:
        return self.items[seq] if 0 <= seq < len(self.items) else None

    def store(self, items: list[MissionItem]) -> None:
        self.items = list(items)

    def clear(self) -> None:
        self.items = []


class FenceStore(ItemStore):
    mission_type = FENCE
    max_items = 84  # AC_PolyFence_loader on 16 KiB: a few polygons' worth


class RallyStore(ItemStore):
    mission_type = RALLY
    max_items = 10  # AP_Rally RALLY_TOTAL's usual upper range


HomeSource = Callable[[], tuple[float, float, float]]  # home (lat, lon, alt AMSL)


class WaypointStore(ItemStore):
    """The mission: item 0 is home (read back from the vehicle), then the uploaded items."""

    def __init__(self, home: HomeSource) -> None:
        super().__init__()
        self.home = home
        self.current = 0  # index of the nav item being flown (0: none yet)

    def count(self) -> int:
        return 1 + len(self.items)

    def get(self, seq: int) -> MissionItem | None:
        if seq == 0:
            lat, lon, alt = self.home()
            return MissionItem(0, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT,
                               0, 0, 0, 0, int(round(lat * 1e7)), int(round(lon * 1e7)), alt)
        return self.items[seq - 1] if 1 <= seq <= len(self.items) else None

    def store(self, items: list[MissionItem]) -> None:
        # an uploaded item 0 (the GCS's home) is accepted and not used, as AP_Mission does
        self.items = [replace(it, seq=i + 1) for i, it in enumerate(items[1:])]
        self.current = 0

    def clear(self) -> None:
        self.items = []
        self.current = 0


Reply = mavlink.MAVLink_message


class MissionProtocol:
    """Upload / download / clear of one store: MissionItemProtocol's state machine."""

    def __init__(self, store: ItemStore, mav: mavlink.MAVLink,
                 on_complete: Callable[[], None] | None = None) -> None:
        self.store = store
        self.mav = mav
        self.on_complete = on_complete  # called (no arguments) after an upload is stored
        self.receiving = False
        self._peer = (0, 0)  # (sysid, compid) of the uploading client
        self._expected = 0
        self._count = 0
        self._staged: list[MissionItem] = []
        self._last_receive = 0.0
        self._last_request = 0.0
        self.uploads = 0
        self.timeouts = 0

    @property
    def mission_type(self) -> int:
        return self.store.mission_type

    def _ack(self, sysid: int, compid: int, result: int) -> Reply:
        return self.mav.mission_ack_encode(sysid, compid, result, self.mission_type)

    def _request(self) -> Reply:
        return self.mav.mission_request_int_encode(*self._peer, self._expected,
                                                   self.mission_type)

    # upload --------------------------------------------------------------------------
    def handle_count(self, m: mavlink.MAVLink_message, now: float) -> list[Reply]:
        src = (m.get_srcSystem(), m.get_srcComponent())
        if self.receiving and src != self._peer:
            return [self._ack(*src, DENIED)]  # someone else is uploading
        if m.count > self.store.max_items + (1 if isinstance(self.store, WaypointStore) else 0):
            return [self._ack(*src, NO_SPACE)]
        self._peer, self._count, self._expected = src, m.count, 0
        self._staged = []
        if m.count == 0:
            self.receiving = False
            return self._complete()
        self.receiving = True
        self._last_receive = self._last_request = now
        return [self._request()]

    def handle_item(self, m: mavlink.MAVLink_message, now: float) -> list[Reply]:
        src = (m.get_srcSystem(), m.get_srcComponent())
        if not self.receiving:
            return [self._ack(*src, ERROR)]  # not expecting items
        if src != self._peer:
            return [self._ack(*src, DENIED)]
        if m.seq != self._expected:
            return [self._ack(*src, INVALID_SEQUENCE)]
        item = item_from_message(m)
        if isinstance(item, int):
            self.receiving = False
            self._staged = []
            return [self._ack(*src, item)]
        self._staged.append(replace(item, mission_type=self.mission_type))
        self._expected += 1
        self._last_receive = self._last_request = now
        if self._expected >= self._count:
            self.receiving = False
            return self._complete()
        return [self._request()]

    def _complete(self) -> list[Reply]:
        self.store.store(self._staged)
        self._staged = []
        self.uploads += 1
        if self.on_complete is not None:
            self.on_complete()
        return [self._ack(*self._peer, ACCEPTED)]

    def update(self, now: float) -> list[Reply]:
        """MissionItemProtocol::update: cancel a stalled upload, re-send a lost request."""
        if not self.receiving:
            return []
        if now - self._last_receive > UPLOAD_TIMEOUT:
            self.receiving = False
            self._staged = []
            self.timeouts += 1
            return [self._ack(*self._peer, CANCELLED)]
        if now - self._last_request > REQUEST_RESEND:
            self._last_request = now
            return [self._request()]
        return []

    # download ------------------------------------------------------------------------
    def handle_request_list(self, m: mavlink.MAVLink_message) -> list[Reply]:
        src = (m.get_srcSystem(), m.get_srcComponent())
        if self.receiving:
            return [self._ack(*src, DENIED)]
        return [self.mav.mission_count_encode(*src, self.store.count(), self.mission_type)]

    def handle_request(self, m: mavlink.MAVLink_message, current: int) -> list[Reply]:
        """MISSION_REQUEST_INT (or the float MISSION_REQUEST) for one item."""
        src = (m.get_srcSystem(), m.get_srcComponent())
        if self.receiving:
            return [self._ack(*src, DENIED)]
        item = self.store.get(m.seq)
        if item is None:
            return [self.mav.mission_count_encode(*src, self.store.count(), self.mission_type),
                    self._ack(*src, ERROR)]
        is_current = 1 if (self.mission_type == MISSION and m.seq == current) else 0
        if m.get_type() == "MISSION_REQUEST":
            x, y = (item.lat, item.lon) if item.frame in GLOBAL_FRAMES else (item.x, item.y)
            return [self.mav.mission_item_encode(
                *src, m.seq, item.frame, item.command, is_current, 1, item.param1, item.param2,
                item.param3, item.param4, x, y, item.z, self.mission_type)]
        return [self.mav.mission_item_int_encode(
            *src, m.seq, item.frame, item.command, is_current, 1, item.param1, item.param2,
            item.param3, item.param4, item.x, item.y, item.z, self.mission_type)]

    def handle_clear_all(self, m: mavlink.MAVLink_message) -> list[Reply]:
        src = (m.get_srcSystem(), m.get_srcComponent())
        if self.receiving:
            return [self._ack(*src, ERROR)]
        self.store.clear()
        if self.on_complete is not None:
            self.on_complete()
        return [self._ack(*src, ACCEPTED)]
