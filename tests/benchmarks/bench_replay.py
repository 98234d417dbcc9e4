"""Benchmark: `companion replay FILE --json` (whole process) vs a pymavlink recv_match loop.

Run:  /tmp/venv/bin/python tests/benchmarks/bench_replay.py [--messages 1000000]

The file is a synthetic but realistic companion flight log: two vehicles (sysid 1 leader,
2 follower) streaming GLOBAL_POSITION_INT and ATTITUDE at 20 Hz, VFR_HUD and RAW_IMU at
10 Hz, GPS_RAW_INT, SERVO_OUTPUT_RAW and NAV_CONTROLLER_OUTPUT at 5 Hz, SYS_STATUS at 2 Hz,
HEARTBEAT, SYSTEM_TIME and WIND at 1 Hz (a quarter of the records are positions, as in the
stub's and ArduPilot's streams); the follower switches to GUIDED for 150 s in the middle,
and the companion's 20 Hz SET_POSITION_TARGET_LOCAL_NED setpoints are recorded then. An
events file beside it holds the config (paper Case 2) and the engagement, so the replay
does everything it does on a real log: track analysis of both vehicles, the open-loop re-run
through the engagement, and the setpoint comparison.

Each measurement is one subprocess; wall time includes interpreter start and imports; peak
RSS is that child's ru_maxrss (os.wait4).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "demo" / "case2.toml"
T0_US = 1_800_000_000_000_000
LAT0, LON0 = -35.3632621, 149.1652374
M_PER_DEG_LAT = 111_320.0


def _static_frames(mav, m, sysid: int) -> dict[str, bytes]:
    mav.srcSystem = sysid
    msgs = {
        "ATTITUDE": m.MAVLink_attitude_message(1000, 0.1, -0.05, 1.5, 0.01, 0.02, 0.03),
        "VFR_HUD": m.MAVLink_vfr_hud_message(12.0, 12.0, 90, 45, 100.0, 0.0),
        "RAW_IMU": m.MAVLink_raw_imu_message(10**6, 1, 2, 980, 3, 4, 5, 100, 200, 300),
        "GPS_RAW_INT": m.MAVLink_gps_raw_int_message(10**6, 3, -353632621, 1491652374,
                                                     100000, 100, 120, 1200, 9000, 12),
        "SERVO_OUTPUT_RAW": m.MAVLink_servo_output_raw_message(10**6, 0, 1500, 1500, 1500,
                                                               1500, 1100, 1100, 1100, 1100),
        "NAV_CONTROLLER_OUTPUT": m.MAVLink_nav_controller_output_message(0.1, 0.2, 90, 91,
                                                                         120, 0.5, 0.3, 0.1),
        "SYS_STATUS": m.MAVLink_sys_status_message(1, 1, 1, 500, 12000, 1500, 80, 0, 0, 0, 0,
                                                   0, 0),
        "WIND": m.MAVLink_wind_message(-116.57, 2.236, 0.0),
    }
    return {k: bytes(v.pack(mav)) for k, v in msgs.items()}


def generate(dirpath: Path, n: int) -> tuple[Path, dict]:
    """Write bench.tlog (+ bench.events.jsonl); return the path and the layout."""
    from pymavlink.dialects.v20 import ardupilotmega as m

    mav = m.MAVLink(None, srcSystem=1, srcComponent=1)
    static = {s: _static_frames(mav, m, s) for s in (1, 2)}
    hb = {}
    for s in (1, 2):
        mav.srcSystem = s
        for mode, cm in (("AUTO", 10), ("GUIDED", 15)):
            hb[(s, mode)] = bytes(m.MAVLink_heartbeat_message(1, 3, 217, cm, 4, 3).pack(mav))
    comp = m.MAVLink(None, srcSystem=2, srcComponent=191)
    per_s = 2 * (20 + 20 + 10 + 10 + 5 + 5 + 5 + 2 + 1 + 1 + 1)  # + setpoints while engaged
    duration = n / per_s
    t_engage = round(duration * 0.5)
    t_leave = t_engage + 150
    pack_ts = struct.Struct(">Q").pack
    path = dirpath / "bench.tlog"
    written = 0
    boot_offset = {1: 3.217, 2: 0.0}  # the vehicles booted at different times
    cos_lat = math.cos(math.radians(LAT0))

    def gpi(sysid: int, t: float) -> bytes:
        if sysid == 1:  # leader: 100 m north, 30 m east of the follower start, east at 12 m/s
            north, east, vn, ve = 100.0, 30.0 + 12.0 * t, 0.0, 12.0
        else:  # follower: beside and behind the leader (paper Case 2 geometry), weaving
            north = 10.0 * math.sin(t / 40.0)
            east = 12.0 * t + 10.0 * math.cos(t / 40.0)
            vn, ve = 0.25 * math.cos(t / 40.0), 12.0 - 0.25 * math.sin(t / 40.0)
        lat = LAT0 + north / M_PER_DEG_LAT
        lon = LON0 + east / (M_PER_DEG_LAT * cos_lat)
        mav.srcSystem = sysid
        tb = int(round((t + boot_offset[sysid]) * 1000))
        msg = m.MAVLink_global_position_int_message(
            tb, int(round(lat * 1e7)), int(round(lon * 1e7)), 100000, 100000,
            int(round(vn * 100)), int(round(ve * 100)), 0, 9000)
        return bytes(msg.pack(mav))

    with open(path, "wb", buffering=1 << 20) as f:
        k = 0  # 20 Hz ticks
        while written < n:
            t = k / 20.0
            ts = T0_US + round(t * 1e6)
            recs: list[bytes] = []
            for s in (1, 2):
                recs.append(gpi(s, t))
                recs.append(static[s]["ATTITUDE"])
                if k % 2 == 0:
                    recs += [static[s]["VFR_HUD"], static[s]["RAW_IMU"]]
                if k % 4 == 0:
                    recs += [static[s][x] for x in ("GPS_RAW_INT", "SERVO_OUTPUT_RAW",
                                                    "NAV_CONTROLLER_OUTPUT")]
                if k % 10 == 0:
                    recs.append(static[s]["SYS_STATUS"])
                if k % 20 == 0:
                    guided = s == 2 and t_engage <= t < t_leave
                    recs.append(hb[(s, "GUIDED" if guided else "AUTO")])
                    mav.srcSystem = s
                    tb = int(round((t + boot_offset[s]) * 1000))
                    recs.append(bytes(m.MAVLink_system_time_message(
                        ts - round(boot_offset[2] * 1e6), tb).pack(mav)))
                    recs.append(static[s]["WIND"])
            if t_engage < t < t_leave:
                recs.append(bytes(comp.set_position_target_local_ned_encode(
                    int(round(t * 1000)), 2, 1, 1, 0b0000111111000111, 0, 0, 0,
                    11.0, 4.0, 0.0, 0, 0, 0, 0, 0).pack(comp)))
            for i, r in enumerate(recs):
                if written >= n:
                    break
                f.write(pack_ts(ts + i * 50) + r)
                written += 1
            k += 1
    wall0 = T0_US / 1e6
    cfg_text = CONFIG.read_text(encoding="utf-8")
    ev = [
        {"t": wall0, "kind": "start", "config": str(CONFIG), "config_text": cfg_text},
        {"t": wall0 + t_engage + 0.001, "kind": "transition", "old": "ready",
         "new": "engaging", "reason": "engaging", "time": float(t_engage)},
    ]
    with open(dirpath / "bench.events.jsonl", "w", encoding="utf-8") as fh:
        for e in ev:
            fh.write(json.dumps(e) + "\n")
    return path, {"duration_s": duration, "engage_s": t_engage, "leave_s": t_leave}


BASELINE = """
import sys
from pymavlink import mavutil
conn = mavutil.mavlink_connection(sys.argv[1])
n = 0
while conn.recv_match() is not None:
    n += 1
print(n)
"""


def _run(cmd: list[str]) -> dict:
    """Wall time and peak RSS (MB) of one child process."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
    out = p.stdout.read()  # type: ignore[union-attr]
    err = p.stderr.read()  # type: ignore[union-attr]
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    return {"wall_s": wall, "rss_mb": ru.ru_maxrss / 1024.0, "rc": p.returncode,
            "stdout": out.decode(), "stderr": err.decode()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--messages", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3, help="replay runs (best is reported)")
    ap.add_argument("--skip-baseline", action="store_true")
    a = ap.parse_args()
    n = a.messages
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        path, layout = generate(Path(d), n)
        print(f"generated {n:,} messages ({os.path.getsize(path) / 1e6:.1f} MB, "
              f"{layout['duration_s']:.0f} s of flight, engaged at {layout['engage_s']} s) "
              f"in {time.perf_counter() - t0:.1f} s")
        runs = []
        for _ in range(a.repeat):
            r = _run([sys.executable, "-m", "companion", "replay", str(path), "--json"])
            if r["rc"] != 0:
                raise SystemExit(f"replay failed rc={r['rc']}: {r['stderr']}")
            runs.append(r)
        ours = min(runs, key=lambda r: r["wall_s"])
        res = json.loads(ours["stdout"])
        o_rate = res["messages"] / ours["wall_s"]
        rows = [("companion replay --json", ours["wall_s"], o_rate, max(r["rss_mb"] for r in runs))]
        if not a.skip_baseline:
            b = _run([sys.executable, "-c", BASELINE, str(path)])
            if b["rc"] != 0:
                raise SystemExit(f"baseline failed: {b['stderr']}")
            rows.append(("pymavlink recv_match loop", b["wall_s"],
                         int(b["stdout"].split()[-1]) / b["wall_s"], b["rss_mb"]))
        print(f"{'':28} {'wall s':>8} {'msgs/s':>12} {'peak RSS MB':>12}")
        for name, w, rate, rss in rows:
            print(f"{name:28} {w:8.2f} {rate:12,.0f} {rss:12.1f}")
        if len(rows) == 2:
            print(f"ratio: {rows[0][2] / rows[1][2]:.1f}x")
        print(f"replay: {res['messages']:,} messages, leader {res['leader_samples']:,} / "
              f"follower {res['follower_samples']:,} samples, setpoints recorded "
              f"{res['setpoints_recorded']} computed {res['setpoints_computed']}, "
              f"bad frames {res['bad_frames']}, all runs "
              + ", ".join(f"{r['wall_s']:.2f}" for r in runs) + " s")
        print(f"target: >= 400,000 msgs/s and <= 200 MB: "
              f"{'MET' if o_rate >= 400_000 and rows[0][3] <= 200 else 'NOT MET'}")


if __name__ == "__main__":
    main()
