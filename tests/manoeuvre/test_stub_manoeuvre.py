"""Acceptance against the stub (issue 12): the leader flies the stub's own `turns`; both
output faces (configs/demo/case2.toml: velocity setpoints, case2-arduplane.toml: GUIDED_CHANGE_*
commands). Arrival and station keeping are measured from the tlog alone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.service.harness import DEMO, DEMO_PLANE

from .stub_flights import (
    START,
    first_arrival,
    fly_manoeuvre,
    rotating_slot_errors,
    slot_error_at,
)

FACES = [pytest.param(DEMO, id="velocity"), pytest.param(DEMO_PLANE, id="arduplane")]
EPS = 0.25  # the demo configs' position_tolerance


@pytest.mark.parametrize("config", FACES)
def test_turn_40s_in_keeps_the_absolute_arrival_instant(tmp_path, config):
    """45 deg at 3 deg/s, 40 s into the 100 s engagement: arrival at the instant asked for at
    the start, within 0.5 %."""
    report, evs = fly_manoeuvre(tmp_path, config, [(START + 40.0, 45.0)], 3.0)
    s = report.summary
    assert s["reached"], s["end_reason"]
    assert s["arrival_slip_s"] == 0.0 and s["replans"] >= 10, s
    assert abs(s["engagement_time_actual"] - 100.0) <= 0.005 * 100.0, s
    # From the tlog alone: in the slot (rotated with the leader's recorded course) at the
    # instant asked for, and not long before it. (The first crossing of eps_p itself is not
    # resolved to 0.5 s from the tlog: on the tail the distance shrinks by ~3 cm/s, about what
    # the 1 cm/s quantisation of the leader's velocity puts on its course at the slot.)
    tlog = tmp_path / "flight.tlog"
    assert slot_error_at(tlog, evs, 100.0) <= 2.0 * EPS
    assert slot_error_at(tlog, evs, 90.0) > EPS
    arrival = first_arrival(tlog, evs, EPS)
    assert arrival is not None and abs(arrival - 100.0) <= 3.0, arrival


@pytest.mark.parametrize("config", FACES)
def test_unachievable_turn_reports_the_slip_and_arrives_then(tmp_path, config):
    """45 deg 80 s in: 100 s is no longer achievable; the slip is reported (event and
    summary) and the follower arrives at the reported time within 0.5 %."""
    report, evs = fly_manoeuvre(tmp_path, config, [(START + 80.0, 45.0)], 3.0)
    s = report.summary
    assert s["reached"], s["end_reason"]
    slip = s["arrival_slip_s"]
    assert slip > 1.0, s
    assert any(e["kind"] == "notice" and "arrival moves" in e["text"] for e in evs)
    due = 100.0 + slip
    assert s["engagement_time"] == pytest.approx(due)
    assert abs(s["engagement_time_actual"] - due) <= 0.005 * due, s
    tlog = tmp_path / "flight.tlog"
    assert slot_error_at(tlog, evs, due) <= 2.0 * EPS
    arrival = first_arrival(tlog, evs, EPS)
    assert arrival is not None and abs(arrival - due) <= 3.0, (arrival, due)


def station_keeping(tmp_path, config, turns, rate, hold):
    report, evs = fly_manoeuvre(tmp_path, config, turns, rate, duration=400.0, hold=hold,
                                wall_limit=240.0, speedup=10.0)
    s = report.summary
    assert s["reached"], s["end_reason"]
    eng = next(e for e in evs if e["kind"] == "engagement")
    arrived = eng["t0"] + s["engagement_time_actual"]
    t, d = rotating_slot_errors(tmp_path / "flight.tlog", evs, arrived + 1.0, arrived + hold)
    assert t[-1] - t[0] > hold - 5.0  # the whole manoeuvre is in the measurement
    return s, float(np.sqrt(np.mean(d**2))), float(d.max())


@pytest.mark.parametrize("config", FACES)
def test_station_keeping_through_a_90_degree_turn(tmp_path, config):
    s, rms, worst = station_keeping(tmp_path, config, [(START + 110.0, 90.0)], 3.0, 50.0)
    assert rms <= 2.0 and worst <= 5.0, (rms, worst, s["slot_error_rms"], s["slot_error_max"])


@pytest.mark.parametrize("config", FACES)
def test_station_keeping_round_a_racetrack(tmp_path, config):
    """Two 180 deg turns at 6 deg/s with a 10 s straight between them."""
    turns = [(START + 110.0, 180.0), (START + 150.0, 180.0)]
    s, rms, worst = station_keeping(tmp_path, config, turns, 6.0, 90.0)
    assert rms <= 2.0 and worst <= 5.0, (rms, worst, s["slot_error_rms"], s["slot_error_max"])
    assert math.isfinite(s["slot_error_rms"])
