"""Algorithm 1 with the full feasibility analysis: k bounds, obstacles, achievable t_f.

`make_plan` is a pure function of a Scenario. It never raises for an infeasible request: the
Plan says `feasible = False` and why, with the achievable set, so that the CLI (exit 3), the
service (refuse, STATUSTEXT) and tests all read the same value: `refusal` is the sentence for a
person, `refusal_code` (a RefusalCode) the constraint that refused it, for programs (the Monte
Carlo campaigns count their refusals by it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import StrEnum

from companion.guidance import feasibility as feas
from companion.guidance.intervals import IntervalSet
from companion.guidance.obstacles import Obstacle, ObstacleLimits, exact_limits, square_limits
from companion.guidance.path import initial_heading, k_min_curvature, k_min_heading, max_curvature
from companion.guidance.roots import brent_root
from companion.guidance.scenario import Scenario
from companion.guidance.speed import error_after, kv_min
from companion.guidance.timing import LeaderMotion, engagement_time, k_for_engagement_time

K_SEARCH_MAX = 1e6  # m; no useful path has a larger guidance constant


class RefusalCode(StrEnum):
    """The constraint that refuses a plan. The k bounds carry their KBound.name; the value is
    the bound that the requested k (guidance.k, or the k of the requested t_f) violates first
    in make_plan's order, or for "min" the bound that empties the feasible set."""

    ENGAGEMENT_TIME = "engagement_time"  # on the track line: t_f is set by [19] alone
    K_MIN = "k_min"  # heading [7] and curvature [18]
    CATCH_UP = "catch_up"  # Algorithm 2, [31], [34]
    STALL = "stall"  # [37]
    MAX_SPEED = "max_speed"  # the follower's top speed over the run
    OBSTACLES = "obstacles"  # [52]-[54]: every bound holds, an obstacle's gap does not


# make_plan's order of the k bounds, which decides the code when several are violated.
BOUND_ORDER = (RefusalCode.K_MIN, RefusalCode.CATCH_UP, RefusalCode.STALL, RefusalCode.MAX_SPEED)


@dataclass(frozen=True)
class KBound:
    """One constraint on k: feasible k satisfy lo <= k <= hi."""

    name: str
    lo: float
    hi: float
    why: str


@dataclass(frozen=True)
class Plan:
    scenario: Scenario
    y_final: float
    big_y: float
    sign: float
    degenerate: bool  # follower already on the track line (|y_f| <= eps_p)
    k: float | None
    k_min: float
    k_min_heading: float
    k_min_curvature: float
    engagement_time: float | None
    engagement_time_min: float | None
    feasible_k: IntervalSet
    feasible_engagement_time: IntervalSet
    kv_min: float
    initial_heading_deg: float | None  # geographic, clockwise from North
    initial_heading_frame_deg: float | None  # psi_0 in the engagement frame [5]
    max_curvature: float | None
    leader_x0_min: float | None
    leader_x0_max: float | None
    k_bounds: tuple[KBound, ...]
    obstacle_limits: tuple[ObstacleLimits, ...]
    obstacle_limits_square: tuple[ObstacleLimits, ...]
    obstacle_limits_exact: tuple[ObstacleLimits, ...]
    feasible_engagement_time_square: IntervalSet
    feasible_engagement_time_exact: IntervalSet
    speed: feas.SpeedEnvelope | None
    feasible: bool
    refusal: str | None
    warnings: tuple[str, ...] = field(default=())
    refusal_code: RefusalCode | None = None  # None when feasible

    @property
    def leader(self) -> LeaderMotion:
        s = self.scenario
        return LeaderMotion(s.leader_x0, s.leader_y0, s.leader_speed, s.leader_accel)

    @property
    def x_star(self) -> float | None:
        if self.k is None:
            return None
        return self.k * math.log(self.big_y / self.scenario.guidance.position_tolerance)


def _leader(s: Scenario) -> LeaderMotion:
    return LeaderMotion(s.leader_x0, s.leader_y0, s.leader_speed, s.leader_accel)


def _mirrored(obstacles: tuple[Obstacle, ...], sign: float) -> tuple[Obstacle, ...]:
    return tuple(Obstacle(o.x, sign * o.y, o.radius) for o in obstacles)


def _nan_is_infeasible(f):
    """A constraint function that treats an undefined value (NaN: a start position whose
    speed profile leaves the float range) as violated, so root brackets stay honest."""

    def g(k: float) -> float:
        v = f(k)
        return v if v == v else 1e30  # finite: Brent interpolates between bracket values

    return g


def _catch_up_bound(s: Scenario, big_y: float, k_min: float) -> KBound:
    """Smallest k for which the follower reaches x* before the leader reaches x* + f_c [31], [34]
    (Algorithm 2 read the other way: x_l0 <= x_l0,max(k))."""
    g, leader = s.guidance, _leader(s)

    def lag(k: float) -> float:
        return (
            feas.arrival_lag(
                s.leader_x0,
                k,
                big_y,
                s.forward_clearance,
                leader,
                g.speed_advantage,
                g.kv,
                g.position_tolerance,
            )
            - 1e-4
        )

    lag = _nan_is_infeasible(lag)
    if lag(k_min) <= 0.0:
        return KBound("catch_up", k_min, math.inf, "the follower catches up before t_f [31]")
    hi = k_min * 2.0
    while lag(hi) > 0.0:
        hi *= 2.0
        if hi > K_SEARCH_MAX:
            return KBound("catch_up", math.inf, math.inf, "the follower never catches up [34]")
    k = brent_root(lag, hi / 2.0, hi, xtol=1e-9)
    return KBound("catch_up", k, math.inf, "the follower must catch up before t_f (Algorithm 2)")


def _stall_bound(s: Scenario, big_y: float) -> KBound:
    """v_f(0) = v_fx(0)/sin(psi_0) >= v_stall [35]: an upper bound on k when the follower starts
    ahead of its slot. sin(psi_0) = k / sqrt(k^2 + Y^2) <= q gives k <= q Y / sqrt(1 - q^2)."""
    g = s.guidance
    x_d0 = s.leader_x0 - s.forward_clearance
    r, kv = g.speed_advantage, g.kv
    if s.follower.stall_speed <= 0.0:
        return KBound("stall", 0.0, math.inf, "no stall speed configured")
    z = -x_d0 / kv
    if z > 700.0:  # far ahead of the slot: [19] asks for an enormous negative speed
        return KBound("stall", math.inf, math.inf, "initial speed below stall for every k [37]")
    q = (1.0 + r - math.exp(z)) * s.leader_speed / (r * s.follower.stall_speed)
    if q >= 1.0:
        return KBound("stall", 0.0, math.inf, "initial speed above stall for every k [37]")
    if q <= 0.0:
        return KBound("stall", math.inf, math.inf, "initial speed below stall for every k [37]")
    return KBound("stall", 0.0, q * big_y / math.sqrt(1.0 - q * q), "initial speed >= stall [37]")


def _max_speed_bound(s: Scenario, big_y: float, k_lo: float) -> KBound:
    """The follower's largest total speed over the run must not exceed its maximum speed.

    Beyond the paper: v_f is largest at the start (steepest path, largest error), and falls
    with k there, so the bound is a lower bound on k found by bisection.
    """
    g, leader = s.guidance, _leader(s)

    def excess(k: float) -> float:
        t_end = engagement_time(k, big_y, s.forward_clearance, leader, g.position_tolerance)
        env = feas.speed_envelope(
            k,
            big_y,
            s.forward_clearance,
            leader,
            g.speed_advantage,
            g.kv,
            min(t_end, 1e5) if math.isfinite(t_end) else 1e3,
            samples=801,
        )
        return env.max_speed - s.follower.max_speed

    excess = _nan_is_infeasible(excess)
    if excess(k_lo) <= 0.0:
        return KBound("max_speed", k_lo, math.inf, "follower speed <= max_speed for every k")
    hi = k_lo * 2.0
    while excess(hi) > 0.0:
        hi *= 2.0
        if hi > K_SEARCH_MAX:
            return KBound("max_speed", math.inf, math.inf, "follower speed exceeds max_speed")
    k = brent_root(excess, hi / 2.0, hi, xtol=1e-6)
    return KBound("max_speed", k, math.inf, "follower speed <= max_speed over the run")


def _degenerate_plan(s: Scenario, y_final: float, sign: float, base: dict) -> Plan:
    """|y_f| <= eps_p: the follower is on the track line; only the speed profile [19] acts.

    The arrival time is then set by r and k_v alone (no k to choose): it is when the exact
    along-track error of [23] brings the closing distance under eps_p.
    """
    g, leader = s.guidance, _leader(s)
    eps, e0, gap = g.position_tolerance, s.leader_x0 - s.forward_clearance, abs(y_final)
    allowed = math.sqrt(max(eps * eps - gap * gap, 0.0)) * (1.0 - 1e-12)

    def dist(t: float) -> float:
        e = float(error_after(e0, leader.x(t) - leader.x0, g.speed_advantage, g.kv))
        return abs(e) - allowed

    if dist(0.0) <= 0.0:
        t_arr = 0.0
    else:
        hi = 1.0
        while dist(hi) > 0.0 and hi < 1e7:
            hi *= 2.0
        t_arr = brent_root(dist, 0.0, hi, xtol=1e-12)
    times = IntervalSet(((t_arr, t_arr),))
    requested = s.engagement_time
    feasible, refusal = True, None
    if requested != "min" and abs(float(requested) - t_arr) > 1e-6:
        feasible = False
        refusal = (
            f"engagement_time {float(requested):g} s cannot be met: the follower is already on "
            f"the track line (|y_f| = {gap:g} m <= position_tolerance), so the engagement time "
            f"is set by the speed profile alone; achievable: {times.describe(' s')}"
        )
    warnings = (
        "follower starts on the track line: the path is the track line itself and only the "
        "speed profile [19] acts; k has no effect",
    )
    return Plan(
        **base,
        degenerate=True,
        k=None,
        engagement_time=t_arr if feasible else None,
        engagement_time_min=t_arr,
        feasible_k=IntervalSet(),
        feasible_engagement_time=times,
        initial_heading_deg=s.leader_course_deg,
        initial_heading_frame_deg=90.0,
        max_curvature=0.0,
        leader_x0_min=None,
        leader_x0_max=None,
        k_bounds=(),
        obstacle_limits=(),
        obstacle_limits_square=(),
        obstacle_limits_exact=(),
        feasible_engagement_time_square=times,
        feasible_engagement_time_exact=times,
        speed=None,
        feasible=feasible,
        refusal=refusal,
        warnings=warnings,
        refusal_code=None if feasible else RefusalCode.ENGAGEMENT_TIME,
    )


def make_plan(s: Scenario) -> Plan:
    """Algorithm 1 [31]-[33] with [6]-[7], [18], [21], [37]-[38], [52]-[54] and Algorithm 2."""
    g, f = s.guidance, s.follower
    eps = g.position_tolerance
    y_final = s.y_final
    sign = -1.0 if y_final < 0.0 else 1.0
    big_y = abs(y_final)
    k_psi = k_min_heading(eps, math.radians(g.heading_tolerance_deg))
    k_c = k_min_curvature(f.min_turn_radius, big_y)
    k_min = max(k_psi, k_c)
    v_kv_min = kv_min(eps, g.speed_tolerance, g.speed_advantage, s.leader_speed)
    base = dict(
        scenario=s,
        y_final=y_final,
        big_y=big_y,
        sign=sign,
        k_min=k_min,
        k_min_heading=k_psi,
        k_min_curvature=k_c,
        kv_min=v_kv_min,
    )
    if big_y <= eps:
        return _degenerate_plan(s, y_final, sign, base)

    warnings: list[str] = []
    if g.kv < v_kv_min:
        warnings.append(
            f"kv = {g.kv:g} is below kv_min = {v_kv_min:.4g} [21]: the terminal speed error "
            f"at eps_p will exceed speed_tolerance = {g.speed_tolerance:g} m/s"
        )
    leader = _leader(s)
    bounds = [KBound("k_min", k_min, math.inf, "heading [7] and curvature [18] limits")]
    bounds.append(_catch_up_bound(s, big_y, k_min))
    bounds.append(_stall_bound(s, big_y))
    bounds.append(_max_speed_bound(s, big_y, max(b.lo for b in bounds)))
    k_set = IntervalSet.from_(0.0)
    for b in bounds:
        k_set = k_set.intersect(IntervalSet.of([(b.lo, b.hi)]))

    obstacles = _mirrored(s.obstacles, sign)
    lim_square = tuple(square_limits(o, big_y) for o in obstacles)
    k_hi_search = max([k_min * 1e3] + [10.0 * (o.x + o.radius) for o in obstacles])
    lim_exact = tuple(exact_limits(o, big_y, k_min * 0.01, k_hi_search) for o in obstacles)

    def t_of_k(k: float) -> float:
        return engagement_time(k, big_y, s.forward_clearance, leader, eps)

    def with_obstacles(limits: tuple[ObstacleLimits, ...]) -> IntervalSet:
        out = k_set
        for lim in limits:
            out = out.intersect(lim.allowed_k())
        return out

    k_square, k_exact = with_obstacles(lim_square), with_obstacles(lim_exact)
    t_square, t_exact = k_square.map_monotone(t_of_k), k_exact.map_monotone(t_of_k)
    exact = g.obstacle_test == "exact"
    feasible_k = k_exact if exact else k_square
    feasible_t = t_exact if exact else t_square
    limits = lim_exact if exact else lim_square

    feasible, refusal, k, t_f = True, None, None, None
    # The k that is tested against the bounds: guidance.k, or the k of the requested t_f.
    k_asked = g.k
    if k_asked is None and s.engagement_time != "min":
        k_asked = k_for_engagement_time(
            float(s.engagement_time), big_y, s.forward_clearance, leader, eps
        )
    if feasible_k.empty:
        feasible = False
        reasons = "; ".join(f"{b.name}: {b.why}" for b in bounds if b.lo >= b.hi)
        refusal = "no k satisfies every constraint" + (f" ({reasons})" if reasons else "")
    elif g.k is not None:
        k = g.k
        t_f = t_of_k(k)
        if not feasible_k.contains(k):
            feasible = False
            refusal = (
                f"k = {k:g} m is outside the feasible set {feasible_k.describe(' m')}; "
                f"achievable engagement times: {feasible_t.describe(' s')}"
            )
    else:
        t_f = feasible_t.lower if s.engagement_time == "min" else float(s.engagement_time)
        if not feasible_t.contains(t_f):
            feasible = False
            refusal = (
                f"engagement_time {t_f:g} s is outside the achievable set "
                f"{feasible_t.describe(' s')}"
            )
        else:
            k = k_for_engagement_time(t_f, big_y, s.forward_clearance, leader, eps)
            # Stay inside the set despite rounding at a closed end (e.g. t_f = t_f,min).
            k = feasible_k.nearest(k)

    psi0 = gamma_deg = None
    x0_min = x0_max = None
    c_max = None
    speed = None
    if k is not None:
        psi0 = math.degrees(initial_heading(k, y_final))
        gamma_deg = psi0 + s.leader_course_deg - 90.0
        c_max = max_curvature(k, big_y)
        x0_max = feas.leader_x0_max(
            k, big_y, s.forward_clearance, leader, g.speed_advantage, g.kv, eps
        )
        x0_min = feas.leader_x0_min(
            k, big_y, s.forward_clearance, s.leader_speed, g.speed_advantage, g.kv, f.stall_speed
        )
        t_end = t_f if t_f is not None else t_of_k(k)
        lag = feas.arrival_lag(
            s.leader_x0, k, big_y, s.forward_clearance, leader, g.speed_advantage, g.kv, eps
        )
        if lag < -1e-4:
            warnings.append(
                f"the follower starts {s.forward_clearance - s.leader_x0:.2f} m ahead of its slot "
                f"and reaches the track line {-lag:.3g} s before its along-track error settles: "
                "arrival may differ from t_f by that much (Algorithm 2)"
            )
        speed = feas.speed_envelope(
            k, big_y, s.forward_clearance, leader, g.speed_advantage, g.kv, t_end
        )
        if speed.min_speed < f.stall_speed:
            warnings.append(
                f"ideal follower speed falls to {speed.min_speed:.2f} m/s at t = "
                f"{speed.t_min:.1f} s, below stall_speed = {f.stall_speed:g} m/s"
            )
    if exact is False and s.obstacles and t_exact != t_square:
        warnings.append(
            "the square obstacle test is conservative; the exact clearance test allows "
            f"t_f in {t_exact.describe(' s')}"
        )
    return Plan(
        **base,
        degenerate=False,
        k=k,
        engagement_time=t_f if feasible else None,
        engagement_time_min=feasible_t.lower if not feasible_t.empty else None,
        feasible_k=feasible_k,
        feasible_engagement_time=feasible_t,
        initial_heading_deg=(gamma_deg % 360.0) if gamma_deg is not None else None,
        initial_heading_frame_deg=psi0,
        max_curvature=c_max,
        leader_x0_min=x0_min,
        leader_x0_max=x0_max,
        k_bounds=tuple(bounds),
        obstacle_limits=limits,
        obstacle_limits_square=lim_square,
        obstacle_limits_exact=lim_exact,
        feasible_engagement_time_square=t_square,
        feasible_engagement_time_exact=t_exact,
        speed=speed,
        feasible=feasible,
        refusal=refusal,
        warnings=tuple(warnings),
        refusal_code=None if feasible else _refusal_code(bounds, k_asked),
    )


def _refusal_code(bounds: list[KBound], k_asked: float | None) -> RefusalCode:
    """Which constraint refuses a plan whose k (or feasible set, for "min") fails."""
    by_name = {b.name: b for b in bounds}
    order = [by_name[c.value] for c in BOUND_ORDER]
    if k_asked is not None:
        for b in order:
            if not (b.lo <= k_asked <= b.hi):
                return RefusalCode(b.name)
        return RefusalCode.OBSTACLES
    # "min" with an empty set: a bound that no k meets, then the stall ceiling below the floor
    # of the others, else the obstacles closed the remaining gap.
    for b in order:
        if math.isinf(b.lo):
            return RefusalCode(b.name)
    floor = max(by_name[n].lo for n in ("k_min", "catch_up", "max_speed"))
    if by_name["stall"].hi < floor:
        return RefusalCode.STALL
    return RefusalCode.OBSTACLES


def with_engagement_time(s: Scenario, t_f: float | str | None) -> Scenario:
    """The scenario with a command-line --engagement-time applied (None: unchanged)."""
    return s if t_f is None else replace(s, engagement_time=t_f)
