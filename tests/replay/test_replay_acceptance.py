"""Acceptance: a tlog recorded by `companion demo` replays to the live arrival time and the
open-loop re-run reproduces every recorded setpoint to within float32 rounding."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from companion.link.tlog import TlogReader

from .conftest import run_replay


def test_demo_replay_matches_live_arrival(demo_flight, capsys):
    rc, res, err = run_replay(capsys, str(demo_flight["tlog"]))
    assert rc == 0, err
    live = demo_flight["summary"]
    assert live["reached"] and res["reached"]
    sample = 1.0 / 20.0  # rate_hz of configs/demo/case2.toml
    assert abs(res["engagement_time_actual"] - live["engagement_time_actual"]) <= sample
    assert res["live_engagement_time_actual"] == live["engagement_time_actual"]
    assert res["config_source"] == "recorded" and res["engagement_source"] == "events"
    assert (res["leader_sysid"], res["follower_sysid"]) == (1, 2)
    assert res["setpoints_recorded"] == live["setpoints_sent"] == res["setpoints_computed"]
    assert res["bad_frames"] == 0
    for key in ("messages", "leader_samples", "follower_samples", "setpoints_recorded",
                "setpoints_computed", "engagement_start_s", "engagement_time_actual",
                "reached", "bad_frames"):
        assert key in res


def test_demo_setpoints_reproduced_within_float32(demo_flight, capsys):
    rc, res, err = run_replay(capsys, str(demo_flight["tlog"]))
    assert rc == 0, err
    assert res["setpoints_matched"] == res["setpoints_recorded"] > 1000
    assert res["setpoints_within_float32"] is True
    # independently: every recorded SET_POSITION_TARGET_LOCAL_NED against the re-run
    import argparse

    from companion.offline.replay import Rerun, _plan_scan, _read_events, _resolve_config, _scan

    args = argparse.Namespace(config=None, leader_sysid=None, follower_sysid=None, start=None)
    _, events = _read_events(demo_flight["tlog"])
    cfg, _ = _resolve_config(args, events)
    sc = _scan(demo_flight["tlog"], _plan_scan(args, cfg, events), None)
    assert isinstance(sc.rerun, Rerun)
    comp = sc.rerun.setpoints  # (n, 11): SETPOINT_COLUMNS
    by_ms = {int(round(row[0] * 1000)): row[1:4] for row in comp}
    with TlogReader(demo_flight["tlog"], types=["SET_POSITION_TARGET_LOCAL_NED"]) as r:
        recorded = [(m.time_boot_ms, m.vx, m.vy, m.vz) for _, m in r
                    if m.get_srcComponent() == 191]
    assert len(recorded) == len(by_ms)
    for tb, *rec in recorded:
        c = by_ms[tb]
        ulp = np.spacing(np.abs(np.float32(c))).astype(np.float64)
        assert np.all(np.abs(np.array(rec) - c) <= ulp), (tb, rec, c)


def test_demo_out_writes_csv_and_figures(demo_flight, capsys, tmp_path):
    out = tmp_path / "replay"
    rc, res, err = run_replay(capsys, str(demo_flight["tlog"]), "--out", str(out))
    assert rc == 0, err
    names = {p.name for p in out.iterdir()}
    assert {"replay.csv", "replay_tracks.png", "replay_closing_distance.png",
            "replay_speeds.png", "replay_setpoints.png"} <= names
    for p in out.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "replay.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == res["follower_samples"]
    for col in ("t_engagement_s", "x", "y", "leader_x", "leader_y", "path_y",
                "path_deviation", "closing_distance", "computed_v_north", "recorded_vx",
                "follower_speed", "follower_course_deg"):
        assert col in rows[0]
    filled = [r for r in rows if r["computed_v_north"] and r["recorded_vx"]]
    # the first setpoint is computed at the GUIDED heartbeat, between two follower fixes
    assert res["setpoints_matched"] - 1 <= len(filled) <= res["setpoints_matched"]


def test_demo_other_config_changes_the_rerun(demo_flight, capsys, tmp_path):
    """--config replaces the recorded config: a code or tuning change checked on a flight."""
    text = demo_flight["events"].read_text().splitlines()[0]
    import json

    cfg_text = json.loads(text)["config_text"].replace("kv = 1.0", "kv = 2.0")
    cfg = tmp_path / "other.toml"
    cfg.write_text(cfg_text)
    rc, res, err = run_replay(capsys, str(demo_flight["tlog"]), "--config", str(cfg))
    assert rc == 0, err
    assert res["config_source"] == "argument"
    assert res["setpoints_within_float32"] is False
    assert res["max_setpoint_difference"] > 1e-3


@pytest.mark.parametrize("human", [True])
def test_demo_human_report(demo_flight, capsys, human):
    from companion.cli import main

    assert main(["replay", str(demo_flight["tlog"])]) == 0
    out = capsys.readouterr().out
    assert "within float32 rounding" in out and "re-run arrival" in out
