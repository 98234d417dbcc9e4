"""Benchmark: the guidance tick against its arithmetic floor, and `companion simulate` wall time.

    python tests/benchmarks/bench_guidance.py [--ticks 20000] [--profile] [--quick]

- tick: `Engagement.handle(LeaderFix)` + `Engagement.handle(FollowerFix)` in the ENGAGING state
  returning a Setpoint (states in, setpoint out), 50 Hz telemetry, Case 2; median of
  time.perf_counter_ns over every tick. Target <= 15 us. Also the median of the ticks before the
  planned arrival t_f alone, which re-anchor the path every tick (guidance.md section 10);
  after t_f (most of the run) the planned path is flown. tests/benchmarks/setpoint_digest.py
  checks that a speed-up changes no setpoint.
- floors: `guidance.law.track_command` alone (projection + virtual target Newton loops), and
  the arithmetic alone (the speed profile [19], the path [1] and its slope at one x, the course
  to a target and [46]: what a tick must compute at the least), by timeit.
- `companion simulate configs/paper/case1-100.toml` (ideal model), whole process, median of 5.
  Target <= 0.5 s.
--profile adds a cProfile of the tick (where the time goes). --quick: tiny sizes, for CI.
Prints a table (name, figure, target, PASS/FAIL) and the machine; exit status is always 0
unless --strict is given (timings are reported, never asserted in CI).
"""

from __future__ import annotations

import argparse
import math
import statistics
import subprocess
import sys
import time
import timeit
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from machine import machine  # noqa: E402 - the benchmarks' one header (this folder)

from companion.config import load  # noqa: E402
from companion.core.engagement import (  # noqa: E402
    Engagement,
    EngagementSettings,
    FollowerFix,
    FollowerMode,
    LeaderFix,
    Setpoint,
    State,
)
from companion.core.estimator import Fix  # noqa: E402
from companion.guidance.law import TrackPath, track_command  # noqa: E402

RATE = 50.0


def _engaged_core():
    """A Case 2 engagement in ENGAGING: the leader flying east at 12 m/s, the follower at the
    origin, telemetry at 50 Hz (as simulate_kinematic feeds the core)."""
    s = load(ROOT / "configs/paper/case2.toml").scenario
    core = Engagement(s, EngagementSettings(rate_hz=RATE, leader_timeout=5.0, follower_timeout=5.0))
    dt = 1.0 / RATE

    def leader(t):
        return Fix(t, 100.0, 30.0 + 12.0 * t, -100.0, 0.0, 12.0)

    for i in range(-int(RATE), 0):
        core.handle(LeaderFix(leader(i * dt)))
    core.handle(FollowerMode(-dt, "GUIDED", True))
    core.handle(FollowerFix(Fix(0.0, 0.0, 0.0, -100.0, 6.0, 8.0)))
    assert core.state is State.ENGAGING, core.state
    return core, leader, dt


def bench_tick(n: int) -> dict[str, float]:
    core, leader, dt = _engaged_core()
    ns = time.perf_counter_ns
    lead_t, fol_t, tick_t = [], [], []
    # The follower flies a plausible straight line (the core rejects jumps > 300 m/s).
    vn, ve = 6.0, 8.0
    setpoints = 0
    t_plan = core.engaged.t0 + core.engaged.engagement_time
    for i in range(1, n + 1):
        t = i * dt
        lf = LeaderFix(leader(t))
        ff = FollowerFix(Fix(t, vn * t, ve * t, -100.0, vn, ve))
        t0 = ns()
        core.handle(lf)
        t1 = ns()
        out = core.handle(ff)
        t2 = ns()
        lead_t.append(t1 - t0)
        fol_t.append(t2 - t1)
        tick_t.append(t2 - t0)
        setpoints += any(isinstance(o, Setpoint) for o in out)
    assert setpoints == n, f"only {setpoints} of {n} ticks produced a setpoint"
    med = statistics.median
    q = statistics.quantiles(tick_t, n=100)
    reanchoring = tick_t[: max(1, min(n, int(t_plan / dt)))]
    return {
        "tick_us": med(tick_t) / 1e3,
        "reanchoring_us": med(reanchoring) / 1e3,
        "leader_us": med(lead_t) / 1e3,
        "follower_us": med(fol_t) / 1e3,
        "tick_p99_us": q[98] / 1e3,
    }


def _arith(x, y, x_d, v_l, r, kv, k, y_f, xt, yt):
    """The arithmetic a tick needs at the least: [19], [1] and [3] at x, the course to a target,
    [46]."""
    v_fx = v_l + (v_l / r) * (1.0 - math.exp(-(x_d - x) / kv))
    ex = math.exp(-x / k)
    _y_path = y_f * (1.0 - ex)
    dy = (y_f / k) * ex
    course = math.atan2(xt - x, yt - y)
    return course, v_fx / math.sin(math.atan2(1.0, dy))


def bench_floors(n: int) -> dict[str, float]:
    path = TrackPath(135.05, 75.0)
    args = (path, 120.0, 50.0, 125.0, 12.0, 10.0, 1.0, 30.0, 8.0, 30.0)
    reps = 5
    law = min(timeit.repeat(lambda: track_command(*args), number=n, repeat=reps)) / n
    a = (120.0, 50.0, 125.0, 12.0, 10.0, 1.0, 135.05, 75.0, 148.0, 62.0)
    arith = min(timeit.repeat(lambda: _arith(*a), number=n, repeat=reps)) / n
    empty = min(timeit.repeat(lambda: None, number=n, repeat=reps)) / n  # the lambda call
    return {"track_command_us": (law - empty) * 1e6, "arith_us": (arith - empty) * 1e6}


def bench_simulate(runs: int) -> float:
    walls = []
    cfg = ROOT / "configs/paper/case1-100.toml"
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "companion", "simulate", str(cfg), "--json"],
            check=True,
            capture_output=True,
            cwd=ROOT,
        )
        walls.append(time.perf_counter() - t0)
    return statistics.median(walls)


def profile_tick(n: int) -> str:
    import cProfile
    import io
    import pstats

    core, leader, dt = _engaged_core()
    ticks = [
        (
            LeaderFix(leader(i * dt)),
            FollowerFix(Fix(i * dt, 6.0 * i * dt, 8.0 * i * dt, -100.0, 6.0, 8.0)),
        )
        for i in range(1, n + 1)
    ]
    prof = cProfile.Profile()
    prof.enable()
    for lf, ff in ticks:
        core.handle(lf)
        core.handle(ff)
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(14)
    return buf.getvalue()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ticks", type=int, default=20000)
    p.add_argument("--simulate-runs", type=int, default=5)
    p.add_argument("--profile", action="store_true")
    p.add_argument("--quick", action="store_true", help="tiny sizes (CI smoke run)")
    p.add_argument("--strict", action="store_true", help="exit 1 when a target is missed")
    a = p.parse_args(argv)
    ticks, floor_n, sims = (300, 2000, 1) if a.quick else (a.ticks, 200_000, a.simulate_runs)
    tick = bench_tick(ticks)
    floors = bench_floors(floor_n)
    sim = bench_simulate(sims)
    rows = [
        (
            "guidance tick, median (leader + follower fix -> setpoint)",
            f"{tick['tick_us']:.1f} us",
            "<= 15 us",
            tick["tick_us"] <= 15.0,
        ),
        ("  of which handle(LeaderFix)", f"{tick['leader_us']:.1f} us", "", None),
        ("  of which handle(FollowerFix) -> Setpoint", f"{tick['follower_us']:.1f} us", "", None),
        ("  ticks before t_f alone (re-anchoring)", f"{tick['reanchoring_us']:.1f} us", "", None),
        ("guidance tick, p99", f"{tick['tick_p99_us']:.1f} us", "", None),
        ("track_command alone (law.py)", f"{floors['track_command_us']:.2f} us", "", None),
        (
            "arithmetic alone ([19], [1], [3], course, [46])",
            f"{floors['arith_us']:.2f} us",
            "~0.5 us",
            None,
        ),
        ("ratio tick / arithmetic", f"{tick['tick_us'] / floors['arith_us']:.0f}x", "", None),
        (
            "ratio tick / track_command",
            f"{tick['tick_us'] / floors['track_command_us']:.1f}x",
            "",
            None,
        ),
        (
            "companion simulate case1-100 ideal, whole process",
            f"{sim:.3f} s",
            "<= 0.5 s",
            sim <= 0.5,
        ),
    ]
    print(f"# bench_guidance on {machine()}")
    print(
        f"# {ticks} ticks at {RATE:g} Hz; floors by timeit x{floor_n}; simulate median of "
        f"{sims}{' (--quick: figures not meaningful)' if a.quick else ''}"
    )
    w = max(len(r[0]) for r in rows)
    print(f"{'benchmark':<{w}}  {'figure':>10}  {'target':>9}  result")
    for name, fig, target, ok in rows:
        verdict = "" if ok is None else ("PASS" if ok else "FAIL")
        print(f"{name:<{w}}  {fig:>10}  {target:>9}  {verdict}")
    if a.profile:
        print(profile_tick(min(ticks, 5000)))
    missed = [r for r in rows if r[3] is False]
    return 1 if (a.strict and missed and not a.quick) else 0


if __name__ == "__main__":
    sys.exit(main())
