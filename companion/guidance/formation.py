"""Several followers: one arrival time, guaranteed separation (guidance.md section 11).

The paper (Suresh and Ratnoo) ends by proposing its single-follower method as the building
block of a multi-vehicle formation on several track lines, with collision avoidance as the
extra requirement. This module is that method, pure (no I/O, no clock):

1. Each follower i gets its own engagement frame E_i: origin at its position at the common
   start t_0, X along the leader's course, so every E_i is parallel to the formation frame
   (the frame of `[scenario]`, whose origin is the first follower's start offline). Its
   Scenario is the base one shifted by its start (x0_i, y0_i) and given its own slot and
   limits; `make_plan` (sections 1-8 unchanged: [1]-[38], [52]-[54], Algorithms 1-2) then
   gives its achievable set T_i.
2. The common set T = intersection of the T_i (interval sets, [53]-[54] per follower).
3. For a candidate t_f, each follower's planned ideal trajectory is the path [1] with k_i from
   [32] (or [59]) flown with the speed profile [19] in its exact closed-loop solution [23]
   (speed.error_after, the model simulate_ideal integrates), shifted into the formation frame.
   d_ij(t_f) = min_t |p_i(t) - p_j(t)| over [0, t_f + hold], pairwise and against the leader.
   S = {t_f : d_ij(t_f) >= d_min for every pair} is scanned on a grid over T and each boundary
   is bisected. The formation's achievable set is T intersect S.
4. The slots themselves must be d_min apart (and from the leader): a static check, first.
5. `assign = "auto"`: followers are matched to slots by a linear assignment (Hungarian, scipy's
   linear_sum_assignment) on the planned path length, then separation-checked; a violation
   moves on to the next-best assignment (Murty's ranking), up to `max_assignments`.

6. At a leader manoeuvre (guidance.md section 12) the formation re-plans all followers from
   their current states for the time left to the common instant; `replan_formation` re-checks
   the re-planned ideal trajectories with the same S machinery before they are flown, and
   picks the earliest separation-feasible common instant after it when that instant fails.

A refusal names the binding follower (for T) or pair (for S) with the time, place and distance
of the closest approach. Separation is planar (altitude is outside the method, as in section 1).

For the service: build the base Scenario from the leader's state in any frame whose X axis is
the leader's course (leader_x0/leader_y0), each FollowerSpec from that follower's position at
the start decision (x0/y0 in the same frame), call `plan_formation` once for the whole
formation (refuse all if it refuses), then fly each `FormationPlan.followers[i].plan` with its
own engagement core; `separation.separation_at` is the in-flight monitor on one telemetry
instant.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from companion.guidance.intervals import IntervalSet
from companion.guidance.obstacles import Obstacle
from companion.guidance.path import lateral, slope
from companion.guidance.plan import Plan, make_plan
from companion.guidance.scenario import FollowerLimits, Scenario
from companion.guidance.separation import SeparationReport, Track, separation
from companion.guidance.speed import error_after
from companion.guidance.timing import LeaderMotion, k_for_engagement_time

LEADER = "leader"
BIG = 1e15  # "infinite" assignment cost: linear_sum_assignment needs finite entries


@dataclass(frozen=True)
class FollowerSpec:
    """One follower: its sysid, its slot (f_c, l_c) and limits, its start in the formation frame.

    (x0, y0) is where the follower is at the common start t_0, in the formation frame (X along
    the leader's course, Y to its left); the base Scenario's leader_x0/leader_y0 are in the
    same frame.
    """

    sysid: int
    forward_clearance: float
    lateral_clearance: float
    limits: FollowerLimits = field(default_factory=FollowerLimits)
    x0: float = 0.0
    y0: float = 0.0

    @property
    def name(self) -> str:
        return f"follower {self.sysid}"

    @property
    def slot(self) -> tuple[float, float]:
        return (self.forward_clearance, self.lateral_clearance)


@dataclass(frozen=True)
class FormationSettings:
    """The `[formation]` keys of a formation, plus the planner's numerical settings."""

    engagement_time: float | str = "min"  # shared t_f, s; "min": min of T intersect S
    min_separation: float = 15.0  # d_min, m
    separation_abort: float | None = None  # m; None: min_separation / 2
    assign: str = "fixed"  # "fixed" or "auto"
    on_follower_loss: str = "continue"  # or "abort_all" (the service's business)
    # m: the separated failsafe's loiter radius for a follower that does not report its
    # WP_LOITER_RAD (the service asks each one); ArduPlane's default (ArduPlane/Parameters.cpp)
    loiter_radius: float = 60.0
    # m between the separated failsafe's altitude layers: follower k (its slot's index, from 0)
    # loiters (k + 1) x this above the highest follower at the formation's first failsafe;
    # 0: no layers (fleet.altitude_layers)
    failsafe_altitude_step: float = 0.0
    hold: float = 10.0  # s after t_f over which separation is checked (station keeping)
    sample_dt: float = 0.05  # s between trajectory samples; minima refined in-step
    grid: int = 96  # candidate t_f per scan of S
    time_tolerance: float = 1e-3  # s, bisection tolerance of S's boundaries
    max_assignments: int = 24  # auto: how many ranked assignments to try
    check_separation: bool = True  # test-only override: False skips S (never from a config)

    @property
    def abort_distance(self) -> float:
        return self.min_separation / 2.0 if self.separation_abort is None else self.separation_abort


@dataclass(frozen=True)
class FollowerPlan:
    """A follower's own plan (sections 1-8) in its own frame E_i, and the slot it was given."""

    spec: FollowerSpec  # with the assigned slot
    slot_index: int  # index into the configured slots (the followers' own, in order)
    plan: Plan


@dataclass(frozen=True)
class FormationPlan:
    """The formation's plan: per-follower plans, T, S, the chosen t_f and why (not)."""

    followers: tuple[FollowerPlan, ...]
    settings: FormationSettings
    leader: LeaderMotion  # in the formation frame
    common_set: IntervalSet  # T = intersection of T_i
    separation_feasible: IntervalSet  # S, within separation_window
    separation_window: tuple[float, float] | None
    achievable: IntervalSet  # T intersect S
    engagement_time: float | None
    planned_separation: SeparationReport | None  # over the ideal trajectories at t_f
    slot_separation: SeparationReport  # the static check of the slots
    assignment: tuple[int, ...]  # slot index per follower
    assignments_tried: int
    feasible: bool
    refusal: str | None
    binding: tuple[str, ...] = ()  # the binding follower, or the pair
    warnings: tuple[str, ...] = ()
    # the t_f planned_separation was computed for (the chosen one, or the refused one)
    checked_engagement_time: float | None = None

    @property
    def arrival_spread_s(self) -> float | None:
        """Spread of the planned arrivals: zero by construction of the common t_f."""
        if self.engagement_time is None:
            return None
        times = [fp.plan.engagement_time for fp in self.followers]
        if any(t is None for t in times):
            return None
        return float(max(times) - min(times))


# ------------------------------------------------------------------------ per-follower


def follower_scenario(base: Scenario, spec: FollowerSpec, engagement_time) -> Scenario:
    """Follower i's Scenario in its own frame E_i: the base shifted by its start (section 11).

    E_i is parallel to the formation frame with its origin at (x0_i, y0_i): the leader and the
    obstacles move by -(x0_i, y0_i); the slot, limits and the shared t_f are the follower's.
    """
    return replace(
        base,
        leader_x0=base.leader_x0 - spec.x0,
        leader_y0=base.leader_y0 - spec.y0,
        forward_clearance=spec.forward_clearance,
        lateral_clearance=spec.lateral_clearance,
        engagement_time=engagement_time,
        follower=spec.limits,
        obstacles=tuple(Obstacle(o.x - spec.x0, o.y - spec.y0, o.radius) for o in base.obstacles),
    )


def _leader(base: Scenario) -> LeaderMotion:
    return LeaderMotion(base.leader_x0, base.leader_y0, base.leader_speed, base.leader_accel)


def planned_k(plan: Plan, t_f: float) -> float:
    """k for t_f by Algorithm 1 / [32] / [59], kept inside the feasible k set (as make_plan)."""
    if plan.degenerate:
        return math.inf
    s = plan.scenario
    k = k_for_engagement_time(
        t_f, plan.big_y, s.forward_clearance, plan.leader, s.guidance.position_tolerance
    )
    return plan.feasible_k.nearest(k) if not plan.feasible_k.empty else k


def ideal_positions(
    plan: Plan, spec: FollowerSpec, k: float, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The planned ideal trajectory in the formation frame at times t (guidance.md section 5).

    x from the exact solution of [23] with [19] (speed.error_after), y = y(x) from [1]: the
    same model as simulate.simulate_ideal, shifted by the follower's start.
    """
    s, g = plan.scenario, plan.scenario.guidance
    leader = plan.leader
    travel = leader.x(t) - leader.x0
    e = error_after(s.leader_x0 - s.forward_clearance, travel, g.speed_advantage, g.kv)
    x = leader.x(t) - s.forward_clearance - e
    if math.isfinite(k):
        y = lateral(x, k, plan.y_final)
    else:
        y = np.full_like(np.asarray(x, dtype=float), plan.y_final)
    return x + spec.x0, y + spec.y0


def path_length(plan: Plan, t_f: float, samples: int = 257) -> float:
    """Length of the planned path [1] from the start to the slot for t_f (assignment cost).

    x runs from 0 to x* + (along-track remainder), i.e. to the slot's x at t_f; the arc length
    is the integral of sqrt(1 + (dy/dx)^2) [3] (trapezoid on a grid dense where the path bends).
    """
    s = plan.scenario
    x_end = float(plan.leader.x(t_f) - s.forward_clearance)
    if x_end <= 0.0:
        return math.hypot(x_end, plan.y_final)
    k = planned_k(plan, t_f)
    if not math.isfinite(k):
        return x_end
    x = x_end * (np.linspace(0.0, 1.0, samples) ** 2)
    f = np.sqrt(1.0 + slope(x, k, plan.y_final) ** 2)
    return float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(x)))


# ------------------------------------------------------------------------- separation


def _tracks_at(
    plans: Sequence[Plan],
    specs: Sequence[FollowerSpec],
    leader: LeaderMotion,
    t_f: float,
    dt: float,
    hold: float,
) -> tuple[np.ndarray, list[Track]]:
    n = int(math.ceil((t_f + hold) / dt)) + 1
    t = np.linspace(0.0, t_f + hold, n)
    tracks = [Track(LEADER, leader.x(t), np.full_like(t, leader.y0))]
    for plan, spec in zip(plans, specs, strict=True):
        x, y = ideal_positions(plan, spec, planned_k(plan, t_f), t)
        tracks.append(Track(spec.name, x, y))
    return t, tracks


def planned_separation(
    plans: Sequence[Plan],
    specs: Sequence[FollowerSpec],
    leader: LeaderMotion,
    t_f: float,
    settings: FormationSettings,
) -> SeparationReport:
    """Closest approach of every pair (and each follower to the leader) for t_f (section 11)."""
    t, tracks = _tracks_at(plans, specs, leader, t_f, settings.sample_dt, settings.hold)
    return separation(t, tracks, settings.min_separation)


def _scan_points(window: IntervalSet, n: int) -> list[list[float]]:
    """n points spread over the window's intervals by length, each interval's ends included."""
    spans = [(lo, hi) for lo, hi in window.intervals]
    total = sum(hi - lo for lo, hi in spans)
    out = []
    for lo, hi in spans:
        if hi - lo <= 0.0:
            out.append([lo])
            continue
        m = max(2, int(round(n * (hi - lo) / total)) + 1) if total > 0 else 2
        out.append(list(np.linspace(lo, hi, m)))
    return out


def separation_feasible_set(
    margin, window: IntervalSet, settings: FormationSettings
) -> IntervalSet:
    """S within the window: margin(t_f) >= 0, scanned on a grid and each boundary bisected.

    Bisection keeps the feasible side, so every end of S has been checked to hold d_min (to
    the sampling of the trajectories); a violation narrower than the grid step can be missed,
    which is why the chosen t_f is always checked on its own as well.
    """
    pieces: list[tuple[float, float]] = []
    tol = settings.time_tolerance
    for pts in _scan_points(window, settings.grid):
        vals = [margin(p) for p in pts]
        start = pts[0] if vals[0] >= 0.0 else None
        for a, b, va, vb in zip(pts[:-1], pts[1:], vals[:-1], vals[1:], strict=True):
            if (va >= 0.0) == (vb >= 0.0):
                continue
            good, bad = (a, b) if va >= 0.0 else (b, a)
            while abs(bad - good) > tol:
                mid = 0.5 * (good + bad)
                if margin(mid) >= 0.0:
                    good = mid
                else:
                    bad = mid
            if va >= 0.0:
                pieces.append((start, good))
                start = None
            else:
                start = good
        if start is not None:
            pieces.append((start, pts[-1]))
    return IntervalSet.of(pieces)


# ------------------------------------------------------------------------- assignment


def _solve(cost: np.ndarray) -> tuple[tuple[int, ...], float] | None:
    from scipy.optimize import linear_sum_assignment  # lazy: ~0.3 s to import

    rows, cols = linear_sum_assignment(cost)
    total = float(cost[rows, cols].sum())
    if np.any(cost[rows, cols] >= BIG):
        return None
    order = np.argsort(rows)
    return tuple(int(c) for c in cols[order]), total


def ranked_assignments(cost: np.ndarray) -> Iterator[tuple[tuple[int, ...], float]]:
    """Assignments (slot per follower) in increasing total cost: Murty's ranking (1968).

    Each solved node is split into sub-problems that fix the first m choices and forbid the
    (m+1)-th, solved by the Hungarian method (linear_sum_assignment). Entries >= BIG are
    forbidden; the iteration ends when no finite assignment remains.
    """
    cost = np.asarray(cost, dtype=float)
    n = cost.shape[0]
    first = _solve(cost)
    if first is None:
        return
    counter = 0
    heap = [(first[1], counter, first[0], (), frozenset())]
    while heap:
        total, _, assign, forced, banned = heapq.heappop(heap)
        yield assign, total
        free_rows = [r for r in range(n) if r not in {f[0] for f in forced}]
        fixed = list(forced)
        for r in free_rows:
            sub = cost.copy()
            new_banned = banned | {(r, assign[r])}
            for br, bc in new_banned:
                sub[br, bc] = BIG
            for fr, fc in fixed:
                keep = sub[fr, fc]
                sub[fr, :] = BIG
                sub[:, fc] = BIG
                sub[fr, fc] = keep
            sol = _solve(sub)
            if sol is not None:
                counter += 1
                heapq.heappush(heap, (sol[1], counter, sol[0], tuple(fixed), new_banned))
            fixed.append((r, assign[r]))


# ------------------------------------------------------------------------- the planner


def _slot_report(followers: Sequence[FollowerSpec], d_min: float) -> SeparationReport:
    """The slots' own separation, and each slot's from the leader (leader at the origin)."""
    tracks = [Track(LEADER, np.zeros(1), np.zeros(1))]
    tracks += [
        Track(
            f"slot of {f.name}", np.array([-f.forward_clearance]), np.array([-f.lateral_clearance])
        )
        for f in followers
    ]
    return separation(np.zeros(1), tracks, d_min, refine=False)


def _window(common: IntervalSet, requested: float | str) -> tuple[float, float]:
    lo = common.lower
    ref = lo if requested == "min" else max(lo, float(requested))
    return lo, max(2.0 * ref, lo + 60.0)


def _describe_pair(rep: SeparationReport) -> str:
    c = rep.closest
    return "" if c is None else c.describe()


@dataclass
class _Planner:
    """Per-call cache of per-follower plans: make_plan(follower i in slot j)."""

    base: Scenario
    followers: Sequence[FollowerSpec]
    settings: FormationSettings
    cache: dict = field(default_factory=dict)

    def spec(self, i: int, j: int) -> FollowerSpec:
        slot = self.followers[j]
        return replace(
            self.followers[i],
            forward_clearance=slot.forward_clearance,
            lateral_clearance=slot.lateral_clearance,
        )

    def plan(self, i: int, j: int, t_f: float | str) -> Plan:
        key = (i, j, t_f)
        if key not in self.cache:
            self.cache[key] = make_plan(follower_scenario(self.base, self.spec(i, j), t_f))
        return self.cache[key]

    def margin_fn(self, plans: Sequence[Plan], specs: Sequence[FollowerSpec]):
        leader, st = _leader(self.base), self.settings

        def margin(t_f: float) -> float:
            rep = planned_separation(plans, specs, leader, t_f, st)
            return rep.distance - st.min_separation

        return margin


def plan_formation(
    base: Scenario, followers: Sequence[FollowerSpec], settings: FormationSettings
) -> FormationPlan:
    """The formation's plan (guidance.md section 11); never raises for an infeasible request.

    `base` gives the leader (leader_x0/leader_y0 in the formation frame), the shared guidance
    parameters, obstacles and wind; `followers` each give a slot, limits and start. With
    assign = "fixed" follower i takes its own slot; with "auto" the slots are re-matched.
    """
    if not followers:
        raise ValueError("plan_formation needs at least one follower")
    st = settings
    slots = _slot_report(followers, st.min_separation)
    leader = _leader(base)
    planner = _Planner(base, followers, st)
    n = len(followers)
    identity = tuple(range(n))

    def refused(reason, binding=(), assignment=identity, tried=1, **kw) -> FormationPlan:
        fps = kw.pop("fps", None)
        if fps is None:
            fps = tuple(
                FollowerPlan(planner.spec(i, j), j, planner.plan(i, j, st.engagement_time))
                for i, j in enumerate(assignment)
            )
        return FormationPlan(
            followers=fps,
            settings=st,
            leader=leader,
            common_set=kw.get("common", IntervalSet()),
            separation_feasible=kw.get("sep", IntervalSet()),
            separation_window=kw.get("window"),
            achievable=kw.get("achievable", IntervalSet()),
            engagement_time=None,
            planned_separation=kw.get("planned"),
            slot_separation=slots,
            assignment=assignment,
            assignments_tried=tried,
            feasible=False,
            refusal=reason,
            binding=tuple(binding),
            checked_engagement_time=kw.get("checked"),
        )

    if not slots.ok:
        c = slots.closest
        return refused(
            f"the slots themselves are closer than min_separation = {st.min_separation:g} m: "
            f"{c.a} and {c.b} are {c.distance:.2f} m apart",
            (c.a, c.b),
        )
    if st.assign == "fixed":
        return _evaluate(planner, identity, 1, refused)
    # auto: cost = planned path length at one reference t_f, infinite where that follower in
    # that slot cannot make it (guidance.md section 11).
    req = st.engagement_time
    sets = [[planner.plan(i, j, req).feasible_engagement_time for j in range(n)] for i in range(n)]
    t_ref = float(req) if req != "min" else _earliest_assignable(sets)
    cost = np.full((n, n), BIG)
    for i in range(n):
        for j in range(n):
            if math.isfinite(t_ref) and sets[i][j].contains(t_ref):
                cost[i, j] = path_length(planner.plan(i, j, req), t_ref)
    first: FormationPlan | None = None
    tried = 0
    for assignment, _total in ranked_assignments(cost):
        tried += 1
        result = _evaluate(planner, assignment, tried, refused)
        if result.feasible:
            return result
        first = first or result
        if tried >= st.max_assignments:
            break
    if first is None:
        return replace(
            _evaluate(planner, identity, 0, refused),
            refusal="no assignment of followers to slots has every follower's achievable set "
            f"containing t_f = {t_ref:g} s",
        )
    return replace(
        first,
        assignments_tried=tried,
        refusal=f'{first.refusal} (best of {tried} assignments tried by assign = "auto")',
    )


def _earliest_assignable(sets: list[list[IntervalSet]]) -> float:
    """For "min": the earliest t_f at which some assignment has every follower able to make
    its slot (a perfect matching on "t_f in T_ij"); the assignment's costs are taken there.
    Candidates are the ends of every T_ij's intervals, in increasing order; nan if none."""
    n = len(sets)
    ends = sorted({lo for row in sets for t in row for lo, _ in t.intervals})
    for t in ends:
        ok = np.array(
            [[0.0 if sets[i][j].contains(t) else BIG for j in range(n)] for i in range(n)]
        )
        if _solve(ok) is not None:
            return t
    return math.nan


def _evaluate(planner: _Planner, assignment: tuple[int, ...], tried: int, refused) -> FormationPlan:
    """T, S and t_f for one assignment (follower i in slot assignment[i])."""
    st, base = planner.settings, planner.base
    req = st.engagement_time
    specs = [planner.spec(i, j) for i, j in enumerate(assignment)]
    plans = [planner.plan(i, j, req) for i, j in enumerate(assignment)]
    kw = dict(assignment=assignment, tried=tried)
    for spec, p in zip(specs, plans, strict=True):
        if p.feasible_engagement_time.empty:
            return refused(f"{spec.name}: {p.refusal}", (spec.name,), **kw)
    common = IntervalSet.from_(0.0)
    for spec, p in zip(specs, plans, strict=True):
        nxt = common.intersect(p.feasible_engagement_time)
        if nxt.empty:
            return refused(
                f"no common engagement time: {spec.name}'s achievable set "
                f"{p.feasible_engagement_time.describe(' s')} does not meet the others' "
                f"{common.describe(' s')}",
                (spec.name,),
                common=nxt,
                **kw,
            )
        common = nxt
    if req != "min" and not common.contains(float(req)):
        outside = [
            s.name
            for s, p in zip(specs, plans, strict=True)
            if not p.feasible_engagement_time.contains(float(req))
        ]
        sets = "; ".join(
            f"{s.name}: {p.feasible_engagement_time.describe(' s')}"
            for s, p in zip(specs, plans, strict=True)
            if s.name in outside
        )
        return refused(
            f"engagement_time {float(req):g} s is outside the common achievable set "
            f"{common.describe(' s')} ({sets})",
            tuple(outside),
            common=common,
            **kw,
        )
    leader = _leader(base)
    margin = planner.margin_fn(plans, specs)
    window = _window(common, req)
    scan = common.intersect(IntervalSet.of([window]))
    if st.check_separation:
        sep = separation_feasible_set(margin, scan, st)
    else:
        sep = scan
    achievable = common.intersect(sep)
    ctx = dict(common=common, sep=sep, window=window, achievable=achievable, **kw)
    if req == "min":
        if achievable.empty:
            t_probe = common.lower
            rep = planned_separation(plans, specs, leader, t_probe, st)
            return refused(
                f"no engagement time in {scan.describe(' s')} keeps every pair "
                f"{st.min_separation:g} m apart; at t_f = {t_probe:.2f} s {_describe_pair(rep)}",
                rep.closest.pair,
                planned=rep,
                checked=t_probe,
                **ctx,
            )
        t_f = achievable.lower
    else:
        t_f = float(req)
    rep = planned_separation(plans, specs, leader, t_f, st)
    if st.check_separation and not rep.ok:
        return refused(
            f"at t_f = {t_f:g} s the formation breaks min_separation = {st.min_separation:g} m: "
            f"{_describe_pair(rep)}; separation-feasible t_f: {achievable.describe(' s')}",
            rep.closest.pair,
            planned=rep,
            checked=t_f,
            **ctx,
        )
    finals = tuple(
        FollowerPlan(
            spec,
            j,
            planner.plan(i, j, t_f) if req == "min" else plans[i],
        )
        for (i, j), spec in zip(enumerate(assignment), specs, strict=True)
    )
    bad = [fp for fp in finals if not fp.plan.feasible]
    if bad:  # the common set said t_f is achievable for each: only rounding can land here
        return refused(
            f"{bad[0].spec.name}: {bad[0].plan.refusal}", (bad[0].spec.name,), fps=finals, **ctx
        )
    warnings = _merged_warnings(finals)
    if not st.check_separation:
        warnings += ("separation NOT checked (test-only override)",)
    return FormationPlan(
        followers=finals,
        settings=st,
        leader=leader,
        common_set=common,
        separation_feasible=sep,
        separation_window=window,
        achievable=achievable,
        engagement_time=t_f,
        planned_separation=rep,
        slot_separation=planner_slots(planner),
        assignment=assignment,
        assignments_tried=tried,
        feasible=True,
        refusal=None,
        warnings=warnings,
        checked_engagement_time=t_f,
    )


def _merged_warnings(finals: Sequence[FollowerPlan]) -> tuple[str, ...]:
    """Each follower's plan warnings, one line per distinct text naming who it concerns."""
    who: dict[str, list[str]] = {}
    for fp in finals:
        for w in fp.plan.warnings:
            who.setdefault(w, []).append(str(fp.spec.sysid))
    return tuple(
        f"follower{'s' if len(ids) > 1 else ''} {', '.join(ids)}: {w}" for w, ids in who.items()
    )


def planner_slots(planner: _Planner) -> SeparationReport:
    return _slot_report(planner.followers, planner.settings.min_separation)


# ------------------------------------------------------------ re-plan on a leader manoeuvre


@dataclass(frozen=True)
class StationTrack:
    """A follower already in its slot at a re-plan: it keeps station on the rotating slot,
    i.e. (with the leader straight on its new course, as the re-plan predicts it) at the fixed
    offset (-f_c, -l_c) from the leader in the re-plan's frame."""

    name: str
    forward_clearance: float
    lateral_clearance: float


@dataclass(frozen=True)
class FormationReplan:
    """The formation's re-plan at a leader manoeuvre (guidance.md sections 11-12).

    verdict: "kept" (the common absolute instant is achievable and separation-feasible: the
    candidates are flown as they are), "slipped" (the earliest separation-feasible common
    instant after it, `engagement_time` s to go, `slip` s later), "none" (no common instant in
    the window keeps every pair d_min apart: nothing of this re-plan may be flown).
    """

    verdict: str
    left: float  # s to go to the common instant asked for
    engagement_time: float | None  # s to go to the instant chosen (None for "none")
    plans: tuple[Plan, ...]  # per re-planned follower, for the instant chosen
    separation: SeparationReport | None  # over the re-planned ideal trajectories
    common_set: IntervalSet  # T from the current states
    # the earliest point of S found after the instant asked for (empty: kept, or none found)
    separation_feasible: IntervalSet
    reason: str
    # replan_margin of the plans chosen (computed even with the check off): < 0 means they
    # bring some pair within d_min (or closer than it already is)
    margin: float = math.inf

    @property
    def slip(self) -> float:
        if self.engagement_time is None:
            return 0.0
        return self.engagement_time - self.left


def _station_tracks(station, leader: LeaderMotion, t: np.ndarray) -> list[Track]:
    return [
        Track(s.name, leader.x(t) - s.forward_clearance,
              np.full_like(t, leader.y0 - s.lateral_clearance))
        for s in station
    ]


def replanned_separation(
    plans: Sequence[Plan],
    specs: Sequence[FollowerSpec],
    leader: LeaderMotion,
    t_f: float,
    settings: FormationSettings,
    station: Sequence[StationTrack] = (),
) -> SeparationReport:
    """planned_separation from the re-plan's instant (t = 0), with the followers already in
    their slots as further vehicles (they are obstacles to the others as much as the leader)."""
    t, tracks = _tracks_at(plans, specs, leader, t_f, settings.sample_dt, settings.hold)
    return separation(t, tracks + _station_tracks(station, leader, t), settings.min_separation)


# A pair already closer than d_min when the re-plan is made (the flight is not the plan: the
# in-flight monitor warns of it) cannot be given d_min by any plan; the re-plan may then not
# bring it closer than it is, less this much (the sampled minimum is refined between samples).
CLOSER_TOLERANCE = 0.05  # m


def replan_margin(rep: SeparationReport, now: SeparationReport) -> float:
    """min over pairs of d_ij - min(d_min, d_ij(now) - CLOSER_TOLERANCE): >= 0 when every pair
    keeps d_min over the re-planned trajectories, or, for a pair inside d_min already, comes
    no closer than it is (`now`: the same vehicles at the re-plan's instant)."""
    d_min = rep.min_separation
    at_now = {p.pair: p.distance for p in now.pairs}
    return min(
        (p.distance - min(d_min, at_now[p.pair] - CLOSER_TOLERANCE) for p in rep.pairs),
        default=math.inf,
    )


def replan_formation(
    plans: Sequence[Plan],
    specs: Sequence[FollowerSpec],
    leader: LeaderMotion,
    left: float,
    settings: FormationSettings,
    station: Sequence[StationTrack] = (),
    aim=None,
) -> FormationReplan:
    """Re-check a formation's manoeuvre re-plan before it is flown (guidance.md §11-12).

    `plans` are the followers' re-plans made at one instant from their current states, each in
    its own frame (origin at the follower, X along the leader's current course: all parallel),
    for `left` s to the common absolute arrival instant; `specs` give each follower's origin in
    one common frame of that instant, `leader` the leader there (straight on its current
    course), `station` the followers already in their slots. The same S-set machinery as the
    start plan (planned_separation, separation_feasible_set) decides:

    * the common instant is in T (every plan feasible) and the re-planned ideal trajectories
      keep every pair d_min apart: "kept";
    * else the earliest t_f >= left in T intersect S (S on the start's grid over [left,
      max(2 left, left + 60)] of T, walked from `left`, its first boundary bisected) is flown
      by all ("slipped"); `aim(T, t)` may move it later when that keeps the margin too (a
      path at its limits is not flown to the second);
    * else "none": the caller must not fly these plans (fleet.Fleet keeps separation by the
      separated failsafe).
    """
    st = settings
    # A follower the new track line passes through has no path, only the speed profile
    # (plan.degenerate; the single core flies it "toward the same instant" too): it does not
    # bind T, and is flown as it is at any instant chosen; its trajectory is still checked.
    live = [p for p in plans if not p.degenerate]
    common = IntervalSet.from_(0.0)
    for p in live:
        common = common.intersect(p.feasible_engagement_time)
    check = st.check_separation

    def report(ps, t_f):
        return replanned_separation(ps, specs, leader, t_f, st, station)

    # Where every vehicle is now: the re-planned trajectories at t = 0 (they start there).
    now = _now_report(plans, specs, leader, st, station)

    def margin(t_f: float) -> float:
        return replan_margin(report(plans, t_f), now)

    if left > 0.0 and all(p.feasible for p in live):
        rep = report(plans, left)
        m = replan_margin(rep, now)
        if not check or m >= 0.0:
            return FormationReplan("kept", left, left, tuple(plans), rep, common, IntervalSet(),
                                   "the common instant keeps every pair apart", m)
        why = f"at the common instant {_describe_pair(rep)}"
    elif left <= 0.0:
        why = f"the common instant is past ({left:+.2f} s)"
    else:
        bad = next(p for p in live if not p.feasible)
        why = f"the common instant is not achievable ({bad.refusal})"
    lo = max(left, 0.0)
    window = IntervalSet.of([(lo, max(2.0 * lo, lo + 60.0))])
    scan = common.intersect(window)

    # Only the earliest separation-feasible instant is wanted: walk the scan's grid from the
    # instant asked for and bisect back from the first feasible point (what
    # separation_feasible_set would find first, without scanning the rest of the window:
    # the service makes this call inline).
    first = _earliest_feasible(margin, scan, st) if check else (
        None if scan.empty else scan.lower)
    sep = IntervalSet() if first is None else IntervalSet.of([(first, first)])
    tries = []
    if first is not None:
        if aim is not None:
            later = float(aim(scan, first))
            if later != first and (not check or margin(later) >= 0.0):
                tries.append(later)
        tries.append(first)
    for t_f in tries:
        finals = tuple(
            p if p.degenerate else make_plan(replace(p.scenario, engagement_time=t_f))
            for p in plans
        )
        if not all(p.feasible for p in finals if not p.degenerate):
            continue
        rep = report(finals, t_f)
        m = replan_margin(rep, now)
        if check and m < 0.0:
            continue
        return FormationReplan("slipped", left, t_f, finals, rep, common, sep,
                               f"{why}; earliest separation-feasible common instant "
                               f"{t_f:.2f} s from now", m)
    return FormationReplan("none", left, None, tuple(plans), None, common, sep,
                           f"{why}; no common instant in {scan.describe(' s')} keeps every "
                           f"pair {st.min_separation:g} m apart")


def _earliest_feasible(margin, window: IntervalSet, settings: FormationSettings):
    """The earliest t_f of the window with margin(t_f) >= 0, to the bisection tolerance on
    the grid of separation_feasible_set (the same points, the same bisection); None if no
    grid point is feasible."""
    for pts in _scan_points(window, settings.grid):
        bad = None
        for p in pts:
            if margin(p) >= 0.0:
                if bad is None:
                    return p
                good = p
                while abs(good - bad) > settings.time_tolerance:
                    mid = 0.5 * (good + bad)
                    if margin(mid) >= 0.0:
                        good = mid
                    else:
                        bad = mid
                return good
            bad = p
    return None


def _now_report(plans, specs, leader, settings, station) -> SeparationReport:
    """Every pair at the re-plan's instant (the first sample of every re-planned trajectory)."""
    t = np.zeros(1)
    tracks = [Track(LEADER, leader.x(t), np.full_like(t, leader.y0))]
    for plan, spec in zip(plans, specs, strict=True):
        x, y = ideal_positions(plan, spec, plan.k if plan.k is not None else math.inf, t)
        tracks.append(Track(spec.name, x, y))
    tracks += _station_tracks(station, leader, t)
    return separation(t, tracks, settings.min_separation, refine=False)
