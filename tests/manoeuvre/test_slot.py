"""The slot in the leader's frame (guidance/slot.py) against a leader flying a known circle,
and station keeping on it through turns offline (the engagement core on the kinematic model)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.config import load
from companion.guidance.leader import LeaderTurn
from companion.guidance.plan import make_plan
from companion.guidance.slot import rotating_slot, slot_limits, station_keeping_velocity
from companion.offline.simulate import simulate_kinematic

DEMO = Path(__file__).resolve().parents[2] / "configs" / "demo" / "case2.toml"
V, FC, LC = 12.0, 25.0, 25.0


def leader_on_circle(t: float, rate: float):
    """(north, east, v_north, v_east, course) on a circle flown at V from course 0.4 rad."""
    c = 0.4 + rate * t
    r = V / rate
    return (r * (math.sin(c) - math.sin(0.4)), r * (math.cos(0.4) - math.cos(c)),
            V * math.cos(c), V * math.sin(c), c)


@pytest.mark.parametrize("rate_deg", [3.0, -3.0, 15.0])
def test_slot_velocity_is_the_derivative_of_the_slot(rate_deg):
    w = math.radians(rate_deg)
    h = 1e-4

    def slot(t):
        n, e, vn, ve, c = leader_on_circle(t, w)
        return rotating_slot(n, e, vn, ve, c, w, FC, LC)

    for t in (0.0, 7.3, 31.0):
        s0, s1, s2 = slot(t - h), slot(t), slot(t + h)
        assert s1.v_north == pytest.approx((s2.north - s0.north) / (2 * h), abs=1e-6)
        assert s1.v_east == pytest.approx((s2.east - s0.east) / (2 * h), abs=1e-6)
        # f_c behind and l_c to the right of the leader
        n, e, _, _, c = leader_on_circle(t, w)
        along = (s1.north - n) * math.cos(c) + (s1.east - e) * math.sin(c)
        right = -(s1.north - n) * math.sin(c) + (s1.east - e) * math.cos(c)
        assert (along, right) == pytest.approx((-FC, LC))


def test_outside_of_a_turn_needs_more_speed_and_a_wider_radius():
    """A purely lateral slot (f_c = 0) on the right, leader turning left: v (1 + l_c w / v)."""
    w = math.radians(-6.0)
    s = rotating_slot(0.0, 0.0, V, 0.0, 0.0, w, 0.0, LC)
    speed = math.hypot(s.v_north, s.v_east)
    assert speed == pytest.approx(V * (1 + LC * abs(w) / V))
    assert speed / abs(w) == pytest.approx((V / abs(w)) * (1 + LC * abs(w) / V))
    inside = rotating_slot(0.0, 0.0, V, 0.0, 0.0, -w, 0.0, LC)
    assert math.hypot(inside.v_north, inside.v_east) == pytest.approx(V * (1 - LC * abs(w) / V))


def test_slot_limits_name_the_limit():
    fast = rotating_slot(0.0, 0.0, V, 0.0, 0.0, math.radians(-10.0), 0.0, LC)
    assert "max_speed" in slot_limits(fast, 8.0, 14.0, 25.0)
    slow = rotating_slot(0.0, 0.0, V, 0.0, 0.0, math.radians(10.0), 0.0, LC)
    assert "stall_speed" in slot_limits(slow, 8.0, 30.0, 25.0)
    tight = rotating_slot(0.0, 0.0, V, 0.0, 0.0, math.radians(30.0), 0.0, 0.0)
    assert "min_turn_radius" in slot_limits(tight, 8.0, 30.0, 25.0)
    assert slot_limits(rotating_slot(0, 0, V, 0, 0, math.radians(3.0), FC, LC), 8, 30, 25) is None


def test_station_keeping_commands_the_slot_velocity_plus_a_correction():
    s = rotating_slot(10.0, 20.0, V, 0.0, 0.0, 0.1, FC, LC)
    assert station_keeping_velocity(s, s.north, s.east) == (s.v_north, s.v_east)
    vn, ve = station_keeping_velocity(s, s.north - 2.0, s.east, gain=0.5)
    assert (vn - s.v_north, ve - s.v_east) == pytest.approx((1.0, 0.0))


def fly(turns, rate, t_end, **follower):
    s = load(DEMO).scenario
    s = replace(s, leader_turns=tuple(LeaderTurn(a, b) for a, b in turns),
                leader_turn_rate_deg_s=rate, follower=replace(s.follower, **follower))
    res = simulate_kinematic(make_plan(s), t_end=t_end)
    after = res.trace.t > res.engagement_time_actual + 1.0
    d = res.trace.closing_distance[after]  # the simulator's own rotating slot, not the core's
    return res, float(np.sqrt(np.mean(d**2))), float(d.max())


@pytest.mark.parametrize(("turns", "rate"), [([(110.0, 90.0)], 3.0), ([(110.0, -90.0)], 3.0),
                                             ([(110.0, 180.0), (150.0, 180.0)], 6.0)])
def test_station_keeping_through_turns_offline(turns, rate):
    res, rms, worst = fly(turns, rate, 200.0)
    assert rms <= 2.0 and worst <= 5.0
    assert res.core["slot_limit"] is None
    assert res.core["slot_error_max"] == pytest.approx(worst, abs=0.5)


def test_slot_beyond_the_followers_speed_is_reported():
    """Leader turning left at 10 deg/s with the slot 25 m to its right: the slot needs
    12 (1 + 25 * 0.175 / 12) = 16.4 m/s, the follower has 14: the summary says so."""
    res, _, worst = fly([(110.0, -90.0)], 10.0, 140.0, max_speed=14.0)
    assert "max_speed" in res.core["slot_limit"]
    assert worst > 5.0
    assert any("slot not flyable" in getattr(e, "text", "") for e in res.events)
