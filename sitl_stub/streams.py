"""Which telemetry the vehicle streams, in ArduPilot's stream groups, at what default rate.

ArduPilot keeps one rate per stream group (the SRx_ parameters, `GCS_MAVLINK::streamRates`,
in Hz) and one interval per message. At start, and whenever a REQUEST_DATA_STREAM names a
group, every message of the group gets the group's interval again
(GCS_Param.cpp `GCS_MAVLINK::handle_request_data_stream` ->
GCS_Common.cpp `initialise_message_intervals_for_stream`, which calls
`set_ap_message_interval` for each entry of the group; `get_interval_for_stream` is 1000/rate
ms, 0 Hz disables). SET_MESSAGE_INTERVAL changes one message only, so the next
REQUEST_DATA_STREAM for its group undoes it: MAVProxy sends REQUEST_DATA_STREAM(ALL, 4 Hz)
every 15 s, which is why a companion behind MAVProxy must re-assert its intervals.

Groups after the ArduCopter/ArduPlane GCS_MAVLink_*.cpp STREAM_*_msgs tables, only the messages
the stub produces. HEARTBEAT is outside every group (always 1 Hz,
`initialise_message_intervals_from_streamrates`); HOME_POSITION too (the stub sends it at 1 Hz).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
SYS_STATUS = mavlink.MAVLINK_MSG_ID_SYS_STATUS
GPS_RAW_INT = mavlink.MAVLINK_MSG_ID_GPS_RAW_INT
GLOBAL_POSITION_INT = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
VFR_HUD = mavlink.MAVLINK_MSG_ID_VFR_HUD
HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION
EXTENDED_SYS_STATE = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
WIND = mavlink.MAVLINK_MSG_ID_WIND
SYSTEM_TIME = mavlink.MAVLINK_MSG_ID_SYSTEM_TIME
AUTOPILOT_VERSION = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
MISSION_CURRENT = mavlink.MAVLINK_MSG_ID_MISSION_CURRENT

POSITION_MESSAGES = (GLOBAL_POSITION_INT, LOCAL_POSITION_NED)

# SRx_ suffix -> (MAV_DATA_STREAM id, the group's messages)
GROUPS: dict[str, tuple[int, tuple[int, ...]]] = {
    # MISSION_CURRENT is MSG_CURRENT_WAYPOINT of STREAM_EXTENDED_STATUS
    "EXT_STAT": (mavlink.MAV_DATA_STREAM_EXTENDED_STATUS, (SYS_STATUS, GPS_RAW_INT,
                                                           MISSION_CURRENT)),
    "POSITION": (mavlink.MAV_DATA_STREAM_POSITION, (GLOBAL_POSITION_INT, LOCAL_POSITION_NED)),
    "EXTRA1": (mavlink.MAV_DATA_STREAM_EXTRA1, (ATTITUDE,)),
    "EXTRA2": (mavlink.MAV_DATA_STREAM_EXTRA2, (VFR_HUD,)),
    "EXTRA3": (mavlink.MAV_DATA_STREAM_EXTRA3, (SYSTEM_TIME, WIND, EXTENDED_SYS_STATE)),
}
GROUP_OF_STREAM = {stream: name for name, (stream, _) in GROUPS.items()}
GROUP_OF_MESSAGE = {m: name for name, (_, msgs) in GROUPS.items() for m in msgs}
# outside every group, at a fixed rate (Hz)
UNGROUPED: dict[int, float] = {HEARTBEAT: 1.0, HOME_POSITION: 1.0}


def default_group_rates(position_rate_hz: float) -> dict[str, float]:
    """The stub's SR0_ defaults (Hz of simulation time); positions at the configured rate.

    ArduPilot's own defaults differ per vehicle and port (many are 0 until a GCS asks); the
    stub streams what a ground station and the companion need without being asked.
    """
    return {"EXT_STAT": 2.0, "POSITION": position_rate_hz, "EXTRA1": 10.0, "EXTRA2": 4.0,
            "EXTRA3": 1.0}


def interval_for_rate(rate_hz: float) -> float | None:
    """get_interval_for_stream: 1/rate s, capped at 60 s; 0 Hz (or less) disables (None)."""
    if rate_hz <= 0:
        return None
    return min(1.0 / rate_hz, 60.0)


def streamed_messages() -> tuple[int, ...]:
    return tuple(UNGROUPED) + tuple(GROUP_OF_MESSAGE)


# what MAV_CMD_REQUEST_MESSAGE can produce (anything streamed, plus these)
REQUESTABLE = set(streamed_messages()) | {AUTOPILOT_VERSION}
