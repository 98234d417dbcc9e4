"""Benchmark: companion.link.tlog.TlogReader vs pymavlink recv_match on a 1M-message tlog.

Run:  python tests/benchmarks/bench_tlog.py [--messages 1000000] [--quick]

Each reader runs in its own subprocess so the figures are whole-process (interpreter
start, imports, reading, decoding) and peak RSS is not shared.  The "analysis" decodes
GLOBAL_POSITION_INT + HEARTBEAT (2 of the 10 message types in the file, 20% of the
records), the typical replay of leader/follower tracks; "all" decodes every record. Both
readers are limited to the same types (recv_match(type=...)); each figure is the best of
--repeat runs, all in one run. TlogReader checks the CRC of every frame in both modes.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import struct
import sys
import tempfile
import time
from pathlib import Path

ANALYSIS_TYPES = ["GLOBAL_POSITION_INT", "HEARTBEAT"]


def _frames() -> list[bytes]:
    from pymavlink.dialects.v20 import ardupilotmega as m

    mav = m.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [
        m.MAVLink_heartbeat_message(1, 3, 217, 15, 4, 3),
        m.MAVLink_global_position_int_message(1000, -353621474, 1491651746, 584000, 10000,
                                              1500, -300, 20, 9000),
        m.MAVLink_attitude_message(1000, 0.1, -0.05, 1.5, 0.01, 0.02, 0.03),
        m.MAVLink_vfr_hud_message(18.0, 17.5, 90, 45, 584.0, 0.2),
        m.MAVLink_sys_status_message(1, 1, 1, 500, 12000, 1500, 80, 0, 0, 0, 0, 0, 0),
        m.MAVLink_gps_raw_int_message(10**6, 3, -353621474, 1491651746, 584000, 100, 120,
                                      1750, 9000, 12),
        m.MAVLink_raw_imu_message(10**6, 1, 2, 980, 3, 4, 5, 100, 200, 300),
        m.MAVLink_servo_output_raw_message(10**6, 0, 1500, 1500, 1500, 1500, 1100, 1100,
                                           1100, 1100),
        m.MAVLink_wind_message(-120.0, 4.0, 0.1),
        m.MAVLink_nav_controller_output_message(0.1, 0.2, 90, 91, 120, 0.5, 0.3, 0.1),
    ]
    out = []
    for seq in range(4):  # a few sequence numbers so frames are not all identical
        for msg in msgs:
            mav.seq = seq
            out.append(bytes(msg.pack(mav)))
    return out


def generate(path: Path, n: int) -> None:
    frames = _frames()
    k = len(frames)
    pack = struct.Struct(">Q").pack
    t0 = 1_700_000_000_000_000
    with open(path, "wb", buffering=1 << 20) as f:
        for i in range(n):
            f.write(pack(t0 + i * 1000) + frames[i % k])


def _child(kind: str, path: str, mode: str) -> None:
    t_start = time.perf_counter()
    n = 0
    if kind == "ours":
        from companion.link.tlog import TlogReader

        types = ANALYSIS_TYPES if mode == "analysis" else None
        with TlogReader(path, types=types) as r:
            for _ts, _msg in r:
                n += 1
            records = r.stats.records
    else:
        from pymavlink import mavutil

        conn = mavutil.mavlink_connection(path)
        types = ANALYSIS_TYPES if mode == "analysis" else None
        while True:
            msg = conn.recv_match(type=types)
            if msg is None:
                break
            n += 1
        records = None
    dt = time.perf_counter() - t_start
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps({"yielded": n, "records": records, "loop_s": dt, "rss_mb": rss_mb}))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--messages", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each (best is reported)")
    ap.add_argument("--quick", action="store_true", help="20,000 messages, one run of each")
    ap.add_argument("--child", nargs=3, metavar=("KIND", "PATH", "MODE"))
    ap.add_argument("--skip-pymavlink-all", action="store_true",
                    help="skip the (slow) pymavlink decode-everything run")
    a = ap.parse_args()
    if a.child:
        _child(*a.child)
        return
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_replay import best_of
    from machine import machine

    n, repeat = (20_000, 1) if a.quick else (a.messages, a.repeat)
    print(f"machine: {machine()}")
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.tlog"
        t0 = time.perf_counter()
        generate(path, n)
        print(f"generated {n:,} messages, {os.path.getsize(path) / 1e6:.1f} MB "
              f"in {time.perf_counter() - t0:.1f} s; best of {repeat} runs each, whole process")
        print(f"{'benchmark':40} {'wall s':>7} {'msgs/s':>10} {'RSS MB':>7} {'yielded':>9}  "
              "ratio")
        for mode in ("analysis", "all"):
            cmd = [sys.executable, __file__, "--child"]
            ours = best_of(cmd + ["ours", str(path), mode], repeat)
            theirs = None
            if not (mode == "all" and a.skip_pymavlink_all):
                theirs = best_of(cmd + ["pymavlink", str(path), mode], repeat)
            o_rate = n / ours["wall_s"]
            got = json.loads(ours["stdout"])["yielded"]
            ratio = ""
            if theirs is not None:
                t_got = json.loads(theirs["stdout"])["yielded"]
                ratio = f"{o_rate / (n / theirs['wall_s']):.2f}x"
                if t_got != got:
                    ratio += f" (WARNING: recv_match yielded {t_got:,})"
            label = "GLOBAL_POSITION_INT+HEARTBEAT" if mode == "analysis" else "every type"
            print(f"{'TlogReader, ' + label:40} {ours['wall_s']:7.2f} {o_rate:10,.0f} "
                  f"{ours['rss_mb']:7.1f} {got:9,}  {ratio}")
            if theirs is not None:
                print(f"{'recv_match, ' + label:40} {theirs['wall_s']:7.2f} "
                      f"{n / theirs['wall_s']:10,.0f} {theirs['rss_mb']:7.1f} {t_got:9,}")


if __name__ == "__main__":
    main()
