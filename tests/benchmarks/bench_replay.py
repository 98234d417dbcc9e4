"""Benchmark: `companion replay FILE --json` (whole process) vs a pymavlink recv_match loop.

Run:  python tests/benchmarks/bench_replay.py [--messages 1000000] [--quick]

The file is a synthetic but realistic companion flight log: two vehicles (sysid 1 leader,
2 follower) streaming GLOBAL_POSITION_INT and ATTITUDE at 20 Hz, VFR_HUD and RAW_IMU at
10 Hz, GPS_RAW_INT, SERVO_OUTPUT_RAW and NAV_CONTROLLER_OUTPUT at 5 Hz, SYS_STATUS at 2 Hz,
HEARTBEAT, SYSTEM_TIME and WIND at 1 Hz (a quarter of the records are positions, as in the
stub's and ArduPilot's streams); the follower switches to GUIDED for 150 s in the middle,
and the companion's 20 Hz SET_POSITION_TARGET_LOCAL_NED setpoints are recorded then. An
events file beside it holds the config (paper Case 2) and the engagement, so the replay
does everything it does on a real log: track analysis of both vehicles, the open-loop re-run
through the engagement, and the setpoint comparison.

Against pymavlink's own loop (mavlink_connection + recv_match on the same file): once limited
to the message types replay decodes (fair: both skip the others), once decoding every type.
Each measurement is one subprocess; wall time includes interpreter start and imports; peak
RSS is that child's ru_maxrss (os.wait4); each is the best of --repeat runs, all in one run.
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

from machine import machine  # the benchmarks' one header (this folder)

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


# pymavlink's own loop: mavlink_connection on the tlog, recv_match until the end. TYPES limits
# it to the message types replay decodes (the fair comparison: both skip the rest), "" = all.
BASELINE = """
import sys
from pymavlink import mavutil
types = sys.argv[2].split(",") if sys.argv[2] else None
conn = mavutil.mavlink_connection(sys.argv[1])
n = 0
while conn.recv_match(type=types) is not None:
    n += 1
print(n)
"""


# The children's environment: as this process's, or (--bytecode-cache) with Python's bytecode
# cache on, in a temporary folder. A pip-installed package is byte-compiled at install time;
# an editable checkout run with PYTHONDONTWRITEBYTECODE=1 compiles companion's modules from
# source in every process (about 0.1 s of a replay's start-up).
CHILD_ENV: dict[str, str] | None = None


def run_child(cmd: list[str]) -> dict:
    """Wall time and peak RSS (MB, that child's ru_maxrss) of one child process."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=out, stderr=err, cwd=ROOT, env=CHILD_ENV)
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        return {"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime,
                "rss_mb": ru.ru_maxrss / 1024.0, "rc": p.returncode,
                "stdout": out.read().decode(), "stderr": err.read().decode()}


def best_of(cmd: list[str], repeat: int) -> dict:
    runs = []
    for _ in range(repeat):
        r = run_child(cmd)
        if r["rc"] != 0:
            raise SystemExit(f"{cmd[:4]} failed rc={r['rc']}: {r['stderr'][-2000:]}")
        runs.append(r)
    best = min(runs, key=lambda r: r["wall_s"])
    best["all_s"] = [r["wall_s"] for r in runs]
    best["rss_mb"] = max(r["rss_mb"] for r in runs)
    # CPU time (user + sys) of the child: on a shared machine it moves far less than the wall
    # time, and for a single-threaded process it is what the wall time is on an idle core
    best["cpu_s"] = min(r["cpu_s"] for r in runs)
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--messages", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each (best is reported)")
    ap.add_argument("--quick", action="store_true", help="20,000 messages, one run of each")
    ap.add_argument("--skip-all-types", action="store_true",
                    help="skip pymavlink decoding every type (the slowest run)")
    ap.add_argument("--bytecode-cache", action="store_true",
                    help="children with Python's bytecode cache (in a temporary folder, one "
                         "warm-up run first), as an installed package runs")  # fmt: skip
    ap.add_argument("--replay-only", action="store_true",
                    help="only companion replay (e.g. to compare two versions)")
    a = ap.parse_args()
    n, repeat = (20_000, 1) if a.quick else (a.messages, a.repeat)
    from companion.offline.replay import _DECODED

    print(f"machine: {machine()}")
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        path, layout = generate(Path(d), n)
        print(f"generated {n:,} messages ({os.path.getsize(path) / 1e6:.1f} MB, "
              f"{layout['duration_s']:.0f} s of flight, engaged at {layout['engage_s']} s) "
              f"in {time.perf_counter() - t0:.1f} s; best of {repeat} runs each")
        replay_cmd = [sys.executable, "-m", "companion", "replay", str(path), "--json"]
        if a.bytecode_cache:
            global CHILD_ENV
            CHILD_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
            CHILD_ENV["PYTHONPYCACHEPREFIX"] = str(Path(d) / "pycache")
            run_child(replay_cmd)  # the warm-up that writes the cache
            print("children with the bytecode cache (PYTHONPYCACHEPREFIX, after one warm-up)")
        else:
            print("children as this process's environment (PYTHONDONTWRITEBYTECODE="
                  f"{os.environ.get('PYTHONDONTWRITEBYTECODE', 'unset')})")
        ours = best_of(replay_cmd, repeat)
        res = json.loads(ours["stdout"])
        rows = [("companion replay --json", ours, n)]
        if a.replay_only:
            print(f"companion replay --json: {n / ours['wall_s']:,.0f} msgs/s, best "
                  f"{ours['wall_s']:.2f} s of " + ", ".join(f"{w:.2f}" for w in ours["all_s"])
                  + f" s, CPU {ours['cpu_s']:.2f} s, peak RSS {ours['rss_mb']:.1f} MB")
            return
        same = best_of([sys.executable, "-c", BASELINE, str(path), ",".join(_DECODED)], repeat)
        rows.append((f"recv_match, replay's {len(_DECODED)} types", same, int(same["stdout"])))
        if not a.skip_all_types:
            every = best_of([sys.executable, "-c", BASELINE, str(path), ""], repeat)
            rows.append(("recv_match, every type", every, int(every["stdout"])))
        rate = {name: n / r["wall_s"] for name, r, _ in rows}
        print(f"{'benchmark':34} {'wall s':>7} {'msgs/s':>10} {'CPU s':>6} {'msgs/CPU s':>11} "
              f"{'RSS MB':>7} {'yielded':>9}  runs")
        for name, r, got in rows:
            print(f"{name:34} {r['wall_s']:7.2f} {rate[name]:10,.0f} {r['cpu_s']:6.2f} "
                  f"{n / r['cpu_s']:11,.0f} {r['rss_mb']:7.1f} {got:9,}  "
                  + ", ".join(f"{w:.2f}" for w in r["all_s"]))
        o = rate[rows[0][0]]
        print(f"ratio vs recv_match of the same types: {o / rate[rows[1][0]]:.2f}x")
        if len(rows) == 3:
            print(f"ratio vs recv_match of every type: {o / rate[rows[2][0]]:.2f}x")
        print(f"replay: {res['messages']:,} messages, leader {res['leader_samples']:,} / "
              f"follower {res['follower_samples']:,} samples, setpoints recorded "
              f"{res['setpoints_recorded']} computed {res['setpoints_computed']}, "
              f"bad frames {res['bad_frames']}")
        met = o >= 600_000 and ours["rss_mb"] <= 200
        cpu_met = n / ours["cpu_s"] >= 600_000 and ours["rss_mb"] <= 200
        quick = " (--quick: not a measurement)" if a.quick else ""
        print(f"target (1M messages): >= 600,000 msgs/s whole process and <= 200 MB peak RSS: "
              f"{'MET' if met else 'NOT MET'} by wall time, {'MET' if cpu_met else 'NOT MET'} "
              f"by CPU time{quick}")


if __name__ == "__main__":
    main()
