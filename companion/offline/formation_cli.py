"""`companion plan` and `companion simulate` for formation configs (guidance.md section 11).

cli.py dispatches here when a config has `[[followers]]`; one-follower configs never reach this
module. The I/O (argument values, printing, figures) is at the edges: `formation_tracks` and
`simulate_formation` are pure functions of a FormationPlan, usable from tests and the service.

JSON (interfaces.md, "Several followers"): the one-follower keys for the first follower, then
`followers` (one object per follower: its own keys and its `sysid`) and `formation`
(`feasible_engagement_time`, `separation_feasible`, `min_separation` {distance, pair, time},
`arrival_spread_s`, ...).
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import Config, ConfigError, load
from companion.guidance.formation import (
    LEADER,
    FollowerSpec,
    FormationPlan,
    ideal_positions,
    plan_formation,
    planned_k,
)
from companion.guidance.separation import SeparationReport, Track, separation

EXIT_OK, EXIT_INFEASIBLE = 0, 3


def is_formation(path: str) -> bool:
    """Whether the config at `path` describes several followers (has `[[followers]]`)."""
    return bool(load(path).followers)


def _num(v) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


# ------------------------------------------------------------------------ from a config


def specs_of(cfg: Config) -> list[FollowerSpec]:
    """The followers' guidance specs; offline, every follower but the first needs its start."""
    specs = []
    for i, fc in enumerate(cfg.followers):
        for key in ("x0", "y0"):
            if i > 0 and getattr(fc, key) is None:
                raise ConfigError(
                    f"followers[{i}].{key}",
                    None,
                    "required by plan and simulate: the follower's start in the [scenario] frame",
                )
        specs.append(fc.spec())
    return specs


def check_slots(cfg: Config, specs: list[FollowerSpec]) -> None:
    """The static check of section 11: slots (and the leader) at least min_separation apart.

    A configuration error (exit 2), named by the second slot's key, before any planning.
    """
    d_min = cfg.formation.min_separation
    for i, a in enumerate(specs):
        if math.hypot(a.forward_clearance, a.lateral_clearance) < d_min:
            raise ConfigError(
                f"followers[{i}].lateral_clearance",
                a.lateral_clearance,
                f"slot ({a.forward_clearance:g}, {a.lateral_clearance:g}) is closer than "
                f"formation.min_separation = {d_min:g} m to the leader",
            )
        for j in range(i):
            b = specs[j]
            d = math.hypot(
                a.forward_clearance - b.forward_clearance, a.lateral_clearance - b.lateral_clearance
            )
            if d < d_min:
                raise ConfigError(
                    f"followers[{i}].lateral_clearance",
                    a.lateral_clearance,
                    f"slot ({a.forward_clearance:g}, {a.lateral_clearance:g}) is {d:.2f} m from "
                    f"followers[{j}]'s ({b.forward_clearance:g}, {b.lateral_clearance:g}): "
                    f"at least formation.min_separation = {d_min:g} m",
                )


def formation_of(args) -> tuple[Config, FormationPlan]:
    cfg = load(args.config)
    specs = specs_of(cfg)
    check_slots(cfg, specs)
    settings = cfg.formation
    t_f = getattr(args, "engagement_time", None)
    if t_f is not None:
        settings = replace(settings, engagement_time=t_f)
    return cfg, plan_formation(cfg.scenario, specs, settings)


# ------------------------------------------------------------------------- pure outputs


@dataclass(frozen=True)
class FollowerTrack:
    """A follower's track in the formation frame with its slot and closing distance."""

    name: str
    sysid: int
    x: np.ndarray
    y: np.ndarray
    closing_distance: np.ndarray
    slot_y: float  # the follower's track line, y = y_l0 - l_c
    slot_at_arrival: tuple[float, float]
    start: tuple[float, float]
    arrival: float | None
    # The slot's own path when it rotates with a turning leader (x, y at every sample):
    # drawn instead of the fixed track line.
    slot_path: tuple[np.ndarray, np.ndarray] | None = None


@dataclass(frozen=True)
class FormationTracks:
    """Every vehicle at common times, and the separation measured over them."""

    label: str  # "planned (ideal)", "ideal", "kinematic"
    t: np.ndarray
    leader_x: np.ndarray
    leader_y: np.ndarray
    followers: tuple[FollowerTrack, ...]
    separation: SeparationReport
    engagement_time: float  # the planned t_f these tracks fly

    def tracks(self) -> list[Track]:
        return [Track(LEADER, self.leader_x, self.leader_y)] + [
            Track(f.name, f.x, f.y) for f in self.followers
        ]


def _slot_xy(fp, leader, t):
    s = fp.spec
    return leader.x(t) - s.forward_clearance, leader.y0 - s.lateral_clearance


def formation_tracks(fplan: FormationPlan, dt: float = 0.05) -> FormationTracks:
    """The planned ideal trajectories (what S was computed from) at the chosen t_f, or for a
    plan refused on separation, at the t_f it was refused for (to show the conflict)."""
    t_f = fplan.checked_engagement_time
    if t_f is None:
        raise ValueError("formation_tracks needs a plan whose separation was checked")
    leader = fplan.leader
    t = np.linspace(
        0.0, t_f + fplan.settings.hold, int(math.ceil((t_f + fplan.settings.hold) / dt)) + 1
    )
    rows = []
    for fp in fplan.followers:
        x, y = ideal_positions(fp.plan, fp.spec, planned_k(fp.plan, t_f), t)
        sx, sy = _slot_xy(fp, leader, t)
        rows.append(
            FollowerTrack(
                fp.spec.name,
                fp.spec.sysid,
                x,
                y,
                np.hypot(sx - x, sy - y),
                float(sy),
                (float(leader.x(t_f) - fp.spec.forward_clearance), float(sy)),
                (fp.spec.x0, fp.spec.y0),
                t_f,
            )
        )
    label = "planned (ideal)" if fplan.feasible else "planned (ideal), REFUSED"
    out = FormationTracks(label, t, leader.x(t), np.full_like(t, leader.y0), tuple(rows), None, t_f)
    return replace(out, separation=separation(t, out.tracks(), fplan.settings.min_separation))


@dataclass(frozen=True)
class FormationSimulation:
    model: str
    results: tuple  # SimulationResult per follower, in the plan's order
    tracks: FormationTracks

    @property
    def arrival_spread_s(self) -> float | None:
        times = [r.engagement_time_actual for r in self.results]
        if any(t is None for t in times):
            return None
        return float(max(times) - min(times))


def simulate_formation(
    fplan: FormationPlan, model: str = "ideal", rate_hz: float = 20.0
) -> FormationSimulation:
    """Each follower's own single-follower simulation (simulate.simulate, unchanged), then the
    separation of every pair measured on the resulting tracks at common times.

    Tracks come out in each follower's frame E_i; adding its start puts them in the formation
    frame. Common times are the samples of the shortest run (every run starts at t = 0 with
    the same step), other runs interpolated onto them.
    """
    from companion.offline.simulate import simulate

    leader = fplan.leader
    results = tuple(simulate(fp.plan, model=model, rate_hz=rate_hz) for fp in fplan.followers)
    shortest = min(results, key=lambda r: r.trace.t[-1])
    t = shortest.trace.t
    rows = []
    for fp, r in zip(fplan.followers, results, strict=True):
        tr = r.trace
        x = np.interp(t, tr.t, tr.x) + fp.spec.x0
        y = np.interp(t, tr.t, tr.y) + fp.spec.y0
        sx, sy = _slot_xy(fp, leader, t)
        t_f = fp.plan.engagement_time
        rows.append(
            FollowerTrack(
                fp.spec.name,
                fp.spec.sysid,
                x,
                y,
                np.interp(t, tr.t, tr.closing_distance),
                float(sy),
                (float(leader.x(t_f) - fp.spec.forward_clearance), float(sy)),
                (fp.spec.x0, fp.spec.y0),
                r.engagement_time_actual,
            )
        )
    tracks = FormationTracks(
        model, t, leader.x(t), np.full_like(t, leader.y0), tuple(rows), None, fplan.engagement_time
    )
    tracks = replace(
        tracks, separation=separation(t, tracks.tracks(), fplan.settings.min_separation)
    )
    return FormationSimulation(model, results, tracks)


def _sep_json(rep: SeparationReport | None) -> dict | None:
    return None if rep is None else rep.to_json()


def formation_json(fplan: FormationPlan, sim: FormationSimulation | None = None) -> dict:
    """The `formation` object of interfaces.md ("Several followers")."""
    st = fplan.settings
    planned = _sep_json(fplan.planned_separation)
    measured = _sep_json(sim.tracks.separation) if sim is not None else None
    headline = measured or planned or {}
    return {
        "feasible": fplan.feasible,
        "refusal": fplan.refusal,
        "binding": list(fplan.binding),
        "engagement_time": _num(fplan.engagement_time),
        "feasible_engagement_time": fplan.common_set.to_json(),
        "separation_feasible": fplan.separation_feasible.to_json(),
        "separation_window": list(fplan.separation_window) if fplan.separation_window else None,
        "achievable_engagement_time": fplan.achievable.to_json(),
        "min_separation": {
            "distance": headline.get("distance"),
            "pair": headline.get("pair"),
            "time": headline.get("time"),
            "place": headline.get("place"),
            "limit": st.min_separation,
            "source": "measured" if measured else ("planned" if planned else None),
            "planned": planned,
            "measured": measured,
        },
        "separation_abort": st.abort_distance,
        "slot_separation": _sep_json(fplan.slot_separation),
        "arrival_spread_s": _num(
            sim.arrival_spread_s if sim is not None else fplan.arrival_spread_s
        ),
        "assign": st.assign,
        "assignment": [
            {
                "sysid": fp.spec.sysid,
                "slot": fp.slot_index,
                "forward_clearance": fp.spec.forward_clearance,
                "lateral_clearance": fp.spec.lateral_clearance,
            }
            for fp in fplan.followers
        ],
        "assignments_tried": fplan.assignments_tried,
        "on_follower_loss": st.on_follower_loss,
        "warnings": list(fplan.warnings),
    }


def _follower_extra(fp) -> dict[str, Any]:
    return {
        "sysid": fp.spec.sysid,
        "name": fp.spec.name,
        "x0": fp.spec.x0,
        "y0": fp.spec.y0,
        "forward_clearance": fp.spec.forward_clearance,
        "lateral_clearance": fp.spec.lateral_clearance,
        "slot": fp.slot_index,
    }


def plan_output(fplan: FormationPlan) -> dict[str, Any]:
    from companion.cli import plan_json

    followers = [dict(plan_json(fp.plan), **_follower_extra(fp)) for fp in fplan.followers]
    out = dict(followers[0])
    # The top-level verdict is the formation's: the first follower alone may be feasible.
    out.update(
        feasible=fplan.feasible,
        refusal=fplan.refusal,
        engagement_time=_num(fplan.engagement_time),
    )
    out["followers"] = followers
    out["formation"] = formation_json(fplan)
    return out


# -------------------------------------------------------------------------------- text


def _fmt(v, unit="", fmt=".3f") -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:{fmt}}{unit}"


def plan_text(fplan: FormationPlan) -> str:
    st = fplan.settings
    lines = []
    for fp in fplan.followers:
        p = fp.plan
        lines.append(
            f"{fp.spec.name:<12} slot ({fp.spec.forward_clearance:g}, "
            f"{fp.spec.lateral_clearance:g}) from ({fp.spec.x0:g}, {fp.spec.y0:g}): "
            f"achievable {p.feasible_engagement_time.describe(' s')}; k {_fmt(p.k, ' m')}, "
            f"heading {_fmt(p.initial_heading_deg, ' deg', '.2f')}"
        )
    lines += [
        f"common set T       {fplan.common_set.describe(' s')}",
        f"separation S       {fplan.separation_feasible.describe(' s')}"
        + (
            f"  (checked over [{fplan.separation_window[0]:.3f}, "
            f"{fplan.separation_window[1]:.3f}] s)"
            if fplan.separation_window
            else ""
        ),
        f"engagement time    {_fmt(fplan.engagement_time, ' s')}",
    ]
    if fplan.planned_separation is not None and fplan.planned_separation.closest is not None:
        lines.append(
            f"min separation     {fplan.planned_separation.closest.describe()} "
            f"(limit {st.min_separation:g} m)"
        )
    if st.assign == "auto":
        lines.append(
            "assignment         "
            + ", ".join(f"{fp.spec.name} -> slot {fp.slot_index}" for fp in fplan.followers)
            + f" ({fplan.assignments_tried} tried)"
        )
    for w in fplan.warnings:
        lines.append(f"warning: {w}")
    if not fplan.feasible:
        lines.append(f"REFUSED: {fplan.refusal}")
    return "\n".join(lines)


def _result_lines(sim: FormationSimulation, fplan: FormationPlan) -> list[str]:
    from companion.cli import result_line

    lines = [
        f"{fp.spec.name}: {result_line(r.summary())}"
        for fp, r in zip(fplan.followers, sim.results, strict=True)
    ]
    rep = sim.tracks.separation
    c = rep.closest
    spread = sim.arrival_spread_s
    lines.append(
        f"formation: arrival spread {_fmt(spread, ' s', '.4f')}, minimum separation "
        + (f"{c.distance:.2f} m ({c.a} / {c.b} at t = {c.time:.2f} s)" if c else "-")
        + f", limit {fplan.settings.min_separation:g} m"
        + ("" if rep.ok else " -- BELOW the limit")
    )
    return lines


# ---------------------------------------------------------------------------- commands


def plan(args) -> int:
    """`companion plan` on a formation config."""
    _, fplan = formation_of(args)
    if args.json:
        print(json.dumps(plan_output(fplan)))
    else:
        print(plan_text(fplan))
    if getattr(args, "plot", None) and fplan.checked_engagement_time is not None:
        from companion.figures.formation import write_formation_figures

        files = write_formation_figures(Path(args.plot), fplan, formation_tracks(fplan))
        print(f"wrote {len(files)} figures to {args.plot}", file=sys.stderr)
    if not fplan.feasible:
        print(f"companion plan: {fplan.refusal}", file=sys.stderr)
        return EXIT_INFEASIBLE
    return EXIT_OK


def simulate(args) -> int:
    """`companion simulate` on a formation config (ideal or kinematic)."""
    if getattr(args, "guidance", "track") != "track":
        raise ConfigError("--guidance", args.guidance, '"track" (formations fly track guidance)')
    if getattr(args, "compare_times", None):
        raise ConfigError("--compare-times", args.compare_times, "not with [[followers]]")
    cfg, fplan = formation_of(args)
    turns = cfg.scenario.leader_turns
    if turns and args.model != "kinematic":
        raise ConfigError(
            "leader.turns", [[t.time, t.course_change_deg] for t in turns],
            "flown with --model kinematic only (the formation through the live coordinator)",
        )
    if not fplan.feasible:
        from companion.cli import simulate_refused

        return simulate_refused(args, fplan.refusal, fplan.common_set,
                                last={"formation": formation_json(fplan)})  # fmt: skip
    rate = args.rate if getattr(args, "rate", None) is not None else cfg.mavlink.rate_hz
    if turns:
        return _simulate_turning(args, cfg, fplan, rate)
    sim = simulate_formation(fplan, model=args.model, rate_hz=rate)
    out = simulate_output(fplan, sim)
    if getattr(args, "plot", None):
        from companion.figures.formation import write_formation_figures

        files = write_formation_figures(Path(args.plot), fplan, sim.tracks)
        print(f"wrote {len(files)} figures to {args.plot}", file=sys.stderr)
    return _print_result(args, out, _result_lines(sim, fplan), fplan)


def simulate_output(fplan: FormationPlan, sim: FormationSimulation) -> dict[str, Any]:
    from companion.cli import plan_json

    followers = [
        dict(r.summary(), **_follower_extra(fp))
        for fp, r in zip(fplan.followers, sim.results, strict=True)
    ]
    out = dict(followers[0])
    out["plan"] = plan_json(fplan.followers[0].plan)
    out["followers"] = followers
    out["formation"] = formation_json(fplan, sim)
    return out


# ------------------------------------------------------------- a leader that turns


def flight_tracks(flight) -> FormationTracks:
    """FormationTracks of a formation flown through the Fleet (formation_flight.py): the
    closing distance is to the rotating slot, and each slot's own path is drawn."""
    rows = []
    for f in flight.followers:
        i_end = -1 if f.arrival is None else int(np.searchsorted(flight.t, f.arrival))
        rows.append(FollowerTrack(
            f.name, f.sysid, f.x, f.y, f.slot_error, float(f.slot_y[i_end]),
            (float(f.slot_x[i_end]), float(f.slot_y[i_end])), (float(f.x[0]), float(f.y[0])),
            f.arrival, (f.slot_x, f.slot_y),
        ))
    due = flight.arrival_due if flight.arrival_due is not None else math.nan
    return FormationTracks("kinematic, leader turning (live coordinator)", flight.t,
                           flight.leader_x, flight.leader_y, tuple(rows), flight.separation, due)


def flight_output(fplan: FormationPlan, flight) -> dict[str, Any]:
    """simulate's JSON for a formation flown through the Fleet: per follower the core's own
    keys (as `run`), the formation's keys with the measured separation and the re-plans."""
    from companion.cli import plan_json

    errors = flight.slot_error_after_arrival()
    followers = []
    for fp, f in zip(fplan.followers, flight.followers, strict=True):
        row = dict(f.summary, model="kinematic", **_follower_extra(fp))
        row["arrival_time"] = f.arrival
        rms_max = errors.get(f.sysid)
        row["slot_error_after_arrival"] = (
            None if rms_max is None else {"rms": rms_max[0], "max": rms_max[1]})
        followers.append(row)
    out = dict(followers[0])
    # simulate's keys (interfaces.md): the track line has no single crossing time when it
    # turns with the leader.
    out.update(model="kinematic", guidance="track", track_line_time=None)
    out["plan"] = plan_json(fplan.followers[0].plan)
    out["followers"] = followers
    form = formation_json(fplan)
    measured = flight.separation.to_json()
    form["min_separation"].update(
        {k: measured[k] for k in ("distance", "pair", "time", "place")},
        source="measured", measured=measured,
    )
    arrivals = [f.arrival for f in flight.followers]
    form["arrival_spread_s"] = (
        None if any(a is None for a in arrivals) else float(max(arrivals) - min(arrivals)))
    fleet = flight.summary["formation"]
    for key in ("replans", "replans_adjusted", "arrival_slip_s", "replan_refusal",
                "replan_min_separation", "aborted", "release_time", "arrival_due"):
        form[key] = fleet[key]
    form["requested_arrival"] = flight.requested_arrival
    form["leader_turns"] = [[t.time, t.course_change_deg]
                            for t in fplan.followers[0].plan.scenario.leader_turns]
    out["formation"] = form
    return out


def _flight_lines(fplan: FormationPlan, flight) -> list[str]:
    from companion.cli import result_line

    lines = [f"{f.name}: {result_line(dict(f.summary, model='kinematic'))}"
             for f in flight.followers]
    c = flight.separation.closest
    errors = flight.slot_error_after_arrival()
    arrivals = [f.arrival for f in flight.followers]
    spread = None if any(a is None for a in arrivals) else max(arrivals) - min(arrivals)
    fm = flight.summary["formation"]
    worst = max(errors.values(), key=lambda e: e[1]) if errors else None
    lines.append(
        f"formation: due at {_fmt(flight.arrival_due, ' s', '.2f')} (asked "
        f"{_fmt(flight.requested_arrival, ' s', '.2f')}, slip {fm['arrival_slip_s']:+.2f} s), "
        f"arrival spread {_fmt(spread, ' s', '.4f')}; {fm['replans']} re-plans, "
        f"{fm['replans_adjusted']} moved for separation or reach"
        + (f", REFUSED: {fm['replan_refusal']}" if fm["replan_refusal"] else "")
        + "; minimum separation "
        + (f"{c.distance:.2f} m ({c.a} / {c.b} at t = {c.time:.2f} s)" if c else "-")
        + f", limit {fplan.settings.min_separation:g} m"
        + ("" if flight.separation.ok else " -- BELOW the limit")
        + ("" if worst is None else
           f"; rotating-slot error after arrival RMS <= {worst[0]:.2f} m, max {worst[1]:.2f} m")
    )
    return lines


def _simulate_turning(args, cfg: Config, fplan: FormationPlan, rate: float) -> int:
    """The formation through `[leader] turns`, flown by the live coordinator (fleet.Fleet):
    the slots rotate with the leader, every manoeuvre re-plan re-checks separation."""
    from companion.offline.formation_flight import fly_formation

    settings = fplan.settings
    flight = fly_formation(cfg.scenario, [fp.spec for fp in fplan.followers],
                           replace(settings, assign="fixed"), rate_hz=rate)
    out = flight_output(fplan, flight)
    if getattr(args, "plot", None):
        from companion.figures.formation import write_formation_figures, write_slot_figure

        tracks = flight_tracks(flight)
        files = write_formation_figures(Path(args.plot), fplan, tracks)
        files.append(write_slot_figure(Path(args.plot), fplan, tracks, flight))
        print(f"wrote {len(files)} figures to {args.plot}", file=sys.stderr)
    return _print_result(args, out, _flight_lines(fplan, flight), fplan)


def _print_result(args: Any, out: dict[str, Any], lines: list[str], fplan: FormationPlan) -> int:
    """A flown formation's result: the JSON object, or the text and the plan's warnings."""
    if args.json:
        print(json.dumps(out))
    else:
        print("\n".join(lines))
        for w in fplan.warnings:
            print(f"warning: {w}", file=sys.stderr)
    return EXIT_OK
