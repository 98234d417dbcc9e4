"""Issue 10, stream rates that hold: the pure stream keeper and lag meter (streams.py)."""

import pytest

from companion.core.streams import (
    LagMeter,
    RateMeter,
    Request,
    StreamKeeper,
    StreamNotice,
    StreamTarget,
)

POS = StreamTarget("leader", 1, 33, "GLOBAL_POSITION_INT", 20.0)
WIND = StreamTarget("follower", 2, 168, "WIND", 1.0)


def _feed(keeper, target, t0, t1, rate):
    n = int(round((t1 - t0) * rate))
    for i in range(n):
        keeper.observe(target.sysid, target.name, t0 + i / rate)


def test_rate_meter_counts_on_the_telemetry_timeline():
    m = RateMeter(2.0)
    for i in range(100):
        m.add(i * 0.05)
    assert m.rate(4.95) == pytest.approx(20.0, abs=0.5)
    assert RateMeter(2.0).rate(1.0) is None


def test_nothing_is_asked_before_the_target_is_heard():
    k = StreamKeeper((POS,))
    assert k.due(0.0, frozenset()) == []
    first = k.due(0.5, frozenset({1}))
    assert [type(a) for a in first] == [Request] and first[0].reason == "first request"


def test_a_rate_that_falls_is_asked_again_and_a_lasting_fall_warns():
    k = StreamKeeper((POS,))
    k.due(0.0, {1})
    _feed(k, POS, 0.0, 5.0, 20.0)
    assert k.due(5.0, {1}) == []  # held
    # Something resets the interval to 4 Hz (MAVProxy's REQUEST_DATA_STREAM on ArduPilot).
    actions = []
    t = 5.0
    for _ in range(12):
        _feed(k, POS, t, t + 1.0, 4.0)
        t += 1.0
        actions += k.due(t, {1})
    requests = [a for a in actions if isinstance(a, Request)]
    warnings = [a for a in actions if isinstance(a, StreamNotice) and a.severity == "warning"]
    assert len(requests) >= 4 and all(r.reason.startswith("measured") for r in requests)
    assert float(requests[-1].reason.split()[1]) < 5.0
    assert len(warnings) == 1 and "cannot hold 20 Hz GLOBAL_POSITION_INT" in warnings[0].text
    # It comes back: an info notice, and no more requests.
    _feed(k, POS, t, t + 3.0, 20.0)
    back = k.due(t + 3.0, {1})
    assert [a.severity for a in back if isinstance(a, StreamNotice)] == ["info"]
    assert k.report(t + 3.0)["leader"]["GLOBAL_POSITION_INT"]["held"]


def test_a_slow_stream_is_not_low_by_counting_phase():
    k = StreamKeeper((WIND,))
    k.due(0.0, {2})
    for t in range(1, 30):
        k.observe(2, "WIND", t - 0.5)
        assert not [a for a in k.due(float(t), {2}) if isinstance(a, Request)], t


def test_a_refused_request_is_not_repeated():
    k = StreamKeeper((WIND,))
    k.due(0.0, {2})
    notes = k.acked(WIND, "UNSUPPORTED")
    assert notes and "UNSUPPORTED" in notes[0].text
    assert k.due(10.0, {2}) == []


def test_lag_is_the_least_of_the_last_round_trips_in_telemetry_seconds():
    lag = LagMeter(keep=3)
    for i, rtt in enumerate((0.010, 0.200, 0.012)):
        lag.sent(i, 1.0 + i)
        assert lag.reply(i, 1.0 + i + rtt) == pytest.approx(rtt)
    assert lag.reply(99, 5.0) is None  # someone else's TIMESYNC
    assert lag.lag(rate=20.0) == pytest.approx(0.010 / 2 * 20.0)
    assert lag.max_rtt == pytest.approx(0.2)
