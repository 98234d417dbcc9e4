"""The sans-I/O engagement core's state machine, driven directly (no sockets, no clocks)."""

from companion.core.engagement import (
    Engagement,
    EngagementSettings,
    FollowerFix,
    FollowerMode,
    LeaderFix,
    ModeCommand,
    Notice,
    Setpoint,
    State,
    Stop,
    Tick,
)
from companion.core.estimator import Fix
from companion.guidance.scenario import Scenario


def _leader(t):
    return LeaderFix(Fix(t, 100.0, 30.0 + 12.0 * t, -100.0, 0.0, 12.0))


def _follower(t, east=0.0):
    return FollowerFix(Fix(t, 0.0, east + 12.0 * t, -100.0, 0.0, 12.0))


def _engaged(**settings):
    core = Engagement(Scenario(engagement_time=100.0), EngagementSettings(**settings))
    for i in range(10):
        core.handle(_leader(i * 0.05))
    out = core.handle(FollowerMode(0.45, "GUIDED", True))
    out += core.handle(_follower(0.5))
    assert core.state is State.ENGAGING, out
    return core


def test_waits_for_heartbeat_leader_fixes_then_engages_in_guided():
    core = Engagement(Scenario(engagement_time=100.0))
    assert core.handle(_follower(0.0)) == [] and core.state is State.WAITING  # no HEARTBEAT yet
    core.handle(FollowerMode(0.0, "AUTO", True))
    for i in range(6):
        core.handle(_leader(i * 0.05))
    core.handle(_follower(0.3))
    assert core.state is State.READY  # plan feasible, operator has not switched to GUIDED
    out = core.handle(FollowerMode(0.4, "GUIDED", True))
    assert core.state is State.ENGAGING
    assert any(isinstance(o, Setpoint) for o in out)


def test_takeover_asks_for_guided():
    core = Engagement(Scenario(engagement_time=100.0), EngagementSettings(takeover=True))
    core.handle(FollowerMode(0.0, "AUTO", True))
    for i in range(6):
        core.handle(_leader(i * 0.05))
    out = core.handle(_follower(0.3))
    assert [o.mode for o in out if isinstance(o, ModeCommand)] == ["GUIDED"]


def test_infeasible_request_is_refused_and_nothing_commanded():
    core = Engagement(Scenario(engagement_time=10.0), EngagementSettings(takeover=True))
    core.handle(FollowerMode(0.0, "AUTO", True))
    out = []
    for i in range(6):
        out += core.handle(_leader(i * 0.05))
    out += core.handle(_follower(0.3))
    assert core.state is State.ENDED and "achievable" in core.refusal
    assert not [o for o in out if isinstance(o, Setpoint | ModeCommand)]
    assert any(isinstance(o, Notice) and o.severity == "critical" for o in out)


def test_leader_silence_dead_reckons_then_fails_safe():
    core = _engaged(leader_timeout=1.0, failsafe_hold=3.0, failsafe_action="RTL")
    out = []
    t = 0.55
    while t < 6.0 and core.state is State.ENGAGING:
        out += core.handle(_follower(t))
        t += 0.05
    texts = [o.text for o in out if isinstance(o, Notice)]
    assert any("holding its last course" in x for x in texts)
    assert core.state is State.FAILSAFE
    assert [o.mode for o in out if isinstance(o, ModeCommand)] == ["RTL"]
    assert abs(t - 0.45 - 4.0) < 0.11  # 1 s + 3 s after the last leader fix
    assert core.handle(_follower(t + 0.05)) == []  # nothing more is commanded


def test_follower_silence_stops_commanding():
    core = _engaged(follower_timeout=1.0)
    out = core.handle(Tick(2.0))
    assert core.state is State.ENDED and "follower telemetry lost" in core.end_reason
    assert not [o for o in out if isinstance(o, Setpoint)]


def test_leaving_guided_ends_within_the_tick_and_is_never_retaken():
    core = _engaged()
    out = core.handle(FollowerMode(1.0, "LOITER", True))
    assert core.state is State.ENDED
    out += core.handle(_leader(1.05)) + core.handle(_follower(1.1))
    out += core.handle(FollowerMode(1.2, "GUIDED", True))
    assert not [o for o in out if isinstance(o, Setpoint | ModeCommand)]


def test_stop_commands_the_exit_action():
    core = _engaged(exit_action="LOITER")
    out = core.handle(Stop(1.0, "signal SIGTERM"))
    assert [o.mode for o in out if isinstance(o, ModeCommand)] == ["LOITER"]
    assert core.state is State.ENDED


def test_implausible_fixes_are_rejected_and_counted():
    core = _engaged()
    core.handle(FollowerFix(Fix(0.6, float("nan"), 0.0, -100.0, 0.0, 12.0)))
    core.handle(FollowerFix(Fix(0.65, 5000.0, 0.0, -100.0, 0.0, 12.0)))  # 100 km/s
    core.handle(_follower(0.5))  # older than the newest
    assert core.rejected == {"follower_not_finite": 1, "follower_jump": 1, "follower_old": 1}
