"""One engagement at a time: make_plan + simulate_kinematic (or simulate_ideal), in parallel.

Workers receive the drawn values (settings.draw) and the base Config, never a random
generator, and the parent puts each result back at its sample index, so the campaign's
arrays are identical for any number of workers. The pool is the standard library's
ProcessPoolExecutor over chunks of sample indices.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from companion.config import Config
from companion.offline.montecarlo.fields import FIELDS
from companion.offline.montecarlo.settings import sample_scenario


def run_one(cfg: Config, samples: dict[str, Any], i: int, model: str, rate_hz: float) -> dict:
    """Plan and fly engagement i; a dict of FIELDS plus feasible / reason / reached."""
    import numpy as np

    from companion.guidance.plan import make_plan
    from companion.offline.simulate import simulate_ideal, simulate_kinematic

    plan = make_plan(sample_scenario(cfg, samples, i))
    row: dict[str, Any] = {name: math.nan for name in FIELDS}
    row.update(feasible=plan.feasible, reason="", reached=False)
    if not plan.feasible:
        row["reason"] = plan.refusal_code.value
        return row
    res = simulate_ideal(plan) if model == "ideal" else simulate_kinematic(plan, rate_hz=rate_hz)
    tr = res.trace
    t_f = plan.engagement_time
    d_tf = float(np.interp(t_f, tr.t, tr.closing_distance)) if t_f is not None else math.nan
    if model == "ideal" and t_f is not None and plan.k is not None:
        # The ideal state at t_f exactly (not interpolated): the closed form.
        from companion.guidance.speed import error_after

        s = plan.scenario
        lead = plan.leader
        e = float(
            error_after(
                s.leader_x0 - s.forward_clearance,
                lead.x(t_f) - lead.x0,
                s.guidance.speed_advantage,
                s.guidance.kv,
            )
        )
        x = lead.x(t_f) - s.forward_clearance - e
        d_tf = math.hypot(e, plan.big_y * math.exp(-x / plan.k))
    airspeed = tr.extra.get("airspeed")
    row.update(
        k=plan.k,
        engagement_time=t_f,
        reached=res.reached,
        engagement_time_actual=(
            res.engagement_time_actual if res.engagement_time_actual is not None else math.nan
        ),
        terminal_error=d_tf,
        terminal_distance=res.terminal_distance,
        max_turn_rate_deg_s=res.max_turn_rate_deg_s,
        min_speed=res.min_speed,
        max_speed=res.max_speed,
        min_airspeed=float(np.min(airspeed)) if airspeed is not None else res.min_speed,
        max_curvature=res.max_curvature,
        # The core's own report of a moved instant (a turning leader); the ideal model keeps it.
        arrival_slip_s=float(res.core.get("arrival_slip_s", 0.0)) if res.core else 0.0,
    )
    return row


def _chunk(
    cfg: Config, samples: dict[str, Any], indices: Sequence[int], model: str, rate_hz: float
) -> list[tuple[int, dict]]:
    return [(i, run_one(cfg, samples, i, model, rate_hz)) for i in indices]


def run_many(
    cfg: Config,
    samples: dict[str, Any],
    indices: Sequence[int],
    model: str,
    rate_hz: float,
    workers: int,
    progress: Callable[[int], None] | None = None,
) -> dict[int, dict]:
    """run_one for every index, on `workers` processes (1: in this process)."""
    indices = list(indices)
    out: dict[int, dict] = {}
    if workers <= 1 or len(indices) <= 1:
        for i in indices:
            out[i] = run_one(cfg, samples, i, model, rate_hz)
            if progress:
                progress(1)
        return out
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # Small chunks keep the cores busy to the end and the progress bar moving; each chunk
    # carries only its own rows of the drawn values.
    size = max(1, min(16, len(indices) // (workers * 4)))
    chunks = [indices[j : j + size] for j in range(0, len(indices), size)]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = []
        for ch in chunks:
            part = {key: {i: values[i] for i in ch} for key, values in samples.items()}
            futures.append(pool.submit(_chunk, cfg, part, ch, model, rate_hz))
        for fut in as_completed(futures):
            rows = fut.result()
            for i, row in rows:
                out[i] = row
            if progress:
                progress(len(rows))
    return out
