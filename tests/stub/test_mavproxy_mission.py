"""Acceptance: MAVProxy, unmodified, loads a QGC WPL 110 mission into the stub, lists it back,
flies it in AUTO (waypoints reached in order, from MAVProxy's own tlog) and switches to RTL."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import pymap3d
import pytest
from pymavlink import mavutil
from stub_helpers import free_udp_port, vehicle

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")
LAT, LON, ALT = -35.3632621, 149.1652374, 100.0


def wait_for(lines: list[str], text: str, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(text in line for line in lines):
            return True
        time.sleep(0.05)
    return False


class MavProxy:
    """MAVProxy on the console, its stdout collected line by line."""

    def __init__(self, port: int, tmp_path: Path) -> None:
        self.tlog = tmp_path / "flight.tlog"
        self.proc = subprocess.Popen(
            [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}",
             f"--logfile={self.tlog}", f"--state-basedir={tmp_path}",
             "--default-modules=param,mode,wp,misc,cmdlong,arm"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            cwd=tmp_path)
        self.lines: list[str] = []
        self.reader = threading.Thread(target=lambda: self.lines.extend(self.proc.stdout),
                                       daemon=True)
        self.reader.start()

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def expect(self, text: str, timeout: float = 20.0) -> None:
        assert wait_for(self.lines, text, timeout), f"no {text!r} in:\n" + "".join(self.lines)

    def close(self) -> None:
        if self.proc.poll() is None and self.proc.stdin is not None:
            self.proc.stdin.close()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.reader.join(5)


@pytest.fixture
def mavproxy(tmp_path):
    if not MAVPROXY.exists():
        pytest.skip("mavproxy.py not installed beside the interpreter")
    started: list[MavProxy] = []

    def start(port: int) -> MavProxy:
        mp = MavProxy(port, tmp_path)
        started.append(mp)
        return mp

    yield start
    for mp in started:
        mp.close()


def geo(north: float, east: float) -> tuple[float, float]:
    lat, lon, _ = pymap3d.ned2geodetic(north, east, 0.0, LAT, LON, ALT)
    return float(lat), float(lon)


def wpl(path: Path, corners: list[tuple[float, float]], alt: float) -> None:
    """A QGC WPL 110 file: home, then waypoints (frame 3: relative altitude)."""
    rows = [f"0\t1\t0\t16\t0\t0\t0\t0\t{LAT:.7f}\t{LON:.7f}\t{ALT:.6f}\t1"]
    for i, (n, e) in enumerate(corners, start=1):
        lat, lon = geo(n, e)
        rows.append(f"{i}\t0\t3\t16\t0\t0\t0\t0\t{lat:.7f}\t{lon:.7f}\t{alt:.6f}\t1")
    path.write_text("QGC WPL 110\n" + "\n".join(rows) + "\n")


def test_mavproxy_wp_load_list_auto_and_rtl(start_stub, mavproxy, tmp_path):
    port = free_udp_port()
    world = start_stub({"speedup": 20.0, "vehicle": [vehicle(
        1, port, flavour="arduplane", mode="LOITER", lat=LAT, lon=LON, alt=ALT,
        course_deg=0.0, speed=15.0)]})
    v = world.vehicle(1)
    corners = [(350.0, 0.0), (350.0, 350.0), (0.0, 350.0)]
    mission = tmp_path / "mission.txt"
    wpl(mission, corners, 30.0)
    mp = mavproxy(port)
    mp.expect("Received", 30)  # the parameters: the link is up
    mp.send(f"wp load {mission}")
    mp.expect("Sent all 4 waypoints")
    assert v.waypoints.count() == 4
    for seq, (n, e) in enumerate(corners, start=1):
        lat, lon = geo(n, e)
        item = v.waypoints.get(seq)
        # the file has 7 decimals and MAVProxy truncates: within 2e-7 deg (2 cm)
        assert abs(item.x - lat * 1e7) <= 2 and abs(item.y - lon * 1e7) <= 2
    mp.send("wp list")
    mp.expect("Saved waypoints to")
    listed = [line.split() for line in mp.lines if line.startswith("16 ")]
    assert len(listed) == 4  # home and the three corners
    for (n, e), row in zip(corners, listed[1:], strict=True):
        lat, lon = geo(n, e)
        assert float(row[2]) == pytest.approx(lat, abs=2e-7)
        assert float(row[3]) == pytest.approx(lon, abs=2e-7)
        assert float(row[4]) == pytest.approx(30.0)
    mp.send("mode AUTO")
    mp.expect("Mode AUTO")
    deadline = time.monotonic() + 60
    while v.counters["mission_items_reached"] < 3 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert v.counters["mission_items_reached"] == 3
    # the mission is done: ArduPlane goes to RTL by itself; leave it in LOITER, then `rtl`
    mp.send("mode LOITER")
    mp.expect("Mode LOITER")
    mp.send("rtl")
    mp.expect("Mode RTL")
    assert v.mode == "RTL"
    time.sleep(1.0)  # a few RTL heartbeats into the tlog
    mp.close()
    # what MAVProxy saw (its tlog): the items reached in order, MISSION_CURRENT following
    log = mavutil.mavlink_connection(str(mp.tlog))
    reached, currents, modes = [], [], []
    alts = []
    while (m := log.recv_match()) is not None:
        if m.get_srcSystem() != 1:
            continue
        t = m.get_type()
        if t == "MISSION_ITEM_REACHED":
            reached.append(m.seq)
        elif t == "MISSION_CURRENT" and (not currents or currents[-1] != m.seq):
            currents.append(m.seq)
        elif t == "HEARTBEAT" and (not modes or modes[-1] != m.custom_mode):
            modes.append(m.custom_mode)
        elif t == "GLOBAL_POSITION_INT" and modes and modes[-1] == 10:
            alts.append(m.relative_alt / 1000)
    assert reached == [1, 2, 3]
    assert [c for c in currents if c > 0][:3] == [1, 2, 3]
    assert modes[:2] == [12, 10] and modes[-1] == 11  # LOITER, AUTO, ..., RTL
    assert math.isclose(max(alts), 30.0, abs_tol=1.0)  # climbed to the items' altitude
