"""Issue 4 acceptance: the service over MAVLink against the stub, on loopback."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from .harness import (
    DEMO,
    DEMO_PLANE,
    ROOT,
    demo_config,
    events,
    fly,
    send_to_vehicle,
    slot_distance_from_tlog,
    tlog_messages,
)


@pytest.mark.parametrize("config", [DEMO, DEMO_PLANE], ids=["velocity", "arduplane"])
def test_demo_case2_over_mavlink(tmp_path, config):
    """Both output profiles: formation reached, |e_t| <= 0.5 %, within 0.5 m of the slot at
    the planned time (from the tlog), exit 0 (the subprocess timeout only bounds a hang)."""
    p = subprocess.run(
        [sys.executable, "-m", "companion", "demo", str(config), "--json", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout)
    assert out["reached"]
    assert abs(out["engagement_time_error_pct"]) <= 0.5
    assert out["wall_time_s"] > 0.0  # reported; the figure is the benchmark's (README)
    assert out["setpoints_sent"] > 1000
    evs = [json.loads(x) for x in (tmp_path / "demo.events.jsonl").read_text().splitlines()]
    d = slot_distance_from_tlog(tmp_path / "demo.tlog", evs)
    assert d <= 0.5
    # Every transition is logged with its reason.
    kinds = [(e["old"], e["new"]) for e in evs if e["kind"] == "transition"]
    assert ("waiting", "ready") in kinds and ("ready", "engaging") in kinds
    assert ("engaging", "in_formation") in kinds
    assert all(e["reason"] for e in evs if e["kind"] == "transition")
    figures = {Path(f).name for f in out["figures"]}
    assert {"demo_tracks.png", "demo_closing_distance.png", "demo_setpoints.png"} <= figures


def test_leader_link_cut_runs_the_failsafe_sequence(tmp_path):
    cfg, stub = demo_config(tmp_path, leader_timeout=1.0, failsafe_hold=3.0,
                            failsafe_action="LOITER")

    def silence_leader(world):
        # The leader's radio goes out of range: its stub link stops sending (an attribute
        # assignment, safe across the stub's thread). A stream disabled by a GCS is another
        # matter: the companion asks for it again (test below).
        world.vehicle(1).link._peer = None

    report, service, world = fly(tmp_path, cfg, stub, [(40.0, silence_leader)])
    assert service.core.state.value == "failsafe"
    assert report.exit_code == 1
    assert world.vehicle(2).mode == "LOITER"
    evs = events(tmp_path)
    msgs = tlog_messages(tmp_path, ["GLOBAL_POSITION_INT", "SYSTEM_TIME"])
    # The leader's last fix on the follower's boot clock (the events' timeline), through
    # SYSTEM_TIME: the stub's vehicles boot at different times, as real ones do.
    unix = {}
    for _, m in msgs:
        if m.get_type() == "SYSTEM_TIME" and m.get_srcComponent() == 1:
            unix.setdefault(m.get_srcSystem(), m.time_unix_usec / 1e6 - m.time_boot_ms / 1e3)
    last_leader = max(m.time_boot_ms / 1e3 for _, m in msgs
                      if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == 1)
    last_leader += unix[1] - unix[2]
    # The first dead-reckoning notice after the cut (a busy host can delay telemetry past
    # leader_timeout earlier too: that notice is true, but not this one).
    dr = next(e for e in evs if e["kind"] == "notice" and "holding its last course" in e["text"]
              and e["time"] >= last_leader)
    fs = next(e for e in evs if e["kind"] == "transition" and e["new"] == "failsafe")
    assert dr["time"] - last_leader == pytest.approx(1.0, abs=0.15)
    assert fs["time"] - last_leader == pytest.approx(4.0, abs=0.15)
    acks = [e for e in evs if e["kind"] == "mode_ack" and e["mode"] == "LOITER"]
    assert acks and acks[0]["result"] == "MAV_RESULT_ACCEPTED"


def test_a_stream_disabled_by_another_client_is_asked_for_again(tmp_path):
    """Issue 10: an interval asked once does not hold (another client, or MAVProxy's
    REQUEST_DATA_STREAM on ArduPilot, resets it): the measured rate falls, the companion asks
    again, and the engagement carries on to formation."""
    cfg, stub = demo_config(tmp_path)

    def disable_leader_positions(world):
        send_to_vehicle(world, 1, lambda mav: mav.command_long_encode(
            1, 1, 511, 0, 33, -1, 0, 0, 0, 0, 0))

    report, service, world = fly(tmp_path, cfg, stub, [(40.0, disable_leader_positions)])
    assert report.exit_code == 0 and report.summary["reached"], report.summary["end_reason"]
    evs = events(tmp_path)
    again = [e for e in evs if e["kind"] == "stream_request" and e["who"] == "leader"
             and e["message"] == "GLOBAL_POSITION_INT" and e["reason"].startswith("measured")]
    assert again, "the fallen rate was not noticed"
    acks = [e for e in evs if e["kind"] == "stream_ack" and e["who"] == "leader"
            and e["message"] == "GLOBAL_POSITION_INT"]
    assert len(acks) >= 2 and all(a["result"] == "ACCEPTED" for a in acks)
    # The gap in the recorded leader positions is closed again within a few seconds.
    times = sorted(m.time_boot_ms / 1e3 for _, m in tlog_messages(tmp_path, ["GLOBAL_POSITION_INT"])
                   if m.get_srcSystem() == 1)
    gaps = np.diff(times)
    assert gaps.max() < 6.0
    streams = report.summary["streams"]["leader"]["GLOBAL_POSITION_INT"]
    assert streams["low_episodes"] >= 1 and streams["requests"] >= 2


def test_mode_change_by_another_client_stops_commanding(tmp_path):
    cfg, stub = demo_config(tmp_path)

    def loiter(world):
        send_to_vehicle(world, 2, lambda mav: mav.command_long_encode(
            2, 1, 176, 0, 1, 5, 0, 0, 0, 0, 0))  # DO_SET_MODE LOITER (Copter 5)

    report, service, world = fly(tmp_path, cfg, stub, [(30.0, loiter)])
    assert service.core.state.value == "ended"
    assert "left GUIDED" in service.core.end_reason
    assert world.vehicle(2).mode == "LOITER"
    msgs = tlog_messages(tmp_path, ["HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED", "GLOBAL_POSITION_INT"])
    # The service learns the mode from the follower's HEARTBEAT. The tlog stores frames as they
    # are read, so a setpoint computed from a fix read just before that HEARTBEAT may follow it
    # in the file: count setpoints by the fix time they were computed from (time_boot_ms).
    seen_loiter, fix_before, setpoints_after = False, None, 0
    last_fix = None
    for _, m in msgs:
        kind = m.get_type()
        if kind == "GLOBAL_POSITION_INT" and m.get_srcSystem() == 2:
            last_fix = m.time_boot_ms
        elif kind == "HEARTBEAT" and m.get_srcSystem() == 2 and m.get_srcComponent() == 1:
            if not seen_loiter and m.custom_mode == 5:
                seen_loiter, fix_before = True, last_fix
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and seen_loiter:
            setpoints_after += m.time_boot_ms > fix_before
    assert seen_loiter
    assert setpoints_after <= 1  # "no setpoint is sent after the next tick"
    # and it never takes the follower back
    assert not [e for e in events(tmp_path) if e["kind"] == "mode_command" and e["mode"] == "GUIDED"][1:]


def test_infeasible_engagement_time_is_refused_and_nothing_commanded(tmp_path):
    cfg, stub = demo_config(tmp_path)
    from dataclasses import replace

    cfg = replace(cfg, scenario=replace(cfg.scenario, engagement_time=20.0))
    report, service, world = fly(tmp_path, cfg, stub)
    assert report.exit_code == 3
    assert "outside the achievable set" in service.core.refusal
    assert re.search(r"\[\d+\.\d+ s, inf\)", service.core.refusal)  # the achievable set
    sent = [m for _, m in tlog_messages(tmp_path, ["SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG",
                                                   "COMMAND_INT", "STATUSTEXT"])
            if m.get_srcComponent() == 191]
    assert not [m for m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert not [m for m in sent if m.get_type() == "COMMAND_INT"]
    assert not [m for m in sent if m.get_type() == "COMMAND_LONG" and m.command == 176]
    assert any("refused" in m.text for m in sent if m.get_type() == "STATUSTEXT")
    assert world.vehicle(2).mode == "AUTO"
