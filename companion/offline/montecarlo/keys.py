"""The keys of the `[montecarlo]` section: the range keys (the drawn inputs) and the others,
each with its unit, range and meaning, and the README reference generated from them.

Pure data with no import from the rest of the package, so that companion.config can put the
section into its reference (config -> montecarlo.keys) while settings.py validates the section
with config's ConfigError (settings -> config, keys): no cycle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class RangeKey:
    name: str
    unit: str
    lo: float
    hi: float
    lo_open: bool
    meaning: str

    @property
    def allowed(self) -> str:
        lo = f"> {self.lo:g}" if self.lo_open else f">= {self.lo:g}"
        return f"a number or a pair [lo, hi] with lo <= hi, each {lo} and <= {self.hi:g}"

    def ok(self, v: float) -> bool:
        return (v > self.lo if self.lo_open else v >= self.lo) and v <= self.hi


# The order is part of the seed's meaning: append new keys at the end.
RANGE_KEYS: tuple[RangeKey, ...] = (
    RangeKey("leader_x0", "m", -1e6, 1e6, False, "leader's initial along-track position x_l0"),
    RangeKey("leader_y0", "m", -1e6, 1e6, False, "leader's lateral position y_l0"),
    RangeKey("leader_speed", "m/s", 0.0, 200.0, True, "leader ground speed v_l"),
    RangeKey("forward_clearance", "m", -1e4, 1e4, False, "f_c of the slot"),
    RangeKey("lateral_clearance", "m", -1e4, 1e4, False, "l_c of the slot"),
    RangeKey("engagement_time", "s", 0.0, 1e6, True, 'desired t_f (a fixed value may be "min")'),
    RangeKey("wind_speed", "m/s", 0.0, 100.0, False, "wind speed (air-mass velocity magnitude)"),
    RangeKey(
        "wind_toward_deg",
        "deg",
        -360.0,
        360.0,
        False,
        "direction the air mass moves toward, clockwise from North (as [wind] north/east)",
    ),
    RangeKey(
        "initial_heading_deg",
        "deg",
        -360.0,
        360.0,
        False,
        "follower's initial heading, clockwise from North (kinematic model)",
    ),
    RangeKey(
        "initial_speed", "m/s", 0.0, 300.0, True, "follower's initial airspeed (kinematic model)"
    ),
)
# A random leader turn ([leader] turns, sitl_stub's key and meaning: at `time` the course
# changes by the angle, ramped at the rate), drawn from a second stream of its own (settings.py)
# so that the draws of RANGE_KEYS stay what they were for every seed. Flown by the scalar
# path (the engagement core's manoeuvre re-plan); the kinematic model only.
TURN_KEYS: tuple[RangeKey, ...] = (
    RangeKey("leader_turn_time", "s", 0.0, 1e7, False, "when the leader's drawn turn starts"),
    RangeKey(
        "leader_turn_deg",
        "deg",
        -3600.0,
        3600.0,
        False,
        "the drawn turn's course change (positive: right), added to [leader] turns; "
        "needs leader_turn_time",
    ),
    RangeKey(
        "leader_turn_rate_deg_s",
        "deg/s",
        0.0,
        360.0,
        True,
        "the leader's turn rate (as [leader] turn_rate_deg_s; default the stub's 0.8 V / 25 m)",
    ),
)
ALL_RANGE_KEYS = RANGE_KEYS + TURN_KEYS
_RANGE = {k.name: k for k in ALL_RANGE_KEYS}

MODELS = ("ideal", "kinematic")


@dataclass(frozen=True)
class OtherKey:
    name: str
    kind: str  # "int", "float", "float?", "str"
    default: Any
    unit: str
    allowed: str
    meaning: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    choices: tuple[str, ...] | None = None


OTHER_KEYS: tuple[OtherKey, ...] = (
    OtherKey(
        "samples",
        "int",
        1000,
        "-",
        "an integer >= 1",
        "engagements when --n is not given",
        1,
        10**8,
    ),
    OtherKey(
        "seed",
        "int",
        0,
        "-",
        "an integer >= 0",
        "random seed when --seed is not given",
        0,
        2**63 - 1,
    ),
    OtherKey(
        "model",
        "str",
        "ideal",
        "-",
        'one of "ideal", "kinematic"',
        "follower model when --model is not given",
        choices=MODELS,
    ),
    OtherKey(
        "workers",
        "int",
        0,
        "-",
        "an integer >= 0",
        "local processes that fly the chunks (kinematic model, no scheduler); 0: one per core "
        "(os.cpu_count()), and no more than have 1500 samples each when vectorised",
        0,
        1024,
    ),
    OtherKey(
        "scheduler",
        "address",
        None,
        "-",
        '"tcp://HOST:PORT" or "tls://HOST:PORT" (port 1..65535)',
        "dask.distributed scheduler the chunks are sent to when --scheduler is not given; "
        "unset: in this machine's processes (workers)",
    ),
    OtherKey(
        "rate_hz",
        "float?",
        None,
        "Hz",
        ">= 1 and <= 100",
        "guidance rate of the kinematic model; default: mavlink.rate_hz",
        1.0,
        100.0,
    ),
    OtherKey(
        "min_stall_margin",
        "float",
        0.5,
        "m/s",
        ">= 0 and <= 100",
        "a run 'stalls' when min airspeed - stall_speed falls below this",
        0.0,
        100.0,
    ),
    OtherKey(
        "max_turn_rate_deg_s",
        "float?",
        None,
        "deg/s",
        "> 0 and <= 3600",
        "a run fails 'turn_rate' above this; default: max_speed / min_turn_radius",
        0.0,
        3600.0,
        lo_open=True,
    ),
)
OTHER_KEYS += (
    OtherKey(
        "start_jitter",
        "float",
        0.0,
        "m",
        ">= 0 and <= 1000",
        "formation campaigns ([[followers]]): each follower's start moved by a uniform offset "
        "in [-j, j] m along X and along Y, drawn from a stream of its own",
        0.0,
        1000.0,
    ),
)
_OTHER = {k.name: k for k in OTHER_KEYS}


def scheduler_address(value: Any) -> str | None:
    """The address if `value` is a dask scheduler address this command accepts, else None."""
    import re  # only when an address is checked: config imports this module on every start

    if not isinstance(value, str):
        return None
    m = re.fullmatch(r"(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):([0-9]{1,5})", value)
    if m is None or not 1 <= int(m.group(3)) <= 65535:
        return None
    return value


def reference_markdown() -> str:
    """README's `[montecarlo]` reference, from the same tables the validator reads."""
    lines = [
        "#### `[montecarlo]` (`companion montecarlo` only)",
        "",
        "Range keys take one number (held fixed) or `[lo, hi]` (uniform); left out, the value "
        "of the rest of the config is used.",
        "",
        "| key | default | unit | allowed | meaning |",
        "|---|---|---|---|---|",
    ]
    for k in ALL_RANGE_KEYS:
        lines.append(f"| `{k.name}` | the config's | {k.unit} | {k.allowed} | {k.meaning} |")
    for k in OTHER_KEYS:
        default = "unset" if k.default is None else repr(k.default).replace("'", '"')
        lines.append(f"| `{k.name}` | {default} | {k.unit} | {k.allowed} | {k.meaning} |")
    lines.append("")
    return "\n".join(lines)
