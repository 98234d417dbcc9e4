"""Issue 10 acceptance: the companion behind MAVProxy as router (`--out` to the companion), as
users run it. MAVProxy asks the vehicles for all streams at 4 Hz (REQUEST_DATA_STREAM) on
connect and every 15 s; on ArduPilot, and on the stub, that resets the intervals the companion
asked for. At 1x and 5x the companion must hold its 20 Hz (by asking again) or say why; at 20x
MAVProxy falls behind and the companion must either reach formation for real (held, checked
from its tlog) or stop with the lag named, never count a pass through the slot."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from companion.config import load
from companion.service.commands import free_udp_ports, stub_config_text
from companion.service.runner import Service

from .harness import DEMO, events, slot_distance_from_tlog

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _fly_behind_mavproxy(tmp: Path, speedup: float, duration: float | None):
    import asyncio

    master, out = free_udp_ports(2)
    cfg = load(DEMO)
    # Behind a router written in Python on a shared 2-core machine, a router pause of 0.2 s
    # wall is 1 s of telemetry at 5x: the link timeouts a user would set behind MAVProxy.
    m = replace(cfg.mavlink, leader=f"udpin:127.0.0.1:{out}", follower=f"udpin:127.0.0.1:{out}",
                record=str(tmp / "flight.tlog"), duration=duration if duration else 200.0,
                leader_timeout=2.0, follower_timeout=2.0)
    cfg = replace(cfg, mavlink=m)
    stub_toml = stub_config_text(cfg, master, master, speedup=speedup)
    (tmp / "stub.toml").write_text(stub_toml)
    horizon = (duration or 170.0) + 30.0
    stub = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--config", str(tmp / "stub.toml"),
                             "--duration", str(horizon)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    proxy = subprocess.Popen(
        [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{master}",
         f"--out=udpout:127.0.0.1:{out}", f"--state-basedir={tmp}", "--default-modules=mode",
         "--non-interactive", f"--logfile={tmp / 'mavproxy.tlog'}"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp)
    try:
        service = Service(cfg, status=None, install_signals=False)
        wall_limit = horizon / speedup + 60.0
        report = asyncio.run(asyncio.wait_for(service.run(), wall_limit))
    finally:
        _stop(proxy)
        _stop(stub)
    return report, service


def _held_at(report, who):
    s = report.summary["streams"][who]["GLOBAL_POSITION_INT"]
    return s


@pytest.mark.skipif(not MAVPROXY.exists(), reason="mavproxy.py not installed")
@pytest.mark.parametrize("speedup,duration", [(1.0, 20.0), (5.0, None)])
def test_behind_mavproxy_the_position_rate_holds(tmp_path, speedup, duration):
    report, service = _fly_behind_mavproxy(tmp_path, speedup, duration)
    evs = events(tmp_path)
    for who in ("leader", "follower"):
        s = _held_at(report, who)
        warnings = [e for e in evs if e["kind"] == "stream" and e["who"] == who
                    and e["severity"] == "warning"]
        # Held: measured at the end within 20 % of the 20 Hz asked; else a warning says why.
        assert (s["held"] and s["measured_hz"] >= 16.0) or warnings, (who, s)
        assert s["held"], (who, s, warnings)
    # MAVProxy's own REQUEST_DATA_STREAMs (on connect, then every 15 s of wall time) are in its
    # tlog; each one after the companion's request reset the stub's intervals (as ArduPilot's
    # GCS_Common.cpp does), and the companion asked again.
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tmp_path / "mavproxy.tlog"))
    resets = 0
    while log.recv_match(type="REQUEST_DATA_STREAM") is not None:
        resets += 1
    log.close()
    if resets >= 2:
        for who in ("leader", "follower"):
            s = _held_at(report, who)
            assert s["low_episodes"] >= 1 and s["requests"] >= 2, (who, s)
            again = [e for e in evs if e["kind"] == "stream_request" and e["who"] == who
                     and e["reason"].startswith("measured")]
            assert again, who
    lag = report.summary["telemetry_lag"]
    assert lag["leader"]["timesync_replies"] > 5 and lag["follower"]["timesync_replies"] > 5
    if duration is None:
        assert report.exit_code == 0 and report.summary["reached"], report.summary["end_reason"]
        assert abs(report.summary["engagement_time_error_pct"]) < 0.5


@pytest.mark.skipif(not MAVPROXY.exists(), reason="mavproxy.py not installed")
def test_behind_mavproxy_at_20x_formation_is_real_or_the_lag_is_named(tmp_path):
    report, service = _fly_behind_mavproxy(tmp_path, 20.0, None)
    s = report.summary
    if not s["reached"]:
        assert report.exit_code == 1
        assert "telemetry lag" in s["end_reason"] and "max_telemetry_lag" in s["end_reason"]
        return
    # Reached: then it must be a formation, not a pass. From the companion's own tlog: the
    # follower stays within 2 eps_p of the slot for arrival_hold after the arrival.
    evs = events(tmp_path)
    eng = next(e for e in evs if e["kind"] == "engagement")
    tol = eng["position_tolerance"]
    arrival = eng["t0"] + s["engagement_time_actual"]
    for dt in (0.2, 0.5, 1.0):
        d = slot_distance_from_tlog(tmp_path / "flight.tlog", evs, at=arrival + dt)
        assert d <= 2.0 * tol + 0.05, (dt, d)
    assert math.isfinite(s["engagement_time_error_pct"])
