"""Stub configuration (TOML, interfaces.md "Stub configuration"): parsed into frozen values.

Every key is checked; an unknown key, a wrong type or an out-of-range value raises
`ConfigError`, whose message is the one stderr line `python -m sitl_stub` prints before
exiting with status 2 (key, value, what is allowed).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROLES = ("leader", "follower")
FLAVOURS = ("arducopter", "arduplane")
MODELS = ("fixed_wing",)
MODES = ("AUTO", "GUIDED", "LOITER", "RTL")
SCHEMES = ("udpout", "udpin", "tcpin")


class ConfigError(ValueError):
    """A configuration value that is not allowed; str() is the one-line diagnostic."""

    def __init__(self, key: str, value: Any, allowed: str) -> None:
        self.key = key
        self.value = value
        self.allowed = allowed
        super().__init__(f"invalid configuration: {key} = {value!r}: {allowed}")


@dataclass(frozen=True)
class Turn:
    """A scripted leader turn: at `time` (s, simulation time) the course changes by the angle."""

    time: float
    course_change_deg: float


@dataclass(frozen=True)
class Endpoint:
    """A pymavlink-style connection string split into its parts."""

    scheme: str  # udpout | udpin | tcpin
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.scheme}:{self.host}:{self.port}"


@dataclass(frozen=True)
class VehicleConfig:
    sysid: int
    role: str = "follower"
    connection: Endpoint = field(default_factory=lambda: Endpoint("udpout", "127.0.0.1", 14550))
    lat: float = -35.3632621
    lon: float = 149.1652374
    alt: float = 100.0  # m AMSL
    course_deg: float = 90.0  # initial course over ground, cw from North
    heading_deg: float | None = None  # initial heading; default: the one that makes good course_deg
    speed: float = 12.0  # m/s, initial ground speed (leader: scheduled ground speed)
    accel: float = 0.0  # m/s^2, leader along-track acceleration
    turns: tuple[Turn, ...] = ()
    turn_rate_deg_s: float | None = None  # leader AUTO turn-rate cap; default V / R_min
    mode: str = "AUTO"
    armed: bool = True
    flavour: str = "arducopter"
    model: str = "fixed_wing"
    min_turn_radius: float = 25.0
    stall_speed: float = 8.0
    max_speed: float = 30.0
    loiter_radius: float = 60.0  # WP_LOITER_RAD (ArduPlane default 60 m)
    guided_timeout: float = 3.0  # GUID_TIMEOUT (ArduCopter default 3 s)
    signing_key: str | None = None  # 64 hex digits or passphrase:WORDS; signs outgoing frames
    require_signing: bool = False  # drop unsigned / wrongly signed frames (needs the key)


@dataclass(frozen=True)
class StubConfig:
    vehicles: tuple[VehicleConfig, ...]
    speedup: float = 1.0
    position_rate_hz: float = 20.0
    physics_rate_hz: float = 100.0
    wind_north: float = 0.0
    wind_east: float = 0.0
    # unix time (s) that simulation time 0 maps to in SYSTEM_TIME; None: the wall clock at start
    epoch: float | None = None


TOP_KEYS = {"speedup", "position_rate_hz", "physics_rate_hz", "epoch", "vehicle", "wind"}
WIND_KEYS = {"north", "east"}


def _number(key: str, value: Any, lo: float, hi: float, *, lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(key, value, f"a finite number in [{lo}, {hi}]")
    v = float(value)
    if v > hi or v < lo or (lo_open and v <= lo):
        bracket = "(" if lo_open else "["
        raise ConfigError(key, value, f"a number in {bracket}{lo}, {hi}]")
    return v


def _choice(key: str, value: Any, allowed: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise ConfigError(key, value, "one of " + ", ".join(f'"{a}"' for a in allowed))
    return value


def parse_endpoint(key: str, value: Any) -> Endpoint:
    """'udpout:HOST:PORT' | 'udpin:HOST:PORT' | 'tcpin:HOST:PORT' (pymavlink syntax)."""
    allowed = 'a string "udpout:HOST:PORT", "udpin:HOST:PORT" or "tcpin:HOST:PORT"'
    if not isinstance(value, str):
        raise ConfigError(key, value, allowed)
    parts = value.split(":")
    if len(parts) != 3 or parts[0] not in SCHEMES or not parts[1] or not parts[2].isdigit():
        raise ConfigError(key, value, allowed)
    port = int(parts[2])
    if not 0 < port < 65536 and not (port == 0 and parts[0] != "udpout"):
        raise ConfigError(key, value, "a port in 1..65535 (0: any free port, for udpin/tcpin)")
    return Endpoint(parts[0], parts[1], port)


def _turns(key: str, value: Any) -> tuple[Turn, ...]:
    if not isinstance(value, list):
        raise ConfigError(key, value, "a list of {time = S, course_change_deg = DEG} tables")
    turns = []
    for i, item in enumerate(value):
        k = f"{key}[{i}]"
        if not isinstance(item, dict):
            raise ConfigError(k, item, "a table {time = S, course_change_deg = DEG}")
        for sub in item:
            if sub not in ("time", "course_change_deg"):
                raise ConfigError(f"{k}.{sub}", item[sub], "keys time, course_change_deg")
        if "time" not in item or "course_change_deg" not in item:
            raise ConfigError(k, item, "both time and course_change_deg")
        turns.append(
            Turn(
                time=_number(f"{k}.time", item["time"], 0.0, 1e7),
                course_change_deg=_number(
                    f"{k}.course_change_deg", item["course_change_deg"], -3600.0, 3600.0
                ),
            )
        )
    return tuple(sorted(turns, key=lambda t: t.time))


def _vehicle(i: int, raw: Any) -> VehicleConfig:
    p = f"vehicle[{i}]"
    if not isinstance(raw, dict):
        raise ConfigError(p, raw, "a table ([[vehicle]])")
    known = set(VehicleConfig.__dataclass_fields__)
    for key in raw:
        if key not in known:
            raise ConfigError(f"{p}.{key}", raw[key], "a known key: " + ", ".join(sorted(known)))
    if "sysid" not in raw:
        raise ConfigError(f"{p}.sysid", None, "an integer in 1..255 (required)")
    sysid = raw["sysid"]
    if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 255:
        raise ConfigError(f"{p}.sysid", sysid, "an integer in 1..255")
    d = VehicleConfig(sysid=sysid)
    kw: dict[str, Any] = {"sysid": sysid}
    if "role" in raw:
        kw["role"] = _choice(f"{p}.role", raw["role"], ROLES)
    role = kw.get("role", d.role)
    kw["mode"] = _choice(f"{p}.mode", raw.get("mode", "AUTO" if role == "leader" else "GUIDED"),
                         MODES)
    if "connection" in raw:
        kw["connection"] = parse_endpoint(f"{p}.connection", raw["connection"])
    if "flavour" in raw:
        kw["flavour"] = _choice(f"{p}.flavour", raw["flavour"], FLAVOURS)
    if "model" in raw:
        kw["model"] = _choice(f"{p}.model", raw["model"], MODELS)
    ranges = {
        "lat": (-90.0, 90.0),
        "lon": (-180.0, 180.0),
        "alt": (-500.0, 20000.0),
        "course_deg": (-360.0, 360.0),
        "heading_deg": (-360.0, 360.0),
        "speed": (0.0, 100.0),
        "accel": (-10.0, 10.0),
        "turn_rate_deg_s": (0.1, 180.0),
        "min_turn_radius": (1.0, 10000.0),
        "stall_speed": (0.5, 100.0),
        "max_speed": (0.5, 200.0),
        "loiter_radius": (1.0, 10000.0),
        "guided_timeout": (0.1, 5.0),  # ArduCopter GUID_TIMEOUT range 0.1..5 s
    }
    for key, (lo, hi) in ranges.items():
        if key in raw:
            kw[key] = _number(f"{p}.{key}", raw[key], lo, hi)
    if "turns" in raw:
        kw["turns"] = _turns(f"{p}.turns", raw["turns"])
    if "signing_key" in raw:
        from sitl_stub.signing import key_bytes

        try:
            key_bytes(str(raw["signing_key"]))
        except ValueError:
            raise ConfigError(f"{p}.signing_key", "<hidden>",
                              "64 hex digits or passphrase:WORDS") from None
        kw["signing_key"] = str(raw["signing_key"])
    if "require_signing" in raw:
        if not isinstance(raw["require_signing"], bool):
            raise ConfigError(f"{p}.require_signing", raw["require_signing"], "true or false")
        if raw["require_signing"] and "signing_key" not in raw:
            raise ConfigError(f"{p}.require_signing", True, "needs signing_key")
        kw["require_signing"] = raw["require_signing"]
    if "armed" in raw:
        if not isinstance(raw["armed"], bool):
            raise ConfigError(f"{p}.armed", raw["armed"], "true or false")
        kw["armed"] = raw["armed"]
    v = VehicleConfig(**kw)
    if v.stall_speed >= v.max_speed:
        raise ConfigError(f"{p}.stall_speed", v.stall_speed, f"less than max_speed ({v.max_speed})")
    return v


def parse_config(raw: dict[str, Any]) -> StubConfig:
    """Validate a decoded TOML document."""
    for key in raw:
        if key not in TOP_KEYS:
            raise ConfigError(key, raw[key], "a known key: " + ", ".join(sorted(TOP_KEYS)))
    kw: dict[str, Any] = {}
    if "speedup" in raw:
        kw["speedup"] = _number("speedup", raw["speedup"], 0.0, 1000.0, lo_open=True)
    if "position_rate_hz" in raw:
        kw["position_rate_hz"] = _number("position_rate_hz", raw["position_rate_hz"], 0.1, 100.0)
    if "physics_rate_hz" in raw:
        kw["physics_rate_hz"] = _number("physics_rate_hz", raw["physics_rate_hz"], 10.0, 1000.0)
    if "epoch" in raw:
        kw["epoch"] = _number("epoch", raw["epoch"], 0.0, 4e9)
    wind = raw.get("wind", {})
    if not isinstance(wind, dict):
        raise ConfigError("wind", wind, "a table [wind] with north, east (m/s)")
    for key in wind:
        if key not in WIND_KEYS:
            raise ConfigError(f"wind.{key}", wind[key], "a known key: east, north")
    kw["wind_north"] = _number("wind.north", wind.get("north", 0.0), -50.0, 50.0)
    kw["wind_east"] = _number("wind.east", wind.get("east", 0.0), -50.0, 50.0)
    vehicles_raw = raw.get("vehicle")
    if not isinstance(vehicles_raw, list) or not vehicles_raw:
        raise ConfigError("vehicle", vehicles_raw, "one or more [[vehicle]] tables")
    vehicles = tuple(_vehicle(i, v) for i, v in enumerate(vehicles_raw))
    seen_ids: set[int] = set()
    seen_listen: set[tuple[str, str, int]] = set()
    for i, v in enumerate(vehicles):
        if v.sysid in seen_ids:
            raise ConfigError(f"vehicle[{i}].sysid", v.sysid, "a sysid not used by another vehicle")
        seen_ids.add(v.sysid)
        ep = v.connection
        if ep.scheme != "udpout" and ep.port != 0:
            kind = "udp" if ep.scheme == "udpin" else "tcp"
            if (kind, ep.host, ep.port) in seen_listen:
                raise ConfigError(f"vehicle[{i}].connection", str(ep),
                                  "a listening address not used by another vehicle")
            seen_listen.add((kind, ep.host, ep.port))
    return StubConfig(vehicles=vehicles, **kw)


def load_config(path: str | Path) -> StubConfig:
    """Read and validate a stub TOML file (OSError / ConfigError on failure)."""
    with open(path, "rb") as f:
        try:
            raw = tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(str(path), "<file>", f"valid TOML ({exc})") from exc
    return parse_config(raw)
