"""A formation through a leader turn (guidance.md sections 11-12), flown offline through the
live coordinator (companion/offline/formation_flight.py -> fleet.Fleet): the slots rotate with the
leader, every manoeuvre re-plan is the formation's, with separation re-checked before it is
flown. Pure and offline: no network, the simulated clock only."""

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from companion.config import load
from companion.core.engagement import slip_target
from companion.guidance.formation import FollowerSpec, follower_scenario, replan_formation
from companion.guidance.leader import LeaderTurn
from companion.guidance.plan import make_plan
from companion.guidance.timing import LeaderMotion
from companion.offline.formation_cli import specs_of
from companion.offline.formation_flight import fly_formation

from .conftest import CONFIGS


def _fly(name, **formation):
    cfg = load(CONFIGS / name)
    return cfg, fly_formation(cfg.scenario, specs_of(cfg), replace(cfg.formation, **formation))


def _closest(flight, start):
    """The smallest distance of any two vehicles from `start` on, from the flown tracks."""
    tracks = flight.tracks()
    keep = flight.t >= start
    best = math.inf
    for i, a in enumerate(tracks):
        for b in tracks[i + 1:]:
            d = np.hypot(a.x[keep] - b.x[keep], a.y[keep] - b.y[keep])
            best = min(best, float(d.min()))
    return best


def _leader_course(flight, i):
    """The leader's course at sample i from its flown positions (frame axes, radians
    counter-clockwise from +X), not from the scripted schedule."""
    dx = flight.leader_x[i] - flight.leader_x[i - 1]
    dy = flight.leader_y[i] - flight.leader_y[i - 1]
    return math.atan2(dy, dx)


def _assert_arrive_together(flight, release, due):
    for f in flight.followers:
        assert f.arrival is not None, f"{f.name} never reached its slot"
        assert abs(f.arrival - due) <= 0.005 * (due - release), (f.name, f.arrival, due)


def test_formation_through_a_leader_turn_keeps_its_rotated_slots_apart_and_arrives_together():
    cfg, flight = _fly("v4-turn.toml")
    fm = flight.summary["formation"]
    release, d_min = fm["release_time"], cfg.formation.min_separation
    # The turn (45 deg at 3 deg/s, 40 s in) was re-planned for the whole formation, and the
    # re-check found every re-plan separated: no slip, one common instant kept.
    assert len(flight.replans) >= 5
    assert {r.replan.verdict for r in flight.replans} == {"kept"}
    assert all(len(r.followers) == 4 for r in flight.replans[:3])
    assert all(r.replan.separation.distance >= d_min for r in flight.replans)
    assert fm["arrival_slip_s"] == 0.0 and flight.arrival_due == flight.requested_arrival
    _assert_arrive_together(flight, release, flight.arrival_due)
    # Separated through the turn, measured on the flown tracks.
    assert _closest(flight, release) >= d_min
    # Each slot rotated with the leader: at the end the follower sits at (f_c behind, l_c to
    # the right) of the leader's own final course, 45 deg off the course it started on.
    i = len(flight.t) - 1
    chi = _leader_course(flight, i)
    assert math.degrees(chi) == pytest.approx(-45.0, abs=0.5)
    for f, spec in zip(flight.followers, specs_of(cfg), strict=True):
        dx, dy = f.x[i] - flight.leader_x[i], f.y[i] - flight.leader_y[i]
        along = dx * math.cos(chi) + dy * math.sin(chi)
        left = -dx * math.sin(chi) + dy * math.cos(chi)
        assert along == pytest.approx(-spec.forward_clearance, abs=1.0), f.name
        assert left == pytest.approx(-spec.lateral_clearance, abs=1.0), f.name
        unrotated = math.hypot(dx + spec.forward_clearance, dy + spec.lateral_clearance)
        assert unrotated > 20.0, f.name  # the fixed (track-frame) slot is far from here
        # Station keeping on the rotating slot after arrival (from the tracks and the
        # leader's flown course, sample by sample).
        after = np.nonzero(flight.t >= f.arrival)[0][1:]
        dxs = f.x[after] - flight.leader_x[after]
        dys = f.y[after] - flight.leader_y[after]
        chis = np.arctan2(flight.leader_y[after] - flight.leader_y[after - 1],
                          flight.leader_x[after] - flight.leader_x[after - 1])
        ex = dxs - (-spec.forward_clearance * np.cos(chis) + spec.lateral_clearance * np.sin(chis))
        ey = dys - (-spec.forward_clearance * np.sin(chis) - spec.lateral_clearance * np.cos(chis))
        err = np.hypot(ex, ey)
        assert np.sqrt(np.mean(err**2)) <= 2.0 and err.max() <= 5.0, f.name


def test_a_re_plan_that_would_break_separation_is_moved_to_a_separated_common_instant():
    cfg, flight = _fly("reversal.toml")
    _, unchecked = _fly("reversal.toml", check_separation=False)
    d_min = cfg.formation.min_separation
    # The control: without the re-check the re-planned ideal trajectories of some re-plan,
    # flown as they were, bring the two followers within d_min of each other.
    broken = [r for r in unchecked.replans if r.replan.separation.distance < d_min]
    assert broken, "the scenario no longer exercises the re-check"
    assert broken[0].replan.separation.closest.pair == ("follower 2", "follower 3")
    # With it: every re-plan flown keeps every pair d_min apart ...
    flown = [r for r in flight.replans if r.replan.verdict != "none"]
    assert flown and all(r.replan.separation.distance >= d_min for r in flown)
    # ... because the binding ones moved to the earliest separation-feasible common instant,
    # the same for both followers, and the formation reports the slip.
    moved = [r for r in flight.replans if r.replan.verdict == "slipped"]
    assert moved and any("follower 2 and follower 3 come within" in r.replan.reason
                         for r in moved)
    assert all(r.replan.slip > 0.0 and set(r.followers) == {2, 3} for r in moved)
    fm = flight.summary["formation"]
    slip = flight.arrival_due - flight.requested_arrival
    assert slip > 1.0 and fm["arrival_slip_s"] == pytest.approx(slip)
    assert fm["replans_adjusted"] == len(moved) and fm["replan_refusal"] is None
    assert any(s is None and n.severity == "warning" and "arrival moves" in n.text
               for s, n in flight.notices)
    for f in flight.followers:
        assert f.summary["arrival_slip_s"] == pytest.approx(slip)
    # Both arrive at the instant reported.
    _assert_arrive_together(flight, fm["release_time"], flight.arrival_due)


def test_no_separation_feasible_common_instant_sends_every_follower_to_a_separated_loiter():
    cfg = load(CONFIGS / "reversal.toml")
    # A tighter reversal earlier in the join: every common instant after the one asked for
    # brings the followers within d_min (the re-check scans to twice the time left).
    sc = replace(cfg.scenario, leader_turns=(LeaderTurn(5.0, 150.0),))
    flight = fly_formation(sc, specs_of(cfg), cfg.formation)
    fm = flight.summary["formation"]
    refused = [r for r in flight.replans if r.replan.verdict == "none"]
    assert len(refused) == 1 and fm["replan_refusal"] is not None
    assert fm["aborted"] and "re-plan refused" in fm["aborted"]
    # Nothing was re-planned after it; every follower was stopped by the abort, which sends
    # LOITER as the separated loiters (fleet.separated_loiter_centres).
    assert flight.replans[-1] is refused[0]
    assert all(f.arrival is None for f in flight.followers)
    assert all(f.summary["end_reason"].startswith("formation abort: re-plan refused")
               for f in flight.followers)


def test_simulate_flies_a_turning_formation_config_with_its_figures(tmp_path):
    import json

    from .conftest import companion

    out = tmp_path / "fig"
    r = companion("simulate", CONFIGS / "v4-turn.toml", "--model", "kinematic", "--json",
                  "--plot", out)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    from .test_commands import FORMATION_KEYS, SIM_KEYS

    assert SIM_KEYS <= doc.keys() and doc["model"] == "kinematic"
    assert all(SIM_KEYS <= f.keys() for f in doc["followers"])
    form = doc["formation"]
    assert FORMATION_KEYS <= form.keys()
    assert form["leader_turns"] == [[40.0, 45.0]]
    assert form["replans"] >= 5 and form["arrival_slip_s"] == 0.0
    assert form["min_separation"]["source"] == "measured"
    assert form["min_separation"]["distance"] >= form["min_separation"]["limit"]
    assert [f["sysid"] for f in doc["followers"]] == [2, 3, 4, 5]
    for f in doc["followers"]:
        assert f["reached"] and f["slot_error_after_arrival"]["max"] <= 5.0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["formation_closing.png", "formation_separation.png", "formation_slots.png",
                     "formation_tracks.png"]
    assert "wrote 4 figures" in r.stderr


def test_a_turning_formation_is_flown_by_the_kinematic_model_only():
    from .conftest import companion

    r = companion("simulate", CONFIGS / "v4-turn.toml", "--model", "ideal")
    assert r.returncode == 2
    line = r.stderr.strip()
    assert "\n" not in line and "leader.turns" in line and "kinematic" in line


@settings(max_examples=25, deadline=None)
@given(
    y3=st.floats(-60.0, 260.0),
    x3=st.floats(-80.0, 80.0),
    lateral=st.sampled_from([-25.0, 50.0, -50.0]),  # follower 2's slot is (25, 25)
    left=st.floats(-5.0, 90.0),
)
@example(y3=100.0, x3=0.0, lateral=-25.0, left=-5.0)  # past the instant: scan from now
@example(y3=200.0, x3=0.0, lateral=-25.0, left=100.0)  # kept
@example(y3=-30.0, x3=-25.0, lateral=50.0, left=30.0)  # moved: the instant is out of reach
@example(y3=-20.0, x3=0.0, lateral=-25.0, left=100.0)  # refused: the paths cross at any t_f
def test_the_re_check_never_flies_a_re_plan_that_breaks_separation(y3, x3, lateral, left):
    """Whatever the states, replan_formation either keeps the instant, moves it later, or
    refuses; what it returns to fly keeps the margin (every pair d_min apart, or no closer
    than it already is), every follower able to make the instant chosen."""
    cfg = load(CONFIGS / "v4.toml")
    base = cfg.scenario
    specs = [FollowerSpec(2, 25.0, 25.0, cfg.followers[0].limits, 0.0, 0.0),
             FollowerSpec(3, abs(lateral), lateral,
                          cfg.followers[1].limits, x3, y3)]
    plans = [make_plan(follower_scenario(base, s, left)) for s in specs]
    leader = LeaderMotion(base.leader_x0, base.leader_y0, base.leader_speed)
    r = replan_formation(plans, specs, leader, left, cfg.formation, aim=slip_target)
    assert r.verdict in ("kept", "slipped", "none")
    if r.verdict == "none":
        assert r.engagement_time is None and r.slip == 0.0
        return
    assert r.margin >= 0.0
    assert r.engagement_time >= left and (r.verdict == "slipped") == (r.engagement_time > left)
    assert all(p.feasible for p in r.plans if not p.degenerate)
    assert all(p.engagement_time == pytest.approx(r.engagement_time)
               for p in r.plans if not p.degenerate)
