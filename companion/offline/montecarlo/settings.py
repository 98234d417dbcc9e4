"""The `[montecarlo]` section of a config, and the random draw of a campaign's engagements.

The section sits beside the usual scenario sections in one TOML file. Every *range key* takes
either one number (held fixed) or a pair `[lo, hi]` (uniform in between); a key left out keeps
the value of the rest of the config. The other keys set the campaign's defaults (the command
line overrides them) and the failure thresholds. `load_campaign` reads the file, validates the
section in the style of companion.config (ConfigError naming key, value and what is allowed)
and hands everything else to `config.from_dict`, which validates it as for any other command.

Determinism: one `numpy.random.default_rng(seed)` draws a (N x len(RANGE_KEYS)) block of
uniforms in C order, one row per engagement, always for every range key (fixed ones too). Row i
is therefore the same whatever N, the model or the number of workers, and workers receive the
drawn values, never a generator. The leader-turn keys (TURN_KEYS) are drawn likewise from a
second stream, `default_rng([seed, TURN_STREAM])`, so that adding them changed no earlier draw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.config import Config, ConfigError, from_dict, read_toml
from companion.guidance.leader import LeaderTurn
from companion.offline.montecarlo.keys import (  # noqa: F401  (MODELS, OTHER_KEYS, scheduler_address: for callers)
    _OTHER,
    _RANGE,
    ALL_RANGE_KEYS,
    MODELS,
    OTHER_KEYS,
    RANGE_KEYS,
    TURN_KEYS,
    OtherKey,
    RangeKey,
    scheduler_address,
)


@dataclass(frozen=True)
class Campaign:
    """The validated section: ranges (lo, hi) or None (= the config's own value)."""

    ranges: dict[str, tuple[float, float] | None] = field(default_factory=dict)
    engagement_time_min: bool = False  # engagement_time = "min" given in [montecarlo]
    samples: int = 1000
    seed: int = 0
    model: str = "ideal"
    workers: int = 0
    rate_hz: float | None = None
    scheduler: str | None = None
    min_stall_margin: float = 0.5
    max_turn_rate_deg_s: float | None = None
    start_jitter: float = 0.0  # m, formation campaigns only


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v))


def _check_other(spec: OtherKey, value: Any) -> Any:
    where = f"montecarlo.{spec.name}"
    if spec.kind == "address":
        if scheduler_address(value) is None:
            raise ConfigError(where, value, spec.allowed)
        return value
    if spec.kind == "str":
        if not isinstance(value, str) or (spec.choices and value not in spec.choices):
            raise ConfigError(where, value, spec.allowed)
        return value
    if not _number(value) or (spec.kind == "int" and not isinstance(value, int)):
        raise ConfigError(where, value, spec.allowed)
    v = float(value)
    if spec.lo is not None and (v < spec.lo or (spec.lo_open and v <= spec.lo)):
        raise ConfigError(where, value, spec.allowed)
    if spec.hi is not None and v > spec.hi:
        raise ConfigError(where, value, spec.allowed)
    return int(value) if spec.kind == "int" else v


def _check_range(spec: RangeKey, value: Any) -> tuple[float, float]:
    where = f"montecarlo.{spec.name}"
    if _number(value):
        lo = hi = float(value)
    elif isinstance(value, list) and len(value) == 2 and all(_number(v) for v in value):
        lo, hi = float(value[0]), float(value[1])
    else:
        raise ConfigError(where, value, spec.allowed)
    if not (spec.ok(lo) and spec.ok(hi) and lo <= hi):
        raise ConfigError(where, value, spec.allowed)
    return lo, hi


def parse_section(table: Any) -> Campaign:
    """Validate the `[montecarlo]` table (ConfigError on the first bad key)."""
    if not isinstance(table, dict):
        raise ConfigError("montecarlo", table, "a table")
    ranges: dict[str, tuple[float, float] | None] = {k.name: None for k in ALL_RANGE_KEYS}
    other: dict[str, Any] = {}
    et_min = False
    for key, value in table.items():
        if key in _RANGE:
            if key == "engagement_time" and value == "min":
                et_min = True
                continue
            ranges[key] = _check_range(_RANGE[key], value)
        elif key in _OTHER:
            other[key] = _check_other(_OTHER[key], value)
        else:
            known = ", ".join([k.name for k in ALL_RANGE_KEYS] + [k.name for k in OTHER_KEYS])
            raise ConfigError(f"montecarlo.{key}", value, f"unknown key; montecarlo takes: {known}")
    # A drawn turn is a time and an angle: one without the other is a mistake, not a default.
    for have, need in (
        ("leader_turn_deg", "leader_turn_time"),
        ("leader_turn_time", "leader_turn_deg"),
    ):
        if ranges[have] is not None and ranges[need] is None:
            raise ConfigError(
                f"montecarlo.{need}", None, f"a number or [lo, hi] whenever {have} is given"
            )
    return Campaign(ranges=ranges, engagement_time_min=et_min, **other)


def load_campaign(path: str | Path) -> tuple[Config, Campaign]:
    """Read CONFIG: the [montecarlo] section here, every other section by companion.config."""
    p = Path(path)
    raw = read_toml(p)
    campaign = parse_section(raw.pop("montecarlo", {}))
    cfg = from_dict(raw, source=str(p))
    f = cfg.scenario.follower
    speeds = campaign.ranges.get("initial_speed")
    if speeds is not None and speeds[1] > f.max_speed:
        raise ConfigError(
            "montecarlo.initial_speed", list(speeds), f"<= follower.max_speed = {f.max_speed:g}"
        )
    return cfg, campaign


TURN_STREAM = 1  # the leader-turn keys' stream: default_rng([seed, TURN_STREAM])


def turns_drawn(campaign: Campaign) -> bool:
    """Whether the campaign draws a leader turn (montecarlo.leader_turn_*)."""
    return campaign.ranges.get("leader_turn_deg") is not None


def base_values(cfg: Config) -> dict[str, float]:
    """The config's own value of every range key (nan: unset, i.e. the model's default)."""
    s = cfg.scenario
    f = s.follower
    return {
        "leader_x0": s.leader_x0,
        "leader_y0": s.leader_y0,
        "leader_speed": s.leader_speed,
        "forward_clearance": s.forward_clearance,
        "lateral_clearance": s.lateral_clearance,
        "engagement_time": math.nan if s.engagement_time == "min" else float(s.engagement_time),
        "wind_speed": math.hypot(s.wind_north, s.wind_east),
        "wind_toward_deg": math.degrees(math.atan2(s.wind_east, s.wind_north)),
        "initial_heading_deg": (
            math.nan if f.initial_heading_deg is None else float(f.initial_heading_deg)
        ),
        "initial_speed": math.nan if f.initial_speed is None else float(f.initial_speed),
        # No drawn turn (the config's own [leader] turns are flown as they are).
        "leader_turn_time": math.nan,
        "leader_turn_deg": 0.0,
        "leader_turn_rate_deg_s": (
            math.nan if s.leader_turn_rate_deg_s is None else float(s.leader_turn_rate_deg_s)
        ),
    }


def draw(cfg: Config, campaign: Campaign, n: int, seed: int) -> dict[str, Any]:
    """N engagements: a dict of float arrays, one per range key, plus wind_north/east.

    engagement_time is nan for "min"; initial_heading_deg / initial_speed nan for "the
    model's default".
    """
    import numpy as np

    u = np.random.default_rng(seed).random((n, len(RANGE_KEYS)))
    u_turn = np.random.default_rng([seed, TURN_STREAM]).random((n, len(TURN_KEYS)))
    return values_from_uniforms(cfg, campaign, u, u_turn)


def draw_chunks(cfg: Config, campaign: Campaign, n: int, seed: int, size: int):
    """(first index, values) for consecutive chunks of `size` engagements: the same values as
    draw(cfg, campaign, n, seed) split, since the generator's stream of doubles does not depend
    on how many are asked for at a time (one 64-bit output each)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    rng_turn = np.random.default_rng([seed, TURN_STREAM])
    for lo in range(0, n, size):
        m = min(size, n - lo)
        u = rng.random((m, len(RANGE_KEYS)))
        u_turn = rng_turn.random((m, len(TURN_KEYS)))
        yield lo, values_from_uniforms(cfg, campaign, u, u_turn)


def values_from_uniforms(cfg: Config, campaign: Campaign, u, u_turn=None) -> dict[str, Any]:
    """The drawn values of the engagements whose uniforms are the rows of u (RANGE_KEYS) and
    of u_turn (TURN_KEYS; None: the turn keys' ranges are unused, their config values kept)."""
    import numpy as np

    n = u.shape[0]
    base = base_values(cfg)
    out: dict[str, Any] = {}
    if u_turn is None:
        u_turn = np.full((n, len(TURN_KEYS)), np.nan)
    uniforms = [(key, u[:, j]) for j, key in enumerate(RANGE_KEYS)]
    uniforms += [(key, u_turn[:, j]) for j, key in enumerate(TURN_KEYS)]
    for key, col in uniforms:
        span = campaign.ranges.get(key.name)
        if key.name == "engagement_time" and campaign.engagement_time_min:
            out[key.name] = np.full(n, np.nan)
        elif span is None:
            out[key.name] = np.full(n, base[key.name])
        else:
            lo, hi = span
            out[key.name] = lo + (hi - lo) * col
    s = cfg.scenario
    if campaign.ranges.get("wind_speed") is None and campaign.ranges.get("wind_toward_deg") is None:
        out["wind_north"] = np.full(n, s.wind_north)
        out["wind_east"] = np.full(n, s.wind_east)
    else:
        d = np.radians(out["wind_toward_deg"])
        out["wind_north"] = out["wind_speed"] * np.cos(d)
        out["wind_east"] = out["wind_speed"] * np.sin(d)
    return out


def sample_scenario(cfg: Config, samples: dict[str, Any], i: int):
    """The scalar Scenario of engagement i (for make_plan / simulate_*)."""
    return scenario_of(cfg.scenario, samples, i)


def scenario_of(s, samples: dict[str, Any], i: int):
    """sample_scenario on the base Scenario `s` (what kinematic.fly holds)."""
    from dataclasses import replace

    def v(key: str) -> float:
        return float(samples[key][i])

    turns, rate = s.leader_turns, s.leader_turn_rate_deg_s
    if "leader_turn_time" in samples:
        when, angle, r = v("leader_turn_time"), v("leader_turn_deg"), v("leader_turn_rate_deg_s")
        if math.isfinite(when) and angle != 0.0:
            turns = tuple(sorted(turns + (LeaderTurn(when, angle),), key=lambda tr: tr.time))
        if math.isfinite(r):
            rate = r

    t_f = v("engagement_time")
    heading, speed = v("initial_heading_deg"), v("initial_speed")
    follower = replace(
        s.follower,
        initial_heading_deg=None if math.isnan(heading) else heading,
        initial_speed=None if math.isnan(speed) else speed,
    )
    return replace(
        s,
        leader_x0=v("leader_x0"),
        leader_y0=v("leader_y0"),
        leader_speed=v("leader_speed"),
        forward_clearance=v("forward_clearance"),
        lateral_clearance=v("lateral_clearance"),
        engagement_time="min" if math.isnan(t_f) else t_f,
        follower=follower,
        wind_north=v("wind_north"),
        wind_east=v("wind_east"),
        leader_turns=turns,
        leader_turn_rate_deg_s=rate,
    )
