"""Decode pymavlink messages into frozen, plain-float telemetry values.

These dataclasses are the *only* thing the sans-I/O engagement core sees of MAVLink.
Every value carries two clocks:

* ``time_boot_s`` -- the vehicle's own clock (``time_boot_ms``/1000).  Messages that
  carry no vehicle time (HEARTBEAT, WIND, COMMAND_ACK, STATUSTEXT) get the latest
  vehicle time seen from that sysid, or None before any was seen.
* ``receive_time`` -- the local clock injected into ``Link`` (monotonic by default).

Implausible samples return None and increment ``TelemetryDecoder.rejected[reason]``.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any, TypeAlias

from companion.link._mav import mavlink2, mavutil

__all__ = [
    "CommandAck",
    "PositionSample",
    "StatusText",
    "Telemetry",
    "TelemetryDecoder",
    "VehicleStatus",
    "WindSample",
]

# Plausibility bounds. Generous: they reject garbage, not unusual flight.
MAX_SPEED_MPS = 300.0  # > any small UAV; GLOBAL_POSITION_INT vx/vy/vz are int16 cm/s anyway
MIN_ALT_M = -1000.0  # Dead Sea shore is -430 m
MAX_ALT_M = 30000.0
GPI_HEADING_UNKNOWN = 65535  # GLOBAL_POSITION_INT.hdg "If unknown, set to: UINT16_MAX"

# FOLLOW_TARGET.est_capabilities bits (common.xml: "bit positions for tracker
# reporting capabilities (POS = 0, VEL = 1, ACCEL = 2, ATT + RATES = 3)").  ArduPilot
# AP_Follow likewise ignores FOLLOW_TARGET without the POS bit.
FT_CAP_POS = 1 << 0
FT_CAP_VEL = 1 << 1
FT_CAP_ATT = 1 << 3

_NON_VEHICLE_TYPES = frozenset(
    {
        mavlink2.MAV_TYPE_GCS,
        mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
        mavlink2.MAV_TYPE_GIMBAL,
        mavlink2.MAV_TYPE_ADSB,
        mavlink2.MAV_TYPE_CAMERA,
    }
)


@dataclass(frozen=True)
class PositionSample:
    """Position/velocity of one vehicle (NED velocities, m/s; altitudes m)."""

    sysid: int
    source: str  # "GLOBAL_POSITION_INT" or "FOLLOW_TARGET"
    time_boot_s: float
    receive_time: float
    lat: float  # deg
    lon: float  # deg
    alt_msl: float  # m AMSL
    relative_alt: float | None  # m above home; FOLLOW_TARGET has none
    vn: float
    ve: float
    vd: float
    heading_deg: float | None  # 0..360, None if the vehicle says unknown


@dataclass(frozen=True)
class VehicleStatus:
    """An autopilot HEARTBEAT."""

    sysid: int
    compid: int
    time_boot_s: float | None
    receive_time: float
    type: int  # MAV_TYPE
    autopilot: int  # MAV_AUTOPILOT
    base_mode: int
    custom_mode: int
    system_status: int
    armed: bool
    mode: str  # e.g. "GUIDED"; "Mode(N)" when the number is unknown for this type


@dataclass(frozen=True)
class WindSample:
    """ArduPilot WIND (ardupilotmega.xml #168).

    ``direction_from_deg`` is where the wind comes FROM: ArduPilot sends
    ``degrees(atan2f(-wind.y, -wind.x))`` of the NED air-mass velocity
    (ArduCopter/GCS_MAVLink_Copter.cpp ``send_wind``; same in ArduPlane), range
    (-180, 180].  ``air_vn``/``air_ve`` are the air mass velocity, i.e. where the wind
    blows TO: ``(-speed*cos(dir), -speed*sin(dir))``.  ``speed_z`` is ArduPilot's
    ``wind.z`` (NED, positive down).
    """

    sysid: int
    time_boot_s: float | None
    receive_time: float
    direction_from_deg: float
    speed: float
    speed_z: float
    air_vn: float
    air_ve: float


@dataclass(frozen=True)
class SystemTime:
    """SYSTEM_TIME: the vehicle's UNIX time (GPS-disciplined on ArduPilot) at time_boot_s.

    Two vehicles' SYSTEM_TIME put their boot clocks on one timeline without any link-latency
    estimate; ArduPilot sends time_unix_usec = 0 until it has GPS time (rejected here).
    """

    sysid: int
    time_boot_s: float
    receive_time: float
    unix_s: float


@dataclass(frozen=True)
class CommandAck:
    sysid: int
    compid: int
    time_boot_s: float | None
    receive_time: float
    command: int
    result: int  # MAV_RESULT
    result_name: str
    progress: int
    result_param2: int
    target_system: int
    target_component: int


@dataclass(frozen=True)
class StatusText:
    sysid: int
    compid: int
    time_boot_s: float | None
    receive_time: float
    severity: int  # MAV_SEVERITY
    text: str
    id: int
    chunk_seq: int


Telemetry: TypeAlias = PositionSample | VehicleStatus | WindSample | CommandAck | StatusText


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def _result_name(result: int) -> str:
    entry = mavlink2.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT({result})"


def mode_name(vehicle_type: int, autopilot: int, base_mode: int, custom_mode: int) -> str:
    """Flight-mode name via pymavlink's per-vehicle-type maps (Copter vs Plane numbers)."""
    if autopilot == mavlink2.MAV_AUTOPILOT_PX4:
        return str(mavutil.interpret_px4_mode(base_mode, custom_mode))
    mapping = mavutil.mode_mapping_bynumber(vehicle_type)
    if mapping and custom_mode in mapping:
        return str(mapping[custom_mode])
    return f"Mode({custom_mode})"


def _yaw_deg_from_quaternion(q: list[float]) -> float | None:
    w, x, y, z = q
    n = w * w + x * x + y * y + z * z
    if not _finite(w, x, y, z) or abs(n - 1.0) > 0.1:
        return None
    yaw = math.degrees(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
    return yaw % 360.0


class TelemetryDecoder:
    """Stateless decoding plus counters and the latest vehicle time per sysid."""

    def __init__(self) -> None:
        self.accepted: collections.Counter[str] = collections.Counter()
        self.rejected: collections.Counter[str] = collections.Counter()
        self.ignored: collections.Counter[str] = collections.Counter()
        self.last_time_boot_s: dict[int, float] = {}

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def decode(self, msg: Any, receive_time: float) -> Telemetry | None:
        """Typed value for the supported types, else None (counted)."""
        mtype = msg.get_type()
        sysid = msg.get_srcSystem()
        tb = getattr(msg, "time_boot_ms", None)
        if isinstance(tb, int):
            self.last_time_boot_s[sysid] = tb / 1000.0
        fn = _DECODERS.get(mtype)
        if fn is None:
            self.ignored[mtype] += 1
            return None
        out = fn(self, msg, receive_time)
        if out is not None:
            self.accepted[mtype] += 1
        return out

    def _origin(self, msg: Any, t: float, compid: bool = True) -> dict[str, Any]:
        """The fields a status value starts with: who sent it (sysid, compid) and when (the
        vehicle's latest boot time, the receive time)."""
        sysid = msg.get_srcSystem()
        head: dict[str, Any] = {"sysid": sysid}
        if compid:
            head["compid"] = msg.get_srcComponent()
        head["time_boot_s"] = self.last_time_boot_s.get(sysid)
        head["receive_time"] = t
        return head

    # --- individual decoders ---------------------------------------------------------
    def _position_ok(self, lat: float, lon: float, alt: float, v: tuple[float, ...]) -> bool:
        if not _finite(lat, lon, alt, *v):
            self._reject("non_finite")
            return False
        if not -90.0 <= lat <= 90.0:
            self._reject("lat_out_of_range")
            return False
        if not -180.0 <= lon <= 180.0:
            self._reject("lon_out_of_range")
            return False
        if lat == 0.0 and lon == 0.0:
            # ArduPilot reports 0,0 before it has a position estimate
            self._reject("no_position")
            return False
        if not MIN_ALT_M <= alt <= MAX_ALT_M:
            self._reject("alt_out_of_range")
            return False
        if math.sqrt(sum(x * x for x in v)) > MAX_SPEED_MPS:
            self._reject("speed_out_of_range")
            return False
        return True

    def _global_position_int(self, msg: Any, t: float) -> PositionSample | None:
        lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
        alt = msg.alt * 1e-3
        v = (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01)
        if not self._position_ok(lat, lon, alt, v):
            return None
        hdg = None if msg.hdg == GPI_HEADING_UNKNOWN else msg.hdg * 0.01
        if hdg is not None and not 0.0 <= hdg <= 360.0:
            self._reject("heading_out_of_range")
            return None
        return PositionSample(
            sysid=msg.get_srcSystem(),
            source="GLOBAL_POSITION_INT",
            time_boot_s=msg.time_boot_ms / 1000.0,
            receive_time=t,
            lat=lat,
            lon=lon,
            alt_msl=alt,
            relative_alt=msg.relative_alt * 1e-3,
            vn=v[0],
            ve=v[1],
            vd=v[2],
            heading_deg=hdg,
        )

    def _follow_target(self, msg: Any, t: float) -> PositionSample | None:
        caps = msg.est_capabilities
        if not caps & FT_CAP_POS:
            self._reject("follow_target_no_position")
            return None
        if not caps & FT_CAP_VEL:
            # guidance needs the leader's velocity; a position-only FOLLOW_TARGET is
            # rejected rather than reported with a fabricated zero velocity
            self._reject("follow_target_no_velocity")
            return None
        lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, float(msg.alt)
        v = (float(msg.vel[0]), float(msg.vel[1]), float(msg.vel[2]))
        if not self._position_ok(lat, lon, alt, v):
            return None
        hdg = _yaw_deg_from_quaternion(list(msg.attitude_q)) if caps & FT_CAP_ATT else None
        ts = msg.timestamp / 1000.0  # FOLLOW_TARGET.timestamp: ms since boot
        self.last_time_boot_s[msg.get_srcSystem()] = ts
        return PositionSample(
            sysid=msg.get_srcSystem(),
            source="FOLLOW_TARGET",
            time_boot_s=ts,
            receive_time=t,
            lat=lat,
            lon=lon,
            alt_msl=alt,
            relative_alt=None,
            vn=v[0],
            ve=v[1],
            vd=v[2],
            heading_deg=hdg,
        )

    def _heartbeat(self, msg: Any, t: float) -> VehicleStatus | None:
        if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID or msg.type in _NON_VEHICLE_TYPES:
            self.ignored["HEARTBEAT_non_autopilot"] += 1
            return None
        return VehicleStatus(
            **self._origin(msg, t),
            type=msg.type,
            autopilot=msg.autopilot,
            base_mode=msg.base_mode,
            custom_mode=msg.custom_mode,
            system_status=msg.system_status,
            armed=bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED),
            mode=mode_name(msg.type, msg.autopilot, msg.base_mode, msg.custom_mode),
        )

    def _system_time(self, msg: Any, t: float) -> SystemTime | None:
        if msg.time_unix_usec <= 0:
            self._reject("system_time_unset")
            return None
        return SystemTime(
            msg.get_srcSystem(), msg.time_boot_ms / 1000.0, t, msg.time_unix_usec / 1e6
        )

    def _wind(self, msg: Any, t: float) -> WindSample | None:
        d, s, sz = float(msg.direction), float(msg.speed), float(msg.speed_z)
        if not _finite(d, s, sz):
            self._reject("non_finite")
            return None
        if s < 0.0 or s > MAX_SPEED_MPS or abs(sz) > MAX_SPEED_MPS:
            self._reject("speed_out_of_range")
            return None
        if not -360.0 <= d <= 360.0:
            self._reject("direction_out_of_range")
            return None
        r = math.radians(d)
        return WindSample(
            **self._origin(msg, t, compid=False),
            direction_from_deg=d,
            speed=s,
            speed_z=sz,
            air_vn=-s * math.cos(r),
            air_ve=-s * math.sin(r),
        )

    def _command_ack(self, msg: Any, t: float) -> CommandAck:
        return CommandAck(
            **self._origin(msg, t),
            command=msg.command,
            result=msg.result,
            result_name=_result_name(msg.result),
            progress=int(getattr(msg, "progress", 0)),
            result_param2=int(getattr(msg, "result_param2", 0)),
            target_system=int(getattr(msg, "target_system", 0)),
            target_component=int(getattr(msg, "target_component", 0)),
        )

    def _statustext(self, msg: Any, t: float) -> StatusText:
        text = msg.text
        if isinstance(text, bytes | bytearray):
            text = text.decode("utf-8", errors="replace")
        return StatusText(
            **self._origin(msg, t),
            severity=msg.severity,
            text=text.rstrip("\x00"),
            id=int(getattr(msg, "id", 0)),
            chunk_seq=int(getattr(msg, "chunk_seq", 0)),
        )


_DECODERS: dict[str, Any] = {
    "GLOBAL_POSITION_INT": TelemetryDecoder._global_position_int,
    "FOLLOW_TARGET": TelemetryDecoder._follow_target,
    "HEARTBEAT": TelemetryDecoder._heartbeat,
    "WIND": TelemetryDecoder._wind,
    "SYSTEM_TIME": TelemetryDecoder._system_time,
    "COMMAND_ACK": TelemetryDecoder._command_ack,
    "STATUSTEXT": TelemetryDecoder._statustext,
}
