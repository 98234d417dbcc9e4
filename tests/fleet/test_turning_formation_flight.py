"""Issue 12 ("several followers") over MAVLink: two followers against the stub while the
leader flies the stub's own `turns`; the slots rotate with the leader, every manoeuvre re-plan
is the formation's with separation re-checked, and everything is checked from the tlog."""

import math

import numpy as np
import pytest

from .harness import events, fly, formation_config, tracks_from

LEADER = 1
# The shortest engagement that shows it: 40 s, the leader turning 30 deg right at 3 deg/s
# from about 12 s in (stub time 13 s: the engagement starts about a second after the stub).
PAIR = """
[scenario]
leader_x0 = 24.0
leader_y0 = 60.0
leader_speed = 12.0
leader_course_deg = 90.0

[formation]
engagement_time = 40.0
min_separation = 15.0

[follower]
min_turn_radius = 25.0
stall_speed = 8.0
max_speed = 30.0
initial_heading_deg = 90.0
initial_speed = 12.0

[guidance]
speed_advantage = 10.0
kv = 1.0
position_tolerance = 0.25
heading_tolerance_deg = 0.25
speed_tolerance = 0.25
lead_distance = 30.0

[mavlink]
leader_sysid = 1
rate_hz = 20
output = "velocity"
takeover = true
hold_after_arrival = 3.0

[[followers]]
sysid = 2
forward_clearance = 25.0
lateral_clearance = 25.0

[[followers]]
sysid = 3
forward_clearance = 25.0
lateral_clearance = -25.0
x0 = 0.0
y0 = 120.0
"""
TURN = 'turns = [{ time = 13.0, course_change_deg = 30.0 }]\nturn_rate_deg_s = 3.0\n'


def _leader_course(tracks, t):
    """The leader's course (rad from North) at t, from its recorded positions a second
    apart (not from the schedule or the service's estimate)."""
    n0, e0 = tracks.at(LEADER, t - 1.0)
    n1, e1 = tracks.at(LEADER, t)
    return math.atan2(e1 - e0, n1 - n0)


def test_formation_through_a_leader_turn_against_the_stub(tmp_path):
    path = tmp_path / "pair.toml"
    path.write_text(PAIR)
    cfg, stub, _ = formation_config(tmp_path, path, speedup=10.0)
    head, sep, rest = stub.partition('role = "leader"\n')
    assert sep
    report, _ = fly(tmp_path, cfg, head + sep + TURN + rest)
    form = report.summary["formation"]
    per = {f["sysid"]: f for f in report.summary["followers"]}
    for sysid in (2, 3):
        assert per[sysid]["reached"], per[sysid]["end_reason"]
    # The turn was re-planned by the formation, separation re-checked, no slip needed.
    assert form["replans"] >= 3 and form["replan_refusal"] is None
    assert form["replans_adjusted"] == 0 and form["arrival_slip_s"] == 0.0
    assert form["replan_min_separation"]["distance"] >= 15.0
    evs = events(tmp_path / "flight.events.jsonl")
    engs = {e["follower"]: e for e in evs if e["kind"] == "engagement"}
    due = engs[2]["arrival_due"]
    assert engs[3]["arrival_due"] == due
    tracks = tracks_from(tmp_path, evs, master=2)
    t_start = min(e["t0"] for e in engs.values())
    # Every follower in its slot at the common instant, the slot rotated with the leader's
    # course as the tlog shows it (about 30 deg off the course at the start).
    chi = _leader_course(tracks, due)
    assert math.degrees(chi) - cfg.scenario.leader_course_deg == pytest.approx(30.0, abs=1.0)
    ln, le = tracks.at(LEADER, due)
    for sysid, fc in ((2, cfg.followers[0]), (3, cfg.followers[1])):
        f_c, l_c = fc.forward_clearance, fc.lateral_clearance
        sn = ln - f_c * math.cos(chi) - l_c * math.sin(chi)
        se = le - f_c * math.sin(chi) + l_c * math.cos(chi)
        fn, fe = tracks.at(sysid, due)
        assert math.hypot(fn - sn, fe - se) <= 1.0, sysid
        # ... which is not where the slot along the start's course would be.
        chi0 = math.radians(cfg.scenario.leader_course_deg)
        un = ln - f_c * math.cos(chi0) - l_c * math.sin(chi0)
        ue = le - f_c * math.sin(chi0) + l_c * math.cos(chi0)
        assert math.hypot(fn - un, fe - ue) > 10.0, sysid
        arrival = per[sysid]["arrival_time"]
        assert abs(arrival - due) <= 0.005 * (due - t_start), (sysid, arrival, due)
    d, pair, _ = tracks.closest_approach(t_start, float("inf"))
    assert d >= cfg.formation.min_separation, (d, pair)
    assert np.isfinite(d)

