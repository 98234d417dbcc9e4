"""Benchmark: our manoeuvring-leader guidance beside an AP_Follow-style baseline (issue 12).

    python tests/benchmarks/bench_follow_baseline.py [--quick]

The same offline flights (configs/demo/case2.toml's geometry, wind and follower start; the
leader flying [leader] turns, guidance/leader.py; the follower on sitl_stub's fixed-wing model
at 20 Hz) flown two ways:
- ours: the engagement core (simulate.simulate_kinematic): the exponential path re-planned to
  the absolute arrival instant on every manoeuvre, then station keeping on the rotating slot
  with its own velocity v_L + omega x r as feed-forward (guidance/slot.py);
- baseline, AP_Follow-style (libraries/AP_Follow/AP_Follow.cpp, update_estimates() and its
  parameter table): the offset relative to the leader's heading (FOLL_OFS_TYPE = 1), the
  velocity command = the leader's velocity as feed-forward + FOLL_POS_P x (offset position -
  follower position), FOLL_POS_P = 0.1 (AP_FOLLOW_POS_P_DEFAULT); also at 0.5 for a stiffer
  reference. It is given the leader's exact state (no estimator), and has no arrival time.

Figures: arrival time (first within eps_p = 0.25 m of the rotating slot, held 1 s within
2 eps_p), the slot error RMS and max over the same window after our arrival, and the wall time
of each flight. Nothing is asserted (tests/benchmarks/test_bench_follow_baseline_smoke.py only
checks that it runs); --quick flies the first two flights only.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from companion.config import load  # noqa: E402
from companion.guidance.frame import EngagementFrame  # noqa: E402
from companion.guidance.leader import LeaderTrack, LeaderTurn  # noqa: E402
from companion.guidance.plan import make_plan  # noqa: E402
from companion.guidance.slot import rotating_slot  # noqa: E402
from companion.offline.simulate import PHYSICS_DT, simulate_kinematic  # noqa: E402
from sitl_stub.models.fixed_wing import FixedWingParams, FixedWingState, step  # noqa: E402
from sitl_stub.navigation import Velocity, velocity_command  # noqa: E402

DEMO = ROOT / "configs" / "demo" / "case2.toml"
FOLL_POS_P = 0.1  # AP_Follow.cpp: AP_FOLLOW_POS_P_DEFAULT
EPS = 0.25

FLIGHTS = [
    # name, turns (time s, course change deg), turn rate deg/s, end s, window from (s after arrival)
    ("45 deg turn 40 s in", [(40.0, 45.0)], 3.0, 130.0),
    ("90 deg turn after arrival", [(110.0, 90.0)], 3.0, 160.0),
    ("racetrack after arrival", [(110.0, 180.0), (150.0, 180.0)], 6.0, 200.0),
]


def scenario(turns, rate):
    s = load(DEMO).scenario
    return replace(s, leader_turns=tuple(LeaderTurn(a, b) for a, b in turns),
                   leader_turn_rate_deg_s=rate)


def arrival(t: np.ndarray, d: np.ndarray, hold: float = 1.0) -> float | None:
    for i in np.nonzero((d[1:] < EPS) & (d[:-1] >= EPS))[0] + 1:
        held = (t >= t[i]) & (t <= t[i] + hold)
        if t[-1] >= t[i] + hold and float(d[held].max()) <= 2 * EPS:
            return float(t[i])
    return None


def baseline(s, t_end: float, gain: float):
    """AP_Follow-style: v = v_L + FOLL_POS_P (s - p), the offset rotated with the leader's
    course; flown on the stub's fixed-wing model with the stub's GUIDED velocity conversion."""
    f, g = s.follower, s.guidance
    track = LeaderTrack(s.leader_x0, s.leader_y0, s.leader_speed, s.leader_turns,
                        s.leader_turn_rate_deg_s)
    frame = EngagementFrame(0.0, 0.0, math.radians(s.leader_course_deg))
    params = FixedWingParams(min_turn_radius=f.min_turn_radius, stall_speed=f.stall_speed,
                             max_speed=f.max_speed, heading_gain=g.heading_gain,
                             airspeed_gain=g.airspeed_gain)
    state = FixedWingState(0.0, 0.0, -100.0, math.radians(f.initial_heading_deg),
                           f.initial_speed)
    wn, we = s.wind_north, s.wind_east
    tick = 0.05
    steps = round(tick / PHYSICS_DT)
    ts, ds = [], []
    for i in range(int(t_end / tick)):
        t = i * tick
        x, y, vx, vy, chi, w = track.state(t)
        n, e = frame.to_local(x, y)
        vn, ve = frame.vector_to_local(vx, vy)
        course = math.atan2(ve, vn)
        slot = rotating_slot(n, e, vn, ve, course, 0.0, s.forward_clearance,
                             s.lateral_clearance)
        ts.append(t)
        ds.append(math.hypot(slot.north - state.north, slot.east - state.east))
        cmd = velocity_command(
            Velocity(vn + gain * (slot.north - state.north),
                     ve + gain * (slot.east - state.east), 0.0),
            -state.down, params, wn, we)
        for _ in range(steps):
            state = step(state, cmd, params, PHYSICS_DT, wn, we)
    return np.array(ts), np.array(ds)


def metrics(t, d, start, end):
    w = (t >= start) & (t <= end)
    return float(np.sqrt(np.mean(d[w] ** 2))), float(d[w].max())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the first two flights only")
    args = ap.parse_args()
    flights = FLIGHTS[:2] if args.quick else FLIGHTS
    print(f"benchmark: bench_follow_baseline  (machine: {platform.processor() or 'cpu'}, "
          f"{os.cpu_count()} CPUs, python {platform.python_version()})")
    print(f"{'flight':28s} {'follower':22s} {'arrival s':>10s} {'due s':>7s} "
          f"{'slot RMS m':>10s} {'slot max m':>10s} {'wall s':>7s}")
    for name, turns, rate, t_end in flights:
        s = scenario(turns, rate)
        w0 = time.perf_counter()
        ours = simulate_kinematic(make_plan(s), t_end=t_end)
        wall = time.perf_counter() - w0
        tr = ours.trace
        t_ours = ours.engagement_time_actual
        start = (t_ours or 100.0) + 1.0
        rms, mx = metrics(tr.t, tr.closing_distance, start, t_end)
        due = ours.core["engagement_time"]
        a = f"{t_ours:.2f}" if t_ours is not None else "never"
        print(f"{name:28s} {'ours':22s} {a:>10s} {due:7.2f} {rms:10.3f} {mx:10.3f} {wall:7.2f}")
        for gain in (FOLL_POS_P, 0.5):
            w0 = time.perf_counter()
            t, d = baseline(s, t_end, gain)
            wall = time.perf_counter() - w0
            t_b = arrival(t, d)
            rms, mx = metrics(t, d, start, t_end)
            a = f"{t_b:.2f}" if t_b is not None else "never"
            label = f"AP_Follow P={gain:g}"
            print(f"{name:28s} {label:22s} {a:>10s} {'-':>7s} {rms:10.3f} {mx:10.3f} "
                  f"{wall:7.2f}")
    print("result: figures above (arrival: first within 0.25 m of the rotating slot, held 1 s;"
          " slot error over [our arrival + 1 s, end]); target: none asserted")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
