"""A campaign: draw N engagements, fly them with one model, collect per-sample arrays and
statistics (the JSON of `companion montecarlo`)."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import Config
from . import ideal
from .scalar import FIELDS, run_many
from .settings import RANGE_KEYS, Campaign, draw

CHUNK = 2500  # vectorised samples per step (memory, and a progress bar that moves)
FAILURES = ("infeasible", "not_reached", "stall", "turn_rate")
STAT_FIELDS = (
    ("engagement_time_error_pct", "%"),
    ("engagement_time_error_s", "s"),
    ("terminal_error", "m"),
    ("terminal_distance", "m"),
    ("max_turn_rate_deg_s", "deg/s"),
    ("stall_margin", "m/s"),
    ("min_speed", "m/s"),
    ("max_speed", "m/s"),
    ("k", "m"),
    ("engagement_time", "s"),
)


@dataclass
class Result:
    model: str
    n: int
    seed: int
    workers: int
    samples: dict[str, np.ndarray]  # the drawn inputs
    arrays: dict[str, np.ndarray]  # per-sample outcomes
    limits: dict[str, float]
    scalar_samples: int = 0  # samples the vectorised model handed to make_plan/simulate_ideal
    timing: dict[str, float] = field(default_factory=dict)


def _ideal(
    cfg: Config, samples: dict, progress: Callable[[int], None] | None, workers: int
) -> tuple[dict, int]:
    s = cfg.scenario
    n = samples["leader_x0"].size
    arrays = {name: np.full(n, np.nan) for name in FIELDS}
    arrays["feasible"] = np.zeros(n, dtype=bool)
    arrays["reached"] = np.zeros(n, dtype=bool)
    arrays["reason"] = np.full(n, "", dtype=object)
    fallback: list[int] = []
    for lo in range(0, n, CHUNK):
        sl = slice(lo, min(lo + CHUNK, n))
        part = {key: samples[key][sl] for key in samples}
        p = ideal.plan(
            s,
            part["leader_x0"],
            part["leader_y0"],
            part["leader_speed"],
            part["forward_clearance"],
            part["lateral_clearance"],
            part["engagement_time"],
        )
        fl = ideal.fly(s, p, part["leader_speed"], part["forward_clearance"])
        for name in ("k", "engagement_time", "feasible", "reason"):
            arrays[name][sl] = p[name]
        for name in (
            "engagement_time_actual",
            "terminal_error",
            "terminal_distance",
            "max_turn_rate_deg_s",
            "min_speed",
            "max_speed",
            "max_curvature",
            "reached",
        ):
            arrays[name][sl] = fl[name]
        arrays["min_airspeed"][sl] = fl["min_speed"]  # no wind in the ideal model
        arrays["k"][sl] = np.where(p["feasible"], p["k"], np.nan)
        fallback += [lo + int(j) for j in np.nonzero(fl["scalar"])[0]]
        if progress:
            progress(sl.stop - sl.start - int(np.count_nonzero(fl["scalar"])))
    if fallback:
        pool = workers if len(fallback) > 64 else 1
        rows = run_many(cfg, samples, fallback, "ideal", 20.0, pool, progress)
        _put_rows(arrays, rows)
    return arrays, len(fallback)


def _put_rows(arrays: dict, rows: dict[int, dict]) -> None:
    for i, row in rows.items():
        for name, value in row.items():
            arrays[name][i] = math.nan if value is None else value


def run_campaign(
    cfg: Config,
    campaign: Campaign,
    n: int,
    seed: int,
    model: str,
    workers: int = 0,
    progress: Callable[[int], None] | None = None,
) -> Result:
    """Draw and fly N engagements (workers 0: one per core; used by the kinematic model)."""
    import time

    t0 = time.perf_counter()
    workers = workers or os.cpu_count() or 1
    samples = draw(cfg, campaign, n, seed)
    t1 = time.perf_counter()
    s = cfg.scenario
    if model == "ideal":
        arrays, n_scalar = _ideal(cfg, samples, progress, workers)
    else:
        rate = campaign.rate_hz if campaign.rate_hz is not None else cfg.mavlink.rate_hz
        arrays = {name: np.full(n, np.nan) for name in FIELDS}
        arrays["feasible"] = np.zeros(n, dtype=bool)
        arrays["reached"] = np.zeros(n, dtype=bool)
        arrays["reason"] = np.full(n, "", dtype=object)
        _put_rows(arrays, run_many(cfg, samples, range(n), model, rate, workers, progress))
        n_scalar = n
    t2 = time.perf_counter()
    f = s.follower
    turn_limit = (
        campaign.max_turn_rate_deg_s
        if campaign.max_turn_rate_deg_s is not None
        else math.degrees(f.max_speed / f.min_turn_radius)
    )
    with np.errstate(invalid="ignore"):
        arrays["engagement_time_error_s"] = (
            arrays["engagement_time_actual"] - arrays["engagement_time"]
        )
        arrays["engagement_time_error_pct"] = (
            100.0 * arrays["engagement_time_error_s"] / arrays["engagement_time"]
        )
        arrays["stall_margin"] = arrays["min_airspeed"] - f.stall_speed
        feasible = arrays["feasible"].astype(bool)
        arrays["fail_infeasible"] = ~feasible
        arrays["fail_not_reached"] = feasible & ~arrays["reached"].astype(bool)
        arrays["fail_stall"] = feasible & (arrays["stall_margin"] < campaign.min_stall_margin)
        arrays["fail_turn_rate"] = feasible & (arrays["max_turn_rate_deg_s"] > turn_limit)
    arrays["reason"] = np.array([str(r) for r in arrays["reason"]], dtype=object)
    return Result(
        model=model,
        n=n,
        seed=seed,
        workers=workers,
        samples=samples,
        arrays=arrays,
        limits={
            "stall_speed": f.stall_speed,
            "min_stall_margin": campaign.min_stall_margin,
            "max_turn_rate_deg_s": turn_limit,
        },
        scalar_samples=n_scalar,
        timing={"draw_s": t1 - t0, "fly_s": t2 - t1, "total_s": time.perf_counter() - t0},
    )


def describe(values: np.ndarray) -> dict[str, Any]:
    """count, mean, std (population), min, p5, p25, p50, p75, p95, max, max_abs of the finite
    values (null when there are none)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {
            "count": 0,
            **{
                k: None
                for k in ("mean", "std", "min", "p5", "p25", "p50", "p75", "p95", "max", "max_abs")
            },
        }
    p = np.percentile(v, [5, 25, 50, 75, 95])
    return {
        "count": int(v.size),
        "mean": float(np.mean(v)),
        "std": float(np.std(v)),
        "min": float(np.min(v)),
        "p5": float(p[0]),
        "p25": float(p[1]),
        "p50": float(p[2]),
        "p75": float(p[3]),
        "p95": float(p[4]),
        "max": float(np.max(v)),
        "max_abs": float(np.max(np.abs(v))),
    }


def statistics(result: Result, config_path: str | None = None) -> dict[str, Any]:
    """The JSON object of `companion montecarlo --json` (timing under "timing" only)."""
    a = result.arrays
    reached = a["reached"].astype(bool)
    feasible = a["feasible"].astype(bool)
    any_fail = np.zeros(result.n, dtype=bool)
    for name in FAILURES:
        any_fail |= a[f"fail_{name}"]
    reasons = sorted({r for r in a["reason"] if r})
    stats: dict[str, Any] = {}
    for name, unit in STAT_FIELDS:
        # Arrival-dependent figures over the runs that arrived; the rest over feasible runs.
        mask = reached if name.startswith("engagement_time_error") else feasible
        stats[name] = dict(describe(a[name][mask]), unit=unit)
    ranges = {}
    for key in RANGE_KEYS:
        v = result.samples[key.name]
        finite = v[np.isfinite(v)]
        ranges[key.name] = [float(finite.min()), float(finite.max())] if finite.size else None
    return {
        "model": result.model,
        "n": result.n,
        "seed": result.seed,
        "config": config_path,
        "feasible": int(feasible.sum()),
        "reached": int(reached.sum()),
        "failed": int(any_fail.sum()),
        "failures": {name: int(a[f"fail_{name}"].sum()) for name in FAILURES},
        "infeasible_by": {r: int(np.sum(a["reason"] == r)) for r in reasons},
        "limits": result.limits,
        "engagement_time_error_pct": stats["engagement_time_error_pct"],
        "terminal_error": stats["terminal_error"],
        "max_turn_rate_deg_s": stats["max_turn_rate_deg_s"],
        "stall_margin": stats["stall_margin"],
        "statistics": stats,
        "sampled_ranges": ranges,
        "scalar_samples": result.scalar_samples,
        # How the run went, not what it found: differs between runs and worker counts.
        "timing": {"workers": result.workers, **{k: round(v, 6) for k, v in result.timing.items()}},
    }


def per_sample_table(result: Result) -> tuple[list[str], list[list[Any]]]:
    """Columns and rows of samples.csv: the drawn inputs, then the outcomes."""
    inputs = [k.name for k in RANGE_KEYS] + ["wind_north", "wind_east"]
    outputs = [
        "feasible",
        "reason",
        "k",
        "engagement_time",
        "reached",
        "engagement_time_actual",
        "engagement_time_error_s",
        "engagement_time_error_pct",
        "terminal_error",
        "terminal_distance",
        "max_turn_rate_deg_s",
        "min_speed",
        "max_speed",
        "min_airspeed",
        "stall_margin",
        "max_curvature",
    ] + [f"fail_{f}" for f in FAILURES]
    cols = ["index"] + inputs + outputs
    rows = []
    for i in range(result.n):
        row: list[Any] = [i]
        row += [result.samples[c][i] for c in inputs]
        row += [result.arrays[c][i] for c in outputs]
        rows.append(row)
    return cols, rows
