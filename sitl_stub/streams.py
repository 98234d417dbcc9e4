"""Which telemetry the vehicle streams, at what default rate, and ArduPilot's stream groups."""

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

POSITION_MESSAGES = (GLOBAL_POSITION_INT, LOCAL_POSITION_NED)


def default_rates(position_rate_hz: float) -> dict[int, float]:
    """Hz of simulation time; position messages at the configured rate."""
    return {
        HEARTBEAT: 1.0,
        SYS_STATUS: 1.0,
        GPS_RAW_INT: 5.0,
        GLOBAL_POSITION_INT: position_rate_hz,
        LOCAL_POSITION_NED: position_rate_hz,
        ATTITUDE: 10.0,
        VFR_HUD: 4.0,
        HOME_POSITION: 1.0,
        EXTENDED_SYS_STATE: 1.0,
        WIND: 1.0,
        SYSTEM_TIME: 1.0,
    }


# REQUEST_DATA_STREAM groups, after ArduCopter/ArduPlane GCS_MAVLink_*.cpp STREAM_* tables
# (only the messages the stub produces)
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (SYS_STATUS, GPS_RAW_INT),
    mavlink.MAV_DATA_STREAM_POSITION: (GLOBAL_POSITION_INT, LOCAL_POSITION_NED),
    mavlink.MAV_DATA_STREAM_EXTRA1: (ATTITUDE,),
    mavlink.MAV_DATA_STREAM_EXTRA2: (VFR_HUD,),
    mavlink.MAV_DATA_STREAM_EXTRA3: (SYSTEM_TIME, WIND, EXTENDED_SYS_STATE),
}
DATA_STREAMS[mavlink.MAV_DATA_STREAM_ALL] = tuple(
    m for group in DATA_STREAMS.values() for m in group
)

# what MAV_CMD_REQUEST_MESSAGE can produce (anything streamed, plus these)
REQUESTABLE = set(default_rates(1.0)) | {AUTOPILOT_VERSION}
