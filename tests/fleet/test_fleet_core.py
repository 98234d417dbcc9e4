"""The formation's live coordination (companion/core/fleet.py), pure: events in, tagged outputs out."""

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import load
from companion.core.engagement import (
    FollowerFix,
    FollowerMode,
    LeaderFix,
    ModeCommand,
    Setpoint,
    State,
    settings_from_config,
)
from companion.core.estimator import Fix
from companion.core.fleet import Fleet, Member, Reposition, separated_loiter_centres
from companion.guidance.frame import EngagementFrame

from .harness import CROSSING, FORMATION

DT = 0.05


def _fleet(path=FORMATION, **formation):
    from dataclasses import replace

    cfg = load(path)
    members = [Member(f.sysid, f.forward_clearance, f.lateral_clearance, f.limits, f.output)
               for f in cfg.followers]
    fm = replace(cfg.formation, **formation)
    return cfg, Fleet(cfg.scenario, members, fm, replace(settings_from_config(cfg),
                                                          takeover=True))


class Sky:
    """Every vehicle flying straight at constant velocity from the config's starts (local NED
    = the first follower's frame rotated onto north/east)."""

    def __init__(self, cfg):
        s = cfg.scenario
        chi = math.radians(s.leader_course_deg)
        frame = EngagementFrame(0.0, 0.0, chi)
        self.leader = (*frame.to_local(s.leader_x0, s.leader_y0),
                       s.leader_speed * math.cos(chi), s.leader_speed * math.sin(chi))
        self.followers = {}
        for f in cfg.followers:
            n, e = frame.to_local(f.x0 or 0.0, f.y0 or 0.0)
            h = math.radians(f.limits.initial_heading_deg or s.leader_course_deg)
            v = f.limits.initial_speed or s.leader_speed
            self.followers[f.sysid] = (n, e, v * math.cos(h), v * math.sin(h))

    @staticmethod
    def fix(state, t):
        n, e, vn, ve = state
        return Fix(t, n + vn * t, e + ve * t, -100.0, vn, ve, 0.0)


def _run(fleet, sky, t_end, modes=None, t_start=0.0):
    out = []
    modes = modes or {}
    t = t_start
    while t < t_end:
        out += fleet.handle(LeaderFix(sky.fix(sky.leader, t)))
        for sysid, state in sky.followers.items():
            if round(t * 20) % 20 == 0 or sysid in modes:
                out += fleet.follower(sysid, FollowerMode(t, modes.pop(sysid, "AUTO")
                                                          if sysid in modes else
                                                          fleet.followers[sysid].mode
                                                          or "AUTO", True))
            out += fleet.follower(sysid, FollowerFix(sky.fix(state, t)))
        t = round(t + DT, 6)
    return out, t


def test_one_start_one_arrival_instant_for_every_follower():
    cfg, fleet = _fleet()
    sky = Sky(cfg)
    out, t = _run(fleet, sky, 0.5)
    takeovers = [(s, o) for s, o in out if isinstance(o, ModeCommand)]
    # Nothing is commanded before the formation is planned; then every follower at once.
    assert sorted(s for s, _ in takeovers) == [2, 3, 4, 5]
    assert all(o.mode == "GUIDED" for _, o in takeovers)
    assert not [o for _, o in out if isinstance(o, Setpoint)]
    assert all(f.core.state is State.WAITING for f in fleet.followers.values())
    # Three report GUIDED: still nothing flies (one start for the whole formation).
    for sysid in (2, 3, 4):
        fleet.follower(sysid, FollowerMode(t, "GUIDED", True))
    out, t = _run(fleet, sky, t + 0.5, t_start=t)
    assert not [o for _, o in out if isinstance(o, Setpoint)]
    out = fleet.follower(5, FollowerMode(t, "GUIDED", True))
    out, t = _run(fleet, sky, t + 0.5, t_start=t)
    engaged = {s: f.core.engaged for s, f in fleet.followers.items()}
    assert all(e is not None for e in engaged.values())
    arrivals = {s: e.t0 + e.engagement_time for s, e in engaged.items()}
    assert max(arrivals.values()) - min(arrivals.values()) < 1e-6
    assert arrivals[2] == fleet.arrival_due
    assert {s for s, o in out if isinstance(o, Setpoint)} == {2, 3, 4, 5}


def test_crossing_refused_names_the_pair_and_commands_nothing():
    cfg, fleet = _fleet(CROSSING)
    out, _ = _run(fleet, Sky(cfg), 0.5)
    assert fleet.refusal is not None and set(fleet.binding) == {"follower 2", "follower 4"}
    assert not [o for _, o in out if isinstance(o, (ModeCommand, Setpoint))]
    assert fleet.done


def test_below_separation_abort_every_follower_gets_a_separated_loiter():
    cfg, fleet = _fleet()
    sky = Sky(cfg)
    _, t = _run(fleet, sky, 0.5)
    for sysid in (2, 3, 4, 5):
        fleet.follower(sysid, FollowerMode(t, "GUIDED", True))
    _, t = _run(fleet, sky, t + 1.0, t_start=t)
    # Follower 3 jumps next to follower 2 (3 m apart, below separation_abort = 7.5 m).
    f2 = fleet.followers[2].fix
    close = Fix(t, f2.north + 3.0, f2.east, f2.down, f2.v_north, f2.v_east, 0.0)
    fleet.follower(3, FollowerFix(close))
    f2_next = Fix(t + DT, f2.north + f2.v_north * (t + DT - f2.time),
                  f2.east + f2.v_east * (t + DT - f2.time), f2.down, f2.v_north, f2.v_east, 0.0)
    out = fleet.follower(2, FollowerFix(f2_next))
    assert fleet.aborted and "follower 2" in fleet.aborted and "follower 3" in fleet.aborted
    loiters = {s: o for s, o in out if isinstance(o, Reposition)}
    assert set(loiters) == {2, 3, 4, 5}
    centres = [(o.north, o.east) for o in loiters.values()]
    r = max(o.radius for o in loiters.values())
    for i, a in enumerate(centres):
        for b in centres[i + 1:]:
            assert math.dist(a, b) >= 2 * r + cfg.formation.min_separation - 1e-6
    assert all(f.core.state is State.ENDED for f in fleet.followers.values())


def test_a_follower_lost_stops_alone_unless_abort_all():
    for policy, others_stop in (("continue", False), ("abort_all", True)):
        cfg, fleet = _fleet(on_follower_loss=policy)
        sky = Sky(cfg)
        _, t = _run(fleet, sky, 0.5)
        for sysid in (2, 3, 4, 5):
            fleet.follower(sysid, FollowerMode(t, "GUIDED", True))
        _, t = _run(fleet, sky, t + 1.0, t_start=t)
        fleet.follower(4, FollowerMode(t, "LOITER", True))  # another client switched it
        assert fleet.followers[4].core.state is State.ENDED and fleet.followers[4].out
        others = [fleet.followers[s].core.state for s in (2, 3, 5)]
        assert all((s is State.ENDED) == others_stop for s in others), (policy, others)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-300, 300), st.floats(-300, 300),
                       st.floats(-80, 80), st.floats(-80, 80)), min_size=2, max_size=9),
    st.floats(1.0, 120.0), st.floats(1.0, 50.0),
)
def test_separated_loiter_centres_keep_every_two_circles_apart(vehicles, radius, d_min):
    pos = [(v[0], v[1]) for v in vehicles]
    off = [(v[2], v[3]) for v in vehicles]
    # Slots closer than 1 m are refused before anything flies (the static slot check).
    for i in range(len(off)):
        for j in range(i + 1, len(off)):
            if math.dist(off[i], off[j]) < 1.0:
                return
    centres = separated_loiter_centres(pos, off, radius, d_min)
    for i in range(len(centres)):
        for j in range(i + 1, len(centres)):
            assert math.dist(centres[i], centres[j]) >= 2 * radius + d_min - 1e-6


def test_a_silent_follower_is_found_lost_from_the_masters_time():
    """Follower 3 stops reporting while the master (follower 2) goes on: ticked (the service
    ticks a link silent in wall time), its core stops it (follower_timeout), alone."""
    cfg, fleet = _fleet()
    sky = Sky(cfg)
    _, t = _run(fleet, sky, 0.5)
    for sysid in (2, 3, 4, 5):
        fleet.follower(sysid, FollowerMode(t, "GUIDED", True))
    _, t = _run(fleet, sky, t + 1.0, t_start=t)
    silent = sky.followers.pop(3)
    assert silent and fleet.followers[3].core.state in (State.ENGAGING, State.IN_FORMATION)
    _, t = _run(fleet, sky, t + 2.0, t_start=t)
    assert fleet.followers[3].core.state is State.ENGAGING  # no time passed for it yet
    fleet.tick([3], t)
    core3 = fleet.followers[3].core
    assert core3.state is State.ENDED and "follower telemetry lost" in core3.end_reason
    assert fleet.followers[3].out
    assert all(fleet.followers[s].core.state is State.ENGAGING for s in (2, 4, 5))


def _released(formation=None, downs=None):
    """A fleet flown 1.5 s (released at 0.5 s), and a Sky whose followers fly at `downs`."""
    cfg, fleet = _fleet(**(formation or {}))
    sky = Sky(cfg)
    if downs:
        base = Sky.fix

        def fix(state, t, _base=base):
            f = _base(state, t)
            for sysid, s in sky.followers.items():
                if s is state and sysid in downs:
                    return Fix(f.time, f.north, f.east, downs[sysid], f.v_north, f.v_east, 0.0)
            return f
        sky.fix = fix
    _, t = _run(fleet, sky, 0.5)
    for sysid in (2, 3, 4, 5):
        fleet.follower(sysid, FollowerMode(t, "GUIDED", True))
    _, t = _run(fleet, sky, t + 1.0, t_start=t)
    return cfg, fleet, sky, t


def _without_leader(fleet, sky, t, t_end):
    """The leader falls silent: the followers' fixes and the watchdog's ticks go on."""
    from companion.core.engagement import Tick

    out = []
    while t < t_end:
        out += fleet.handle(Tick(t))
        for sysid, state in sky.followers.items():
            out += fleet.follower(sysid, FollowerFix(sky.fix(state, t)))
        t = round(t + DT, 6)
    return out, t


def test_altitude_layers_by_slot_index_above_the_highest():
    from companion.core.fleet import altitude_layers

    base, ups = altitude_layers([0, 2, 1], [100.0, 130.0, 90.0], 20.0)
    # Layer 0 is the formation's own altitude: the first failsafe layer is one step above it.
    assert base == 130.0 and ups == [150.0, 190.0, 170.0]
    # A later failsafe keeps the first one's base: its layer is its own, never another's.
    assert altitude_layers([3], [400.0], 20.0, base=130.0) == (130.0, [210.0])


def test_leader_lost_every_follower_loiters_on_its_own_layer():
    """A silent leader: every follower's separated loiter is at its slot's layer, (k + 1) x
    step above the highest follower (follower 4 flies 12 m above the others); the circles are
    2 R + d_min apart as without layers."""
    step = 20.0
    downs = {2: -100.0, 3: -100.0, 4: -112.0, 5: -100.0}
    cfg, fleet, sky, t = _released({"failsafe_altitude_step": step}, downs)
    out, t = _without_leader(fleet, sky, t, t + 8.0)
    loiters = {s: o for s, o in out if isinstance(o, Reposition)}
    assert set(loiters) == {2, 3, 4, 5}
    slots = {fp.spec.sysid: fp.slot_index for fp in fleet.plan.followers}
    for sysid, o in loiters.items():
        assert o.up == 112.0 + (slots[sysid] + 1) * step, (sysid, o.up)
    ups = sorted(o.up for o in loiters.values())
    assert all(b - a >= step for a, b in zip(ups, ups[1:], strict=False))
    centres = [(o.north, o.east) for o in loiters.values()]
    for i, a in enumerate(centres):
        for b in centres[i + 1:]:
            assert math.dist(a, b) >= 2 * 60.0 + cfg.formation.min_separation - 1e-6
    assert all(f.core.state is State.FAILSAFE for f in fleet.followers.values())


def test_without_layers_every_follower_loiters_at_its_own_altitude():
    _, fleet, sky, t = _released()
    out, _ = _without_leader(fleet, sky, t, t + 8.0)
    loiters = [o for _, o in out if isinstance(o, Reposition)]
    assert len(loiters) == 4 and all(o.up is None for o in loiters)


def test_separation_is_measured_in_space():
    """Two followers 5 m apart horizontally but 30 m apart vertically are 30.4 m apart: no
    warning; the same two at one altitude are 5 m apart."""
    from companion.guidance.separation import separation_at

    rep = separation_at(0.0, {"a": (0.0, 0.0, -100.0), "b": (3.0, 4.0, -130.0)}, 15.0)
    assert rep.closest.distance == math.sqrt(925.0) and rep.ok
    rep = separation_at(0.0, {"a": (0.0, 0.0), "b": (3.0, 4.0)}, 15.0)
    assert rep.closest.distance == 5.0 and not rep.ok


def test_below_separation_abort_in_the_failsafe_is_still_reported():
    """Every follower in failsafe (the leader lost) and on its loiter: two of them then come
    within separation_abort. Nothing is left to abort, but the monitor still runs (the watch
    after the failsafe) and says so, once for the pair, critical."""
    cfg, fleet, sky, t = _released()
    out, t = _without_leader(fleet, sky, t, t + 8.0)
    assert all(f.core.state is State.FAILSAFE for f in fleet.followers.values())
    assert fleet.watch_until is not None and not fleet.done
    # Follower 3 reported 3 m from follower 2: the master's next fix runs the monitor.
    f2 = sky.fix(sky.followers[2], t)
    fleet.follower(3, FollowerFix(Fix(t, f2.north + 3.0, f2.east, f2.down, f2.v_north,
                                      f2.v_east, 0.0)))
    out = fleet.follower(2, FollowerFix(f2))
    crit = [o for _, o in out if getattr(o, "severity", None) == "critical"]
    assert len(crit) == 1 and "follower 2/follower 3" in crit[0].text
    assert "separation_abort" in crit[0].text and "failsafe" in crit[0].text
    # Still close at the next fix: said once, not every fix.
    t2 = round(t + DT, 6)
    f2 = sky.fix(sky.followers[2], t2)
    fleet.follower(3, FollowerFix(Fix(t2, f2.north + 3.0, f2.east, f2.down, 0.0, 0.0, 0.0)))
    out = fleet.follower(2, FollowerFix(f2))
    assert not [o for _, o in out if getattr(o, "severity", None) == "critical"]
    assert fleet.measured_min[0] < cfg.formation.abort_distance


def test_the_monitor_goes_on_when_the_master_falls_silent():
    """The master follower (2) stops reporting: the monitor runs on the next follower's fixes
    (its separation samples go on, in the same timeline)."""
    from companion.core.fleet import SeparationSample

    cfg, fleet, sky, t = _released()
    sky.followers.pop(2)
    out, t = _run(fleet, sky, t + 3.0, t_start=t)
    samples = [o for _, o in out if isinstance(o, SeparationSample)]
    late = [s for s in samples if s.time > t - 1.5]
    assert late, [s.time for s in samples]
    assert all("follower 2" not in (p.a, p.b) for s in late for p in s.report.pairs)


def test_a_follower_stopped_alone_loiters_above_those_flying_on():
    """Follower 3's core alone finds the leader lost (as a follower's clock run ahead makes
    it): its separated loiter is a step above every follower, the others fly on at theirs;
    the formation's later failsafe puts the others on layers of their own, none on 3's."""
    step = 20.0
    cfg, fleet, sky, t = _released({"failsafe_altitude_step": step})
    core3 = fleet.followers[3].core
    lost_at = core3.leader.latest.time + 10.0  # its own view: the leader 10 s old
    out = fleet.tick([3], lost_at)
    out += fleet.tick([3], lost_at + 0.1)
    mine = [o for s, o in out if isinstance(o, Reposition)]
    assert [s for s, o in out if isinstance(o, Reposition)] == [3] and len(mine) == 1
    assert mine[0].up == 100.0 + (fleet._slot_index(fleet.followers[3]) + 1) * step
    assert mine[0].up >= 100.0 + step  # above every follower still flying
    assert all(fleet.followers[s].core.state in (State.ENGAGING, State.IN_FORMATION)
               for s in (2, 4, 5))
    out, t = _without_leader(fleet, sky, t, t + 8.0)
    ups = {s: o.up for s, o in out if isinstance(o, Reposition)}
    assert set(ups) == {2, 4, 5}
    assert len(set(ups.values()) | {mine[0].up}) == 4


def test_the_monitor_watches_a_failsafe_of_any_action():
    """failsafe_action = "RTL": no separated loiter, but every follower is still flying, now
    towards its home; the formation is watched (separation samples) as after the loiters."""
    from dataclasses import replace

    from companion.core.fleet import SeparationSample

    cfg, fleet = _fleet()
    fleet.settings = replace(fleet.settings, failsafe_action="RTL")
    for f in fleet.followers.values():
        f.core.settings = replace(f.core.settings, failsafe_action="RTL")
    sky = Sky(cfg)
    _, t = _run(fleet, sky, 0.5)
    for sysid in (2, 3, 4, 5):
        fleet.follower(sysid, FollowerMode(t, "GUIDED", True))
    _, t = _run(fleet, sky, t + 1.0, t_start=t)
    out, t = _without_leader(fleet, sky, t, t + 8.0)
    assert not [o for _, o in out if isinstance(o, Reposition)]
    assert {s for s, o in out if isinstance(o, ModeCommand) and o.mode == "RTL"} == {2, 3, 4, 5}
    assert fleet.watch_until is not None and not fleet.done
    out, _ = _without_leader(fleet, sky, t, t + 3.0)
    assert [o for _, o in out if isinstance(o, SeparationSample)]
