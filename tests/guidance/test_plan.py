"""make_plan: Algorithm 1 with every bound, mirroring, the degenerate track, refusals."""

import math
from dataclasses import replace

import pytest

from companion.guidance.plan import make_plan
from companion.guidance.scenario import FollowerLimits, GuidanceParams


def test_case1_reference_values(case1):
    """paper-cases.md, Case 1 table."""
    p = make_plan(case1)
    assert p.y_final == 75.0
    assert p.k_min_curvature == pytest.approx(9.62, abs=5e-3)
    assert p.k_min_heading == pytest.approx(57.2958, abs=5e-5)
    assert p.k_min == pytest.approx(57.3, abs=5e-2)
    assert p.engagement_time_min == pytest.approx(42.19, abs=5e-3)
    assert p.k == pytest.approx(81.254, abs=5e-4)
    assert p.initial_heading_frame_deg == pytest.approx(47.29, abs=5e-3)
    assert p.initial_heading_deg == pytest.approx(47.29, abs=5e-3)  # leader course 90 deg
    for t_f, k in ((100.0, 135.049), (150.0, 202.294)):
        assert make_plan(replace(case1, engagement_time=t_f)).k == pytest.approx(k, abs=5e-4)


def test_kv_below_bound_warns_not_fails(case1):
    p = make_plan(case1)
    assert p.feasible
    assert p.kv_min == pytest.approx(1.195, abs=5e-4)
    assert any("kv_min" in w for w in p.warnings)
    p2 = make_plan(replace(case1, guidance=GuidanceParams(kv=1.2)))
    assert not any("kv_min" in w for w in p2.warnings)


def test_request_below_t_f_min_is_refused_with_the_set(case1):
    p = make_plan(replace(case1, engagement_time=30.0))
    assert not p.feasible and p.k is None
    assert "42.186" in p.refusal


def test_min_picks_t_f_min(case1):
    p = make_plan(replace(case1, engagement_time="min"))
    assert p.engagement_time == pytest.approx(p.engagement_time_min)
    assert p.k == pytest.approx(p.k_min)


def test_k_override(case1):
    p = make_plan(replace(case1, guidance=GuidanceParams(k=100.0)))
    assert p.k == 100.0
    assert p.engagement_time == pytest.approx((100 * math.log(7500) + 25 - 30) / 12)
    assert not make_plan(replace(case1, guidance=GuidanceParams(k=20.0))).feasible


def test_negative_y_final_mirrors(case1):
    up = make_plan(case1)
    down = make_plan(replace(case1, leader_y0=-100.0, lateral_clearance=-25.0))
    assert down.y_final == -75.0
    assert down.k == pytest.approx(up.k)
    assert down.engagement_time == pytest.approx(up.engagement_time)
    # The follower turns right instead of left: psi_0 mirrored about the X axis.
    assert down.initial_heading_frame_deg == pytest.approx(180.0 - up.initial_heading_frame_deg)


def test_degenerate_y_final_zero(case1):
    s = replace(case1, leader_y0=25.0, engagement_time="min")
    p = make_plan(s)
    assert p.degenerate and p.feasible and p.k is None
    assert p.engagement_time > 0 and math.isfinite(p.engagement_time)
    assert p.warnings
    refused = make_plan(replace(s, engagement_time=100.0))
    assert not refused.feasible and "track line" in refused.refusal


def test_leader_too_far_ahead_needs_larger_k(case1):
    # Leader far ahead: the follower must catch up first (Algorithm 2), so k grows past k_min.
    p = make_plan(replace(case1, leader_x0=400.0, engagement_time="min"))
    assert p.feasible
    catch = next(b for b in p.k_bounds if b.name == "catch_up")
    assert catch.lo > p.k_min_heading
    assert p.k >= catch.lo


def test_stall_bound_limits_k_when_follower_is_ahead(case1):
    # One metre ahead: v_fx(0) = 9.94 m/s, so sin(psi_0) <= 9.94/11.5 caps k near 128.8 m.
    s = replace(case1, leader_x0=24.0, follower=FollowerLimits(stall_speed=11.5))
    p = make_plan(replace(s, engagement_time="min"))
    stall = next(b for b in p.k_bounds if b.name == "stall")
    assert stall.hi == pytest.approx(128.8, abs=0.5)
    assert p.feasible and p.speed.min_speed >= 11.5 - 1e-6
    assert make_plan(replace(s, engagement_time=10_000.0)).feasible is False
    # Fifteen metres ahead the follower would have to fly backwards: nothing is feasible.
    hopeless = make_plan(replace(s, leader_x0=10.0, engagement_time="min"))
    assert not hopeless.feasible and "stall" in hopeless.refusal


def test_max_speed_bound(case1):
    p = make_plan(replace(case1, engagement_time="min", follower=FollowerLimits(max_speed=15.0)))
    bound = next(b for b in p.k_bounds if b.name == "max_speed")
    assert bound.lo > p.k_min
    assert p.speed.max_speed <= 15.0 + 1e-6


def test_plan_is_pure_and_deterministic(case1):
    assert make_plan(case1) == make_plan(case1)
