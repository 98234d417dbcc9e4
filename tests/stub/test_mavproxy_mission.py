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


def test_mavproxy_copter_takeoff_20_then_land(start_stub, mavproxy):
    """ArduCopter face, multirotor model: `arm throttle`, `takeoff 20`, `mode LAND`."""
    port = free_udp_port()
    world = start_stub({"speedup": 20.0, "vehicle": [vehicle(
        1, port, flavour="arducopter", mode="GUIDED", armed=False, lat=LAT, lon=LON, alt=ALT,
        course_deg=0.0, speed=0.0)]})
    v = world.vehicle(1)
    mp = mavproxy(port)
    mp.expect("Received", 30)
    mp.send("arm throttle")
    mp.expect("ARM_DISARM: ACCEPTED")
    assert v.armed and v.landed
    mp.send("takeoff 20")
    mp.expect("NAV_TAKEOFF: ACCEPTED")
    deadline = time.monotonic() + 30
    while v.state.altitude < 19.5 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert v.state.altitude == pytest.approx(20.0, abs=0.6)
    mp.send("mode LAND")
    mp.expect("Mode LAND")
    deadline = time.monotonic() + 30
    while not v.landed and time.monotonic() < deadline:
        time.sleep(0.05)
    assert v.landed and not v.armed
    time.sleep(0.5)
    mp.close()
    log = mavutil.mavlink_connection(str(mp.tlog))
    states = []
    while (m := log.recv_match(type="EXTENDED_SYS_STATE")) is not None:
        if m.get_srcSystem() == 1 and (not states or states[-1] != m.landed_state):
            states.append(m.landed_state)
    on_ground, takeoff, in_air, landing = 1, 3, 2, 4  # MAV_LANDED_STATE
    assert states == [on_ground, takeoff, in_air, landing, on_ground]


def test_mavproxy_as_router_resets_a_20hz_interval_like_ardupilot(start_stub, gcs, tmp_path):
    """Behind MAVProxy (--out to the client), MAVProxy's REQUEST_DATA_STREAM(ALL, 4 Hz) at
    connect and every 15 s resets the position group: a client's 20 Hz SET_MESSAGE_INTERVAL
    falls back to 4 Hz as on ArduPilot, and re-asserting it brings 20 Hz back."""
    if not MAVPROXY.exists():
        pytest.skip("mavproxy.py not installed beside the interpreter")
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    port = free_udp_port()
    world = start_stub({"speedup": 5.0, "vehicle": [vehicle(1, port, flavour="arducopter")]})
    v = world.vehicle(1)
    proc = subprocess.Popen(
        [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}",
         f"--out=udp:127.0.0.1:{gcs.port}", f"--state-basedir={tmp_path}",
         "--default-modules=mode", "--non-interactive"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        cwd=tmp_path)
    gpi = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT

    def per_second() -> int:
        """GLOBAL_POSITION_INT over the next 2 s of stub time, per second."""
        gcs.collect(0.3)  # what was queued before the change
        first = gcs.recv("GLOBAL_POSITION_INT", 5, sysid=1)
        assert first is not None
        n = 0
        while (m := gcs.recv("GLOBAL_POSITION_INT", 5, sysid=1)) is not None:
            if m.time_boot_ms - first.time_boot_ms > 2000:
                return n // 2
            n += 1
        raise AssertionError("positions stopped")

    try:
        gcs.wait_peer(1, timeout=20)  # heartbeats through MAVProxy
        deadline = time.monotonic() + 20  # MAVProxy's first request, at connect
        while v.stream_rates["POSITION"] != 4.0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert v.stream_rates["POSITION"] == 4.0
        assert per_second() <= 5
        assert gcs.command_long(1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, gpi, 50000,
                                timeout=5) == mavlink.MAV_RESULT_ACCEPTED
        assert 18 <= per_second() <= 22
        # MAVProxy's periodic request (every 15 s of its wall time) takes it back to 4 Hz
        deadline = time.monotonic() + 25
        while v.intervals.get(gpi) != 0.25 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert v.intervals.get(gpi) == 0.25
        assert per_second() <= 5
        # the client's re-assertion (what the companion must do) restores it
        assert gcs.command_long(1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, gpi, 50000,
                                timeout=5) == mavlink.MAV_RESULT_ACCEPTED
        assert 18 <= per_second() <= 22
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
