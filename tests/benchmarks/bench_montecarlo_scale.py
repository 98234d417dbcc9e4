"""Benchmark: Monte Carlo campaigns at scale (issue 14).

    python tests/benchmarks/bench_montecarlo_scale.py [--quick] [--n 10000] [--subsample 40]
                                                      [--big 1000000]

- kinematic: `companion montecarlo configs/montecarlo/case2.toml --n N --model kinematic
  --json` as a whole process (interpreter start included; target <= 30 s for N = 10,000 on
  this 2-core machine), and beside it, in the same run, the scalar path (make_plan +
  simulate_kinematic through the engagement core, scalar.run_many on a pool of every core) on
  the first `--subsample` samples of the same draw: runs/s of each and the ratio; the subsample
  is also checked for agreement (arrival within 1e-6 s, same verdicts);
- 1,000,000 ideal samples through a dask LocalCluster (2 workers, loopback): the CLI with
  --scheduler and --out (samples.parquet streamed chunk by chunk; statistics and figures read
  back from it): wall time, peak RSS of the CLI process (target <= 500 MB) and of each worker;
- worker scaling on this machine: the kinematic campaign on 1 and on 2 local processes, and
  the ideal one on a LocalCluster of 1 and of 2 workers, with the load average beside them
  (the cores are shared: the figures say what this machine gave, not what it could).

Prints a table (name, figure, target, PASS/FAIL) and the machine. --quick: tiny sizes (CI).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from machine import machine  # noqa: E402 - the benchmarks' one header (this folder)

from companion.offline.montecarlo.campaign import (  # noqa: E402
    _derive,
    _empty,
    _put_rows,
    run_campaign,
)
from companion.offline.montecarlo.scalar import run_many  # noqa: E402
from companion.offline.montecarlo.settings import draw, load_campaign  # noqa: E402

CONFIG = ROOT / "configs/montecarlo/case2.toml"

# Runs a command; reports on stderr's last line the peak RSS of it alone (its only child) and
# the CPU time of it and of every process it waited for (its worker pool).
_RSS_WRAPPER = (
    "import resource, subprocess, sys\n"
    "p = subprocess.run(sys.argv[1:])\n"
    "u = resource.getrusage(resource.RUSAGE_CHILDREN)\n"
    "print(u.ru_maxrss, u.ru_utime + u.ru_stime, file=sys.stderr)\n"
    "sys.exit(p.returncode)\n"
)


def load() -> str:
    return "load avg {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def cli(*args: str) -> tuple[float, float, dict]:
    """(wall s, peak RSS MB of the CLI process, its JSON with "cpu_s" added: CPU seconds of
    the CLI and its local worker processes)."""
    cmd = [sys.executable, "-c", _RSS_WRAPPER, sys.executable, "-m", "companion", *args]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed ({p.returncode}): {p.stderr[-2000:]}")
    rss_kb, cpu = p.stderr.strip().splitlines()[-1].split()
    out = json.loads(p.stdout)
    out["cpu_s"] = float(cpu)
    return wall, int(rss_kb) / 1024.0, out


def scalar_subsample(m: int, workers: int) -> tuple[float, dict, dict]:
    """The scalar path on the first m samples of the campaign's draw (seed 0)."""
    cfg, campaign = load_campaign(CONFIG)
    samples = draw(cfg, campaign, m, 0)
    t0 = time.perf_counter()
    rows = run_many(cfg, samples, range(m), "kinematic", 20.0, workers)
    wall = time.perf_counter() - t0
    arrays = _empty(m)
    _put_rows(arrays, rows)
    _derive(arrays, cfg, campaign)
    vec = run_campaign(cfg, campaign, m, 0, "kinematic", workers=1).arrays
    return wall, arrays, vec


def agree(ref: dict, vec: dict) -> tuple[bool, float]:
    same = all(
        np.array_equal(ref[f], vec[f])
        for f in ("feasible", "reached", "fail_stall", "fail_turn_rate", "fail_not_reached")
    )
    arrived = ref["reached"]
    err = (
        float(
            np.max(
                np.abs(ref["engagement_time_actual"][arrived] - vec["engagement_time_actual"][arrived])
            )
        )
        if arrived.any()
        else 0.0
    )
    return same and err <= 1e-6, err


def cluster_run(n_workers: int, n: int, out: Path | None) -> tuple:
    """The ideal CLI on a fresh LocalCluster: (wall s, CLI peak RSS MB, workers' peak RSS MB,
    the CLI's JSON)."""
    from distributed import Client, LocalCluster

    with LocalCluster(
        n_workers=n_workers,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        args = ["montecarlo", str(CONFIG), "--n", str(n), "--json"]
        args += ["--scheduler", cluster.scheduler_address]
        if out is not None:
            args += ["--out", str(out)]
        wall, rss, stats = cli(*args)
        assert stats["timing"]["executor"] == "dask" and stats["n"] == n
        with Client(cluster) as client:
            peaks = client.run(
                lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
            )
    return wall, rss, sorted(peaks.values()), stats


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=10_000, help="kinematic campaign size")
    p.add_argument("--subsample", type=int, default=40, help="scalar-path runs beside it")
    p.add_argument("--big", type=int, default=1_000_000, help="ideal campaign on the cluster")
    p.add_argument("--scaling-n", type=int, default=4000, help="kinematic N of the scaling rows")
    p.add_argument("--quick", action="store_true", help="tiny sizes (CI smoke run)")
    a = p.parse_args(argv)
    if a.quick:
        a.n, a.subsample, a.big, a.scaling_n = 200, 4, 20_000, 100
    cores = os.cpu_count() or 1
    rows: list[tuple[str, str, str, bool | None]] = []
    ok = True

    # -- kinematic, whole process, and the scalar pool on a subsample beside it
    before = load()
    t_vec, rss_vec, st = cli(
        "montecarlo", str(CONFIG), "--n", str(a.n), "--model", "kinematic", "--json"
    )
    t_sc, ref, vec = scalar_subsample(a.subsample, cores)
    good, err = agree(ref, vec)
    ok &= good
    rate_vec, rate_sc = a.n / t_vec, a.subsample / t_sc
    full = a.n == 10_000
    rows += [
        (f"kinematic N={a.n}, whole process (CLI --json)", f"{t_vec:.2f} s", "<= 30 s",
         t_vec <= 30.0 if full else None),
        (f"  vectorised, {st['timing']['workers']} process(es) ({before})",
         f"{rate_vec:.0f} runs/s", "", None),
        ("  CPU time, CLI + its worker processes", f"{st['cpu_s']:.1f} s", "", None),
        ("  samples on the scalar path", str(st["scalar_samples"]), "0", st["scalar_samples"] == 0),
        ("  peak RSS of the CLI process", f"{rss_vec:.0f} MB", "", None),
        (f"scalar pool ({cores} processes), first {a.subsample} samples",
         f"{t_sc:.2f} s", "", None),
        ("  scalar path", f"{rate_sc:.2f} runs/s", "", None),
        ("  ratio vectorised / scalar pool (runs/s)", f"{rate_vec / rate_sc:.0f}x", "", None),
        ("  subsample agrees (verdicts, |d arrival| <= 1e-6 s)", f"{err:.1e} s", "True", good),
        ("  scalar pool for the whole campaign, extrapolated",
         f"{a.n / rate_sc:.0f} s", "", None),
    ]

    # -- 1M ideal through a dask LocalCluster, streamed to Parquet
    with tempfile.TemporaryDirectory(prefix="bench-mc-") as tmp:
        before = load()
        t_big, rss_big, peaks, st_big = cluster_run(2, a.big, Path(tmp) / "out")
        size_mb = (Path(tmp) / "out" / "samples.parquet").stat().st_size / 2**20
    rss_ok = rss_big <= 500.0
    ok &= rss_ok or a.quick
    rows += [
        (f"ideal N={a.big}, LocalCluster 2 workers, --out (CLI)", f"{t_big:.1f} s", "",
         None),
        (f"  {a.big / t_big:.0f} runs/s ({before})", "", "", None),
        ("  CPU time of the CLI process (the workers' not counted)",
         f"{st_big['cpu_s']:.1f} s", "", None),
        ("  peak RSS of the CLI process", f"{rss_big:.0f} MB", "<= 500 MB",
         rss_ok if not a.quick else None),
        ("  peak RSS of each worker", ", ".join(f"{v:.0f}" for v in peaks) + " MB", "", None),
        ("  samples.parquet", f"{size_mb:.0f} MB", "", None),
    ]

    # -- worker scaling on this machine
    cfg, campaign = load_campaign(CONFIG)
    walls = {}
    for w in (1, 2):
        before = load()
        t0 = time.perf_counter()
        run_campaign(cfg, campaign, a.scaling_n, 0, "kinematic", workers=w)
        walls[w] = time.perf_counter() - t0
        rows.append((f"kinematic N={a.scaling_n}, {w} local process(es) ({before})",
                     f"{walls[w]:.2f} s", "", None))
    rows.append(("  speed-up 2 vs 1", f"{walls[1] / walls[2]:.2f}x", "<= 2x", None))
    dask_walls = {}
    n_scale = a.big // 4
    for w in (1, 2):
        before = load()
        dask_walls[w] = cluster_run(w, n_scale, None)[0]
        rows.append((f"ideal N={n_scale}, LocalCluster {w} worker(s) (CLI, {before})",
                     f"{dask_walls[w]:.2f} s", "", None))
    rows.append(("  speed-up 2 vs 1", f"{dask_walls[1] / dask_walls[2]:.2f}x", "<= 2x", None))

    print(f"# bench_montecarlo_scale on {machine()}")
    if a.quick:
        print("# --quick: tiny sizes, figures not meaningful")
    w = max(len(r[0]) for r in rows)
    print(f"{'benchmark':<{w}}  {'figure':>12}  {'target':>9}  result")
    for name, fig, target, good_ in rows:
        res = "" if good_ is None else ("PASS" if good_ else "FAIL")
        print(f"{name:<{w}}  {fig:>12}  {target:>9}  {res}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
