"""What each output profile sends for a Setpoint: pure, shared by the service and replay;
and how console status reaches a terminal or a log (StatusWriter, progress_enabled).

`velocity`: one SET_POSITION_TARGET_LOCAL_NED velocity setpoint per tick (ArduCopter GUIDED,
PX4 offboard): ArduCopter drops a velocity target after 3 s (GUID_TIMEOUT), PX4 leaves
offboard after COM_OF_LOSS_T = 1 s, so it is streamed at rate_hz.

`arduplane`: ArduPlane ignores velocity in SET_POSITION_TARGET_* in GUIDED; it takes
COMMAND_INT MAV_CMD_GUIDED_CHANGE_HEADING / _SPEED / _ALTITUDE (GCS_MAVLink_Plane.cpp,
handle_command_int_guided_slew_commands). Heading and speed are sent at every tick whose value
moved by COURSE_STEP_DEG / SPEED_STEP since the last one sent, steps far below what the law's
corrections on the exponential's tail are. A coarser step is a held command: with 0.01 deg and
5 mm/s (the former steps) the ArduPlane faces of the formation demo flew millimetres off
their path, and on that tail a millimetre is a tenth of a second (+0.1 to +0.27 % late over
MAVLink, issue 11; -0.07 % in the offline kinematic loop). Measured offline
(`simulate --model kinematic` with this filter on configs/formation/v4.toml): 0.01 deg / 5 mm/s
-0.066 %, 0.52 commands per tick; these steps -0.007 %, 1.30; every float32 change +0.0003 %,
2.00. ArduPlane drops a repeat of the value it is already flying (`is_equal` against
guided_state.target_heading / target_airspeed_cm), so the refresh every REFRESH_S, which
repairs a lost datagram, costs it nothing. The altitude keeps a 0.5 m step (it is not part of
the arrival test).

A heading command carries its lateral acceleration limit (param3): ArduPlane banks at most
atan(param3 / g) to reach it (ArduPlane/mode_guided.cpp ModeGuided::update: bank_limit from
guided_state.target_heading_accel_limit, itself MAX(param3, 0.05) in GCS_MAVLink_Plane.cpp).
A 0 there is not "no limit": it is 0.05 m/s^2, a bank of 0.3 deg, and the aircraft hardly
turns. The limit sent is V_a^2 / R_min, the acceleration of a turn of the follower's own
minimum radius at the commanded airspeed (the radius the plan respects, [18]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from .engagement import Setpoint

REFRESH_S = 1.0  # telemetry seconds
COURSE_STEP_DEG = 1e-4  # 1e-4 deg at 12 m/s is 0.02 mm/s of cross-track drift
SPEED_STEP = 5e-5  # m/s; [19] turns it into a few hundredths of a mm along the track
ALTITUDE_STEP = 0.5  # m


@dataclass(frozen=True)
class PlaneCommand:
    kind: str  # "heading" (course over ground, deg), "speed" (airspeed, m/s), "altitude" (m)
    value: float
    time: float
    lateral_accel: float = 0.0  # heading only: param3, m/s^2 (0: ArduPlane's 0.05 floor)


class PlaneCommands:
    """Turns the per-tick Setpoints into ArduPlane GUIDED commands, on change and refreshed.
    `min_turn_radius` (m) sets the heading commands' lateral acceleration limit."""

    def __init__(self, min_turn_radius: float | None = None) -> None:
        self.min_turn_radius = min_turn_radius
        self.course = math.nan
        self.airspeed = math.nan
        self.altitude = math.nan
        self.sent_at = -math.inf

    def update(self, sp: Setpoint) -> list[PlaneCommand]:
        out: list[PlaneCommand] = []
        refresh = sp.time - self.sent_at >= REFRESH_S
        turn = abs((sp.course_deg - self.course + 180.0) % 360.0 - 180.0)
        if refresh or not turn < COURSE_STEP_DEG:  # (NaN at first: sent)
            accel = (sp.airspeed**2 / self.min_turn_radius if self.min_turn_radius else 0.0)
            out.append(PlaneCommand("heading", sp.course_deg, sp.time, accel))
            self.course = sp.course_deg
        if refresh or not abs(sp.airspeed - self.airspeed) < SPEED_STEP:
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
