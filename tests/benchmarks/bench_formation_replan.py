"""Benchmark: the formation's re-plan at a leader manoeuvre (guidance.md sections 11-12).

    python tests/benchmarks/bench_formation_replan.py [--quick] [--strict]

Flies the turning formation configs offline through the live coordinator
(companion/offline/formation_flight.py -> fleet.Fleet) and times every `Fleet._formation_replan` call:
all followers re-planned from their current states (make_plan each) and the separation
re-check of the re-planned ideal trajectories; when the common instant fails, the S scan too.
The service makes this call inline on its event loop, so a re-plan that keeps the instant
should cost well under one tick.

- v4-turn (four followers, 45 deg at 3 deg/s): every re-plan kept. Target: median <= 50 ms
  (one tick at 20 Hz), max <= 200 ms.
- v8 through the same turn (eight followers): median <= 100 ms.
- reversal (two followers, 170 deg at 9 deg/s): the re-plans moved for separation (S scanned).
  Target: <= 0.5 s each.
--quick: v4-turn only, for the smoke test. Prints a table (name, figure, target, PASS/FAIL) and
the machine; exit status is 0 unless --strict is given (timings are reported, never asserted
in CI).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import companion.core.fleet as fleet_module  # noqa: E402
from companion.config import load  # noqa: E402
from companion.guidance.leader import LeaderTurn  # noqa: E402
from companion.offline.formation_cli import specs_of  # noqa: E402
from companion.offline.formation_flight import fly_formation  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402 - the benchmarks' one header (this folder)

CONFIGS = ROOT / "configs" / "formation"




def timed_flight(config: str, turns=None) -> list[tuple[float, str]]:
    """(seconds, verdict) of every formation re-plan made in the flight."""
    cfg = load(CONFIGS / config)
    scenario = cfg.scenario
    if turns is not None:
        scenario = replace(scenario, leader_turns=turns, leader_turn_rate_deg_s=3.0)
    calls: list[tuple[float, str]] = []
    original = fleet_module.Fleet._formation_replan

    def timed(self, *args):
        n = len(self.replans)
        t0 = time.perf_counter()
        out = original(self, *args)
        dt = time.perf_counter() - t0
        if len(self.replans) > n:  # not a call throttled away
            calls.append((dt, self.replans[-1].replan.verdict))
        return out

    fleet_module.Fleet._formation_replan = timed
    try:
        fly_formation(scenario, specs_of(cfg), cfg.formation)
    finally:
        fleet_module.Fleet._formation_replan = original
    return calls


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--strict", action="store_true")
    args = ap.parse_args()
    rows = []

    def kept_rows(name, calls, median_target, max_target=None):
        kept = [dt for dt, v in calls if v == "kept"]
        if not kept:
            rows.append((f"{name}: kept re-plans", "none made", "", "FAIL"))
            return
        med = statistics.median(kept)
        rows.append((f"{name}: kept re-plan median ({len(kept)})", f"{1e3 * med:.1f} ms",
                     f"<= {1e3 * median_target:.0f} ms",
                     "PASS" if med <= median_target else "FAIL"))
        if max_target is not None:
            worst = max(kept)
            rows.append((f"{name}: kept re-plan max", f"{1e3 * worst:.1f} ms",
                         f"<= {1e3 * max_target:.0f} ms",
                         "PASS" if worst <= max_target else "FAIL"))

    kept_rows("v4-turn, 4 followers", timed_flight("v4-turn.toml"), 0.05, 0.2)
    if not args.quick:
        kept_rows("v8, 8 followers, 45 deg turn", timed_flight(
            "v8.toml", (LeaderTurn(40.0, 45.0),)), 0.1)
        moved = [dt for dt, v in timed_flight("reversal.toml") if v != "kept"]
        for i, dt in enumerate(moved):
            rows.append((f"reversal: re-plan moved for separation #{i + 1}", f"{1e3 * dt:.0f} ms",
                         "<= 500 ms", "PASS" if dt <= 0.5 else "FAIL"))
    print(f"machine: {machine()}")
    width = max(len(r[0]) for r in rows)
    print(f"{'benchmark':<{width}}  {'result':>16}  {'target':>10}")
    for name, figure, target, verdict in rows:
        print(f"{name:<{width}}  {figure:>16}  {target:>10}  {verdict}")
    failed = any(r[3] == "FAIL" for r in rows)
    return 1 if failed and args.strict else 0


if __name__ == "__main__":
    raise SystemExit(main())
