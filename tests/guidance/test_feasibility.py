"""Algorithm 2 [34], the stall bound [35]-[38] and the speed envelope."""

import math
from dataclasses import replace

import pytest

from companion.guidance import feasibility as feas
from companion.guidance.path import track_line_reach
from companion.guidance.speed import along_track_speed
from companion.guidance.timing import LeaderMotion, engagement_time

K, Y, FC, EPS = 57.2958, 75.0, 25.0, 0.01
LEADER = LeaderMotion(30.0, 100.0, 12.0)


@pytest.mark.parametrize("r", [2.0, 10.0])
def test_algorithm2_bisection_agrees_with_the_papers_fixed_step(r):
    step = 0.01
    fixed = feas.leader_x0_max_fixed_step(K, Y, FC, LEADER, r, 1.0, EPS, step=step)
    fast = feas.leader_x0_max(K, Y, FC, LEADER, r, 1.0, EPS)
    # The fixed-step search stops at the first grid point inside the tolerance: within one step.
    assert fast - step <= fixed <= fast + 1e-9
    lag = feas.arrival_lag(fast, K, Y, FC, LEADER, r, 1.0, EPS)
    assert abs(lag) <= 1e-4 + 1e-9
    assert feas.arrival_lag(fast + 0.01, K, Y, FC, LEADER, r, 1.0, EPS) > 1e-4


def test_algorithm2_start_point_is_x_star_plus_fc():
    x_star = track_line_reach(K, Y, EPS)
    lead = replace(LEADER, x0=x_star + FC)
    assert engagement_time(K, Y, FC, lead, EPS) == 0.0  # [34]
    assert feas.leader_x0_max(K, Y, FC, LEADER, 10.0, 1.0, EPS) < x_star + FC


def test_x_l0_max_falls_as_r_grows():
    # The speed advantage v_l/r of [19] shrinks with r, so the leader must start further back
    # (the paper's Figure 7: smaller r widens the feasible range).
    values = [feas.leader_x0_max(K, Y, FC, LEADER, r, 1.0, EPS) for r in (1.0, 2.0, 5.0, 10.0)]
    assert values == sorted(values, reverse=True)


@pytest.mark.parametrize("r, v_stall", [(2.0, 8.0), (10.0, 8.0), (2.0, 11.0), (5.0, 6.0)])
def test_stall_bound_eq37_is_where_initial_speed_equals_stall(r, v_stall):
    x_d0 = feas.stall_x_d0_min(K, Y, 12.0, r, 1.0, v_stall)
    sin_psi0 = K / math.hypot(K, Y)
    if math.isfinite(x_d0):
        v_f0 = float(along_track_speed(x_d0, 12.0, r, 1.0)) / sin_psi0  # [35]
        assert v_f0 == pytest.approx(v_stall, rel=1e-9)
        assert feas.leader_x0_min(K, Y, FC, 12.0, r, 1.0, v_stall) == pytest.approx(x_d0 + FC)  # [38]


def test_stall_bound_edge_cases():
    # Argument <= 0: no start position avoids the stall.
    assert feas.stall_x_d0_min(K, Y, 12.0, 10.0, 1.0, 60.0) == math.inf
    # Argument >= 1: the bound is <= 0, i.e. x_l0,min <= f_c.
    assert feas.stall_x_d0_min(K, Y, 12.0, 10.0, 1.0, 1.0) <= 0.0


def test_speed_envelope_max_at_start_when_behind():
    env = feas.speed_envelope(K, Y, FC, LEADER, 10.0, 1.0, 60.0)
    assert env.t_max == 0.0
    assert env.max_speed == pytest.approx(21.73, abs=0.01)
    assert env.min_speed >= 12.0 - 1e-6
