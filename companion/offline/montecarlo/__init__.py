"""`companion montecarlo CONFIG --n N [--seed S] [--model ideal|kinematic] [--json] [--out DIR]`

Random engagements drawn from the ranges of the config's `[montecarlo]` section (see
settings.py for the keys), flown by the ideal model vectorised with numpy (ideal.py) or by
the kinematic closed loop vectorised likewise (kinematic.py), in chunks run in this process,
on local processes or on a dask.distributed cluster (--scheduler); statistics of e_t, terminal
error, max turn rate, stall margin and failures; histograms and scatter plots with --out.

This module is imported by the CLI on every start: only argparse and the standard library at
the top; numpy, tqdm and matplotlib are imported inside `run`.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_INFEASIBLE = 0, 1, 2, 3


def _int_at_least(low: int) -> Any:
    """An argparse type: an integer >= `low`, one line for each error."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{text!r}: must be >= {low}")
        return v

    return parse


_positive_int, _nonnegative_int = _int_at_least(1), _int_at_least(0)


def _scheduler(text: str) -> str:
    from companion.offline.montecarlo.settings import scheduler_address

    if scheduler_address(text) is None:
        raise argparse.ArgumentTypeError(
            f"{text!r}: a dask scheduler address tcp://HOST:PORT or tls://HOST:PORT"
        )
    return text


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
        help="local processes (default montecarlo.workers; 0: one per core, fewer for a "
        "small vectorised campaign); results do not depend on it",
    )
    p.add_argument(
        "--scheduler",
        type=_scheduler,
        metavar="ADDRESS",
        help="dask.distributed scheduler (tcp://HOST:8786) to send the chunks to "
        "(default montecarlo.scheduler; unset: this machine); results do not depend on it",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument(
        "--out",
        metavar="DIR",
        help="write figures, samples.parquet (streamed), samples.csv (<= 200,000 samples) "
        "and summary.json there",
    )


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
    if stats.get("scalar_samples"):
        lines.append(
            f"{stats['scalar_samples']} samples flown by the scalar path: "
            + (
                stats["scalar_reason"]
                if stats.get("scalar_reason")
                else "not covered by the vectorised model (follower on the track line, "
                "decelerating leader or exact obstacle test)"
            )
        )
    turn = stats.get("leader_turn")
    if turn is not None:
        frac = "-" if turn["slip_fraction"] is None else f"{100.0 * turn['slip_fraction']:.1f} %"
        rep = turn["arrival_error_reported_pct"]
        lines.append(
            f"leader turns: {turn['slipped']} arrivals slipped ({frac} of the feasible plans, "
            f"by up to {f(turn['arrival_slip_s']['max'])} s); e_t against the reported instant: "
            f"mean {f(rep['mean'])} %, max|.| {f(rep['max_abs'])} %"
        )
    lines.append(f"wall {stats['timing']['total_s']:.3f} s ({_ran_on(stats)})")
    return "\n".join(lines)


def _ran_on(stats: dict) -> str:
    """Where the samples were flown, for the text summary."""
    t = stats["timing"]
    scalar_all = stats.get("scalar_samples", 0) == stats["n"]
    how = "vectorised" if stats.get("vectorised", True) and not scalar_all else "scalar path"
    if t.get("executor") == "dask":
        return f"{how}, dask scheduler {t['scheduler']}, {t['workers']} workers"
    if t.get("executor") == "processes":
        return f"{how}, {t['workers']} worker processes"
    return f"{how}, in this process"


def _write_out(out_dir: str, result, stats: dict, sink) -> list[str]:
    import json
    from pathlib import Path

    from companion.figures.montecarlo import write_figures

    out = Path(out_dir)
    files = [str(p) for p in write_figures(out, result)]
    files += [str(p) for p in sink.files]
    (out / "summary.json").write_text(json.dumps(stats, indent=1) + "\n", encoding="utf-8")
    files.append(str(out / "summary.json"))
    return files


def _run_formation(args, cfg, campaign, n, seed, model, workers, scheduler) -> int:
    """A config with [[followers]]: a formation campaign (formation.py)."""
    from tqdm import tqdm

    from companion.offline.montecarlo.formation import (
        run_formation_campaign,
        statistics,
        text,
        write_out,
    )

    quiet = args.json or not sys.stderr.isatty()
    with tqdm(total=n, desc=f"montecarlo formation {model}", unit="run", file=sys.stderr,
              disable=quiet) as bar:  # fmt: skip
        try:
            result = run_formation_campaign(
                cfg, campaign, n, seed, model, workers, progress=bar.update, scheduler=scheduler
            )
        except OSError as exc:
            if not scheduler:
                raise
            why = f"{type(exc).__name__}: {exc}".splitlines()[0]
            print(f"companion montecarlo: dask scheduler {scheduler} unreachable: {why}",
                  file=sys.stderr)  # fmt: skip
            return EXIT_ERROR
    stats = statistics(result, config_path=str(args.config))
    if args.out:
        stats["files"] = write_out(args.out, result, stats, cfg)
    return _report(args, stats, text, lambda: (
        "no drawn formation has a feasible plan "
        f"({stats['refused_separation']} refused for separation, "
        f"{stats['refused_follower']} by a follower's own limits)"))  # fmt: skip


def _report(args, stats: dict[str, Any], text: Any, none_feasible: Any) -> int:
    """A campaign's statistics: the JSON object or `text(stats)` on stdout; exit 3 with
    `none_feasible()` on stderr when no drawn sample had a feasible plan."""
    import json

    if args.json:
        print(json.dumps(stats))
    else:
        print(text(stats))
        if args.out:
            print(f"wrote {len(stats['files'])} files to {args.out}", file=sys.stderr)
    if stats["feasible"] == 0:
        print(f"companion montecarlo: {none_feasible()}", file=sys.stderr)
        return EXIT_INFEASIBLE
    return EXIT_OK


def run(args) -> int:
    from companion.offline.montecarlo.campaign import run_campaign, statistics
    from companion.offline.montecarlo.settings import load_campaign

    cfg, campaign = load_campaign(args.config)
    n = args.n if args.n is not None else campaign.samples
    seed = args.seed if args.seed is not None else campaign.seed
    model = args.model or campaign.model
    workers = args.workers if args.workers is not None else campaign.workers
    scheduler = args.scheduler or campaign.scheduler
    if cfg.followers:
        return _run_formation(args, cfg, campaign, n, seed, model, workers, scheduler)
    sink = None
    if args.out:
        from companion.offline.montecarlo.store import TableSink

        # The per-sample table streams to samples.parquet (and .csv) chunk by chunk.
        sink = TableSink(args.out, n)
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
        try:
            result = run_campaign(
                cfg,
                campaign,
                n,
                seed,
                model,
                workers,
                progress=bar.update,
                scheduler=scheduler,
                sink=sink,
            )
        except OSError as exc:  # dask's connect timeout is an OSError too
            if not scheduler:
                raise
            why = (str(exc).splitlines() or [type(exc).__name__])[0]
            print(
                f"companion montecarlo: dask scheduler {scheduler} unreachable: {why}",
                file=sys.stderr,
            )
            return EXIT_ERROR
    if result.note:
        print(
            f"companion montecarlo: {result.note} is not vectorised: "
            "every sample flown by the scalar path",
            file=sys.stderr,
        )
    elif result.sample_note and result.scalar_samples:
        print(
            f"companion montecarlo: {result.sample_note} is not vectorised: "
            f"{result.scalar_samples} of {result.n} samples flown by the scalar path "
            "(the engagement core, with its manoeuvre re-plan)",
            file=sys.stderr,
        )
    stats = statistics(result, config_path=str(args.config))
    if args.out:
        stats["files"] = _write_out(args.out, result, stats, sink)
    return _report(args, stats, _text, lambda: (
        f"no drawn engagement has a feasible plan (infeasible by: {stats['infeasible_by']})"))
