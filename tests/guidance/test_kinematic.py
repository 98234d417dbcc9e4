"""The realistic follower of guidance.md section 9 (Beard-McLain model with wind) and the
Lee et al. comparison."""

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.config import load
from companion.guidance.plan import make_plan
from companion.offline.analysis import lee_comparison, sweep_k
from companion.offline.simulate import simulate_kinematic

CONFIGS = "configs/paper"


@pytest.fixture(scope="module")
def case2():
    plan = make_plan(load(f"{CONFIGS}/case2.toml").scenario)
    return plan, simulate_kinematic(plan)


def test_case2_engagement_time_error_within_target(case2):
    """Paper: 99.8 s for 100 s (e_t = -0.2 %); target |e_t| <= 0.2 %."""
    plan, res = case2
    assert plan.k == pytest.approx(135.05, abs=0.01)
    assert res.reached
    assert abs(res.engagement_time_error_pct) <= 0.2


def test_case2_respects_turn_rate_and_airspeed_limits(case2):
    plan, res = case2
    f = plan.scenario.follower
    airspeed = res.trace.extra["airspeed"]
    assert np.all(airspeed >= f.stall_speed - 1e-9) and np.all(airspeed <= f.max_speed + 1e-9)
    limit = np.degrees(airspeed / f.min_turn_radius)
    assert np.all(np.abs(res.trace.turn_rate_deg_s) <= limit + 1e-6)


def test_case2_wind_triangle_makes_good_the_commanded_ground_speed(case2):
    _, res = case2
    t = res.trace
    late = t.t > 60.0  # settled on the path
    np.testing.assert_allclose(t.speed[late], t.extra["groundspeed_cmd"][late], atol=0.05)


def test_case2_keeps_station_after_arrival(case2):
    _, res = case2
    t = res.trace
    after = t.t > res.engagement_time_actual + 1.0
    assert after.any() and np.max(t.closing_distance[after]) < 0.05


def test_replanning_extension_reduces_the_error():
    s = load(f"{CONFIGS}/case2.toml").scenario
    base = simulate_kinematic(make_plan(replace(s, guidance=replace(s.guidance, replan=False))))
    replanned = simulate_kinematic(make_plan(replace(s, guidance=replace(s.guidance, replan=True))))
    assert abs(replanned.engagement_time_error_pct) < abs(base.engagement_time_error_pct)


def test_sweep_over_k_reports_error_for_each_k():
    s = load(f"{CONFIGS}/case2.toml").scenario
    rows = sweep_k(s, [80.0, 135.0, 200.0])
    assert [r[0] for r in rows] == [80.0, 135.0, 200.0]
    assert all(r[2] is not None and abs(r[2]) < 2.0 for r in rows)


def test_lee_comparison_side_by_side():
    plan = make_plan(load(f"{CONFIGS}/lee-comparison.toml").scenario)
    runs = lee_comparison(plan)
    labels = [label for label, _, _ in runs]
    assert any("k_l" in lb for lb in labels) and any("k_u" in lb for lb in labels)
    assert labels[-1].startswith("Lee")
    proposed = [r for label, _, r in runs if label.startswith("proposed")]
    lee = runs[-1][2]
    # The proposed limiting paths reach the slot on time and clear the obstacle's square.
    for r in proposed:
        assert r.reached and abs(r.engagement_time_error_s) < 1e-6
        assert r.min_obstacle_clearance >= 0.0
    # Lee et al. has no speed profile: at the leader's speed it never closes the gap.
    assert not lee.reached
    assert lee.track_line_time is None or lee.track_line_time > 0
    assert math.isfinite(lee.max_turn_rate_deg_s)
