"""`companion montecarlo CONFIG --n N [--seed S] [--model ideal|kinematic] [--json] [--out DIR]`

Random engagements drawn from the ranges of the config's `[montecarlo]` section (see
settings.py for the keys), flown by the ideal model vectorised with numpy (ideal.py) or by
the kinematic model on a process pool (scalar.py); statistics of e_t, terminal error, max
turn rate, stall margin and failures; histograms and scatter plots with --out.

This module is imported by the CLI on every start: only argparse and the standard library at
the top; numpy, tqdm and matplotlib are imported inside `run`.
"""

from __future__ import annotations

import argparse
import sys

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_INFEASIBLE = 0, 1, 2, 3


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be >= 1")
    return v


def _nonnegative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be >= 0")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="TOML config with a [montecarlo] section of ranges")
    p.add_argument(
        "--n", type=_positive_int, metavar="N", help="engagements (default montecarlo.samples)"
    )
    p.add_argument(
        "--seed", type=_nonnegative_int, metavar="S", help="random seed (default montecarlo.seed)"
    )
    p.add_argument(
        "--model", choices=("ideal", "kinematic"), help="follower model (default montecarlo.model)"
    )
    p.add_argument(
        "--workers",
        type=_nonnegative_int,
        metavar="W",
        help="processes for the kinematic model (default montecarlo.workers; "
        "0: one per core); results do not depend on it",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--out", metavar="DIR", help="write figures, samples.csv and summary.json there")


def _text(stats: dict) -> str:
    def f(v, fmt=".4g"):
        return "-" if v is None else f"{v:{fmt}}"

    lines = [
        f"{stats['model']} model, N = {stats['n']}, seed {stats['seed']}: "
        f"{stats['feasible']} feasible plans, {stats['reached']} reached the slot, "
        f"{stats['failed']} with a failure",
        "failures: "
        + ", ".join(f"{k} {v}" for k, v in stats["failures"].items())
        + (
            "  (infeasible by: "
            + ", ".join(f"{k} {v}" for k, v in stats["infeasible_by"].items())
            + ")"
            if stats["infeasible_by"]
            else ""
        ),
        f"{'':28} {'mean':>10} {'std':>10} {'p5':>10} {'p50':>10} {'p95':>10} {'max|.|':>10}",
    ]
    for name, d in stats["statistics"].items():
        lines.append(
            f"{name + ' (' + d['unit'] + ')':28} {f(d['mean']):>10} {f(d['std']):>10} "
            f"{f(d['p5']):>10} {f(d['p50']):>10} {f(d['p95']):>10} {f(d['max_abs']):>10}"
        )
    t = stats["timing"]
    lines.append(f"wall {t['total_s']:.3f} s ({t['workers']} worker(s))")
    return "\n".join(lines)


def _write_out(out_dir: str, result, stats: dict) -> list[str]:
    import csv
    import json
    import math
    from pathlib import Path

    from .campaign import per_sample_table
    from .plots import write_figures

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = [str(p) for p in write_figures(out, result)]
    cols, rows = per_sample_table(result)
    with open(out / "samples.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for row in rows:
            w.writerow(
                [
                    ""
                    if isinstance(v, float) and math.isnan(v)
                    else (repr(float(v)) if isinstance(v, float) else v)
                    for v in (x.item() if hasattr(x, "item") else x for x in row)
                ]
            )
    files.append(str(out / "samples.csv"))
    (out / "summary.json").write_text(json.dumps(stats, indent=1) + "\n", encoding="utf-8")
    files.append(str(out / "summary.json"))
    return files


def run(args) -> int:
    import json
    import os

    from .campaign import run_campaign, statistics
    from .settings import load_campaign

    cfg, campaign = load_campaign(args.config)
    n = args.n if args.n is not None else campaign.samples
    seed = args.seed if args.seed is not None else campaign.seed
    model = args.model or campaign.model
    workers = args.workers if args.workers is not None else campaign.workers
    workers = workers or os.cpu_count() or 1
    quiet = args.json or not sys.stderr.isatty()
    from tqdm import tqdm

    with tqdm(
        total=n,
        desc=f"montecarlo {model}",
        unit="run",
        file=sys.stderr,
        disable=quiet,
        smoothing=0.1,
    ) as bar:
        result = run_campaign(cfg, campaign, n, seed, model, workers, progress=bar.update)
    stats = statistics(result, config_path=str(args.config))
    if args.out:
        files = _write_out(args.out, result, stats)
        stats["files"] = files
    if args.json:
        print(json.dumps(stats))
    else:
        print(_text(stats))
        if args.out:
            print(f"wrote {len(stats['files'])} files to {args.out}", file=sys.stderr)
    if stats["feasible"] == 0:
        print(
            "companion montecarlo: no drawn engagement has a feasible plan "
            f"(infeasible by: {stats['infeasible_by']})",
            file=sys.stderr,
        )
        return EXIT_INFEASIBLE
    return EXIT_OK
