"""Benchmark: Monte Carlo campaigns (issue 7): the vectorised ideal model and the kinematic pool.

    python tests/benchmarks/bench_montecarlo.py [--n 10000] [--kinematic-n 8] [--quick]

- reference: a plain numpy RK4 of 10,000 x 1,000 steps of a 3-state system (the ideal
  dynamics [22]-[23] in state form), the issue's calibration of this machine (~1.2 s);
- ideal, 10,000 engagements of configs/montecarlo/case2.toml: in-process `run_campaign` and
  the whole `companion montecarlo ... --json` process (interpreter start included).
  Target <= 3 s;
- kinematic: N runs on 1 worker and on every core (runs/s, speed-up), and that the two give
  identical per-sample arrays (the vectorised loop since issue 14: at these tiny N it measures
  numpy's per-operation overhead; bench_montecarlo_scale.py measures it at scale);
- manoeuvring leader (configs/montecarlo/leader-turn.toml): runs/s of the scalar path through
  the engagement core (every sample turns), 1 worker;
- formation (configs/montecarlo/formation-v4.toml, four followers): runs/s with the ideal
  model and with the kinematic one (a formation plan and four flights per run), 1 worker.
Prints a table (name, figure, target, PASS/FAIL) and the machine. --quick: tiny sizes (CI).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from machine import machine  # noqa: E402 - the benchmarks' one header (this folder)

from companion.offline.montecarlo.campaign import run_campaign  # noqa: E402
from companion.offline.montecarlo.settings import load_campaign  # noqa: E402

CONFIG = ROOT / "configs/montecarlo/case2.toml"
TURN_CONFIG = ROOT / "configs/montecarlo/leader-turn.toml"
FORMATION_CONFIG = ROOT / "configs/montecarlo/formation-v4.toml"


def rk4_reference(n: int, steps: int) -> float:
    """RK4 of [22]-[23] (e, psi, v_fx) for n engagements, `steps` steps of 0.1 s."""
    v_l, r, kv, k = 12.0, 10.0, 1.0, 135.0
    e = np.linspace(0.0, 50.0, n)
    psi = np.full(n, 1.0)
    v = np.full(n, 13.0)

    def f(e, psi, v):
        return (
            v_l - v,
            v * np.sin(psi) * np.cos(psi) / k,
            (v_l / (r * kv)) * np.exp(-e / kv) * (v_l - v),
        )

    h = 0.1
    t0 = time.perf_counter()
    for _ in range(steps):
        a = f(e, psi, v)
        b = f(e + 0.5 * h * a[0], psi + 0.5 * h * a[1], v + 0.5 * h * a[2])
        c = f(e + 0.5 * h * b[0], psi + 0.5 * h * b[1], v + 0.5 * h * b[2])
        d = f(e + h * c[0], psi + h * c[1], v + h * c[2])
        e = e + h / 6.0 * (a[0] + 2 * b[0] + 2 * c[0] + d[0])
        psi = psi + h / 6.0 * (a[1] + 2 * b[1] + 2 * c[1] + d[1])
        v = v + h / 6.0 * (a[2] + 2 * b[2] + 2 * c[2] + d[2])
    return time.perf_counter() - t0


def ideal_in_process(n: int) -> tuple[float, int]:
    cfg, campaign = load_campaign(CONFIG)
    run_campaign(cfg, campaign, min(n, 200), 0, "ideal")  # warm-up (imports, caches)
    t0 = time.perf_counter()
    res = run_campaign(cfg, campaign, n, 0, "ideal")
    return time.perf_counter() - t0, res.scalar_samples


def ideal_whole_process(n: int, runs: int = 3) -> float:
    walls = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "companion", "montecarlo", str(CONFIG), "--n", str(n), "--json"],
            check=True,
            capture_output=True,
            cwd=ROOT,
        )
        walls.append(time.perf_counter() - t0)
    return float(np.median(walls))


def kinematic(n: int, workers: int) -> tuple[float, dict]:
    cfg, campaign = load_campaign(CONFIG)
    t0 = time.perf_counter()
    res = run_campaign(cfg, campaign, n, 0, "kinematic", workers=workers)
    return time.perf_counter() - t0, res.arrays


def leader_turn(n: int) -> tuple[float, int, int]:
    cfg, campaign = load_campaign(TURN_CONFIG)
    t0 = time.perf_counter()
    res = run_campaign(cfg, campaign, n, 0, "kinematic", workers=1)
    slipped = int(np.count_nonzero(res.arrays["feasible"] & (res.arrays["arrival_slip_s"] > 0)))
    return time.perf_counter() - t0, res.scalar_samples, slipped


def formation(n: int, model: str) -> tuple[float, int]:
    from companion.offline.montecarlo.formation import SEPARATION, run_formation_campaign

    cfg, campaign = load_campaign(FORMATION_CONFIG)
    t0 = time.perf_counter()
    res = run_formation_campaign(cfg, campaign, n, 0, model, workers=1)
    return time.perf_counter() - t0, int(np.count_nonzero(res.arrays["refused"] == SEPARATION))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=10_000)
    p.add_argument("--kinematic-n", type=int, default=8)
    p.add_argument("--turn-n", type=int, default=8, help="leader-turn campaign size")
    p.add_argument("--formation-n", type=int, default=20, help="formation campaign (ideal)")
    p.add_argument("--formation-kinematic-n", type=int, default=2)
    p.add_argument("--quick", action="store_true", help="tiny sizes (CI smoke run)")
    a = p.parse_args(argv)
    tn, fn, fkn = (1, 2, 0) if a.quick else (a.turn_n, a.formation_n, a.formation_kinematic_n)
    n, kn, rk = (300, 2, (1000, 100)) if a.quick else (a.n, a.kinematic_n, (10_000, 1_000))
    cores = os.cpu_count() or 1
    t_rk4 = rk4_reference(*rk)
    t_in, n_scalar = ideal_in_process(n)
    t_proc = ideal_whole_process(n, 1 if a.quick else 3)
    t_k1, arr1 = kinematic(kn, 1)
    t_kc, arrc = kinematic(kn, cores)
    same = all(
        np.array_equal(np.asarray(arr1[key]), np.asarray(arrc[key]), equal_nan=True)
        if np.asarray(arr1[key]).dtype.kind == "f"
        else list(arr1[key]) == list(arrc[key])
        for key in arr1
    )
    t_turn, turn_scalar, turn_slipped = leader_turn(tn)
    t_form, form_sep = formation(fn, "ideal")
    t_formk = formation(fkn, "kinematic")[0] if fkn else None
    rows = [
        (
            f"numpy RK4 reference, {rk[0]} x {rk[1]} steps, 3 states",
            f"{t_rk4:.3f} s",
            "(~1.2 s)",
            None,
        ),
        (
            f"montecarlo ideal N={n}, in-process run_campaign",
            f"{t_in:.3f} s",
            "<= 3 s",
            t_in <= 3.0 if n == 10_000 else None,
        ),
        (
            f"montecarlo ideal N={n}, whole process (CLI --json)",
            f"{t_proc:.3f} s",
            "<= 3 s",
            t_proc <= 3.0 if n == 10_000 else None,
        ),
        ("  samples handed to the scalar model", f"{n_scalar}", "", None),
        (f"montecarlo kinematic N={kn}, 1 worker", f"{t_k1:.2f} s", "", None),
        ("  per run (1 worker)", f"{t_k1 / kn:.3f} s", "", None),
        (f"montecarlo kinematic N={kn}, {cores} workers", f"{t_kc:.2f} s", "", None),
        ("  speed-up", f"{t_k1 / t_kc:.2f}x", f"<= {cores}x", None),
        ("  identical per-sample arrays, 1 vs all workers", str(same), "True", same),
        (
            f"leader-turn campaign N={tn}, scalar path, 1 worker",
            f"{tn / t_turn:.2f} runs/s",
            "",
            None,
        ),
        ("  samples on the scalar path / slipped", f"{turn_scalar} / {turn_slipped}", "", None),
        (f"formation v4 campaign N={fn}, ideal, 1 worker", f"{fn / t_form:.2f} runs/s", "", None),
        ("  refused for separation", f"{form_sep}", "", None),
    ]
    if t_formk is not None:
        rows.append(
            (
                f"formation v4 campaign N={fkn}, kinematic, 1 worker",
                f"{t_formk / fkn:.2f} s/run",
                "",
                None,
            )
        )
    print(f"# bench_montecarlo on {machine()}")
    if a.quick:
        print("# --quick: tiny sizes, figures not meaningful")
    w = max(len(r[0]) for r in rows)
    print(f"{'benchmark':<{w}}  {'figure':>9}  {'target':>8}  result")
    for name, fig, target, ok in rows:
        print(
            f"{name:<{w}}  {fig:>9}  {target:>8}  {'' if ok is None else ('PASS' if ok else 'FAIL')}"
        )
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
