"""Issue 10, never act on stale data: formation is position, course and speed within tolerance
and held (not a crossing); past max_telemetry_lag nothing more is commanded; the plan is made on
what the follower is doing. The core driven directly with synthetic telemetry."""

import itertools
import math

import numpy as np
import pytest

from companion.core.engagement import (
    Engagement,
    EngagementSettings,
    FollowerFix,
    FollowerMode,
    LeaderFix,
    LinkLag,
    ModeCommand,
    Notice,
    Setpoint,
    State,
)
from companion.core.estimator import Fix, LineFit, line_fit_reading
from companion.guidance.scenario import GuidanceParams, Scenario
from companion.guidance.turn_in import predict_turn
from companion.offline.montecarlo import kinematic

DT = 0.05
G = GuidanceParams(position_tolerance=0.25, heading_tolerance_deg=0.25, speed_tolerance=0.25)


def slot(t):
    """Leader flies east at 12 m/s along north = 100; the slot is 25 m behind, 25 m right."""
    return 75.0, 5.0 + 12.0 * t


def _start(**settings) -> Engagement:
    core = Engagement(Scenario(engagement_time=100.0, guidance=G), EngagementSettings(**settings))
    for i in range(10):
        t = i * DT
        core.handle(LeaderFix(Fix(t, 100.0, 30.0 + 12.0 * t, -100.0, 0.0, 12.0)))
    core.handle(FollowerMode(0.45, "GUIDED", True))
    return core


def _fly(core, offset, t_end, t0=0.5):
    """Follower fixes at slot(t) + (offset(t), 0), reaching there from the origin by t0 + 1."""
    out = []
    n = int(round((t_end - t0) / DT))
    for i in range(n + 1):
        t = t0 + i * DT
        core.handle(LeaderFix(Fix(t, 100.0, 30.0 + 12.0 * t, -100.0, 0.0, 12.0)))
        sn, se = slot(t)
        target = (sn + offset(t), se)
        w = min((t - t0) / 1.0, 1.0)  # first second: from the origin onto the offset track
        north, east = w * target[0], w * target[1]
        out += core.handle(FollowerFix(Fix(t, north, east, -100.0, 0.0, 12.0)))
    return out


def test_a_pass_through_the_slot_is_not_an_arrival():
    core = _start()
    out = _fly(core, lambda t: -10.0 if t < 5.0 else -10.0 + 4.0 * (t - 5.0), 12.0)
    assert core.state is State.ENGAGING
    assert core.engaged.arrival is None and core.engaged.passes == 1
    assert any(isinstance(o, Notice) and "without holding formation" in o.text for o in out)
    assert core.summary()["reached"] is False


TAU = 11.0  # s: the exponential's tail as flown (k / v_l = 135 m / 12 m/s in Case 2)


def settle(t):
    return -10.0 * math.exp(-(t - 1.5) / TAU) if t > 1.5 else -10.0


CROSSING = 1.5 + TAU * math.log(10.0 / 0.25)  # 10 e^(-(t - 1.5) / tau) = eps_p


def test_an_arrival_that_holds_counts_from_its_first_crossing():
    core = _start()
    out = _fly(core, settle, CROSSING + 5.0)
    assert core.state is State.IN_FORMATION
    # The fitted track (3 s line) lags the exponential a little: within a tenth of a second.
    assert core.engaged.arrival == pytest.approx(CROSSING, abs=0.1)
    entered = [o for o in out if getattr(o, "new", None) is State.IN_FORMATION]
    assert entered and entered[0].time >= core.engaged.arrival + G.arrival_hold - 1e-9


def test_the_arrival_on_the_paths_own_decay_is_its_crossing():
    """The closing gap decaying as the planned path makes it decay (e^(-v_l t / k)): the
    arrival is the crossing of eps_p to a few ms. A line through the last 3 s under-reads a
    decaying gap at its newest fix (by (v_l/k)^2 (3 s)^2 / 12 of it: 0.07 s of arrival at this
    k); estimator.line_fit_reading takes that out."""
    core = _start()
    first = []

    def on_path(t):
        if core.engaged is None:
            return -10.0
        tau = core.engaged.path.k / 12.0
        if not first:
            first.append(t)
        return -10.0 * math.exp(-(t - first[0]) / tau)

    _fly(core, on_path, 200.0)
    tau = core.engaged.path.k / 12.0
    crossing = first[0] + tau * math.log(10.0 / 0.25)
    assert core.state is State.IN_FORMATION
    assert core.engaged.arrival == pytest.approx(crossing, abs=0.005)


def test_line_fit_reading_is_the_line_fits_own():
    """line_fit_reading is what LineFit reads at its newest fix of a decaying signal, as a
    fraction of the signal there; the vectorised loop's copy is the same function."""
    for rate in (1e-9, 1e-4, 0.05, 0.089, 0.3):
        fit = LineFit(window=3.0)
        ts = [i * DT for i in range(200)]
        for t in ts:
            fit.add(Fix(t, 5.0 * math.exp(-rate * t), 12.0 * t, -100.0, 0.0, 12.0))
        est = fit.estimate(ts[-1])
        true = 5.0 * math.exp(-rate * ts[-1])
        reading = line_fit_reading(len(fit), fit.span, rate)
        assert est.north / true == pytest.approx(reading, rel=1e-9), rate
        assert kinematic.line_fit_reading(len(fit), fit.span, np.array([rate]))[0] == \
            pytest.approx(reading, rel=1e-12)
    assert line_fit_reading(61, 3.0, 0.0) == 1.0 and line_fit_reading(2, 3.0, 0.1) == 1.0


def test_course_off_delays_the_arrival_until_it_holds():
    """Within the position tolerance but drifting across the track at 5 cm/s for 4 s (course
    off by about 0.33 deg > eps_psi): not formation until the drift stops."""
    drift_end = CROSSING + 4.0

    def drifting(t):
        return settle(t) + 0.05 * min(max(t - CROSSING, 0.0), 4.0)

    core = _start()
    _fly(core, drifting, drift_end + 5.0)
    assert core.state is State.IN_FORMATION
    assert core.engaged.arrival > drift_end - G.arrival_hold - 0.2
    assert core.engaged.passes == 0
    plain = _start()
    _fly(plain, settle, drift_end + 5.0)
    assert plain.engaged.arrival == pytest.approx(CROSSING, abs=0.1)


def test_lag_past_the_limit_while_engaged_commands_the_failsafe():
    core = _start(max_telemetry_lag=0.5)
    _fly(core, lambda t: -10.0, 3.0)
    assert core.state is State.ENGAGING
    assert core.handle(LinkLag(3.0, "leader", 0.3)) == []
    out = core.handle(LinkLag(3.05, "leader", 2.4))
    assert core.state is State.ENGAGING  # warned: failsafe after failsafe_hold unless it recovers
    assert any(isinstance(o, Notice) and "unless it recovers" in o.text for o in out)
    assert core.handle(LinkLag(4.0, "leader", 0.2))[0].text.startswith("telemetry lag back")
    core.handle(LinkLag(4.5, "leader", 2.4))
    out = core.handle(LinkLag(4.5 + 3.0, "leader", 2.4))  # failsafe_hold 3 s, still lagging
    assert core.state is State.FAILSAFE
    assert [o.mode for o in out if isinstance(o, ModeCommand)] == ["LOITER"]
    assert "telemetry lag 2.40 s on the leader link" in core.end_reason
    assert not [o for o in _fly(core, lambda t: -10.0, 9.0, t0=7.6) if isinstance(o, Setpoint)]


def test_lag_before_the_start_holds_the_start():
    core = _start(max_telemetry_lag=0.5)
    out = core.handle(LinkLag(0.4, "follower", 3.0))
    assert any(isinstance(o, Notice) and "not starting" in o.text for o in out)
    _fly(core, lambda t: -10.0, 1.0)
    assert core.state in (State.WAITING, State.READY) and core.engaged is None
    core.handle(LinkLag(1.1, "follower", 0.01))
    _fly(core, lambda t: -10.0, 2.0, t0=1.15)
    assert core.state is State.ENGAGING


def test_the_plan_flies_the_turn_onto_the_path_first_and_keeps_the_arrival_instant():
    """A follower found flying the wrong way (circling in GUIDED) is planned with the turn."""
    core = Engagement(Scenario(engagement_time=100.0, guidance=G))
    for i in range(10):
        t = i * DT
        core.handle(LeaderFix(Fix(t, 100.0, 30.0 + 12.0 * t, -100.0, 0.0, 12.0)))
    core.handle(FollowerMode(0.45, "GUIDED", True))
    # Flying west (270 deg) at 12 m/s, away from the leader.
    out = core.handle(FollowerFix(Fix(0.5, 0.0, 0.0, -100.0, 0.0, -12.0)))
    eng = core.engaged
    assert eng is not None and eng.turn is not None
    turn = predict_turn(math.radians(270.0), eng.turn.course1, 12.0, 25.0)
    assert eng.turn.duration == pytest.approx(turn.duration)
    assert eng.turn.duration > 2.0  # well over 90 deg at R 25 m, 12 m/s
    assert eng.engagement_time == pytest.approx(100.0)  # the absolute instant is kept
    assert eng.plan.engagement_time == pytest.approx(100.0 - eng.turn.duration, abs=1e-3)
    notes = [o.text for o in out if isinstance(o, Notice)]
    assert any("measured course 270.0 deg" in n and "turn" in n for n in notes)
    sp = [o for o in out if isinstance(o, Setpoint)][0]
    assert sp.course_deg == pytest.approx(math.degrees(eng.turn.course1) % 360.0)


def test_past_t_f_the_command_stays_on_the_curve_being_flown():
    """Not yet arrived at t_f (a follower that fell behind its exponential): the command keeps
    the curve the follower was flying, re-anchored where it is, instead of jumping back to the
    path planned at the start. Seen in 20x formation flights: that jump turned the ArduPlane
    faces 0.7 deg off the leader's course just past t_f, and the course test held their
    arrival ~3 s (e_t +2.7 %)."""
    slow = 3.0 * TAU  # the follower closes three times slower than planned

    def behind(t):
        return -10.0 * math.exp(-(t - 1.5) / slow) if t > 1.5 else -10.0

    core = _start()
    out = _fly(core, behind, 0.5 + 104.0)
    t_plan = core.engaged.t0 + core.engaged.engagement_time
    assert core.engaged.arrival is None  # still behind at t_f: the case in question
    sps = [o for o in out if isinstance(o, Setpoint) and t_plan - 2.0 <= o.time <= t_plan + 2.0]
    assert sps and sps[0].time < t_plan < sps[-1].time
    steps = [abs(b.course_deg - a.course_deg) for a, b in itertools.pairwise(sps)]
    assert max(steps) < 0.02, max(steps)


def test_the_last_tick_before_t_f_keeps_a_flyable_command():
    """A follower 3 mm outside eps_p as t_f comes, on its slot along the track: the re-anchored
    k' = run / ln(gap / eps_p) is 0 / 0 there. Recorded in a 20x formation flight: on the tick
    30 us before t_f, k' came out 1e-4 m, the speed command went to max_speed (30 m/s), and,
    kept past t_f, flew the follower 8 m past its slot (e_t +3 to +11 %). In the last
    REANCHOR_HOLD_S the k flown before is kept, to t_f and past it."""
    gap = G.position_tolerance + 0.003

    def outside(t):
        return -gap - (10.0 - gap) * math.exp(-(t - 1.5) / 5.0) if t > 1.5 else -10.0

    core = Engagement(Scenario(engagement_time=100.0 + 3e-5, guidance=G), EngagementSettings())
    for i in range(10):
        t = i * DT
        core.handle(LeaderFix(Fix(t, 100.0, 30.0 + 12.0 * t, -100.0, 0.0, 12.0)))
    core.handle(FollowerMode(0.45, "GUIDED", True))
    out = _fly(core, outside, 0.5 + 103.0)
    eng = core.engaged
    t_plan = eng.t0 + eng.engagement_time
    sps = [o for o in out if isinstance(o, Setpoint) and t_plan - 3.0 <= o.time <= t_plan + 2.0]
    assert any(0.0 < t_plan - sp.time < 1e-3 for sp in sps)  # the tick in question
    assert max(abs(sp.ground_speed - 12.0) for sp in sps) < 0.5
    steps = [abs(b.course_deg - a.course_deg) for a, b in itertools.pairwise(sps)]
    assert max(steps) < 0.02, max(steps)
    assert eng.reanchored_k is not None and eng.reanchored_k > 50.0
