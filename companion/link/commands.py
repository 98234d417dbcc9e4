"""Setpoint and command encoders, and an ACK-tracking command sender.

Encoders are pure: they return pymavlink message objects (MAVLink 2 dialect) that
``Link.send`` packs with the companion's sysid/compid.  Field choices were checked
against the ArduPilot sources named in each function.
"""

from __future__ import annotations

import asyncio
import copy
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from companion.link._mav import MAVLinkMessage, mavlink2, mavutil
from companion.link.telemetry import CommandAck

__all__ = [
    "CommandFailed",
    "CommandSender",
    "CommandTimeout",
    "DEFAULT_ACK_TIMEOUT_S",
    "DEFAULT_RETRIES",
    "TYPE_MASK_VELOCITY",
    "TYPE_MASK_VELOCITY_YAW",
    "do_set_mode",
    "guided_change_altitude",
    "guided_change_heading",
    "guided_change_speed",
    "mode_number",
    "set_message_interval",
    "statustext",
    "velocity_ned",
]

_M = mavlink2
# POSITION_TARGET_TYPEMASK bits (common.xml); a set bit means "ignore".
_IGNORE_POS = (
    _M.POSITION_TARGET_TYPEMASK_X_IGNORE
    | _M.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | (_M.POSITION_TARGET_TYPEMASK_Z_IGNORE)
)
_IGNORE_ACC = (
    _M.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | _M.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | _M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)
#: Velocity + yaw, exactly what MAVSDK ``OffboardImpl::set_velocity_ned`` sends
#: (IGNORE_X|Y|Z|AX|AY|AZ|YAW_RATE = 0x09C7 = 2503).
TYPE_MASK_VELOCITY_YAW = _IGNORE_POS | _IGNORE_ACC | _M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
#: Velocity only (also ignore yaw) = 0x0DC7 = 3527.  ArduCopter
#: ``handle_message_set_position_target_local_ned`` (GCS_MAVLink_Copter.cpp) maps
#: "pos_ignore && !vel_ignore" to ``mode_guided.set_velaccel``; with ACC ignored the
#: accel vector is zero, and with YAW/YAW_RATE ignored it keeps its auto-yaw behaviour.
#: FORCE_SET must stay clear (Copter rejects force_set with accel not ignored).
TYPE_MASK_VELOCITY = TYPE_MASK_VELOCITY_YAW | _M.POSITION_TARGET_TYPEMASK_YAW_IGNORE


def velocity_ned(
    target_system: int,
    target_component: int,
    vn: float,
    ve: float,
    vd: float,
    *,
    yaw_rad: float | None = None,
    time_boot_ms: int = 0,
) -> MAVLinkMessage:
    """SET_POSITION_TARGET_LOCAL_NED velocity setpoint in MAV_FRAME_LOCAL_NED (m/s).

    ArduCopter stops if no new velocity setpoint arrives for 3 s (mode_guided.cpp
    GUIDED velocity timeout), so stream this at >= 1 Hz (we intend 5-10 Hz).
    """
    for name, v in (("vn", vn), ("ve", ve), ("vd", vd)):
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v}")
    if yaw_rad is not None and not math.isfinite(yaw_rad):
        raise ValueError(f"yaw_rad must be finite, got {yaw_rad}")
    mask = TYPE_MASK_VELOCITY if yaw_rad is None else TYPE_MASK_VELOCITY_YAW
    return _M.MAVLink_set_position_target_local_ned_message(
        time_boot_ms & 0xFFFFFFFF,
        target_system,
        target_component,
        _M.MAV_FRAME_LOCAL_NED,
        mask,
        0.0, 0.0, 0.0,
        float(vn), float(ve), float(vd),
        0.0, 0.0, 0.0,
        0.0 if yaw_rad is None else float(yaw_rad),
        0.0,
    )  # fmt: skip


def _command_int(
    target_system: int,
    target_component: int,
    command: int,
    *,
    frame: int = _M.MAV_FRAME_GLOBAL,
    p1: float = 0.0,
    p2: float = 0.0,
    p3: float = 0.0,
    p4: float = 0.0,
    x: int = 0,
    y: int = 0,
    z: float = 0.0,
) -> MAVLinkMessage:
    return _M.MAVLink_command_int_message(
        target_system, target_component, frame, command, 0, 0, p1, p2, p3, p4, x, y, z
    )


def _command_long(
    target_system: int, target_component: int, command: int, *params: float
) -> MAVLinkMessage:
    p = list(params) + [0.0] * (7 - len(params))
    return _M.MAVLink_command_long_message(target_system, target_component, command, 0, *p)


def guided_change_speed(
    target_system: int,
    target_component: int,
    speed_mps: float,
    *,
    accel_mps2: float = 0.0,
    speed_type: int = _M.SPEED_TYPE_AIRSPEED,
) -> MAVLinkMessage:
    """ArduPlane MAV_CMD_GUIDED_CHANGE_SPEED (43000) as COMMAND_INT.

    ArduPlane ``handle_command_int_guided_slew_commands`` (GCS_MAVLink_Plane.cpp):
    only in GUIDED (else FAILED); ``param1`` must be SPEED_TYPE_AIRSPEED (else DENIED);
    ``param2`` target airspeed; ``param3`` slew rate handed to
    ``mode_guided.handle_change_airspeed`` (0 = immediate).  Only COMMAND_INT reaches it.
    """
    if not math.isfinite(speed_mps) or speed_mps <= 0.0:
        raise ValueError(f"speed_mps must be finite and > 0, got {speed_mps}")
    if not math.isfinite(accel_mps2) or accel_mps2 < 0.0:
        raise ValueError(f"accel_mps2 must be finite and >= 0, got {accel_mps2}")
    return _command_int(
        target_system, target_component, _M.MAV_CMD_GUIDED_CHANGE_SPEED,
        p1=float(speed_type), p2=float(speed_mps), p3=float(accel_mps2),
    )  # fmt: skip


def guided_change_altitude(
    target_system: int,
    target_component: int,
    alt_m: float,
    *,
    frame: int = _M.MAV_FRAME_GLOBAL,
    climb_rate_mps: float = 0.0,
) -> MAVLinkMessage:
    """ArduPlane MAV_CMD_GUIDED_CHANGE_ALTITUDE (43001) as COMMAND_INT.

    ArduPlane reads the altitude from ``z`` in the COMMAND_INT ``frame``
    (MAV_FRAME_GLOBAL = AMSL, GLOBAL_RELATIVE_ALT = above home), denies ``z`` of 0 or
    -1, and ``param3`` is the vertical *rate* (m/s, 0 = as fast as possible), not an
    acceleration.
    """
    if not math.isfinite(alt_m) or alt_m in (0.0, -1.0):
        raise ValueError(f"alt_m must be finite and not 0/-1 (ArduPlane denies), got {alt_m}")
    if not math.isfinite(climb_rate_mps):
        raise ValueError(f"climb_rate_mps must be finite, got {climb_rate_mps}")
    return _command_int(
        target_system, target_component, _M.MAV_CMD_GUIDED_CHANGE_ALTITUDE,
        frame=frame, p3=abs(float(climb_rate_mps)), z=float(alt_m),
    )  # fmt: skip


def guided_change_heading(
    target_system: int,
    target_component: int,
    heading_deg: float,
    *,
    heading_type: int = _M.HEADING_TYPE_COURSE_OVER_GROUND,
    max_lateral_accel_mps2: float = 0.0,
) -> MAVLinkMessage:
    """ArduPlane MAV_CMD_GUIDED_CHANGE_HEADING (43002) as COMMAND_INT.

    ``param1`` HEADING_TYPE (0 course over ground, 1 heading, 2 default = cancel),
    ``param2`` deg in [0, 360) (ArduPlane denies outside), ``param3`` lateral accel
    limit m/s^2 (ArduPlane uses ``MAX(param3, 0.05)``).
    """
    if not math.isfinite(heading_deg):
        raise ValueError(f"heading_deg must be finite, got {heading_deg}")
    if not math.isfinite(max_lateral_accel_mps2) or max_lateral_accel_mps2 < 0.0:
        raise ValueError(f"max_lateral_accel_mps2 must be >= 0, got {max_lateral_accel_mps2}")
    hdg = float(heading_deg) % 360.0
    # -1e-17 % 360 == 360.0 in floating point, and 360 - 1e-6 is 360.0 once param2 is packed
    # as a float32: ArduPlane would deny either (param2 >= 360)
    if struct.unpack("<f", struct.pack("<f", hdg))[0] >= 360.0:
        hdg = 0.0
    return _command_int(
        target_system, target_component, _M.MAV_CMD_GUIDED_CHANGE_HEADING,
        p1=float(heading_type), p2=hdg, p3=float(max_lateral_accel_mps2),
    )  # fmt: skip


def mode_number(mode: str, vehicle_type: int) -> int:
    """ArduPilot custom-mode number for ``mode`` on a MAV_TYPE (Plane GUIDED=15, Copter=4)."""
    mapping = mavutil.mode_mapping_byname(vehicle_type)
    if not mapping:
        raise ValueError(f"no ArduPilot mode table for MAV_TYPE {vehicle_type}")
    key = mode.strip().upper()
    if key not in mapping:
        raise ValueError(
            f"unknown mode {mode!r} for MAV_TYPE {vehicle_type}; known: {sorted(mapping)}"
        )
    return int(mapping[key])


def do_set_mode(
    target_system: int, target_component: int, mode: str, vehicle_type: int
) -> MAVLinkMessage:
    """COMMAND_LONG MAV_CMD_DO_SET_MODE: param1 CUSTOM_MODE_ENABLED, param2 mode number."""
    return _command_long(
        target_system, target_component, _M.MAV_CMD_DO_SET_MODE,
        float(_M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(mode_number(mode, vehicle_type)),
    )  # fmt: skip


def set_message_interval(
    target_system: int, target_component: int, message_id: int, interval_us: int
) -> MAVLinkMessage:
    """COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL (511): -1 disables, 0 = default rate."""
    if interval_us < -1:
        raise ValueError(f"interval_us must be >= -1, got {interval_us}")
    return _command_long(
        target_system, target_component, _M.MAV_CMD_SET_MESSAGE_INTERVAL,
        float(message_id), float(interval_us),
    )  # fmt: skip


def statustext(text: str, severity: int = _M.MAV_SEVERITY_INFO) -> MAVLinkMessage:
    """STATUSTEXT (50 bytes of UTF-8, truncated; longer chunking is not needed here)."""
    raw = text.encode("utf-8")[:50]
    return _M.MAVLink_statustext_message(severity, raw, 0, 0)


# --- ACK tracking ------------------------------------------------------------------

#: MAVSDK defaults: ``Mavsdk::DEFAULT_TIMEOUT_S = 0.5`` (mavsdk.h) and
#: ``MavlinkCommandSender::DEFAULT_RETRIES = 3`` (mavlink_command_sender.h).  The
#: companion sits on a low-latency local link to the autopilot (UART/UDP), like MAVSDK;
#: QGC's longer 3 s timeout targets radio links to a GCS.
DEFAULT_ACK_TIMEOUT_S = 0.5
DEFAULT_RETRIES = 3


class CommandTimeout(TimeoutError):
    def __init__(self, command: int, target_system: int, attempts: int) -> None:
        super().__init__(
            f"no COMMAND_ACK for command {command} from sysid {target_system} "
            f"after {attempts} attempts"
        )
        self.command = command
        self.target_system = target_system
        self.attempts = attempts


class CommandFailed(RuntimeError):
    """Raised by ``CommandSender.send_checked`` for a final result other than ACCEPTED."""

    def __init__(self, ack: CommandAck) -> None:
        super().__init__(f"command {ack.command} -> {ack.result_name}")
        self.ack = ack


class _Sender(Protocol):
    source_system: int

    def send(self, msg: MAVLinkMessage) -> None: ...


@dataclass
class _Pending:
    future: asyncio.Future[CommandAck]
    in_progress: bool = False
    progress: list[CommandAck] = field(default_factory=list)


class CommandSender:
    """Send COMMAND_LONG/COMMAND_INT and resolve on the matching COMMAND_ACK.

    Feed every decoded ``CommandAck`` to ``handle_ack``.  One command per
    (target sysid, command id) is outstanding at a time, as the MAVLink command
    protocol requires; later callers queue behind it.  Retransmissions of COMMAND_LONG
    increment ``confirmation``.  MAV_RESULT_IN_PROGRESS restarts the timeout without
    consuming a retry.
    """

    def __init__(
        self,
        link: _Sender,
        *,
        timeout_s: float = DEFAULT_ACK_TIMEOUT_S,
        retries: int = DEFAULT_RETRIES,
        on_event: Callable[[str, dict[str, Any]], None] | None = None,
    ) -> None:
        self._link = link
        self.timeout_s = timeout_s
        self.retries = retries
        self._on_event = on_event
        self._pending: dict[tuple[int, int], _Pending] = {}
        self._locks: dict[tuple[int, int], asyncio.Lock] = {}
        self.unmatched_acks = 0

    def outstanding(self) -> list[tuple[int, int]]:
        return list(self._pending)

    def handle_ack(self, ack: CommandAck) -> bool:
        """Resolve the pending command this ACK answers; True if it matched one."""
        if ack.target_system not in (0, self._link.source_system):
            return False  # an ACK for some other GCS/companion on the same link
        p = self._pending.get((ack.sysid, ack.command))
        if p is None or p.future.done():
            self.unmatched_acks += 1
            return False
        if ack.result == mavlink2.MAV_RESULT_IN_PROGRESS:
            p.in_progress = True
            p.progress.append(ack)
            return True
        p.future.set_result(ack)
        return True

    async def send(
        self,
        msg: MAVLinkMessage,
        *,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> CommandAck:
        """Send and await the final ACK (any result). Raises CommandTimeout."""
        if msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT"):
            raise ValueError(f"CommandSender only sends COMMAND_LONG/INT, got {msg.get_type()}")
        timeout = self.timeout_s if timeout_s is None else timeout_s
        n_retries = self.retries if retries is None else retries
        key = (int(msg.target_system), int(msg.command))
        lock = self._locks.setdefault(key, asyncio.Lock())
        async with lock:
            p = _Pending(asyncio.get_running_loop().create_future())
            self._pending[key] = p
            try:
                for attempt in range(n_retries + 1):
                    out = msg
                    if attempt and msg.get_type() == "COMMAND_LONG":
                        out = copy.copy(msg)
                        out.confirmation = min(attempt, 255)
                    self._link.send(out)
                    self._event("command_sent", key, attempt)
                    while True:
                        p.in_progress = False
                        try:
                            async with asyncio.timeout(timeout):
                                return await asyncio.shield(p.future)
                        except TimeoutError:
                            if p.in_progress:
                                continue  # IN_PROGRESS seen: keep waiting, same attempt
                            break
                self._event("command_timeout", key, n_retries)
                raise CommandTimeout(key[1], key[0], n_retries + 1)
            finally:
                self._pending.pop(key, None)

    async def send_checked(self, msg: MAVLinkMessage, **kw: Any) -> CommandAck:
        """Like ``send`` but raise CommandFailed unless MAV_RESULT_ACCEPTED."""
        ack = await self.send(msg, **kw)
        if ack.result != mavlink2.MAV_RESULT_ACCEPTED:
            raise CommandFailed(ack)
        return ack

    def _event(self, kind: str, key: tuple[int, int], attempt: int) -> None:
        if self._on_event is not None:
            self._on_event(kind, {"target_system": key[0], "command": key[1], "attempt": attempt})
