"""What each output profile sends for a Setpoint: pure, shared by the service and replay;
and how console status reaches a terminal or a log (StatusWriter, progress_enabled).

`velocity`: one SET_POSITION_TARGET_LOCAL_NED velocity setpoint per tick (ArduCopter GUIDED,
PX4 offboard): ArduCopter drops a velocity target after 3 s (GUID_TIMEOUT), PX4 leaves
offboard after COM_OF_LOSS_T = 1 s, so it is streamed at rate_hz.

`arduplane`: ArduPlane ignores velocity in SET_POSITION_TARGET_* in GUIDED; it takes
COMMAND_INT MAV_CMD_GUIDED_CHANGE_HEADING / _SPEED / _ALTITUDE (GCS_MAVLink_Plane.cpp,
handle_command_int_guided_slew_commands). Heading and speed are sent at every tick whose value
differs from the last one sent as the float32 the field carries: like the velocity profile's
stream, at the guidance rate. A deadband here is a held command: the re-anchored law's
corrections on the exponential's tail are a few thousandths of a degree and mm/s per tick,
and holding them back until they add up to a step (formerly 0.01 deg and 5 mm/s) left the
ArduPlane faces of the formation demo millimetres off their path, which on that tail is
+0.1 to +0.27 % of arrival time (issue 11). ArduPlane itself drops a repeat of the value it is
already flying (`is_equal` against guided_state.target_heading / target_airspeed_cm), so an
unchanged value is not re-sent, except by the refresh every second that repairs a lost
datagram. The altitude keeps a 0.5 m step (it does not enter the arrival test).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

from .engagement import Setpoint

REFRESH_S = 1.0  # telemetry seconds
ALTITUDE_STEP = 0.5  # m


def as_float32(value: float) -> float:
    """The value as a MAVLink float field carries it (COMMAND_INT param2 is a float32)."""
    return struct.unpack("<f", struct.pack("<f", value))[0]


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
        # Compared as sent (float32, the heading in [0, 360) as commands.py wraps it): a value
        # the vehicle could not tell from the last one is not a new command.
        course = as_float32(sp.course_deg % 360.0)
        if course >= 360.0:  # 360 - 1e-12 is 360.0 as a float32: north, sent as 0
            course = 0.0
        if refresh or course != self.course:
            out.append(PlaneCommand("heading", sp.course_deg, sp.time))
            self.course = course
        airspeed = as_float32(sp.airspeed)
        if refresh or airspeed != self.airspeed:
            out.append(PlaneCommand("speed", sp.airspeed, sp.time))
            self.airspeed = airspeed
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


# ------------------------------------------------------------------------ console status


def _isatty(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False


class StatusWriter:
    """The one-line console status: redrawn in place ("\\r\\x1b[K", no newline) on a
    terminal, at most every period_s; on anything else (a log file, a pipe, CI) plain lines
    without control bytes, at most one every plain_period_s so that a log stays readable.
    Notices are whole lines on both. Time comes from the caller (`now`, any monotonic
    seconds): the writer keeps no clock of its own.

        w = StatusWriter(sys.stderr)
        if w.due(now):
            w.update(line, now)
        w.notice("arrived")       # a line of its own; the status is redrawn by the next update
        w.close()                 # ends a status line left on the terminal with a newline
    """

    def __init__(self, stream: Any, period_s: float = 0.5, plain_period_s: float = 5.0) -> None:
        self.stream = stream
        self.tty = _isatty(stream)
        self.period_s = period_s if self.tty else plain_period_s
        self._last = -math.inf
        self._drawn = False  # a status line is on the terminal, without its newline

    def due(self, now: float) -> bool:
        return now - self._last >= self.period_s

    def update(self, line: str, now: float) -> None:
        self._last = now
        if self.tty:
            self._write("\r\x1b[K" + line)
            self._drawn = True
        else:
            self._write(line + "\n")

    def notice(self, text: str) -> None:
        self._write(("\r\x1b[K" if self.tty else "") + text + "\n")
        self._drawn = False

    def close(self) -> None:
        if self._drawn:
            self._write("\n")
            self._drawn = False

    def _write(self, text: str) -> None:
        self.stream.write(text)
        self.stream.flush()


def progress_enabled(stream: Any, quiet: bool) -> bool:
    """Progress bars (tqdm) only on a terminal: on a pipe or a log they are control bytes."""
    return not quiet and _isatty(stream)
