"""Replay of a manoeuvring flight (issue 12 acceptance): the open-loop re-run of the
engagement core on the recorded telemetry reproduces every recorded setpoint to float32
rounding, re-plans on the leader's turn included (the core is pure: the same fixes give the
same plans)."""

from __future__ import annotations

import json

from companion.cli import main
from tests.service.harness import DEMO

from .stub_flights import START, fly_manoeuvre


def test_manoeuvring_flight_replays_to_float32(tmp_path, capsys):
    report, _ = fly_manoeuvre(tmp_path, DEMO, [(START + 40.0, 45.0)], 3.0)
    live = report.summary
    assert live["reached"], live["end_reason"]
    assert live["replans"] >= 10
    rc = main(["replay", str(tmp_path / "flight.tlog"), "--json"])
    out = capsys.readouterr().out.strip()
    assert rc == 0
    res = json.loads(out)
    assert res["setpoints_matched"] == res["setpoints_recorded"] > 1000
    assert res["setpoints_within_float32"] is True
    assert abs(res["engagement_time_actual"] - live["engagement_time_actual"]) <= 0.05
