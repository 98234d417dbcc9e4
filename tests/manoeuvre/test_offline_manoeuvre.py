"""A manoeuvring leader offline (guidance.md section 12): `[leader] turns`, the re-plan to the
absolute arrival instant and the reported slip, flown by the engagement core on the kinematic
model (simulate.py), with arrival judged by the simulator against the rotating slot."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.config import ConfigError, from_dict, load
from companion.guidance.leader import LeaderTrack, LeaderTurn
from companion.guidance.plan import make_plan
from companion.offline.simulate import simulate_kinematic

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "configs" / "demo" / "case2.toml"


def scenario(turns=(), rate=3.0, **guidance):
    s = load(DEMO).scenario
    return replace(
        s, leader_turns=tuple(LeaderTurn(t, a) for t, a in turns), leader_turn_rate_deg_s=rate,
        guidance=replace(s.guidance, **guidance),
    )


def test_leader_section_parses_the_stubs_key():
    cfg = from_dict({"leader": {"turns": [{"time": 40, "course_change_deg": 45.0},
                                          {"time": 10.0, "course_change_deg": -90}],
                                "turn_rate_deg_s": 3}})
    assert cfg.scenario.leader_turns == (LeaderTurn(10.0, -90.0), LeaderTurn(40.0, 45.0))
    assert cfg.scenario.leader_turn_rate_deg_s == 3.0
    assert from_dict({}).scenario.leader_turns == ()


@pytest.mark.parametrize(
    ("leader", "key"),
    [
        ({"turns": [{"time": 1.0}]}, "leader.turns[0]"),
        ({"turns": [{"time": -1.0, "course_change_deg": 5.0}]}, "leader.turns[0].time"),
        ({"turns": "left"}, "leader.turns"),
        ({"turn_rate_deg_s": 0.0}, "leader.turn_rate_deg_s"),
        ({"bank": 30}, "leader.bank"),
    ],
)
def test_leader_section_errors_name_the_key(leader, key):
    with pytest.raises(ConfigError) as err:
        from_dict({"leader": leader})
    assert err.value.key == key


def test_turns_need_a_constant_speed_leader():
    with pytest.raises(ConfigError) as err:
        from_dict({"scenario": {"leader_accel": 0.01},
                   "leader": {"turns": [{"time": 1.0, "course_change_deg": 5.0}]}})
    assert err.value.key == "scenario.leader_accel"


def test_leader_track_is_the_integral_of_its_velocity():
    """Exact arcs: positions agree with a fine midpoint integration of the velocity, and the
    course follows the stub's meaning (cumulative, ramped at the rate)."""
    tr = LeaderTrack(5.0, -3.0, 12.0, (LeaderTurn(10.0, 45.0), LeaderTurn(20.0, -90.0)), 3.0)
    x, y, dt = 5.0, -3.0, 1e-3
    for i in range(int(80.0 / dt)):
        _, _, vx, vy, _, _ = tr.state((i + 0.5) * dt)
        x, y = x + vx * dt, y + vy * dt
    ex, ey, *_ = tr.state(80.0)
    assert math.hypot(x - ex, y - ey) < 1e-6
    # the first turn is still ramping (15 s at 3 deg/s) when the second is due at 20 s
    assert math.degrees(tr.state(20.0)[4]) == pytest.approx(30.0)
    assert math.degrees(tr.state(80.0)[4]) == pytest.approx(-45.0)
    assert math.degrees(tr.state(25.0)[5]) == pytest.approx(-3.0)


def test_straight_leader_unchanged_by_the_leader_slot_frame():
    """Without a manoeuvre `slot_frame = "leader"` flies exactly what "track" (today) flies,
    station keeping after the arrival included."""
    a = simulate_kinematic(make_plan(scenario(slot_frame="leader")))
    b = simulate_kinematic(make_plan(scenario(slot_frame="track")))
    assert a.engagement_time_actual == b.engagement_time_actual
    assert a.core["replans"] == b.core["replans"]
    assert np.array_equal(a.trace.x, b.trace.x) and np.array_equal(a.trace.y, b.trace.y)
    assert a.core["slot_error_rms"] is None  # never on the rotating slot


def test_turn_keeps_the_absolute_arrival_instant():
    """45 deg at 3 deg/s, 40 s into a 100 s engagement: re-planned along the new course, the
    follower is at the rotating slot at the instant asked for at the start, within 0.5 %."""
    res = simulate_kinematic(make_plan(scenario([(40.0, 45.0)])), t_end=130.0)
    assert res.core["replans"] >= 10
    assert res.core["arrival_slip_s"] == 0.0
    assert res.reached
    assert abs(res.engagement_time_actual - 100.0) <= 0.005 * 100.0
    # and stays in the slot after it (the core's own station keeping)
    after = res.trace.t > res.engagement_time_actual + 5.0
    assert after.any() and float(res.trace.closing_distance[after].max()) < 2.0


def test_unachievable_turn_reports_the_slip_and_arrives_then():
    """A 45 deg turn 80 s into the 100 s engagement: the slot swings away and 100 s is no
    longer achievable; the slip is announced and the follower arrives at the new time."""
    res = simulate_kinematic(make_plan(scenario([(80.0, 45.0)])), t_end=160.0)
    slip = res.core["arrival_slip_s"]
    assert slip > 1.0
    notices = [e.text for e in res.events if "arrival moves" in getattr(e, "text", "")]
    assert notices
    due = res.core["engagement_time"]
    assert due == pytest.approx(100.0 + slip)
    assert res.reached
    assert abs(res.engagement_time_actual - due) <= 0.005 * due
