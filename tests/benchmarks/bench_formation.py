"""Benchmark: planning a formation with separation (guidance.md section 11).

    python tests/benchmarks/bench_formation.py [--repeat 5] [--quick]

- plan_formation in-process on configs/formation/v4.toml (four followers) and v8.toml (eight),
  engagement_time = 100 s and "min", assign = "fixed" and "auto": per-follower plans
  (make_plan each), the common set T, the separation-feasible set S scanned over T with its
  boundaries bisected, and the check at the chosen t_f. Median of --repeat runs after one
  warm-up (the warm-up pays for scipy's import, reported on its own line).
  Targets: four followers <= 0.5 s, eight <= 2 s.
- separation_at (the live monitor's call): nine vehicles (36 pairs) at one instant, by timeit.
- `companion plan configs/formation/v4.toml` and v8.toml, whole process (interpreter start
  included), median of --repeat.
--quick: one repeat, for the smoke test. Prints a table (name, figure, target, PASS/FAIL) and
the machine; exit status is always 0 unless --strict is given (timings are reported, never
asserted in CI).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
import timeit
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from machine import machine  # noqa: E402 - the benchmarks' one header (this folder)

from companion.config import load  # noqa: E402
from companion.guidance.formation import plan_formation  # noqa: E402
from companion.guidance.separation import separation_at  # noqa: E402
from companion.offline.formation_cli import specs_of  # noqa: E402

CONFIGS = ROOT / "configs" / "formation"


def time_plan(config: str, t_f, assign: str, repeat: int) -> tuple[float, bool, int]:
    cfg = load(CONFIGS / config)
    specs = specs_of(cfg)
    settings = replace(cfg.formation, engagement_time=t_f, assign=assign)
    plan_formation(cfg.scenario, specs, settings)  # warm-up (imports, caches of numpy)
    runs = []
    result = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = plan_formation(cfg.scenario, specs, settings)
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs), result.feasible, len(specs)


def time_scipy_import() -> float:
    code = "import time; t=time.perf_counter(); import scipy.optimize; print(time.perf_counter()-t)"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    return float(p.stdout.strip())


def time_process(config: str, repeat: int) -> float:
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        p = subprocess.run(
            [sys.executable, "-m", "companion", "plan", str(CONFIGS / config), "--json"],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=ROOT,
        )
        runs.append(time.perf_counter() - t0)
        if p.returncode != 0:
            raise RuntimeError(p.stderr)
    return statistics.median(runs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="one repeat (smoke test)")
    ap.add_argument("--strict", action="store_true", help="exit 1 when a target is missed")
    args = ap.parse_args(argv)
    repeat = 1 if args.quick else max(1, args.repeat)

    rows: list[tuple[str, str, str, str]] = []
    missed = False

    def row(name: str, seconds: float, target: float | None, note: str = "") -> None:
        nonlocal missed
        verdict = ""
        if target is not None:
            ok = seconds <= target
            missed |= not ok
            verdict = "PASS" if ok else "FAIL"
        figure = f"{seconds * 1000:.0f} ms" + (f" ({note})" if note else "")
        rows.append((name, figure, "" if target is None else f"<= {target:g} s", verdict))

    for config, target in (("v4.toml", 0.5), ("v8.toml", 2.0)):
        for t_f in (100.0, "min"):
            for assign in ("fixed", "auto"):
                sec, feasible, n = time_plan(config, t_f, assign, repeat)
                t_s = f"{t_f:g} s" if t_f != "min" else '"min"'
                row(
                    f"plan_formation {n} followers, t_f {t_s}, assign {assign}",
                    sec,
                    target,
                    "feasible" if feasible else "REFUSED",
                )
    row("import scipy.optimize (first auto plan only)", time_scipy_import(), None)
    positions = {f"vehicle {i}": (25.0 * i, 10.0 * i) for i in range(9)}
    number = 200 if args.quick else 5000
    per_call = timeit.timeit(lambda: separation_at(1.0, positions, 15.0), number=number) / number
    rows.append(
        ("separation_at, 9 vehicles (36 pairs), one instant", f"{per_call * 1e6:.0f} us", "", "")
    )
    for config in ("v4.toml", "v8.toml"):
        row(
            f"companion plan configs/formation/{config}, whole process",
            time_process(config, repeat),
            None,
        )

    width = max(len(r[0]) for r in rows)
    print(f"{'benchmark':<{width}}  {'figure':<24} {'target':<9} result")
    for name, figure, target, verdict in rows:
        print(f"{name:<{width}}  {figure:<24} {target:<9} {verdict}")
    print(f"machine: {machine()}; repeat {repeat} (median)")
    return 1 if (args.strict and missed) else 0


if __name__ == "__main__":
    sys.exit(main())
