"""`companion simulate` with `[leader] turns`: a manoeuvre reproducible without the network."""

from __future__ import annotations

import json
from pathlib import Path

from companion.cli import main

DEMO = Path(__file__).resolve().parents[2] / "configs" / "demo" / "case2.toml"
TURN = "\n[leader]\nturns = [{ time = 80.0, course_change_deg = 45.0 }]\nturn_rate_deg_s = 3.0\n"


def config(tmp_path: Path) -> Path:
    p = tmp_path / "turning.toml"
    p.write_text(DEMO.read_text() + TURN)
    return p


def test_simulate_kinematic_flies_the_turn_and_reports_the_slip(tmp_path, capsys):
    rc = main(["simulate", str(config(tmp_path)), "--model", "kinematic", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert out["reached"] and out["replans"] >= 10
    assert out["arrival_slip_s"] > 1.0  # 45 deg 80 s into 100 s: not achievable any more
    # e_t is against the time planned at the start: late by about the slip
    assert out["engagement_time_error_s"] > 0.9 * out["arrival_slip_s"]


def test_simulate_ideal_refuses_a_turning_leader(tmp_path, capsys):
    rc = main(["simulate", str(config(tmp_path)), "--json"])
    cap = capsys.readouterr()
    assert rc == 2
    assert "leader.turns" in cap.err and "--model kinematic" in cap.err
    assert len(cap.err.strip().splitlines()) == 1
