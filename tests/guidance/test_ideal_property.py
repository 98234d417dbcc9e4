"""Acceptance: the ideal simulation reaches the slot within 1e-6 s of the planned t_f for
Case 1 and for >= 200 random feasible scenarios (both signs of y_f, accelerating leaders).

"Feasible" is the planner's own set: x_l0 between the stall bound [38] and Algorithm 2's
x_l0,max, with Algorithm 2's |t_f - t_follower| criterion holding. The 1e-6 s agreement needs the along-track error to have decayed to ~1e-6 m by
t_f, so the random x_l0 is drawn below an Algorithm 2 boundary taken at 1e-7 s instead of the
paper's 1e-4 s (at the 1e-4 s boundary the arrival can be up to ~1e-4 s late, by definition).
"""

import math
from dataclasses import replace

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from companion.guidance import feasibility as feas
from companion.guidance.path import k_min_curvature, k_min_heading
from companion.guidance.plan import make_plan
from companion.guidance.scenario import FollowerLimits, GuidanceParams, Scenario
from companion.guidance.timing import LeaderMotion, engagement_time
from companion.offline.simulate import simulate_ideal


@pytest.mark.parametrize("t_f", [60.0, 100.0, 150.0])
def test_case1_ideal_arrival_within_1e_6_s(t_f):
    plan = make_plan(Scenario(engagement_time=t_f))
    res = simulate_ideal(plan)
    assert res.reached
    assert abs(res.engagement_time_actual - t_f) <= 1e-6
    assert res.terminal_distance == pytest.approx(0.01, abs=1e-9)


scenarios = st.fixed_dictionaries(
    {
        "y_final": st.floats(5.0, 300.0),
        "sign": st.sampled_from([1.0, -1.0]),
        "fc": st.floats(0.0, 60.0),
        "v_l": st.floats(6.0, 30.0),
        "accel": st.one_of(st.just(0.0), st.floats(-0.01, 0.05)),
        "r": st.floats(1.0, 20.0),
        "kv": st.floats(0.3, 5.0),
        "r_min": st.floats(5.0, 150.0),
        "k_factor": st.floats(1.0, 4.0),
        "x_frac": st.floats(0.0, 1.0),
    }
)


@settings(max_examples=220, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(scenarios)
def test_random_feasible_scenarios_arrive_on_time(d):
    eps = 0.01
    big_y, fc, r, kv = d["y_final"], d["fc"], d["r"], d["kv"]
    k_min = max(k_min_heading(eps, math.radians(0.01)), k_min_curvature(d["r_min"], big_y))
    k = k_min * d["k_factor"]
    leader = LeaderMotion(0.0, 0.0, d["v_l"], d["accel"])
    x_hi = feas.leader_x0_max(k, big_y, fc, leader, r, kv, eps, tolerance_s=1e-7)
    x_lo = max(feas.leader_x0_min(k, big_y, fc, d["v_l"], r, kv, 0.0), x_hi - 400.0)
    assume(math.isfinite(x_hi) and x_hi > x_lo)
    x_l0 = x_lo + d["x_frac"] * (x_hi - x_lo)
    t_f = engagement_time(k, big_y, fc, replace(leader, x0=x_l0), eps)
    # A decelerating leader must still be moving at t_f.
    assume(math.isfinite(t_f) and t_f > 1.0 and d["v_l"] + d["accel"] * t_f > 1.0)
    # A follower starting *ahead* of its slot also has to have settled by t_f (Algorithm 2's
    # |t_f - t_follower| criterion, read in both directions).
    lag = feas.arrival_lag(x_l0, k, big_y, fc, replace(leader, x0=x_l0), r, kv, eps)
    assume(abs(lag) <= 1e-7)
    y_l0 = d["sign"] * big_y + (d["sign"] * 20.0)  # y_f = y_l0 - l_c
    s = Scenario(
        leader_x0=x_l0, leader_y0=y_l0, leader_speed=d["v_l"], leader_accel=d["accel"],
        forward_clearance=fc, lateral_clearance=d["sign"] * 20.0, engagement_time=t_f,
        follower=FollowerLimits(min_turn_radius=d["r_min"], stall_speed=0.0, max_speed=1e4),
        guidance=GuidanceParams(speed_advantage=r, kv=kv),
    )
    plan = make_plan(s)
    assert plan.feasible, plan.refusal
    assert plan.y_final == pytest.approx(d["sign"] * big_y)
    res = simulate_ideal(plan)
    assert res.reached
    assert abs(res.engagement_time_actual - plan.engagement_time) <= 1e-6
    assert res.max_curvature <= (1.0 / d["r_min"]) * (1 + 1e-9)
