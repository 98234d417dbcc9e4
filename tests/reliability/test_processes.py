"""Issue 6: crash safety and soak, with every part its own process (stub, proxy, service)."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import pytest

from companion.config import load
from companion.link.tlog import TlogReader
from companion.service.commands import free_udp_ports, stub_config_text

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "configs" / "demo" / "case2.toml"
SPEEDUP = 20.0


def _toml_mavlink(m) -> str:
    lines = ["[mavlink]"]
    for k, v in vars(m).items():
        if v is None:
            continue
        lines.append(f"{k} = {json.dumps(v)}")
    return "\n".join(lines) + "\n"


def _service_config(tmp: Path, leader_port: int, follower_port: int, **mavlink) -> Path:
    """The demo config with [mavlink] pointed at our ports, written as TOML."""
    cfg = load(DEMO)
    m = replace(cfg.mavlink, leader=f"udpin:127.0.0.1:{leader_port}",
                follower=f"udpin:127.0.0.1:{follower_port}", record=str(tmp / "flight.tlog"),
                **mavlink)
    text = DEMO.read_text().split("[mavlink]")[0] + _toml_mavlink(m)
    path = tmp / "service.toml"
    path.write_text(text)
    return path


@contextmanager
def processes(*cmds, tmp: Path):
    procs = []
    try:
        for i, cmd in enumerate(cmds):
            log = open(tmp / f"proc{i}.log", "w")  # noqa: SIM115 - closed below
            procs.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                           cwd=ROOT), log))
        yield [p for p, _ in procs]
    finally:
        for p, log in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
            log.close()


def _stub_cmd(tmp: Path, cfg_path: Path, leader_port: int, follower_port: int, duration: float):
    cfg = load(cfg_path)
    (tmp / "stub.toml").write_text(stub_config_text(cfg, leader_port, follower_port, SPEEDUP))
    return [sys.executable, "-m", "sitl_stub", "--config", str(tmp / "stub.toml"),
            "--duration", str(duration)]


def test_kill_minus_9_leaves_a_tlog_that_replays(tmp_path):
    lp, fp = free_udp_ports(2)
    svc = _service_config(tmp_path, lp, fp)
    service = [sys.executable, "-m", "companion", "run", str(svc)]
    with processes(_stub_cmd(tmp_path, svc, lp, fp, 400.0), service, tmp=tmp_path) as (_, run):
        tlog = tmp_path / "flight.tlog"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # mid-engagement: wait for setpoints in the events
            ev = tmp_path / "flight.events.jsonl"
            if ev.exists() and '"new": "engaging"' in ev.read_text():
                break
            time.sleep(0.05)
        # Well into the engagement: wait until the tlog holds about 30 s of flight.
        while tlog.stat().st_size < 250_000:
            assert time.monotonic() < deadline + 30, "the tlog does not grow"
            time.sleep(0.05)
        killed_at = time.time()
        os.kill(run.pid, signal.SIGKILL)
        run.wait(5)
    assert run.returncode == -signal.SIGKILL
    with TlogReader(tlog) as reader:
        last_us = max(ts for ts, _ in reader)
        assert reader.stats.records > 1000
    assert killed_at - last_us / 1e6 <= 0.5  # flushed at least every 0.5 s
    p = subprocess.run([sys.executable, "-m", "companion", "replay", str(tlog), "--json"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-1500:]
    out = json.loads(p.stdout)
    assert out["follower_samples"] > 500 and out["setpoints_recorded"] > 300


def _rss_kb(pid: int) -> int:
    text = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmRSS:\s+(\d+) kB", text).group(1))


@pytest.mark.slow
def test_soak_station_keeping_15_simulated_minutes_with_loss(tmp_path):
    """15 simulated minutes of station keeping at 20x with 5 % loss: resident memory grows by
    <= 10 MB, no errors. About 50 s wall (the 30-minute figure in the README was measured with
    duration=1800; CI keeps to its 15-minute budget)."""
    lp, fp = free_udp_ports(2)
    plp, pfp = free_udp_ports(2)
    svc = _service_config(tmp_path, lp, fp, duration=900.0, hold_after_arrival=None)
    proxy = [sys.executable, "-m", "companion.testing.faultproxy", "--loss", "0.05",
             "--seed", "5", "--time-scale", str(1 / SPEEDUP), "--max-duration", "200"]
    cmds = [
        proxy + ["--listen", f"127.0.0.1:{plp}", "--target", f"127.0.0.1:{lp}"],
        proxy + ["--listen", f"127.0.0.1:{pfp}", "--target", f"127.0.0.1:{fp}"],
        _stub_cmd(tmp_path, svc, plp, pfp, 1100.0),
        [sys.executable, "-m", "companion", "run", str(svc), "--json"],
    ]
    samples = []
    with processes(*cmds, tmp=tmp_path) as procs:
        run = procs[-1]
        t0 = time.monotonic()
        while run.poll() is None and time.monotonic() - t0 < 150:
            try:
                samples.append((time.monotonic() - t0, _rss_kb(run.pid)))
            except (FileNotFoundError, AttributeError):
                break
            time.sleep(1.0)
        run.wait(30)
    out = json.loads((tmp_path / "proc3.log").read_text().strip().splitlines()[-1])
    assert run.returncode == 0, out
    assert out["reached"] and "duration" in out["end_reason"]
    assert out["setpoints_sent"] > 15_000
    # From 5 simulated minutes (warm: imports, buffers, plan) to the end.
    warm = [kb for t, kb in samples if t >= 15.0]
    growth_mb = (warm[-1] - warm[0]) / 1024
    print(f"RSS {warm[0] / 1024:.1f} MB -> {warm[-1] / 1024:.1f} MB, growth {growth_mb:.2f} MB")
    assert growth_mb <= 10.0


def test_sigint_stops_commanding_commands_exit_action_and_flushes(tmp_path):
    """SIGINT mid-engagement: exit_action (LOITER) is commanded and ACKed, records flushed,
    exit 0."""
    lp, fp = free_udp_ports(2)
    svc = _service_config(tmp_path, lp, fp, exit_action="LOITER")
    service = [sys.executable, "-m", "companion", "run", str(svc), "--json"]
    with processes(_stub_cmd(tmp_path, svc, lp, fp, 400.0), service, tmp=tmp_path) as (_, run):
        ev = tmp_path / "flight.events.jsonl"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if ev.exists() and '"new": "engaging"' in ev.read_text():
                break
            time.sleep(0.05)
        # Setpoints flowing: the tlog grows past what the wait for positions leaves in it.
        tlog, start = tmp_path / "flight.tlog", (tmp_path / "flight.tlog").stat().st_size
        while tlog.stat().st_size < start + 20_000:
            assert time.monotonic() < deadline + 30, "no setpoints after engaging"
            time.sleep(0.05)
        run.send_signal(signal.SIGINT)
        run.wait(20)
    assert run.returncode == 0
    events = [json.loads(x) for x in ev.read_text().splitlines()]
    kinds = [e["kind"] for e in events]
    assert "end" in kinds  # flushed to the last record
    assert any(e["kind"] == "mode_command" and e["mode"] == "LOITER" for e in events)
    assert any(e["kind"] == "mode_ack" and e["result"] == "MAV_RESULT_ACCEPTED" for e in events)
    end = next(e for e in events if e["kind"] == "transition" and e["new"] == "ended")
    assert "SIGINT" in end["reason"]
    # After the stop, no setpoint computed from a later fix left the service.
    with TlogReader(tmp_path / "flight.tlog", types=["SET_POSITION_TARGET_LOCAL_NED"]) as r:
        last_sp = max(m.time_boot_ms for _, m in r if m.get_srcComponent() == 191)
    assert last_sp / 1000.0 <= end["time"] + 0.051
