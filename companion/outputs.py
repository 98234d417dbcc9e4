"""What each output profile sends for a Setpoint: pure, shared by the service and replay.

`velocity`: one SET_POSITION_TARGET_LOCAL_NED velocity setpoint per tick (ArduCopter GUIDED,
PX4 offboard): ArduCopter drops a velocity target after 3 s (GUID_TIMEOUT), PX4 leaves
offboard after COM_OF_LOSS_T = 1 s, so it is streamed at rate_hz.

`arduplane`: ArduPlane ignores velocity in SET_POSITION_TARGET_* in GUIDED; it takes
COMMAND_INT MAV_CMD_GUIDED_CHANGE_HEADING / _SPEED / _ALTITUDE (GCS_MAVLink_Plane.cpp,
handle_command_int_guided_slew_commands). Each is sent when its value moves by more than a
step, and refreshed every second so a lost datagram is repaired quickly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .engagement import Setpoint

REFRESH_S = 1.0  # telemetry seconds
COURSE_STEP_DEG = 0.01  # 0.01 deg at 12 m/s is 2 mm/s of cross-track drift
SPEED_STEP = 0.005  # m/s: [19] turns 0.01 m/s into ~1 cm of along-track error
ALTITUDE_STEP = 0.5  # m


@dataclass(frozen=True)
class PlaneCommand:
    kind: str  # "heading" (course over ground, deg), "speed" (airspeed, m/s), "altitude" (m)
    value: float
    time: float


class PlaneCommands:
    """Turns the per-tick Setpoints into ArduPlane GUIDED commands, on change and refreshed."""

    def __init__(self) -> None:
        self.course = math.nan
        self.airspeed = math.nan
        self.altitude = math.nan
        self.sent_at = -math.inf

    def update(self, sp: Setpoint) -> list[PlaneCommand]:
        out: list[PlaneCommand] = []
        refresh = sp.time - self.sent_at >= REFRESH_S
        turn = abs((sp.course_deg - self.course + 180.0) % 360.0 - 180.0)
        if refresh or math.isnan(self.course) or turn >= COURSE_STEP_DEG:
            out.append(PlaneCommand("heading", sp.course_deg, sp.time))
            self.course = sp.course_deg
        if refresh or math.isnan(self.airspeed) or abs(sp.airspeed - self.airspeed) >= SPEED_STEP:
            out.append(PlaneCommand("speed", sp.airspeed, sp.time))
            self.airspeed = sp.airspeed
        if (
            refresh
            or math.isnan(self.altitude)
            or abs(sp.altitude - self.altitude) >= ALTITUDE_STEP
        ):
            out.append(PlaneCommand("altitude", sp.altitude, sp.time))
            self.altitude = sp.altitude
        if refresh:
            self.sent_at = sp.time
        return out
