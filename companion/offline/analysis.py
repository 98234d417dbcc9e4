"""Studies built from the planner and the simulator: the paper's Figure 15 sweep, the
feasibility curves of Figures 7 and 8, and the side-by-side comparison with Lee et al."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from companion.guidance import feasibility as feas
from companion.guidance.plan import Plan, make_plan
from companion.guidance.scenario import Scenario
from companion.offline.simulate import SimulationResult, simulate_ideal, simulate_kinematic


def sweep_k(
    scenario: Scenario,
    k_values: Sequence[float],
    rate_hz: float = 20.0,
    progress: Callable[[int], None] | None = None,
) -> list[tuple[float, float | None, float | None]]:
    """(k, planned t_f, e_t %) of the kinematic model for each k (the paper's Figure 15)."""
    out = []
    for k in k_values:
        plan = make_plan(replace(scenario, guidance=replace(scenario.guidance, k=float(k))))
        if not plan.feasible:
            out.append((float(k), None, None))
        else:
            res = simulate_kinematic(plan, rate_hz=rate_hz)
            out.append((float(k), plan.engagement_time, res.engagement_time_error_pct))
        if progress:
            progress(1)
    return out


def feasibility_curves(
    scenario: Scenario,
    k: float,
    r_values: Sequence[float],
    v_stall_values: Sequence[float],
    r_for_stall_sweep: float = 2.0,
) -> dict:
    """Figures 7 and 8: x_l0,max (Algorithm 2) and the follower's maximum speed vs r, and
    x_l0,min [38] vs r and vs v_stall, for the scenario's Y, f_c and k_v and the given k."""
    g = scenario.guidance
    big_y = abs(scenario.y_final)
    leader = make_plan(scenario).leader
    x_max, v_max, x_min_r = [], [], []
    for r in r_values:
        xm = feas.leader_x0_max(
            k, big_y, scenario.forward_clearance, leader, r, g.kv, g.position_tolerance
        )
        x_max.append(xm)
        lead = replace(leader, x0=xm)
        env = feas.speed_envelope(
            k, big_y, scenario.forward_clearance, lead, r, g.kv, t_end=200.0, samples=2001
        )
        v_max.append(env.max_speed)
        x_min_r.append(
            feas.leader_x0_min(
                k,
                big_y,
                scenario.forward_clearance,
                scenario.leader_speed,
                r,
                g.kv,
                scenario.follower.stall_speed,
            )
        )
    x_min_v = [
        feas.leader_x0_min(
            k, big_y, scenario.forward_clearance, scenario.leader_speed, r_for_stall_sweep, g.kv, vs
        )
        for vs in v_stall_values
    ]

    def clean(v: list[float]) -> list[float | None]:
        return [x if math.isfinite(x) else None for x in v]

    return {
        "r": list(map(float, r_values)),
        "x_l0_max": clean(x_max),
        "follower_max_speed": clean(v_max),
        "x_l0_min_vs_r": clean(x_min_r),
        "v_stall": list(map(float, v_stall_values)),
        "x_l0_min_vs_v_stall": clean(x_min_v),
        "params": {
            "y_final": scenario.y_final,
            "forward_clearance": scenario.forward_clearance,
            "k": k,
            "kv": g.kv,
            "v_stall": scenario.follower.stall_speed,
            "r_for_stall_sweep": r_for_stall_sweep,
        },
    }


def default_feasibility_grid() -> tuple[np.ndarray, np.ndarray]:
    return np.linspace(0.5, 20.0, 40), np.linspace(2.0, 12.0, 41)


def lee_comparison(plan: Plan, model: str = "ideal") -> list[tuple[str, Plan, SimulationResult]]:
    """Lee et al. at its k beside the proposed method on its two limiting paths (k_l, k_u of
    [52]) for the first obstacle that has them (paper-cases.md, "Comparison with Lee et al.")."""
    s = plan.scenario
    runs: list[tuple[str, Plan, SimulationResult]] = []
    for lim in plan.obstacle_limits:
        for label, k in (("proposed k_l", lim.k_l), ("proposed k_u", lim.k_u)):
            if k is None:
                continue
            p = make_plan(replace(s, guidance=replace(s.guidance, k=k)))
            if not p.feasible:
                continue
            res = simulate_ideal(p) if model == "ideal" else simulate_kinematic(p)
            runs.append((f"{label} = {k:.2f} m", p, res))
        if runs:
            break
    runs.append(
        (f"Lee et al. k = {s.guidance.lee_k:g} m", plan, simulate_kinematic(plan, guidance="lee"))
    )
    return runs
