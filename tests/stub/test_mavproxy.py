"""Acceptance: MAVProxy, unmodified and non-interactive, connects, fetches parameters, switches
to GUIDED, and writes a tlog that pymavlink reads back."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from stub_helpers import free_udp_port, vehicle

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


def wait_for(lines: list[str], text: str, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(text in line for line in lines):
            return True
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("flavour,guided", [("arduplane", 15), ("arducopter", 4)])
def test_mavproxy_params_mode_and_tlog(start_stub, tmp_path, flavour, guided):
    if not MAVPROXY.exists():
        pytest.skip("mavproxy.py not installed beside the interpreter")
    port = free_udp_port()
    world = start_stub({"speedup": 2.0, "vehicle": [vehicle(1, port, flavour=flavour,
                                                             mode="AUTO")]})
    tlog = tmp_path / "flight.tlog"
    proc = subprocess.Popen(
        [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}",
         f"--logfile={tlog}", f"--state-basedir={tmp_path}", "--default-modules=param,mode,ftp"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        cwd=tmp_path,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    try:
        n = len(world.vehicle(1).params)
        assert wait_for(lines, f"Received {n} parameters", 20), "".join(lines)
        assert proc.stdin is not None
        proc.stdin.write("mode GUIDED\n")
        proc.stdin.flush()
        assert wait_for(lines, "DO_SET_MODE: ACCEPTED", 10), "".join(lines)
        assert wait_for(lines, "Mode GUIDED", 10), "".join(lines)
        assert world.vehicle(1).mode == "GUIDED"
        time.sleep(1.5)  # a few GUIDED heartbeats into the tlog
        proc.stdin.close()  # EOF on the console: MAVProxy's input loop stops, MAVProxy exits
        proc.wait(15)
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        reader.join(5)
    # the parameters came over the parameter protocol after the MAVFTP NAK
    assert world.vehicle(1).counters["ftp_nak"] >= 1
    assert (tmp_path / "mav.parm").read_text().count("\n") >= n
    # pymavlink reads the tlog back: heartbeats before and after the mode change, positions
    log = mavutil.mavlink_connection(str(tlog))
    modes, positions, params = set(), 0, set()
    while (m := log.recv_match()) is not None:
        if m.get_srcSystem() != 1:
            continue
        if m.get_type() == "HEARTBEAT":
            modes.add(m.custom_mode)
        elif m.get_type() == "GLOBAL_POSITION_INT":
            positions += 1
        elif m.get_type() == "PARAM_VALUE":
            params.add(m.param_id)
    assert guided in modes and len(modes) >= 2
    assert positions > 10
    assert "SYSID_THISMAV" in params
