"""Stub configuration (TOML, interfaces.md "Stub configuration"): parsed into frozen values.

Like ArduPilot's @Param blocks (and the companion's own config), every key has a unit, a range,
a default and one line of meaning, here in KEYS; the validator and `reference_markdown` (the
README's reference, `python -m sitl_stub.config`) both read it, so they cannot drift apart.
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
MODELS = ("multirotor", "fixed_wing")
MODES = ("AUTO", "GUIDED", "LOITER", "RTL")
SCHEMES = ("udpout", "udpin", "tcpin")


@dataclass(frozen=True)
class Key:
    """One configuration key: where it lives, its type, default, unit, range and meaning."""

    section: str  # "" (top level), "vehicle" ([[vehicle]]) or "wind"
    name: str
    kind: str  # float, float?, int, bool, str, str?, endpoint, turns
    default: Any
    unit: str
    meaning: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    choices: tuple[str, ...] | None = None
    allowed_text: str | None = None
    default_text: str | None = None  # when the default depends on other keys

    @property
    def path(self) -> str:
        return f"{self.section}.{self.name}" if self.section else self.name

    @property
    def allowed(self) -> str:
        if self.allowed_text is not None:
            return self.allowed_text
        if self.choices:
            return "one of " + ", ".join(f'"{c}"' for c in self.choices)
        if self.kind == "bool":
            return "true or false"
        bracket = "(" if self.lo_open else "["
        return f"a number in {bracket}{self.lo:g}, {self.hi:g}]"


# fmt: off
KEYS: tuple[Key, ...] = (
    Key("", "speedup", "float", 1.0, "-", "simulation time / wall time (the world's pace)", 0.0, 1000.0, lo_open=True),
    Key("", "position_rate_hz", "float", 20.0, "Hz", "GLOBAL_POSITION_INT / LOCAL_POSITION_NED rate (SR0_POSITION)", 0.1, 100.0),
    Key("", "physics_rate_hz", "float", 100.0, "Hz", "fixed physics step of simulation time", 10.0, 1000.0),
    Key("", "epoch", "float?", None, "s", "unix time of simulation time 0 in SYSTEM_TIME", 0.0, 4e9, default_text="the wall clock at start"),
    Key("wind", "north", "float", 0.0, "m/s", "wind toward the north (air-mass velocity; SIM_WIND_SPD/DIR)", -50.0, 50.0),
    Key("wind", "east", "float", 0.0, "m/s", "wind toward the east", -50.0, 50.0),
    Key("vehicle", "sysid", "int", None, "-", "MAVLink system id (required, unique)", 1, 255, allowed_text="an integer in 1..255", default_text="required"),
    Key("vehicle", "role", "str", "follower", "-", "leader: AUTO flies the scripted line; follower: GUIDED by default", choices=ROLES),
    Key("vehicle", "connection", "endpoint", "udpout:127.0.0.1:14550", "-", "the vehicle's own endpoint (pymavlink syntax); port 0: any free port (udpin/tcpin)", allowed_text='"udpout:HOST:PORT", "udpin:HOST:PORT" or "tcpin:HOST:PORT"'),
    Key("vehicle", "lat", "float", -35.3632621, "deg", "start latitude (also home and the EKF origin)", -90.0, 90.0),
    Key("vehicle", "lon", "float", 149.1652374, "deg", "start longitude", -180.0, 180.0),
    Key("vehicle", "alt", "float", 100.0, "m", "start altitude AMSL", -500.0, 20000.0),
    Key("vehicle", "course_deg", "float", 90.0, "deg", "initial course over ground, clockwise from North", -360.0, 360.0),
    Key("vehicle", "heading_deg", "float?", None, "deg", "initial heading", -360.0, 360.0, default_text="the one that makes good course_deg in the wind"),
    Key("vehicle", "speed", "float", 12.0, "m/s", "initial ground speed (leader: scheduled ground speed)", 0.0, 100.0),
    Key("vehicle", "accel", "float", 0.0, "m/s^2", "leader along-track acceleration of the scripted line", -10.0, 10.0),
    Key("vehicle", "turns", "turns", (), "-", "scripted leader turns: [{time = S, course_change_deg = DEG}, ...]", allowed_text="a list of {time = S, course_change_deg = DEG} tables", default_text="none"),
    Key("vehicle", "turn_rate_deg_s", "float?", None, "deg/s", "turn-rate cap of the scripted line", 0.1, 180.0, default_text="0.8 V / R_min"),
    Key("vehicle", "mode", "str", "AUTO", "-", "initial flight mode", choices=MODES, default_text='"AUTO" for a leader, "GUIDED" for a follower'),
    Key("vehicle", "armed", "bool", True, "-", "start armed (flying) or disarmed"),
    Key("vehicle", "flavour", "str", "arducopter", "-", "which autopilot's MAVLink face (modes, GUIDED semantics, parameters)", choices=FLAVOURS),
    Key("vehicle", "model", "str", "multirotor", "-", "dynamics model (sitl_stub/models/): a multirotor can hover and land on the spot, a fixed wing cannot stop", choices=MODELS, default_text='"multirotor" for arducopter, "fixed_wing" for arduplane'),
    Key("vehicle", "min_turn_radius", "float", 25.0, "m", "fixed wing: coordinated-turn radius R_min", 1.0, 10000.0),
    Key("vehicle", "stall_speed", "float", 8.0, "m/s", "lowest airspeed (AIRSPEED_MIN); below max_speed", 0.5, 100.0),
    Key("vehicle", "max_speed", "float", 30.0, "m/s", "fixed wing: highest airspeed (AIRSPEED_MAX); multirotor: top horizontal speed (WPNAV_SPEED)", 0.5, 200.0),
    Key("vehicle", "loiter_radius", "float", 60.0, "m", "WP_LOITER_RAD (ArduPlane default 60 m)", 1.0, 10000.0),
    Key("vehicle", "guided_timeout", "float", 3.0, "s", "GUID_TIMEOUT (ArduCopter default 3 s, range 0.1..5)", 0.1, 5.0),
    Key("vehicle", "signing_key", "str?", None, "-", "MAVLink 2 signing key; outgoing frames are signed", allowed_text="64 hex digits or passphrase:WORDS", default_text="unset"),
    Key("vehicle", "require_signing", "bool", False, "-", "drop unsigned / wrongly signed frames (needs signing_key)"),
)
# fmt: on
SECTIONS = ("", "wind", "vehicle")
BY_PATH = {k.path: k for k in KEYS}
TOP_KEYS = {k.name for k in KEYS if not k.section} | {"vehicle", "wind"}
WIND_KEYS = {k.name for k in KEYS if k.section == "wind"}


def _d(path: str) -> Any:
    return BY_PATH[path].default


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
    """One [[vehicle]] table; defaults and meanings in KEYS."""

    sysid: int
    role: str = _d("vehicle.role")
    connection: Endpoint = field(default_factory=lambda: parse_endpoint(
        "vehicle.connection", _d("vehicle.connection")))
    lat: float = _d("vehicle.lat")
    lon: float = _d("vehicle.lon")
    alt: float = _d("vehicle.alt")
    course_deg: float = _d("vehicle.course_deg")
    heading_deg: float | None = _d("vehicle.heading_deg")
    speed: float = _d("vehicle.speed")
    accel: float = _d("vehicle.accel")
    turns: tuple[Turn, ...] = _d("vehicle.turns")
    turn_rate_deg_s: float | None = _d("vehicle.turn_rate_deg_s")
    mode: str = _d("vehicle.mode")
    armed: bool = _d("vehicle.armed")
    flavour: str = _d("vehicle.flavour")
    model: str = _d("vehicle.model")
    min_turn_radius: float = _d("vehicle.min_turn_radius")
    stall_speed: float = _d("vehicle.stall_speed")
    max_speed: float = _d("vehicle.max_speed")
    loiter_radius: float = _d("vehicle.loiter_radius")
    guided_timeout: float = _d("vehicle.guided_timeout")
    signing_key: str | None = _d("vehicle.signing_key")
    require_signing: bool = _d("vehicle.require_signing")


@dataclass(frozen=True)
class StubConfig:
    vehicles: tuple[VehicleConfig, ...]
    speedup: float = _d("speedup")
    position_rate_hz: float = _d("position_rate_hz")
    physics_rate_hz: float = _d("physics_rate_hz")
    wind_north: float = _d("wind.north")
    wind_east: float = _d("wind.east")
    epoch: float | None = _d("epoch")


def _number(key: str, value: Any, lo: float, hi: float, *, lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(key, value, f"a finite number in [{lo}, {hi}]")
    v = float(value)
    if v > hi or v < lo or (lo_open and v <= lo):
        bracket = "(" if lo_open else "["
        raise ConfigError(key, value, f"a number in {bracket}{lo}, {hi}]")
    return v


def _key_number(spec: Key, where: str, value: Any) -> float:
    assert spec.lo is not None and spec.hi is not None
    return _number(where, value, spec.lo, spec.hi, lo_open=spec.lo_open)


def _choice(key: str, value: Any, allowed: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise ConfigError(key, value, "one of " + ", ".join(f'"{a}"' for a in allowed))
    return value


def _bool(key: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(key, value, "true or false")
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
    known = {k.name for k in KEYS if k.section == "vehicle"}
    for key in raw:
        if key not in known:
            raise ConfigError(f"{p}.{key}", raw[key], "a known key: " + ", ".join(sorted(known)))
    if "sysid" not in raw:
        raise ConfigError(f"{p}.sysid", None, "an integer in 1..255 (required)")
    sysid = raw["sysid"]
    if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 255:
        raise ConfigError(f"{p}.sysid", sysid, "an integer in 1..255")
    kw: dict[str, Any] = {"sysid": sysid}
    if "role" in raw:
        kw["role"] = _choice(f"{p}.role", raw["role"], ROLES)
    role = kw.get("role", _d("vehicle.role"))
    kw["mode"] = _choice(f"{p}.mode", raw.get("mode", "AUTO" if role == "leader" else "GUIDED"),
                         MODES)
    if "connection" in raw:
        kw["connection"] = parse_endpoint(f"{p}.connection", raw["connection"])
    if "flavour" in raw:
        kw["flavour"] = _choice(f"{p}.flavour", raw["flavour"], FLAVOURS)
    flavour = kw.get("flavour", _d("vehicle.flavour"))
    kw["model"] = _choice(f"{p}.model", raw.get(
        "model", "multirotor" if flavour == "arducopter" else "fixed_wing"), MODELS)
    for spec in KEYS:
        if spec.section != "vehicle" or spec.name not in raw or spec.name in kw:
            continue
        where, value = f"{p}.{spec.name}", raw[spec.name]
        if spec.choices:
            kw[spec.name] = _choice(where, value, spec.choices)
        elif spec.kind in ("float", "float?"):
            kw[spec.name] = _key_number(spec, where, value)
        elif spec.kind == "bool":
            kw[spec.name] = _bool(where, value)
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
    if kw.get("require_signing") and "signing_key" not in raw:
        raise ConfigError(f"{p}.require_signing", True, "needs signing_key")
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
    for spec in KEYS:
        if not spec.section and spec.name in raw:
            kw[spec.name] = _key_number(spec, spec.name, raw[spec.name])
    wind = raw.get("wind", {})
    if not isinstance(wind, dict):
        raise ConfigError("wind", wind, "a table [wind] with north, east (m/s)")
    for key in wind:
        if key not in WIND_KEYS:
            raise ConfigError(f"wind.{key}", wind[key], "a known key: east, north")
    for name in ("north", "east"):
        spec = BY_PATH[f"wind.{name}"]
        kw[f"wind_{name}"] = _key_number(spec, spec.path, wind.get(name, spec.default))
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


def _default_text(k: Key) -> str:
    if k.default_text is not None:
        return k.default_text
    if isinstance(k.default, bool):
        return str(k.default).lower()
    if isinstance(k.default, str):
        return f'"{k.default}"'
    return f"{k.default:g}" if isinstance(k.default, float) else repr(k.default)


def reference_markdown() -> str:
    """The README's configuration reference, generated from KEYS."""
    titles = {"": "top level", "wind": "`[wind]`", "vehicle": "`[[vehicle]]` (one per vehicle)"}
    lines: list[str] = []
    for section in SECTIONS:
        lines += [f"#### {titles[section]}", "",
                  "| key | default | unit | allowed | meaning |", "|---|---|---|---|---|"]
        for k in KEYS:
            if k.section == section:
                lines.append(f"| `{k.name}` | {_default_text(k)} | {k.unit} | {k.allowed} | "
                             f"{k.meaning} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    print(reference_markdown(), end="")
