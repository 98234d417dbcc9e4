"""Formation campaigns: random engagements of several followers (a config with `[[followers]]`,
guidance.md section 11), planned by `guidance.formation.plan_formation` and flown by
`formation_cli.simulate_formation`, both called as they are.

Each engagement draws the leader's geometry, speed, the shared t_f and the wind from the
`[montecarlo]` ranges (the first stream of settings.py, so a seed means what it means for one
follower) and, with `start_jitter = j`, moves every follower's start by a uniform offset in
[-j, j] m along X and Y, drawn from a stream of its own (`default_rng([seed, JITTER_STREAM])`,
chunk by chunk like the first). Per sample it records whether the formation plan was refused
and why ("separation": no shared t_f keeps every pair min_separation apart, or the slots
themselves are too close; "follower": a follower's own achievable set, or their intersection),
and for the flown ones each pair's minimum separation over the flight (the leader included),
the arrival spread (latest minus earliest follower arrival) and the worst follower's e_t.

The single-follower keys that a formation gives per follower (the slot, the follower's start
heading and speed) and the drawn leader turn are refused here: each follower's slot and start
come from its `[[followers]]` table. Samples are independent and each chunk is one pure task on
its drawn values (campaign._ordered / _executor run them), so the per-sample results are the
same for any chunk size and executor.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from itertools import combinations
from typing import Any

import numpy as np

from companion.config import Config, ConfigError
from companion.offline.montecarlo.settings import Campaign, draw_chunks

JITTER_STREAM = 2  # the start offsets' stream: default_rng([seed, JITTER_STREAM])
CHUNK = 4  # engagements per task: each costs a formation plan and F flights
# Keys of one follower that a formation sets per follower in [[followers]] (or cannot fly).
NOT_IN_FORMATION = (
    "forward_clearance",
    "lateral_clearance",
    "initial_heading_deg",
    "initial_speed",
    "leader_turn_time",
    "leader_turn_deg",
    "leader_turn_rate_deg_s",
)
SEPARATION, FOLLOWER = "separation", "follower"  # why a formation plan is refused


def vehicle_names(cfg: Config) -> list[str]:
    """The leader and each follower as guidance.formation names them (FollowerSpec.name)."""
    return ["leader"] + [f"follower {f.sysid}" for f in cfg.followers]


def pair_column(a: str, b: str) -> str:
    """The per-sample column of a pair's minimum separation, e.g. sep_leader_follower2."""
    return "sep_" + a.replace(" ", "") + "_" + b.replace(" ", "")


def pairs(cfg: Config) -> list[tuple[str, str]]:
    """Every pair of vehicles, in separation.pair_indices order (leader first)."""
    return list(combinations(vehicle_names(cfg), 2))


def check(cfg: Config, campaign: Campaign, model: str) -> None:
    """ConfigError for what a formation campaign cannot draw."""
    for key in NOT_IN_FORMATION:
        if campaign.ranges.get(key) is not None:
            raise ConfigError(
                f"montecarlo.{key}",
                list(campaign.ranges[key]),
                "not drawn in a formation campaign: each follower's slot and start are its "
                "[[followers]] table's (montecarlo.start_jitter moves the starts)",
            )
    if cfg.scenario.leader_turns:
        raise ConfigError(
            "leader.turns",
            [[t.time, t.course_change_deg] for t in cfg.scenario.leader_turns],
            "a straight leader in a formation campaign",
        )


def draw_formation_chunks(cfg: Config, campaign: Campaign, n: int, seed: int, size: int):
    """settings.draw_chunks plus each follower's start offsets start_dx_<i>, start_dy_<i>."""
    n_f = len(cfg.followers)
    rng = np.random.default_rng([seed, JITTER_STREAM])
    j = campaign.start_jitter
    for lo, part in draw_chunks(cfg, campaign, n, seed, size):
        u = rng.random((part["leader_x0"].size, 2 * n_f))
        for i in range(n_f):
            part[f"start_dx_{i}"] = j * (2.0 * u[:, 2 * i] - 1.0)
            part[f"start_dy_{i}"] = j * (2.0 * u[:, 2 * i + 1] - 1.0)
        yield lo, part


def fly_one(cfg: Config, part: dict[str, np.ndarray], i: int, model: str, rate_hz: float) -> dict:
    """Plan and fly engagement i of a chunk: one row of the per-sample table."""
    from companion.guidance.formation import plan_formation
    from companion.offline.formation_cli import simulate_formation, specs_of

    def v(key: str) -> float:
        return float(part[key][i])

    t_f = v("engagement_time")
    t_f_req: float | str = cfg.formation.engagement_time if math.isnan(t_f) else t_f
    base = replace(
        cfg.scenario,
        leader_x0=v("leader_x0"),
        leader_y0=v("leader_y0"),
        leader_speed=v("leader_speed"),
        wind_north=v("wind_north"),
        wind_east=v("wind_east"),
        engagement_time=t_f_req,
    )
    specs = [
        replace(s, x0=s.x0 + v(f"start_dx_{j}"), y0=s.y0 + v(f"start_dy_{j}"))
        for j, s in enumerate(specs_of(cfg))
    ]
    fplan = plan_formation(base, specs, replace(cfg.formation, engagement_time=t_f_req))
    row: dict[str, Any] = {
        "feasible": fplan.feasible,
        "refused": "",
        "binding": " / ".join(fplan.binding),
        "engagement_time": math.nan,
        "reached": False,
        "arrival_spread_s": math.nan,
        "min_separation": math.nan,
        "planned_min_separation": math.nan,
        "separation_breached": False,
        "engagement_time_error_pct_worst": math.nan,
    }
    row.update({pair_column(a, b): math.nan for a, b in pairs(cfg)})
    if not fplan.feasible:
        by_separation = fplan.planned_separation is not None or not fplan.slot_separation.ok
        row["refused"] = SEPARATION if by_separation else FOLLOWER
        return row
    sim = simulate_formation(fplan, model=model, rate_hz=rate_hz)
    rep = sim.tracks.separation
    for p in rep.pairs:
        row[pair_column(p.a, p.b)] = p.distance
    arrivals = [r.engagement_time_actual for r in sim.results]
    reached = all(a is not None for a in arrivals)
    t_plan = float(fplan.engagement_time)
    row.update(
        engagement_time=t_plan,
        reached=reached,
        arrival_spread_s=sim.arrival_spread_s if sim.arrival_spread_s is not None else math.nan,
        min_separation=rep.distance,
        planned_min_separation=fplan.planned_separation.distance,
        separation_breached=not rep.ok,
        engagement_time_error_pct_worst=(
            max(100.0 * (a - t_plan) / t_plan for a in arrivals) if reached else math.nan
        ),
    )
    return row


def columns(cfg: Config) -> list[str]:
    """The outcome columns of a formation campaign's per-sample table, in order."""
    return [
        "feasible",
        "refused",
        "binding",
        "engagement_time",
        "reached",
        "arrival_spread_s",
        "min_separation",
        "planned_min_separation",
        "separation_breached",
        "engagement_time_error_pct_worst",
    ] + [pair_column(a, b) for a, b in pairs(cfg)]


class _Task:
    """One chunk of a formation campaign (picklable for processes and dask)."""

    def __init__(self, cfg: Config, model: str, rate_hz: float) -> None:
        self.args = (cfg, model, rate_hz)

    def __call__(self, part: dict) -> dict:
        cfg, model, rate_hz = self.args
        m = part["leader_x0"].size
        rows = [fly_one(cfg, part, i, model, rate_hz) for i in range(m)]
        return {c: np.array([r[c] for r in rows], dtype=_dtype(rows[0][c])) for c in columns(cfg)}


def _dtype(value: Any):
    if isinstance(value, bool):
        return bool
    if isinstance(value, str):
        return object
    return float


@dataclass
class FormationResult:
    model: str
    n: int
    seed: int
    workers: int
    followers: int
    min_separation: float
    pairs: list[tuple[str, str]]
    samples: dict[str, np.ndarray]  # drawn inputs, start offsets included
    arrays: dict[str, np.ndarray]  # per-sample outcomes (columns())
    executor: str = "in-process"
    scheduler: str | None = None
    timing: dict[str, float] = field(default_factory=dict)


def run_formation_campaign(
    cfg: Config,
    campaign: Campaign,
    n: int,
    seed: int,
    model: str,
    workers: int = 1,
    progress=None,
    scheduler: str | None = None,
    chunk_size: int | None = None,
) -> FormationResult:
    """Draw and fly N formation engagements (every sample by the scalar path: a formation plan
    and one single-follower simulation per follower)."""
    import time

    from companion.offline.montecarlo.campaign import _executor, _ordered

    check(cfg, campaign, model)
    t0 = time.perf_counter()
    workers = workers or os.cpu_count() or 1
    rate = campaign.rate_hz if campaign.rate_hz is not None else cfg.mavlink.rate_hz
    make_submit, wait_any, close, used, label = _executor(workers, scheduler)
    fn = _Task(cfg, model, rate)
    submit = make_submit(fn) if make_submit else None
    size = chunk_size or CHUNK
    tasks = draw_formation_chunks(cfg, campaign, n, seed, size)
    parts, outs = [], []
    try:
        for _lo, part, out in _ordered(tasks, fn, submit, wait_any, 2 * used + 2, progress):
            parts.append(part)
            outs.append(out)
    finally:
        close()
    t1 = time.perf_counter()
    return FormationResult(
        model=model,
        n=n,
        seed=seed,
        workers=used,
        followers=len(cfg.followers),
        min_separation=cfg.formation.min_separation,
        pairs=pairs(cfg),
        samples={k: np.concatenate([p[k] for p in parts]) for k in parts[0]},
        arrays={k: np.concatenate([o[k] for o in outs]) for k in outs[0]},
        executor=label,
        scheduler=scheduler,
        timing={"fly_s": t1 - t0, "total_s": time.perf_counter() - t0},
    )


def statistics(result: FormationResult, config_path: str | None = None) -> dict[str, Any]:
    """The JSON object of `companion montecarlo --json` for a formation campaign."""
    from companion.offline.montecarlo.campaign import describe

    a = result.arrays
    feasible, reached = a["feasible"], a["reached"] & a["feasible"]
    refused_sep = a["refused"] == SEPARATION
    refused_fol = a["refused"] == FOLLOWER
    return {
        "model": result.model,
        "n": result.n,
        "seed": result.seed,
        "config": config_path,
        "formation": {
            "followers": result.followers,
            "min_separation": result.min_separation,
        },
        "feasible": int(feasible.sum()),
        "reached": int(reached.sum()),
        "refused_separation": int(refused_sep.sum()),
        "refused_separation_fraction": float(refused_sep.sum()) / result.n,
        "refused_follower": int(refused_fol.sum()),
        "separation_breached": int((a["separation_breached"] & feasible).sum()),
        "arrival_spread_s": dict(describe(a["arrival_spread_s"][reached]), unit="s"),
        "engagement_time_error_pct_worst": dict(
            describe(a["engagement_time_error_pct_worst"][reached]), unit="%"
        ),
        "min_separation": dict(describe(a["min_separation"][feasible]), unit="m"),
        "planned_min_separation": dict(describe(a["planned_min_separation"][feasible]), unit="m"),
        "pairs": {
            f"{p} / {q}": dict(describe(a[pair_column(p, q)][feasible]), unit="m")
            for p, q in result.pairs
        },
        "timing": {
            "workers": result.workers,
            "executor": result.executor,
            **({"scheduler": result.scheduler} if result.scheduler else {}),
            **{k: round(v, 6) for k, v in result.timing.items()},
        },
    }


def text(stats: dict) -> str:
    """The text summary of a formation campaign."""

    def f(v, fmt=".4g"):
        return "-" if v is None else f"{v:{fmt}}"

    fm = stats["formation"]
    lines = [
        f"formation of {fm['followers']} followers, {stats['model']} model, N = {stats['n']}, "
        f"seed {stats['seed']}: {stats['feasible']} feasible plans, {stats['reached']} with "
        f"every follower in its slot",
        f"refused for separation: {stats['refused_separation']} "
        f"({100.0 * stats['refused_separation_fraction']:.1f} %), by a follower's own limits: "
        f"{stats['refused_follower']}; flown below min_separation = {fm['min_separation']:g} m: "
        f"{stats['separation_breached']}",
        f"{'':34} {'mean':>10} {'min':>10} {'p5':>10} {'p50':>10} {'max':>10}",
    ]
    rows = [
        ("arrival spread (s)", stats["arrival_spread_s"]),
        ("worst e_t (%)", stats["engagement_time_error_pct_worst"]),
        ("min separation, flown (m)", stats["min_separation"]),
        ("min separation, planned (m)", stats["planned_min_separation"]),
    ] + [(f"  {name} (m)", d) for name, d in stats["pairs"].items()]
    for name, d in rows:
        lines.append(
            f"{name:34} {f(d['mean']):>10} {f(d['min']):>10} {f(d['p5']):>10} "
            f"{f(d['p50']):>10} {f(d['max']):>10}"
        )
    lines.append(f"wall {stats['timing']['total_s']:.3f} s")
    return "\n".join(lines)


def write_out(out_dir: str, result: FormationResult, stats: dict, cfg: Config) -> list[str]:
    """samples.parquet, samples.csv, summary.json and two histograms in out_dir."""
    import csv
    import json
    from pathlib import Path

    import pyarrow as pa
    import pyarrow.parquet as pq

    from companion.figures.montecarlo import _hist

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # The drawn t_f is the requested one (nan: "min"); the outcome engagement_time the plan's.
    inputs = [
        ("engagement_time_requested" if c == "engagement_time" else c) for c in result.samples
    ]
    names = ["index", *inputs, *columns(cfg)]
    data = [
        np.arange(result.n),
        *result.samples.values(),
        *(result.arrays[c] for c in columns(cfg)),
    ]
    arrays = [pa.array([str(x) for x in v]) if v.dtype == object else pa.array(v) for v in data]
    pq.write_table(pa.Table.from_arrays(arrays, names=names), out / "samples.parquet")
    with open(out / "samples.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        w.writerows(zip(*(v.tolist() for v in data), strict=True))
    ctx = f"formation, {result.model} model, N = {result.n}, seed {result.seed}"
    feasible = result.arrays["feasible"]
    files = [
        _hist(
            out,
            result.arrays["min_separation"][feasible],
            "minimum separation of any pair over the flight (m)",
            "Formation: closest approach per run",
            "mc_formation_min_separation",
            ctx,
            limit=(result.min_separation, f"min_separation {result.min_separation:g} m"),
        ),
        _hist(
            out,
            result.arrays["arrival_spread_s"][feasible & result.arrays["reached"]],
            "arrival spread: latest minus earliest follower (s)",
            "Formation: arrival spread per run",
            "mc_formation_arrival_spread",
            ctx,
        ),
    ]
    (out / "summary.json").write_text(json.dumps(stats, indent=1) + "\n", encoding="utf-8")
    return [str(p) for p in files] + [
        str(out / "samples.parquet"),
        str(out / "samples.csv"),
        str(out / "summary.json"),
    ]
