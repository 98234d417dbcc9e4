"""The commands of companion/README.md (the interface reference): argument parsing and output.

Exit status: 0 success; 2 bad usage or invalid configuration; 3 a well-formed request that
cannot be met (the achievable set is printed); 1 anything else.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.config import Config, ConfigError, load

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_INFEASIBLE = 0, 1, 2, 3


class UsageError(Exception):
    """A bad command line: one line for stderr (exit 2), naming the option, value, allowed."""


class _Parser(argparse.ArgumentParser):
    """argparse with the project's usage errors: one line on stderr (no usage block), so
    that "one line naming the option, the value and what is allowed" holds for every option
    (subparsers are made of this class too: add_subparsers uses type(self))."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(f"{self.prog}: {message} (see {self.prog} --help)")


def _num(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def _engagement_time_arg(text: str) -> float | str:
    if text == "min":
        return "min"
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number of seconds or "min"') from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be > 0 s")
    return v


def _rate_arg(text: str) -> float:
    """--rate: the bounds of mavlink.rate_hz (a tick must be longer than nothing, and the
    kinematic model steps at most at 100 Hz = 1 / PHYSICS_DT)."""
    from companion.config import KEYS

    key = next(k for k in KEYS if k.path == "mavlink.rate_hz")
    allowed = f"allowed {key.allowed} {key.unit} (as {key.path})"
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number; {allowed}") from None
    if not math.isfinite(v) or v < key.lo or v > key.hi:
        raise argparse.ArgumentTypeError(f"{text!r}: {allowed}")
    return v


def check_output_dirs(args: argparse.Namespace) -> None:
    """--out and --plot name directories (created when missing): refuse, before any work, a
    path that is an existing file or lies under one (mkdir would raise FileExistsError or
    NotADirectoryError). Shared by plan, simulate, demo, replay and montecarlo."""
    for attr in ("plot", "out"):
        value = getattr(args, attr, None)
        if not value:
            continue
        path = Path(value)
        for p in (path, *path.parents):
            if p.exists():
                if not p.is_dir():
                    what = "is an existing file" if p == path else f"lies under the file {p}"
                    raise UsageError(
                        f"companion {args.command}: --{attr} {value}: {what}; --{attr} names a "
                        "directory (created if missing)"
                    )
                break


def _time_list(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: comma-separated seconds expected") from None
    if not values or any(not math.isfinite(v) or v <= 0 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: positive seconds expected")
    return values


def plan_json(plan) -> dict[str, Any]:
    """The `plan` JSON object: the keys of companion/README.md, then extras."""

    def limits(lims):
        return [
            {
                "x": o.obstacle.x,
                "y": o.obstacle.y,
                "radius": o.obstacle.radius,
                "k_l": _num(o.k_l),
                "k_u": _num(o.k_u),
                "hindrance": o.hindrance,
                "reason": o.reason,
            }
            for o in lims
        ]

    return {
        "y_final": plan.y_final,
        "k": _num(plan.k),
        "k_min": plan.k_min,
        "k_min_heading": plan.k_min_heading,
        "k_min_curvature": plan.k_min_curvature,
        "engagement_time": _num(plan.engagement_time),
        "engagement_time_min": _num(plan.engagement_time_min),
        "feasible_k": plan.feasible_k.to_json(),
        "feasible_engagement_time": plan.feasible_engagement_time.to_json(),
        "kv_min": _num(plan.kv_min),
        "initial_heading_deg": _num(plan.initial_heading_deg),
        "max_curvature": _num(plan.max_curvature),
        "leader_x0_min": _num(plan.leader_x0_min),
        "leader_x0_max": _num(plan.leader_x0_max),
        "warnings": list(plan.warnings),
        "feasible": plan.feasible,
        "refusal": plan.refusal,
        "refusal_code": plan.refusal_code.value if plan.refusal_code is not None else None,
        "initial_heading_frame_deg": _num(plan.initial_heading_frame_deg),
        "x_star": _num(plan.x_star),
        "max_curvature_limit": 1.0 / plan.scenario.follower.min_turn_radius,
        "obstacle_test": plan.scenario.guidance.obstacle_test,
        "obstacles": limits(plan.obstacle_limits),
        "obstacles_square": limits(plan.obstacle_limits_square),
        "obstacles_exact": limits(plan.obstacle_limits_exact),
        "feasible_engagement_time_square": plan.feasible_engagement_time_square.to_json(),
        "feasible_engagement_time_exact": plan.feasible_engagement_time_exact.to_json(),
        "k_bounds": [
            {"name": b.name, "lo": _num(b.lo), "hi": _num(b.hi), "why": b.why}
            for b in plan.k_bounds
        ],
        "speed_min": _num(plan.speed.min_speed) if plan.speed else None,
        "speed_max": _num(plan.speed.max_speed) if plan.speed else None,
        "degenerate": plan.degenerate,
    }


def _plan_text(plan) -> str:
    def f(v, unit="", fmt=".3f"):
        return "-" if v is None or not math.isfinite(v) else f"{v:{fmt}}{unit}"

    lines = [
        f"y_final            {plan.y_final:.3f} m",
        f"k_min              {f(plan.k_min, ' m')}  (heading {f(plan.k_min_heading, ' m', '.4f')}, "
        f"curvature {f(plan.k_min_curvature, ' m')})",
        f"t_f,min            {f(plan.engagement_time_min, ' s')}",
        f"achievable t_f     {plan.feasible_engagement_time.describe(' s')}",
        f"feasible k         {plan.feasible_k.describe(' m')}",
    ]
    for lim in plan.obstacle_limits:
        o = lim.obstacle
        lines.append(
            f"  obstacle ({o.x:g}, {o.y:g}) r={o.radius:g}: k_l {f(lim.k_l, ' m')}, "
            f"k_u {f(lim.k_u, ' m')}  ({lim.reason})"
        )
    if plan.scenario.obstacles:
        lines.append(f"  exact test allows {plan.feasible_engagement_time_exact.describe(' s')}")
    lines += [
        f"engagement time    {f(plan.engagement_time, ' s')}",
        f"k                  {f(plan.k, ' m')}",
        f"initial heading    {f(plan.initial_heading_deg, ' deg', '.2f')} geographic "
        f"(psi_0 = {f(plan.initial_heading_frame_deg, ' deg', '.2f')})",
        f"max curvature      {f(plan.max_curvature, ' 1/m', '.5f')}  "
        f"(limit {1.0 / plan.scenario.follower.min_turn_radius:.5f})",
        f"kv_min             {f(plan.kv_min, ' m', '.4f')}",
        f"leader x0 range    [{f(plan.leader_x0_min, ' m')}, {f(plan.leader_x0_max, ' m')}]",
    ]
    if plan.speed:
        lines.append(
            f"follower speed     {plan.speed.min_speed:.2f} .. {plan.speed.max_speed:.2f} m/s"
        )
    for w in plan.warnings:
        lines.append(f"warning: {w}")
    if not plan.feasible:
        lines.append(f"REFUSED: {plan.refusal}")
    return "\n".join(lines)


def _load_plan(args) -> tuple[Config, Any]:
    from companion.guidance.plan import make_plan, with_engagement_time

    cfg = load(args.config)
    scenario = with_engagement_time(cfg.scenario, getattr(args, "engagement_time", None))
    if getattr(args, "engagement_time", None) is not None and scenario.guidance.k is not None:
        scenario = replace(scenario, guidance=replace(scenario.guidance, k=None))
    return cfg, make_plan(scenario)


def cmd_plan(args) -> int:
    if (formation := _formation(args)) is not None:  # [[followers]]: guidance.md section 11
        return formation.plan(args)
    _, plan = _load_plan(args)
    if args.json:
        print(json.dumps(plan_json(plan)))
    else:
        print(_plan_text(plan))
    if args.plot:
        from companion.figures.report import write_feasibility_figures, write_limiting_paths_figure
        from companion.offline.analysis import default_feasibility_grid, feasibility_curves

        out = Path(args.plot)
        files: list[Path] = []
        if plan.k is not None:
            r_grid, v_grid = default_feasibility_grid()
            files += write_feasibility_figures(
                out, feasibility_curves(plan.scenario, plan.k, r_grid, v_grid)
            )
        if plan.scenario.obstacles:
            files.append(write_limiting_paths_figure(out, plan, "plan"))
        print(f"wrote {len(files)} figures to {out}", file=sys.stderr)
    if not plan.feasible:
        print(f"companion plan: {plan.refusal}", file=sys.stderr)
        return EXIT_INFEASIBLE
    return EXIT_OK


def _formation(args):
    """formation_cli when the config has [[followers]], else None (the one-follower path)."""
    from companion.offline import formation_cli

    return formation_cli if formation_cli.is_formation(args.config) else None


def result_line(summary: dict[str, Any]) -> str:
    def f(v, fmt=".3f"):
        return "-" if v is None else f"{v:{fmt}}"

    if summary["reached"]:
        head = f"reached formation at t = {f(summary['engagement_time_actual'])} s"
    else:
        head = f"did NOT reach formation (terminal distance {f(summary['terminal_distance'])} m)"
    planned = summary.get("engagement_time")
    tail = ""
    if planned is not None:
        tail = (
            f" (planned {f(planned)} s, e_t = {f(summary['engagement_time_error_pct'], '+.3f')} %,"
            f" {f(summary['engagement_time_error_s'], '+.4f')} s)"
        )
    return (
        f"[{summary['model']}/{summary.get('guidance', 'track')}] {head}{tail}; "
        f"k = {f(summary['k'])} m, max turn rate {f(summary['max_turn_rate_deg_s'], '.2f')} deg/s, "
        f"speed {f(summary['min_speed'], '.2f')}..{f(summary['max_speed'], '.2f')} m/s"
    )


def simulate_refused(args, refusal: str, feasible: Any, why: str = "", *,
                     first: dict[str, Any] | None = None,
                     last: dict[str, Any] | None = None) -> int:  # fmt: skip
    """`companion simulate` refused before flying: the refusal on stderr and, with --json,
    the one object that says so (`first`'s keys before the refusal, `last`'s after the
    feasible set); exit 3."""
    print(f"companion simulate: {why}{refusal}", file=sys.stderr)
    if args.json:
        print(json.dumps({"model": args.model, "reached": False, **(first or {}),
                          "refusal": refusal, "feasible_engagement_time": feasible.to_json(),
                          **(last or {})}))  # fmt: skip
    return EXIT_INFEASIBLE


def cmd_simulate(args) -> int:
    if (formation := _formation(args)) is not None:  # [[followers]]: guidance.md section 11
        return formation.simulate(args)
    from companion.offline.simulate import simulate

    if args.compare_times and args.guidance == "lee":
        raise UsageError(
            "companion simulate: --compare-times flies the proposed method at those times; "
            "--guidance lee already flies its own comparison: use one of them"
        )
    cfg, plan = _load_plan(args)
    if not plan.feasible:
        return simulate_refused(args, plan.refusal, plan.feasible_engagement_time)
    rate = args.rate if args.rate is not None else cfg.mavlink.rate_hz
    compare_plans = []
    if args.compare_times:
        from companion.guidance.plan import make_plan

        # All of them planned before anything is flown: a refusal costs no simulation.
        for t_f in args.compare_times:
            p_t = make_plan(
                replace(
                    plan.scenario,
                    engagement_time=t_f,
                    guidance=replace(plan.scenario.guidance, k=None),
                )
            )
            if not p_t.feasible:
                return simulate_refused(args, p_t.refusal, p_t.feasible_engagement_time,
                                        f"--compare-times {t_f:g}: ",
                                        first={"engagement_time": t_f})  # fmt: skip
            compare_plans.append((t_f, p_t))
    result = simulate(plan, model=args.model, guidance=args.guidance, rate_hz=rate)
    summary = result.summary()
    comparison = None
    runs = []
    if compare_plans:
        for t_f, p_t in compare_plans:
            runs.append(
                (
                    f"t_f = {t_f:g} s",
                    p_t,
                    simulate(p_t, model=args.model, guidance="track", rate_hz=rate),
                )
            )
        comparison = [dict(r.summary(), label=label) for label, _, r in runs]
        summary["comparison"] = comparison
    if args.guidance == "lee":
        from companion.offline.analysis import lee_comparison

        runs = lee_comparison(plan, model=args.model)
        comparison = [dict(r.summary(), label=label) for label, _, r in runs]
        summary["comparison"] = comparison
    summary["plan"] = plan_json(plan)
    if args.plot:
        _simulate_plots(Path(args.plot), plan, result, args, rate, runs)
    if args.json:
        print(json.dumps(summary))
    else:
        print(result_line(summary))
        for row in comparison or []:
            clearance = row["min_obstacle_clearance"]
            extra = "" if clearance is None else f", obstacle clearance {clearance:.2f} m"
            print(f"  {row['label']:<28} {result_line(row)}{extra}")
        for w in plan.warnings:
            print(f"warning: {w}", file=sys.stderr)
    return EXIT_OK


def _simulate_plots(out: Path, plan, result, args, rate: float, runs: list) -> None:
    """Every figure of `simulate --plot`, each written once and all of them counted; `runs`
    are the comparison runs already flown (Lee et al.'s or --compare-times)."""
    from companion.figures import report

    files = report.write_flight_figures(out, plan, result, args.model)
    if plan.scenario.obstacles:
        files.append(report.write_limiting_paths_figure(out, plan, args.model))
    if runs:
        name = "lee_comparison" if args.guidance == "lee" else "engagement_times"
        files += report.write_comparison_figure(out, plan, runs, name)
    if args.guidance != "lee" and args.model == "kinematic" and not args.no_sweep:
        import numpy as np
        from tqdm import tqdm

        from companion.offline.analysis import sweep_k

        k0 = plan.k
        ks = np.linspace(max(plan.k_min, 0.5 * k0), 1.6 * k0, 17)
        from companion.core.outputs import progress_enabled

        with tqdm(
            total=len(ks),
            desc="e_t sweep over k",
            unit="run",
            file=sys.stderr,
            disable=not progress_enabled(sys.stderr, quiet=args.json),
        ) as bar:
            rows = sweep_k(plan.scenario, ks, rate_hz=rate, progress=bar.update)
        files.append(
            report.write_sweep_figure(out, [r[0] for r in rows], [r[2] for r in rows], "et_vs_k")
        )
    print(f"wrote {len(files)} figures to {out}", file=sys.stderr)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    p = _Parser(
        prog="companion",
        description="Time-constrained formation flight by track guidance (MAVLink companion).",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sp = sub.add_parser("plan", help="Algorithm 1 and the feasibility analysis (no simulation)")
    sp.add_argument("config", help="TOML config")
    sp.add_argument(
        "--engagement-time",
        type=_engagement_time_arg,
        metavar="S",
        help='desired t_f in s, or "min" (overrides the config)',
    )
    sp.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    sp.add_argument("--plot", metavar="DIR", help="write feasibility figures (paper Figs 7, 8)")
    sp.set_defaults(func=cmd_plan)

    ss = sub.add_parser("simulate", help="offline closed-loop simulation (no network)")
    ss.add_argument("config", help="TOML config")
    ss.add_argument("--model", choices=("ideal", "kinematic"), default="ideal")
    ss.add_argument(
        "--guidance",
        choices=("track", "lee"),
        default="track",
        help="track: the proposed method; lee: Lee et al.'s, beside the proposed",
    )
    ss.add_argument("--engagement-time", type=_engagement_time_arg, metavar="S")
    ss.add_argument(
        "--rate",
        type=_rate_arg,
        metavar="HZ",
        help="guidance rate of the kinematic model, 1..100 Hz (default mavlink.rate_hz)",
    )
    ss.add_argument("--json", action="store_true")
    ss.add_argument("--plot", metavar="DIR", help="write the paper's figures as PNG")
    ss.add_argument("--no-sweep", action="store_true", help="skip the e_t-vs-k sweep when plotting")
    ss.add_argument(
        "--compare-times",
        type=_time_list,
        metavar="T1,T2,...",
        help="also fly these engagement times and overlay them (the paper's Case 1 figures)",
    )

    ss.set_defaults(func=cmd_simulate)

    sr = sub.add_parser("run", help="the live service beside an autopilot (or the stub)")
    sr.add_argument("config", help="TOML config with a [mavlink] section")
    sr.add_argument("--engagement-time", type=_engagement_time_arg, metavar="S")
    sr.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    sr.set_defaults(func=_lazy("companion.service.commands", "cmd_run"))

    sd = sub.add_parser("demo", help="stub vehicles + the service on loopback (paper Case 2)")
    sd.add_argument("config", nargs="?", help="companion config (default: configs/demo/case2.toml)")
    sd.add_argument("--speedup", type=float, default=20.0, help="simulation speed-up (default 20)")
    sd.add_argument("--json", action="store_true")
    sd.add_argument("--out", metavar="DIR", default="demo-out", help="tlog, events, plots")
    sd.set_defaults(func=_lazy("companion.service.commands", "cmd_demo"))

    chosen = next((a for a in (argv or []) if not a.startswith("-")), None)
    sp_r = sub.add_parser("replay", help="post-flight analysis and open-loop re-run of a tlog")
    sm = sub.add_parser("montecarlo", help="Monte Carlo campaign over random engagements")
    # Their modules load only when chosen: `companion plan` must not pay for them.
    for name, parser in (("replay", sp_r), ("montecarlo", sm)):
        if chosen == name:
            _lazy_arguments(f"companion.offline.{name}", parser)
    return p


def _lazy(module: str, name: str):
    """A command implemented in another module, imported only when it runs (start-up time:
    `companion plan` must not pay for asyncio, pymavlink or matplotlib)."""

    def run(args):
        import importlib

        return getattr(importlib.import_module(module), name)(args)

    return run


def _lazy_arguments(module: str, parser: argparse.ArgumentParser) -> None:
    """Commands whose module defines `add_arguments(parser)` and `run(args) -> int`."""
    import importlib

    mod = importlib.import_module(module)
    mod.add_arguments(parser)
    parser.set_defaults(func=mod.run)


def _fail(text: str, code: int, as_json: bool) -> int:
    """One line on stderr; with --json also the one JSON object stdout promises."""
    print(text, file=sys.stderr)
    if as_json:
        print(json.dumps({"error": text, "exit_code": code}))
    return code


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Before parsing succeeds there is no args.json: the flag as typed decides.
    as_json = "--json" in argv
    try:
        parser = build_parser(argv)
        args = parser.parse_args(argv)
        check_output_dirs(args)
    except UsageError as exc:
        return _fail(str(exc), EXIT_USAGE, as_json)
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        return _fail(str(exc), EXIT_USAGE, as_json)
    except ConfigError as exc:
        return _fail(f"companion {args.command}: {exc}", EXIT_USAGE, as_json)
    except KeyboardInterrupt:
        return EXIT_OK
    except BrokenPipeError:
        return EXIT_OK
    except Exception as exc:
        # A bug: the traceback stays on stderr (exit 1); --json still gets its one object.
        if as_json:
            print(json.dumps({"error": f"{type(exc).__name__}: {exc}", "exit_code": EXIT_ERROR}))
        raise


if __name__ == "__main__":
    sys.exit(main())
