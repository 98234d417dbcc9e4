"""Issue 10: the crashes the CI-seeded fuzz run found, each as a direct test of its cause."""

import math

from companion.core.engagement import (
    Engagement,
    EngagementSettings,
    FollowerFix,
    FollowerMode,
    FollowerWind,
    LeaderFix,
    State,
    Tick,
)
from companion.core.estimator import Fix
from companion.guidance.law import airspeed_for_ground_velocity
from companion.guidance.scenario import Scenario
from companion.guidance.speed import kv_min


def _engaged_core() -> Engagement:
    core = Engagement(Scenario(engagement_time="min"), EngagementSettings(min_leader_fixes=3))
    for i in range(6):
        core.handle(LeaderFix(Fix(i * 0.05, 100.0, 30.0 + 0.6 * i, -100.0, 0.0, 12.0)))
    core.handle(FollowerMode(0.0, "GUIDED", True))
    core.handle(FollowerFix(Fix(0.25, 0.0, 0.0, -100.0, 0.0, 10.0)))
    assert core.state is State.ENGAGING
    return core


def test_huge_wind_is_rejected_and_never_reaches_the_wind_triangle():
    core = _engaged_core()
    core.handle(FollowerWind(0.3, 0.1, 1e200))
    assert core.wind == (0.0, 0.0)
    assert core.rejected["wind_implausible"] == 1
    out = core.handle(FollowerFix(Fix(0.35, 0.0, 0.6, -100.0, 0.0, 10.0)))
    assert core.state is State.ENGAGING and out


def test_wind_triangle_cannot_overflow():
    # [47]-[48] written as |v_g - w|: finite for any finite wind.
    va = airspeed_for_ground_velocity(12.0, 0.3, 1e200, -1e200)
    assert math.isfinite(va) and va > 1e200
    assert math.isclose(airspeed_for_ground_velocity(12.0, 0.0, 1.0, 0.0), 11.0)


def test_back_dated_and_duplicate_leader_fixes_get_the_jump_test():
    core = _engaged_core()
    latest = core.leader.latest
    for dt in (0.0, -0.01, -1.0):
        core.handle(LeaderFix(Fix(latest.time + dt, 100.0, 3.6e5, -100.0, 0.0, 12.0)))
    assert core.rejected["leader_jump"] == 3
    assert core.leader.latest == latest


def test_positions_and_speeds_beyond_any_aircraft_are_rejected():
    core = _engaged_core()
    core.handle(LeaderFix(Fix(0.4, 100.0, 3.6e16, -100.0, 0.0, 12.0)))
    core.handle(LeaderFix(Fix(0.45, 100.0, 33.0, -100.0, 0.0, 1e9)))
    assert core.rejected["leader_out_of_range"] == 1
    assert core.rejected["leader_speed"] == 1


def test_kv_min_for_a_fast_leader_does_not_divide_by_zero():
    # [21] with log1p: eps_v r / v_l is tiny and log(1 - it) would be exactly 0.
    k = kv_min(0.01, 0.01, 10.0, 1e300)
    assert math.isfinite(k) and k > 0
    assert kv_min(0.01, 0.0, 10.0, 12.0) == math.inf
    assert kv_min(0.01, 0.01, 10.0, 0.0) == math.inf
    assert math.isclose(kv_min(0.01, 0.01, 10.0, 12.0), -0.01 / math.log(1 - 0.1 / 12.0))


def test_a_tick_at_an_absurd_time_is_rejected_and_status_never_raises():
    core = _engaged_core()
    core.handle(Tick(math.inf))
    core.handle(Tick(1e300))
    assert core.rejected["tick_not_finite"] == 2
    core.status()
    core.summary()
