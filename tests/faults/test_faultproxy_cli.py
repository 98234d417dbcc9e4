"""`python -m companion.testing.faultproxy` as a subprocess: starts, forwards, stops."""

from __future__ import annotations

import json
import selectors
import signal
import subprocess
import sys
import time

import pytest
from fault_helpers import numbers

CMD = [sys.executable, "-m", "companion.testing.faultproxy"]


def _ready(proc: subprocess.Popen, timeout: float = 10.0) -> dict[str, tuple[str, int]]:
    """Parse 'READY listen=H:P source=H:P target=H:P' from the child's stdout."""
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    try:
        if not sel.select(timeout):
            raise AssertionError("no READY line from the fault proxy")
        line = proc.stdout.readline()
    finally:
        sel.close()
    assert line.startswith("READY "), line
    out = {}
    for item in line.split()[1:]:
        key, _, addr = item.partition("=")
        host, _, port = addr.rpartition(":")
        out[key] = (host, int(port))
    return out


def _stats(stdout: str) -> dict:
    lines = [ln for ln in stdout.splitlines() if ln.startswith("STATS ")]
    assert len(lines) == 1, stdout
    return json.loads(lines[0][len("STATS "):])


def test_cli_forwards_with_faults_and_stops_on_sigterm(peers, tmp_path) -> None:
    vehicle, service = peers(1), peers(255)
    stats_file = tmp_path / "stats.json"
    proc = subprocess.Popen(
        CMD + ["--target", f"127.0.0.1:{service.address[1]}", "--seed", "3",
               "--up-duplicate", "1.0", "--down-loss", "1.0", "--msgid", "GLOBAL_POSITION_INT",
               "--max-duration", "30", "--stats-file", str(stats_file)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        addrs = _ready(proc)
        for i in range(10):
            vehicle.send(vehicle.gpi(i), addrs["listen"])
            vehicle.send(vehicle.heartbeat(), addrs["listen"])
        got = service.wait(30)
        service.send(service.gpi(99), addrs["source"])  # down, lost
        time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "RuntimeWarning" not in err
    assert sorted(numbers(got)) == sorted(list(range(10)) * 2) and len(got) == 30
    report = _stats(out)
    assert report["stop_reason"] == "stopped"
    assert report["stats"]["up"]["duplicated"] == 10 and report["stats"]["up"]["matched"] == 10
    assert report["stats"]["down"]["dropped"] == 1
    assert json.loads(stats_file.read_text()) == report


def test_cli_stops_by_itself_at_max_duration(peers) -> None:
    service = peers(255)
    t0 = time.monotonic()
    proc = subprocess.run(CMD + ["--target", f"127.0.0.1:{service.address[1]}",
                                 "--max-duration", "0.5", "--time-scale", "0.05"],
                          capture_output=True, text=True, timeout=20)
    assert proc.returncode == 0, proc.stderr
    assert time.monotonic() - t0 < 15
    assert proc.stdout.startswith("READY ")
    assert _stats(proc.stdout)["stop_reason"] == "duration"


@pytest.mark.parametrize("args", [["--target", "10.1.2.3:14550"],
                                  ["--target", "127.0.0.1:14550", "--loss", "2"],
                                  ["--target", "127.0.0.1:14550", "--cut-at", "x:1"],
                                  ["--target", "127.0.0.1:14550", "--max-datagrams", "0"]])
def test_cli_bad_usage_exits_2(args: list[str]) -> None:
    proc = subprocess.run(CMD + args, capture_output=True, text=True, timeout=20)
    assert proc.returncode == 2
    assert proc.stderr.startswith("faultproxy: ") and proc.stdout == ""
