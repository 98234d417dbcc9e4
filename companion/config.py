"""TOML configuration -> frozen dataclasses, with one key reference for validator and README.

Like ArduPilot's @Param blocks, every key has a unit, a range, a default and one line of
meaning, here in KEYS; `validate` and `reference_markdown` (README's config reference) both
read it, so they cannot drift apart. Unknown sections and keys are errors: a typo must not
silently fall back to a default.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.core.engagement import EngagementSettings
from companion.guidance.formation import FollowerSpec, FormationSettings
from companion.guidance.leader import LeaderTurn
from companion.guidance.obstacles import Obstacle
from companion.guidance.scenario import AIRFRAMES, FollowerLimits, GuidanceParams, Scenario
from companion.offline.montecarlo.keys import reference_markdown as montecarlo_reference


class ConfigError(ValueError):
    """An invalid configuration: names the key, the value and what is allowed (exit 2)."""

    def __init__(self, key: str, value: Any, allowed: str):
        self.key, self.value, self.allowed = key, value, allowed
        super().__init__(f"invalid configuration: {key} = {value!r}: {allowed}")


@dataclass(frozen=True)
class Key:
    section: str
    name: str
    kind: str  # "float", "int", "bool", "str", "float|min", "float?"
    default: Any
    unit: str
    allowed: str  # human text, shown in errors and the README
    meaning: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    choices: tuple[str, ...] | None = None

    @property
    def path(self) -> str:
        return f"{self.section}.{self.name}"


def _k(
    section,
    name,
    kind,
    default,
    unit,
    meaning,
    lo=None,
    hi=None,
    lo_open=False,
    choices=None,
    allowed=None,
) -> Key:
    if allowed is None:
        if choices:
            allowed = "one of " + ", ".join(f'"{c}"' for c in choices)
        elif kind == "bool":
            allowed = "true or false"
        else:
            lo_s = "" if lo is None else (f"> {lo:g}" if lo_open else f">= {lo:g}")
            hi_s = "" if hi is None else f"<= {hi:g}"
            allowed = " and ".join(p for p in (lo_s, hi_s) if p) or "any number"
    return Key(section, name, kind, default, unit, allowed, meaning, lo, hi, lo_open, choices)


# fmt: off
# The engagement core's own defaults (engagement.EngagementSettings) are the [mavlink] keys' it
# takes (settings_from_config): one source, read here by KEYS and MavlinkConfig.
_CORE = EngagementSettings()

KEYS: tuple[Key, ...] = (
    # [scenario]: the engagement frame of guidance.md section 1
    _k("scenario", "leader_x0", "float", 30.0, "m", "leader's initial along-track position x_l0 (follower at the origin)", -1e6, 1e6),
    _k("scenario", "leader_y0", "float", 100.0, "m", "leader's lateral position y_l0 (left of the follower is positive)", -1e6, 1e6),
    _k("scenario", "leader_speed", "float", 12.0, "m/s", "leader ground speed v_l (initial, with leader_accel)", 0.0, 200.0, lo_open=True),
    _k("scenario", "leader_accel", "float", 0.0, "m/s^2", "leader along-track acceleration a [56]-[59]", -5.0, 5.0),
    _k("scenario", "leader_course_deg", "float", 90.0, "deg", "leader's geographic course; the X axis points this way", -360.0, 360.0),
    # [formation]
    _k("formation", "forward_clearance", "float", 25.0, "m", "f_c: the slot is this far behind the leader (one follower; with [[followers]] each table has its own)", -1e4, 1e4),
    _k("formation", "lateral_clearance", "float", 25.0, "m", "l_c: the slot is this far to the leader's right (one follower; with [[followers]] each table has its own)", -1e4, 1e4),
    _k("formation", "engagement_time", "float|min", "min", "s", 'desired t_f; "min" means t_f,min [33] (with [[followers]]: shared by all, "min" = min of T and S, paper section 11)', 0.0, 1e6, lo_open=True, allowed='a number > 0, or "min"'),
    # [formation] keys of several followers (guidance.md section 11); ignored without [[followers]]
    _k("formation", "min_separation", "float", 15.0, "m", "with [[followers]]: d_min, the least distance between any two vehicles of the formation (leader included), at all times", 0.0, 1e4, lo_open=True),
    _k("formation", "separation_abort", "float?", None, "m", "with [[followers]]: below this every follower gets failsafe_action; default: min_separation / 2", 0.0, 1e4, lo_open=True, allowed="a number > 0 and <= min_separation"),
    _k("formation", "assign", "str", "fixed", "-", "with [[followers]]: fixed: each follower takes its own slot; auto: followers matched to slots by linear assignment, then separation-checked", choices=("fixed", "auto")),
    _k("formation", "on_follower_loss", "str", "continue", "-", "with [[followers]]: a follower lost or leaving GUIDED stops alone (continue) or every follower gets failsafe_action (abort_all)", choices=("continue", "abort_all")),
    _k("formation", "loiter_radius", "float", 60.0, "m", "with [[followers]]: the separated failsafe's loiter radius for a follower that does not report WP_LOITER_RAD when asked (PARAM_REQUEST_READ); ArduPlane's default", 0.0, 1e4, lo_open=True),
    _k("formation", "failsafe_altitude_step", "float", 0.0, "m", "with [[followers]]: altitude layers of the separated failsafe: follower k (its slot's index, 0 first) loiters (k + 1) x this above the highest follower at the first failsafe, so its circle and the flight onto it are apart vertically from every other follower's and from those still flying; 0: every follower keeps its altitude (the circles are kept apart, the flights onto them are not)", 0.0, 1e3),
    # [follower]
    _k("follower", "min_turn_radius", "float", 25.0, "m", "R_min: C_UAV = 1/R_min bounds k [18]", 0.0, 1e5, lo_open=True),
    _k("follower", "stall_speed", "float", 8.0, "m/s", 'v_stall: lower speed bound [35]-[38]; with model = "multirotor" the default is 0 (it can hover)', 0.0, 200.0),
    _k("follower", "max_speed", "float", 30.0, "m/s", "upper speed bound of the follower", 0.0, 300.0, lo_open=True),
    _k("follower", "initial_heading_deg", "float?", None, "deg", "initial heading, clockwise from North; default: the path's psi_0 [5]", -360.0, 360.0),
    _k("follower", "initial_speed", "float?", None, "m/s", "initial airspeed; default: the speed the ideal path needs", 0.0, 300.0, lo_open=True),
    _k("follower", "model", "str", "fixed_wing", "-", "airframe of simulate --model kinematic and of the demo's stub follower (the stub's model key): fixed_wing (course and airspeed, cannot stop) or multirotor (velocity setpoints, can hover)", choices=AIRFRAMES),
    # [guidance]
    _k("guidance", "speed_advantage", "float", 10.0, "-", "r of [19]: v_fx < v_l (r+1)/r", 0.0, 1e4, lo_open=True),
    _k("guidance", "kv", "float", 1.0, "m", "k_v of [19]; [21] gives its lower bound", 0.0, 1e5, lo_open=True),
    _k("guidance", "position_tolerance", "float", 0.01, "m", "eps_p: arrival is closing distance < eps_p", 0.0, 100.0, lo_open=True),
    _k("guidance", "heading_tolerance_deg", "float", 0.01, "deg", "eps_psi of [6]-[7]", 0.0, 45.0, lo_open=True),
    _k("guidance", "speed_tolerance", "float", 0.01, "m/s", "eps_v of [20]-[21]", 0.0, 100.0, lo_open=True),
    _k("guidance", "lead_distance", "float", 30.0, "m", "virtual-target distance R ([39]-[50], paper: 30 m)", 0.0, 1e4, lo_open=True),
    _k("guidance", "obstacle_test", "str", "square", "-", "square: the paper's bounding square [52]; exact: circle clearance", choices=("square", "exact")),
    _k("guidance", "k", "float?", None, "m", "override Algorithm 1's k (the engagement time then follows from [32])", 0.0, 1e7, lo_open=True),
    _k("guidance", "arrival_hold", "float", 1.0, "s", "formation counts as reached once position, course and speed stay within tolerance this long (a pass through the slot is no arrival)", 0.0, 60.0),
    _k("guidance", "replan", "bool", True, "-", "re-anchor the exponential at the follower each tick (companion/guidance/README.md section 8), each re-anchored path checked against the obstacles, its k corrected for the pursuit's chord and course lag"),
    _k("guidance", "manoeuvre_course_deg", "float", 2.0, "deg", "re-plan when the leader's course changed by more than this since the last plan (guidance.md section 12)", 0.0, 180.0, lo_open=True),
    _k("guidance", "manoeuvre_speed", "float", 0.5, "m/s", "re-plan when the leader's speed changed by more than this since the last plan", 0.0, 100.0, lo_open=True),
    _k("guidance", "slot_frame", "str", "leader", "-", "leader: the slot rotates with the leader's course (re-planned on a manoeuvre, station kept on the rotating slot); track: fixed at the start", choices=("leader", "track")),
    _k("guidance", "heading_gain", "float", 2.0, "1/s", "follower heading-hold bandwidth b_psi in the kinematic model", 0.0, 100.0, lo_open=True),
    _k("guidance", "airspeed_gain", "float", 1.0, "1/s", "follower airspeed-hold bandwidth b_Va in the kinematic model", 0.0, 100.0, lo_open=True),
    _k("guidance", "lee_k", "float", 175.0, "m", "Lee et al.'s guidance constant (paper: 175 m)", 0.0, 1e7, lo_open=True),
    _k("guidance", "lee_kp", "float", 1.0, "1/s", "Lee et al.'s proportional heading-rate gain k_p", 0.0, 100.0, lo_open=True),
    _k("guidance", "lee_speed", "float?", None, "m/s", "Lee et al.'s constant speed; default: the leader's speed", 0.0, 300.0, lo_open=True),
    # [[obstacles]]
    _k("obstacles", "x", "float", None, "m", "obstacle centre, engagement frame", -1e6, 1e6, allowed="a number (required)"),
    _k("obstacles", "y", "float", None, "m", "obstacle centre, engagement frame", -1e6, 1e6, allowed="a number (required)"),
    _k("obstacles", "radius", "float", None, "m", "obstacle radius", 0.0, 1e5, lo_open=True, allowed="a number > 0 (required)"),
    # [[followers]]: one table per follower of a formation (guidance.md section 11)
    _k("followers", "sysid", "int", None, "-", "the follower's MAVLink system id (unique, not the leader's); names it in messages", 1, 255, allowed="an integer 1..255 (required)"),
    _k("followers", "connection", "str?", None, "-", "the follower's pymavlink connection string; default: mavlink.follower (a shared link)", allowed="a pymavlink connection string"),
    _k("followers", "forward_clearance", "float", None, "m", "f_c of this follower's slot: this far behind the leader", -1e4, 1e4, allowed="a number (required)"),
    _k("followers", "lateral_clearance", "float", None, "m", "l_c of this follower's slot: this far to the leader's right (negative: left)", -1e4, 1e4, allowed="a number (required)"),
    _k("followers", "output", "str?", None, "-", "output profile; default: mavlink.output", choices=("velocity", "arduplane")),
    _k("followers", "min_turn_radius", "float?", None, "m", "R_min of this follower; default: follower.min_turn_radius", 0.0, 1e5, lo_open=True),
    _k("followers", "stall_speed", "float?", None, "m/s", "v_stall of this follower; default: follower.stall_speed", 0.0, 200.0),
    _k("followers", "max_speed", "float?", None, "m/s", "maximum speed of this follower; default: follower.max_speed", 0.0, 300.0, lo_open=True),
    _k("followers", "initial_heading_deg", "float?", None, "deg", "initial heading, clockwise from North; default: follower.initial_heading_deg", -360.0, 360.0),
    _k("followers", "initial_speed", "float?", None, "m/s", "initial airspeed; default: follower.initial_speed", 0.0, 300.0, lo_open=True),
    _k("followers", "x0", "float?", None, "m", "offline (plan/simulate): the follower's start along the leader's course, in the frame of [scenario]; default 0 for the first, required for the others", -1e6, 1e6),
    _k("followers", "y0", "float?", None, "m", "offline (plan/simulate): the follower's start to the left of the leader's course, frame of [scenario]; default 0 for the first, required for the others", -1e6, 1e6),
    # [leader]: offline leader motion (guidance.md section 12); sitl_stub's keys and meanings
    _k("leader", "turns", "turns", [], "-", "offline (simulate): scripted leader turns; at `time` s the course changes by `course_change_deg` (positive: right), ramped at turn_rate_deg_s", allowed="a list of {time = S, course_change_deg = DEG} tables"),
    _k("leader", "turn_rate_deg_s", "float?", None, "deg/s", "offline: the leader's turn rate; default: 0.8 V / 25 m, the stub's", 0.1, 180.0),
    # [wind]
    _k("wind", "north", "float", 0.0, "m/s", "wind toward the north (air-mass velocity)", -100.0, 100.0),
    _k("wind", "east", "float", 0.0, "m/s", "wind toward the east (air-mass velocity)", -100.0, 100.0),
    # [mavlink]: run / demo
    _k("mavlink", "leader", "str", "udpin:0.0.0.0:14550", "-", "leader's pymavlink connection string (same string twice: one shared link)", allowed="a pymavlink connection string"),
    _k("mavlink", "follower", "str", "udpin:0.0.0.0:14550", "-", "follower's pymavlink connection string", allowed="a pymavlink connection string"),
    _k("mavlink", "leader_sysid", "int", 1, "-", "leader's MAVLink system id", 1, 255),
    _k("mavlink", "follower_sysid", "int", 2, "-", "follower's MAVLink system id", 1, 255),
    _k("mavlink", "source_system", "int", 0, "-", "the companion's own sysid; 0: the follower's (ArduPilot routes same-sysid companions)", 0, 255),
    _k("mavlink", "rate_hz", "float", _CORE.rate_hz, "Hz", "guidance and telemetry rate (ArduCopter GUIDED wants > 1/GUID_TIMEOUT)", 1.0, 100.0),
    _k("mavlink", "output", "str", "velocity", "-", "velocity: SET_POSITION_TARGET_LOCAL_NED; arduplane: GUIDED_CHANGE_* commands", choices=("velocity", "arduplane")),
    _k("mavlink", "takeover", "bool", _CORE.takeover, "-", "switch the follower to GUIDED at start instead of waiting for the operator"),
    _k("mavlink", "leader_timeout", "float", _CORE.leader_timeout, "s", "leader telemetry age before the failsafe starts (dead reckoning)", 0.05, 60.0),
    _k("mavlink", "failsafe_hold", "float", _CORE.failsafe_hold, "s", "time dead-reckoning the leader before failsafe_action (GUID_TIMEOUT-like)", 0.0, 600.0),
    _k("mavlink", "follower_timeout", "float", _CORE.follower_timeout, "s", "follower telemetry age after which commanding stops", 0.05, 60.0),
    _k("mavlink", "failsafe_action", "str", _CORE.failsafe_action, "-", "mode commanded when the failsafe gives up", choices=("LOITER", "RTL", "none")),
    _k("mavlink", "exit_action", "str", _CORE.exit_action, "-", "mode commanded on SIGINT/SIGTERM while engaged", choices=("LOITER", "RTL", "none")),
    _k("mavlink", "altitude", "float?", _CORE.altitude, "m", "altitude held (relative to home); default: the follower's at start", -1000.0, 10000.0),
    _k("mavlink", "record", "str?", None, "-", "tlog path of everything received and sent; events go to <name>.events.jsonl", allowed="a file path"),
    _k("mavlink", "signing_key", "str?", None, "-", "MAVLink 2 signing key: 64 hex digits, a key file, or passphrase:WORDS (MAVProxy's); outgoing frames are signed", allowed="64 hex digits, a key file path, or passphrase:WORDS"),
    _k("mavlink", "require_signing", "bool", False, "-", "drop (and count) unsigned or wrongly signed frames from the vehicles; needs signing_key"),
    _k("mavlink", "duration", "float?", None, "s", "stop after this much telemetry time (default: run until stopped)", 0.0, 1e7, lo_open=True),
    _k("mavlink", "max_telemetry_lag", "float", 1.0, "s", "one-way telemetry lag (TIMESYNC round trip / 2, in telemetry seconds) past which commanding stops: failsafe_action", 0.0, 60.0, lo_open=True),
    _k("mavlink", "hold_after_arrival", "float?", _CORE.hold_after_arrival, "s", "end this long after formation is reached (default: keep station)", 0.0, 1e7),
)
# fmt: on

SECTIONS = (
    "scenario", "formation", "follower", "guidance", "obstacles", "followers", "leader", "wind",
    "mavlink",
)
_BY_PATH = {k.path: k for k in KEYS}
# Keys of the tables a formation adds; the [formation] table's own slot keys stay the Scenario's.
_FORMATION_KEYS = ("min_separation", "separation_abort", "assign", "on_follower_loss",
                   "loiter_radius", "failsafe_altitude_step")
_REQUIRED = {"obstacles.x", "obstacles.y", "obstacles.radius", "followers.sysid",
             "followers.forward_clearance", "followers.lateral_clearance"}
_LIMIT_KEYS = ("min_turn_radius", "stall_speed", "max_speed", "initial_heading_deg", "initial_speed")


@dataclass(frozen=True)
class MavlinkConfig:
    leader: str = "udpin:0.0.0.0:14550"
    follower: str = "udpin:0.0.0.0:14550"
    leader_sysid: int = 1
    follower_sysid: int = 2
    source_system: int = 0
    rate_hz: float = _CORE.rate_hz
    output: str = "velocity"
    takeover: bool = _CORE.takeover
    leader_timeout: float = _CORE.leader_timeout
    failsafe_hold: float = _CORE.failsafe_hold
    follower_timeout: float = _CORE.follower_timeout
    failsafe_action: str = _CORE.failsafe_action
    exit_action: str = _CORE.exit_action
    altitude: float | None = _CORE.altitude
    record: str | None = None
    signing_key: str | None = None
    require_signing: bool = False
    duration: float | None = None
    hold_after_arrival: float | None = _CORE.hold_after_arrival
    # Not the core's default (inf: a core fed by a replay or a simulation has no link): a live
    # link past 1 s of lag is not to be flown on.
    max_telemetry_lag: float = 1.0


@dataclass(frozen=True)
class FollowerConfig:
    """One `[[followers]]` table: the deployment (sysid, link, output) and the guidance spec.

    x0/y0 are None where the table leaves them out: offline commands require them for every
    follower but the first (formation_cli says so, exit 2); the service takes starts from
    telemetry instead.
    """

    sysid: int
    connection: str
    output: str
    forward_clearance: float
    lateral_clearance: float
    limits: FollowerLimits
    x0: float | None = None
    y0: float | None = None

    def spec(self) -> FollowerSpec:
        """The guidance's view (guidance/formation.py), a missing start taken as the origin."""
        return FollowerSpec(
            self.sysid,
            self.forward_clearance,
            self.lateral_clearance,
            self.limits,
            0.0 if self.x0 is None else self.x0,
            0.0 if self.y0 is None else self.y0,
        )


@dataclass(frozen=True)
class Config:
    scenario: Scenario
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    source: str = "<defaults>"
    # Several followers (guidance.md section 11): empty for a one-follower config, whose path
    # through every command is then exactly the one-follower one.
    followers: tuple[FollowerConfig, ...] = ()
    formation: FormationSettings = field(default_factory=FormationSettings)


def _check(key: Key, value: Any, where: str) -> Any:
    if key.kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(where, value, key.allowed)
        return value
    if key.kind in ("str", "str?"):
        if not isinstance(value, str) or (key.choices and value not in key.choices):
            raise ConfigError(where, value, key.allowed)
        if not value:
            raise ConfigError(where, value, key.allowed)
        return value
    if key.kind == "float|min" and value == "min":
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(where, value, key.allowed)
    if key.kind == "int" and not isinstance(value, int):
        raise ConfigError(where, value, key.allowed + " (an integer)")
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(where, value, key.allowed)
    if key.lo is not None and (v < key.lo or (key.lo_open and v <= key.lo)):
        raise ConfigError(where, value, key.allowed)
    if key.hi is not None and v > key.hi:
        raise ConfigError(where, value, key.allowed)
    return int(value) if key.kind == "int" else v


def _section(raw: dict, name: str) -> dict[str, Any]:
    table = raw.get(name, {})
    if not isinstance(table, dict):
        raise ConfigError(name, table, "a table")
    out = {}
    for key, value in table.items():
        spec = _BY_PATH.get(f"{name}.{key}")
        if spec is None:
            known = ", ".join(k.name for k in KEYS if k.section == name)
            raise ConfigError(f"{name}.{key}", value, f"unknown key; {name} takes: {known}")
        out[key] = _check(spec, value, f"{name}.{key}")
    return out


def from_dict(raw: dict[str, Any], source: str = "<dict>") -> Config:
    """Validate a parsed TOML document and build the frozen Config."""
    for name in raw:
        if name not in SECTIONS:
            raise ConfigError(name, raw[name], "unknown section; sections: " + ", ".join(SECTIONS))
    sc, fm, fo = _section(raw, "scenario"), _section(raw, "formation"), _section(raw, "follower")
    fm_multi = {key: fm.pop(key) for key in _FORMATION_KEYS if key in fm}
    gu, wi, mv = _section(raw, "guidance"), _section(raw, "wind"), _section(raw, "mavlink")
    obstacles_raw = raw.get("obstacles", [])
    if not isinstance(obstacles_raw, list):
        raise ConfigError("obstacles", obstacles_raw, "an array of tables ([[obstacles]])")
    obstacles = []
    for i, ob in enumerate(obstacles_raw):
        if not isinstance(ob, dict):
            raise ConfigError(f"obstacles[{i}]", ob, "a table with x, y, radius")
        vals = {}
        for key, value in ob.items():
            spec = _BY_PATH.get(f"obstacles.{key}")
            if spec is None:
                raise ConfigError(
                    f"obstacles[{i}].{key}", value, "unknown key; obstacles take: x, y, radius"
                )
            vals[key] = _check(spec, value, f"obstacles[{i}].{key}")
        for key in ("x", "y", "radius"):
            if key not in vals:
                raise ConfigError(f"obstacles[{i}].{key}", None, "required")
        obstacles.append(Obstacle(vals["x"], vals["y"], vals["radius"]))
    if fo.get("model") == "multirotor":
        # A multirotor can hover: no lower speed bound unless one is given (the stub's
        # multirotor flies any ground speed from 0 up to WPNAV_SPEED).
        fo.setdefault("stall_speed", 0.0)
    follower = FollowerLimits(**fo)
    if follower.max_speed <= follower.stall_speed:
        raise ConfigError(
            "follower.max_speed",
            follower.max_speed,
            f"must exceed stall_speed = {follower.stall_speed:g}",
        )
    guidance = GuidanceParams(**gu)
    turns, turn_rate = _leader(raw, sc)
    scenario = Scenario(
        **sc,
        **fm,
        leader_turns=turns,
        leader_turn_rate_deg_s=turn_rate,
        follower=follower,
        guidance=guidance,
        obstacles=tuple(obstacles),
        wind_north=wi.get("north", 0.0),
        wind_east=wi.get("east", 0.0),
    )
    mavlink = MavlinkConfig(**mv)
    if follower.model == "multirotor" and mavlink.output == "arduplane":
        raise ConfigError(
            "follower.model", follower.model,
            'flown with mavlink.output = "velocity" (ArduPlane\'s GUIDED commands steer a fixed wing)',
        )
    followers, formation = _formation(raw, fm, fm_multi, follower, guidance, mavlink)
    if followers and follower.model != "fixed_wing":
        # each [[followers]] table's limits start from [follower]'s, but not its airframe yet:
        # refused rather than flown silently on the fixed wing
        raise ConfigError("follower.model", follower.model, '"fixed_wing" with [[followers]]')
    if mavlink.signing_key is not None:
        from companion.link.signing import parse_key

        try:
            parse_key(mavlink.signing_key)
        except (ValueError, OSError) as exc:
            raise ConfigError("mavlink.signing_key", "<hidden>", str(exc)) from None
    elif mavlink.require_signing:
        raise ConfigError("mavlink.require_signing", True, "needs mavlink.signing_key")
    return Config(
        scenario=scenario, mavlink=mavlink, source=source, followers=followers, formation=formation
    )


def _leader(raw: dict, sc: dict) -> tuple[tuple[LeaderTurn, ...], float | None]:
    """`[leader]`: the offline leader's turns, validated as sitl_stub validates its own."""
    table = raw.get("leader", {})
    if not isinstance(table, dict):
        raise ConfigError("leader", table, "a table")
    table = dict(table)
    value = table.pop("turns", [])
    rest = _section({"leader": table}, "leader")
    shape = "a list of {time = S, course_change_deg = DEG} tables"
    if not isinstance(value, list):
        raise ConfigError("leader.turns", value, shape)
    turns = []
    for i, item in enumerate(value):
        where = f"leader.turns[{i}]"
        if not isinstance(item, dict) or set(item) != {"time", "course_change_deg"}:
            raise ConfigError(where, item, "a table with exactly time and course_change_deg")
        for key, lo, hi in (("time", 0.0, 1e7), ("course_change_deg", -3600.0, 3600.0)):
            v = item[key]
            if isinstance(v, bool) or not isinstance(v, int | float) or not lo <= v <= hi:
                raise ConfigError(f"{where}.{key}", v, f"a number in [{lo:g}, {hi:g}]")
        turns.append(LeaderTurn(float(item["time"]), float(item["course_change_deg"])))
    if turns and sc.get("leader_accel", 0.0) != 0.0:
        raise ConfigError(
            "scenario.leader_accel", sc["leader_accel"], "0 when [leader] turns are given"
        )
    return tuple(sorted(turns, key=lambda t: t.time)), rest.get("turn_rate_deg_s")


def _formation(
    raw: dict, fm: dict, fm_multi: dict, follower: FollowerLimits, guidance: GuidanceParams,
    mavlink: MavlinkConfig,
) -> tuple[tuple[FollowerConfig, ...], FormationSettings]:
    """`[[followers]]` and the formation keys of `[formation]` (interfaces.md "Several
    followers"). Without `[[followers]]` the result is empty and nothing else changes."""
    min_sep = fm_multi.get("min_separation", 15.0)
    abort = fm_multi.get("separation_abort")
    if abort is not None and abort > min_sep:
        raise ConfigError(
            "formation.separation_abort", abort, f"a number > 0 and <= min_separation = {min_sep:g}"
        )
    settings = FormationSettings(
        engagement_time=fm.get("engagement_time", "min"),
        min_separation=min_sep,
        separation_abort=abort,
        assign=fm_multi.get("assign", "fixed"),
        on_follower_loss=fm_multi.get("on_follower_loss", "continue"),
        loiter_radius=fm_multi.get("loiter_radius", 60.0),
        failsafe_altitude_step=fm_multi.get("failsafe_altitude_step", 0.0),
    )
    if "followers" not in raw:
        return (), settings
    tables = raw["followers"]
    if not isinstance(tables, list) or not tables:
        raise ConfigError("followers", tables, "an array of tables ([[followers]]), at least one")
    for key in ("forward_clearance", "lateral_clearance"):
        if key in fm:
            raise ConfigError(
                f"formation.{key}", fm[key], "set per follower in [[followers]] when they are given"
            )
    if guidance.k is not None:
        raise ConfigError(
            "guidance.k", guidance.k,
            "not with [[followers]]: each follower's k follows from the shared engagement time",
        )
    out: list[FollowerConfig] = []
    seen: dict[int, int] = {}
    for i, table in enumerate(tables):
        where = f"followers[{i}]"
        if not isinstance(table, dict):
            raise ConfigError(where, table, "a table with sysid, forward_clearance, lateral_clearance")
        vals = {}
        for key, value in table.items():
            spec = _BY_PATH.get(f"followers.{key}")
            if spec is None:
                known = ", ".join(k.name for k in KEYS if k.section == "followers")
                raise ConfigError(f"{where}.{key}", value, f"unknown key; followers take: {known}")
            vals[key] = _check(spec, value, f"{where}.{key}")
        for key in ("sysid", "forward_clearance", "lateral_clearance"):
            if key not in vals:
                raise ConfigError(f"{where}.{key}", None, "required")
        sysid = vals["sysid"]
        if sysid in seen:
            raise ConfigError(
                f"{where}.sysid", sysid, f"unique; followers[{seen[sysid]}] has it already"
            )
        if sysid == mavlink.leader_sysid:
            raise ConfigError(f"{where}.sysid", sysid, "not the leader's (mavlink.leader_sysid)")
        seen[sysid] = i
        limits = FollowerLimits(
            **{k: vals[k] if vals.get(k) is not None else getattr(follower, k) for k in _LIMIT_KEYS}
        )
        if limits.max_speed <= limits.stall_speed:
            raise ConfigError(
                f"{where}.max_speed", limits.max_speed,
                f"must exceed stall_speed = {limits.stall_speed:g}",
            )
        out.append(
            FollowerConfig(
                sysid=sysid,
                connection=vals.get("connection") or mavlink.follower,
                output=vals.get("output") or mavlink.output,
                forward_clearance=vals["forward_clearance"],
                lateral_clearance=vals["lateral_clearance"],
                limits=limits,
                x0=vals.get("x0"),
                y0=vals.get("y0"),
            )
        )
    return tuple(out), settings


def read_toml(path: str | Path) -> dict[str, Any]:
    """The parsed TOML document; ConfigError naming the file when unreadable or invalid."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError("CONFIG", str(p), f"a readable TOML file ({exc.strerror})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("CONFIG", str(p), f"valid TOML ({exc})") from None


def load(path: str | Path) -> Config:
    """Read and validate a TOML config; ConfigError (exit 2) on any problem."""
    return from_dict(read_toml(path), source=str(path))


def reference_markdown() -> str:
    """The README's configuration reference, generated from KEYS."""
    lines = []
    for section in SECTIONS:
        header = f"[[{section}]]" if section in ("obstacles", "followers") else f"[{section}]"
        lines += [
            f"#### `{header}`",
            "",
            "| key | default | unit | allowed | meaning |",
            "|---|---|---|---|---|",
        ]
        for k in KEYS:
            if k.section != section:
                continue
            default = (
                "required"
                if k.default is None and k.path in _REQUIRED
                else ("unset" if k.default is None else repr(k.default).replace("'", '"'))
            )
            if isinstance(k.default, bool):
                default = str(k.default).lower()
            lines.append(f"| `{k.name}` | {default} | {k.unit} | {k.allowed} | {k.meaning} |")
        lines.append("")
    # [montecarlo] has range keys of its own; its table lives beside its validator.
    return "\n".join(lines) + "\n" + montecarlo_reference()


if __name__ == "__main__":
    print(reference_markdown())
