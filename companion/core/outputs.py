"""What each output profile sends for a Setpoint: pure, shared by the service and replay;
and how console status reaches a terminal or a log (StatusWriter, progress_enabled).

`velocity`: one SET_POSITION_TARGET_LOCAL_NED velocity setpoint per tick (ArduCopter GUIDED,
PX4 offboard): ArduCopter drops a velocity target after 3 s (GUID_TIMEOUT), PX4 leaves
offboard after COM_OF_LOSS_T = 1 s, so it is streamed at rate_hz.

`arduplane`: ArduPlane ignores velocity in SET_POSITION_TARGET_* in GUIDED; it takes
COMMAND_INT MAV_CMD_GUIDED_CHANGE_HEADING / _SPEED / _ALTITUDE (GCS_MAVLink_Plane.cpp,
handle_command_int_guided_slew_commands). Heading and speed are sent when they move by a step
(COURSE_STEP_DEG, SPEED_STEP), and a smaller change is held at most MAX_HOLD_S. Without that
bound a change below the step was held until the 1 s refresh: on the exponential's tail the
law's corrections are thousandths of a degree and mm/s a tick, so the aircraft flew a command
that was always a little behind, millimetres off its path, and there a millimetre is a tenth
of a second of arrival (the ArduPlane faces of the formation demo arrived +0.1 to +0.27 % late
over MAVLink, issue 11). Measured offline (`simulate --model kinematic` on
configs/formation/v4.toml with this filter between the core and the airframe): 0.01 deg /
5 mm/s held until the refresh (the former profile) -0.066 % at 0.52 commands a tick; these
steps, held at most 0.25 s, -0.008 % at 0.55 (0.01 deg / 5 mm/s held 0.25 s: -0.008 % at
0.71; every float32 change: +0.0003 % at 2.00, and as many ACKs come back, which on a loaded
host made the 20x flights lose the leader's telemetry). ArduPlane drops a repeat of the value it is
already flying (`is_equal` against guided_state.target_heading / target_airspeed_cm), so the
refresh every REFRESH_S, which repairs a lost datagram, costs it nothing. The altitude keeps
its 0.5 m step (it is not part of the arrival test).

A heading command carries its lateral acceleration limit (param3): ArduPlane banks at most
atan(param3 / g) to reach it (ArduPlane/mode_guided.cpp ModeGuided::update: bank_limit from
guided_state.target_heading_accel_limit, itself MAX(param3, 0.05) in GCS_MAVLink_Plane.cpp).
A 0 there is not "no limit": it is 0.05 m/s^2, a bank of 0.3 deg, and the aircraft hardly
turns. The limit sent is V_a^2 / R_min, the acceleration of a turn of the follower's own
minimum radius at the commanded airspeed (the radius the plan respects, [18]).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

from companion.core.engagement import Setpoint
from companion.link._mav import mavlink2
from companion.link.commands import TYPE_MASK_VELOCITY

REFRESH_S = 1.0  # telemetry seconds
COURSE_STEP_DEG = 0.05  # sent at once: a turn's every tick
SPEED_STEP = 0.02  # m/s, sent at once
MAX_HOLD_S = 0.25  # telemetry seconds a change smaller than the step may wait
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
        self.course_at = -math.inf  # when each was last sent
        self.airspeed_at = -math.inf

    def update(self, sp: Setpoint) -> list[PlaneCommand]:
        out: list[PlaneCommand] = []
        refresh = sp.time - self.sent_at >= REFRESH_S
        turn = abs((sp.course_deg - self.course + 180.0) % 360.0 - 180.0)  # NaN at first
        overdue = sp.time - self.course_at >= MAX_HOLD_S - 1e-6  # (ticks are floats)
        if refresh or not turn < COURSE_STEP_DEG or (overdue and turn > 0.0):
            accel = (sp.airspeed**2 / self.min_turn_radius if self.min_turn_radius else 0.0)
            out.append(PlaneCommand("heading", sp.course_deg, sp.time, accel))
            self.course, self.course_at = sp.course_deg, sp.time
        change = abs(sp.airspeed - self.airspeed)
        overdue = sp.time - self.airspeed_at >= MAX_HOLD_S - 1e-6
        if refresh or not change < SPEED_STEP or (overdue and change > 0.0):
            out.append(PlaneCommand("speed", sp.airspeed, sp.time))
            self.airspeed, self.airspeed_at = sp.airspeed, sp.time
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


# ------------------------------------------------- velocity setpoints, packed with less work

_SPT = mavlink2.MAVLink_set_position_target_local_ned_message
_SPT_HEADER = struct.Struct("<BBBBBBBHB")  # MAVLink 2: magic, len, flags x2, seq, ids, msgid
_SPT_CRC_EXTRA = bytes((_SPT.crc_extra,))
_finite = math.isfinite


class VelocitySetpoint(_SPT):
    """SET_POSITION_TARGET_LOCAL_NED with velocities only: link/commands.velocity_ned's message
    (the same fields, so the same datagram to the byte), made and packed with less work, as a
    formation sends one per follower fix, each in the burst of the others' fixes.

    `make` fills the fields without the generated __init__; `pack` is pymavlink's
    (`MAVLink_message._pack`: MAVLink 2, trailing zero bytes of the payload cut, X.25 CRC with
    CRC_EXTRA) in one struct call a part, without the header object's round trip. A signed or
    MAVLink 1 link goes through pymavlink's own pack (tests/service/test_velocity_setpoint.py
    compares the two)."""

    @classmethod
    def make(cls, target_system: int, target_component: int, vn: float, ve: float, vd: float,
             time_boot_ms: int) -> VelocitySetpoint:
        if not (_finite(vn) and _finite(ve) and _finite(vd)):
            for name, v in (("vn", vn), ("ve", ve), ("vd", vd)):
                if not _finite(v):
                    raise ValueError(f"{name} must be finite, got {v}")
        m = cls.__new__(cls)
        d = m.__dict__
        d.update(_BLANK)
        d["time_boot_ms"] = time_boot_ms & 0xFFFFFFFF
        d["target_system"] = target_system
        d["target_component"] = target_component
        d["vx"], d["vy"], d["vz"] = float(vn), float(ve), float(vd)
        return m

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        if force_mavlink1 or mav.signing.sign_outgoing:
            return super().pack(mav, force_mavlink1=force_mavlink1)
        payload = self.unpacker.pack(
            self.time_boot_ms, self.x, self.y, self.z, self.vx, self.vy, self.vz, self.afx,
            self.afy, self.afz, self.yaw, self.yaw_rate, self.type_mask, self.target_system,
            self.target_component, self.coordinate_frame,
        )
        plen = len(payload)
        while plen > 1 and payload[plen - 1] == 0:
            plen -= 1
        if plen != len(payload):
            payload = payload[:plen]
        seq, src, comp = mav.seq, mav.srcSystem, mav.srcComponent
        head = _SPT_HEADER.pack(253, plen, 0, 0, seq, src, comp, _SPT.id & 0xFFFF, _SPT.id >> 16)
        body = head + payload
        crc = mavlink2.x25crc(body[1:] + _SPT_CRC_EXTRA).crc
        buf = body + crc.to_bytes(2, "little")
        d = self.__dict__
        d["_header"] = mavlink2.MAVLink_header(_SPT.id, 0, 0, plen, seq, src, comp)
        d["_payload"] = payload
        d["_crc"] = crc
        d["_msgbuf"] = bytearray(buf)
        return buf


def _blank() -> dict:
    m = _SPT(0, 0, 0, mavlink2.MAV_FRAME_LOCAL_NED, TYPE_MASK_VELOCITY,
             0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # fmt: skip
    return dict(m.__dict__)  # (pack replaces the header, as pymavlink's own does)


_BLANK = _blank()

