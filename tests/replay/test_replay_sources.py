"""Sysid detection, engagement from setpoints / --start, MAVProxy tlogs, --live."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from .conftest import build_records, run_replay, write_tlog

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _recorded_config(demo_flight, tmp_path) -> Path:
    first = json.loads(demo_flight["events"].read_text().splitlines()[0])
    p = tmp_path / "recorded.toml"
    p.write_text(first["config_text"])
    return p


def test_sysids_detected_by_guided_mode(tmp_path, capsys):
    p = write_tlog(tmp_path / "a.tlog", build_records(30, sysids=(7, 9), guided=(7,)))
    rc, res, err = run_replay(capsys, str(p))
    assert rc == 0, err
    assert (res["leader_sysid"], res["follower_sysid"], res["sysid_source"]) == (9, 7, "detected")


def test_sysids_ambiguous_exit_3(tmp_path, capsys):
    p = write_tlog(tmp_path / "b.tlog", build_records(30, sysids=(1, 2, 3), guided=()))
    rc, res, err = run_replay(capsys, str(p))
    assert rc == 3 and res["exit_code"] == 3  # --json: the one object, the error in it
    assert "--leader-sysid" in err and "1, 2, 3" in err


def test_sysids_one_given_other_inferred(tmp_path, capsys):
    p = write_tlog(tmp_path / "c.tlog", build_records(30, sysids=(1, 2), guided=()))
    rc, res, err = run_replay(capsys, str(p), "--follower-sysid", "1")
    assert rc == 0, err
    assert (res["leader_sysid"], res["follower_sysid"]) == (2, 1)


def test_requested_sysid_absent_exit_3(tmp_path, capsys):
    p = write_tlog(tmp_path / "d.tlog", build_records(30))
    rc, res, err = run_replay(capsys, str(p), "--leader-sysid", "5", "--follower-sysid", "2")
    assert rc == 3 and "sysid 5" in err


def test_start_without_config_exit_2(tmp_path, capsys):
    p = write_tlog(tmp_path / "e.tlog", build_records(30))
    rc, res, err = run_replay(capsys, str(p), "--start", "1")
    assert rc == 2 and "--config" in err


def test_engagement_from_recorded_setpoints(demo_flight, tmp_path, capsys):
    """No events file: the first recorded setpoint marks the engagement; same setpoints."""
    tlog = tmp_path / "no_events.tlog"
    shutil.copy(demo_flight["tlog"], tlog)
    rc, res, err = run_replay(capsys, str(tlog), "--config", _recorded_config(demo_flight,
                                                                              tmp_path).as_posix())
    assert rc == 0, err
    assert res["engagement_source"] == "setpoints"
    assert res["setpoints_within_float32"] is True
    assert res["setpoints_matched"] == res["setpoints_recorded"]
    live = demo_flight["summary"]["engagement_time_actual"]
    assert abs(res["engagement_time_actual"] - live) <= 0.05


def test_start_on_a_log_without_events(demo_flight, tmp_path, capsys):
    tlog = tmp_path / "foreign.tlog"
    shutil.copy(demo_flight["tlog"], tlog)
    cfg = _recorded_config(demo_flight, tmp_path)
    rc, res, err = run_replay(capsys, str(tlog), "--config", str(cfg), "--start", "1.0")
    assert rc == 0, err
    assert res["engagement_source"] == "start"
    assert res["setpoints_computed"] > 0
    assert 1.0 <= res["engagement_start_s"] < 1.1
    assert res["setpoints_recorded"] == demo_flight["summary"]["setpoints_sent"]
    rc, res, err = run_replay(capsys, str(tlog), "--config", str(cfg), "--start", "9999")
    assert rc == 3 and "past the end" in err


def test_live_streams_to_udpin(tmp_path, capsys):
    from pymavlink import mavutil

    recs = build_records(20)
    p = write_tlog(tmp_path / "live.tlog", recs)
    port = _free_udp_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    got: list = []

    def listen():
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and len(got) < len(recs):
            m = rx.recv_match(blocking=True, timeout=0.2)
            if m is not None:
                got.append(m)

    t = threading.Thread(target=listen, daemon=True)
    t.start()
    time.sleep(0.1)
    from companion.cli import main

    t0 = time.monotonic()
    rc = main(["replay", str(p), "--live", f"udpout:127.0.0.1:{port}", "--rate", "5", "--json"])
    wall = time.monotonic() - t0
    t.join(12)
    rx.close()
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert out["sent"] == len(recs)
    span = (recs[-1][0] - recs[0][0]) / 1e6
    assert wall >= span / 5 * 0.9  # the recorded timing, scaled
    assert len(got) == len(recs)
    assert {m.get_type() for m in got} == {"HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE"}


@pytest.mark.skipif(not MAVPROXY.exists(), reason="mavproxy.py not installed")
def test_mavproxy_tlog_replays(tmp_path, capsys):
    """MAVProxy, unmodified, records two stub vehicles; the replay reads its tlog."""
    port = _free_udp_port()
    stub_cfg = tmp_path / "stub.toml"
    stub_cfg.write_text(f"""
speedup = 5.0
position_rate_hz = 10
[[vehicle]]
sysid = 1
role = "leader"
connection = "udpout:127.0.0.1:{port}"
lat = -35.3623627
lon = 149.1655675
alt = 100.0
course_deg = 90.0
speed = 12.0
mode = "AUTO"
[[vehicle]]
sysid = 2
role = "follower"
connection = "udpout:127.0.0.1:{port}"
flavour = "arducopter"
model = "fixed_wing"
lat = -35.3632621
lon = 149.1652374
alt = 100.0
course_deg = 20.0
speed = 10.0
mode = "GUIDED"
min_turn_radius = 25.0
stall_speed = 8.0
max_speed = 30.0
""")
    tlog = tmp_path / "mavproxy.tlog"
    stub = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--config", str(stub_cfg),
                             "--duration", "60"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    proc = subprocess.Popen(
        [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}",
         f"--logfile={tlog}", f"--state-basedir={tmp_path}", "--default-modules=mode",
         "--target-system=2"],
        stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        cwd=tmp_path,
    )
    try:
        # Wait (bounded) until MAVProxy has logged a few seconds of both vehicles.
        deadline = time.monotonic() + 60.0
        while not tlog.exists() or tlog.stat().st_size < 60_000:
            assert time.monotonic() < deadline, "MAVProxy wrote no tlog"
            time.sleep(0.05)
        assert proc.stdin is not None
        proc.stdin.close()
        proc.wait(15)
    finally:
        for pr in (proc, stub):
            if pr.poll() is None:
                pr.terminate()
                try:
                    pr.wait(5)
                except subprocess.TimeoutExpired:
                    pr.kill()
                    pr.wait(5)
    assert tlog.exists() and tlog.stat().st_size > 1000
    cfg = Path(__file__).resolve().parents[2] / "configs" / "demo" / "case2.toml"
    rc, res, err = run_replay(capsys, str(tlog), "--config", str(cfg), "--start", "1.0")
    assert rc == 0, err
    assert (res["leader_sysid"], res["follower_sysid"]) == (1, 2)
    assert res["leader_samples"] > 20 and res["follower_samples"] > 20
    assert res["bad_frames"] == 0
    assert res["setpoints_recorded"] == 0 and res["setpoints_computed"] > 0
