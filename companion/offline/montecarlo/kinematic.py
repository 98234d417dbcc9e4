"""The kinematic closed loop vectorised with numpy across engagements.

The scalar campaign flies each engagement through `simulate.simulate_kinematic`: the service's
own engagement core (engagement.py) computes one setpoint per guidance tick with the law of
guidance/law.py, and sitl_stub's Beard-McLain model (sitl_stub/models/fixed_wing.py) integrates
the follower between ticks. This module runs the same closed loop for a whole chunk of
engagements at once, one numpy operation per step of the scalar code, so that every sample
gives the same answer as its scalar flight (tests/montecarlo/test_vectorised_kinematic.py:
arrival within 1e-6 s and the same verdict on 610 random samples):

- Guidance, per tick and per sample, as Engagement._setpoint does it: the virtual target on the
  exponential path [1] at lead distance R (law.project and law.virtual_target, with their
  Newton iterations and their per-sample early exits), the along-track speed [19] and ground
  speed [46] clamped to [stall, max], the wind triangle [47]-[48] for the airspeed command,
  the course through degrees % 360 as the Setpoint carries it; re-anchoring of the path
  (guidance.md section 10) while `replan` is set, after the turn-in and until the core's own
  (confirmed) arrival or t_plan: k' (law.reanchored_k) corrected for the pursuit's chord and
  the course lag (law.pursuit_corrected_k, warm-started from last tick's ratio as the core
  keeps it in eng.k_ratio), then checked against the obstacles' squares
  (obstacles.reanchored_allowed: the nearest clear k, else the planned path); past t_plan and
  not yet arrived, the last re-anchored k through where the follower is. Each frame the
  core makes is held as its origin. The core's manoeuvre re-plan and rotating slot never fire
  for a straight constant-speed leader (see `unsupported`); a fixed k goes to the scalar path.
- The leader's line fit: the leader of a campaign flies a straight line at constant speed, so
  the core's least-squares line through its fixes *is* that line (to rounding); the guidance
  uses x_l(t) = x_l0 + v_l t directly.
- The core's start (Engagement._engage, at t = 0 on the follower's first fix): the turn-in
  of Engagement._plan_with_turn (`plan_with_turn`: turn_in.predict_turn from the measured
  ground course onto the path's initial heading at min_turn_radius, the path planned from the
  arc's end for the time left, iterated up to 4 times; the straight plan when the one after
  the turn is infeasible; none within MIN_TURN_DEG or below 1 m/s), the times of _engage
  (`engage_times`); while turning, the constant course turn.course1 at the law's ground speed
  on the planned path; at the first tick at or after path_start, Engagement._end_turn
  (`end_turn`: re-planned from the follower's actual position for the same instant, the
  first plan kept where that instant is not achievable from exactly there). Plans are
  ideal.plan's (make_plan vectorised) in a frame with the core's origin (`plan_from`);
  make_plan itself runs, one sample at a time, only where ideal.plan has no answer
  (`plan_one`: a degenerate plan after the turn, an infeasible re-plan at the turn's end).
- The core's arrival, which only matters with `replan` (re-anchoring runs until the core's
  CONFIRMED arrival): the closing distance on the raw fix, and below 10 eps_p + 1 m on the
  follower's fitted track (LineFit, 3 s window, evaluated at the newest fix; the gap to the
  track line divided by the line's reading of the path's decay, `line_fit_reading`)
  (`core_distance`); Engagement._arrival_test (`arrival_test`): the candidate at the first
  crossing of eps_p interpolated in the tick, dropped above 2 eps_p, confirmed after
  arrival_hold when the least-squares velocity through the held fixes (`held_velocity`,
  engagement._held_velocity) matches the leader's course and speed within eps_psi / eps_v,
  else the window slid on to the next fix within eps_p.
- Setpoint rate gating: the simulator ticks exactly at the guidance rate, so every tick passes
  the core's `now - last >= 0.999 / rate` test and carries a new setpoint.
- The airframe: classical RK4 of fixed_wing.derivatives/step at the simulator's PHYSICS_DT,
  course-over-ground reference (heading from the wind triangle each stage), turn-rate limit
  V_a / R_min, airspeed loop and clamp; wrap_pi reproduced without fmod (exact for the angles
  that occur). The altitude loop is idle (the simulator starts at the commanded altitude).
- The simulator's arrival test (`simulator_arrival`): closing distance to the slot under eps_p
  at a physics substep, located inside the substep (simulate._crossing_in_step); the flight
  continues for HOLD_AFTER_ARRIVAL s of station keeping, or to the horizon 1.5 t_f + 30 s.
- The outputs of scalar.run_one: terminal error interpolated at t_f on the tick grid, maximum
  |turn rate| and min/max ground speed and min airspeed over the ticks, the maximum
  curvature as np.gradient of the unwrapped course over ground divided by the ground speed.

Samples finish at different ticks: finished ones are masked out and the live ones compacted.
What this module does not cover is reported by `unsupported` and flown by the scalar path.
"""

from __future__ import annotations

import math

import numpy as np

from companion.core.engagement import REANCHOR_HOLD_S
from companion.guidance.scenario import Scenario
from companion.offline.montecarlo.fields import KINEMATIC_FLOWN

PHYSICS_DT = 0.01  # s, simulate.PHYSICS_DT
HOLD_AFTER_ARRIVAL = 10.0  # s, simulate.HOLD_AFTER_ARRIVAL
TWO_PI = 2.0 * math.pi
DEG = 180.0 / math.pi  # math.degrees multiplies by this
RAD = math.pi / 180.0  # math.radians multiplies by this
EXP_MAX = 700.0  # law._exp
FOLLOWER_WINDOW = 3.0  # s, Engagement.follower_fit
FIT_NEAR = 10.0  # the core fits the follower's track within FIT_NEAR eps_p + 1 m of the slot


def unsupported(s: Scenario) -> str | None:
    """Why the whole campaign cannot be vectorised (None: it can)."""
    if s.follower.model != "fixed_wing":
        # This loop is the fixed wing's RK4 written over arrays; another airframe is flown by
        # the scalar simulator (companion/offline/airframe.py), one engagement at a time.
        return f"a {s.follower.model} follower (follower.model)"
    if s.leader_accel != 0.0:
        # The core plans a constant-speed leader from a 2 s line fit through accelerating
        # fixes: that fit lags the parabola, and only the scalar core reproduces it.
        return "an accelerating leader (scenario.leader_accel != 0)"
    if s.guidance.k is not None:
        return "a fixed k (guidance.k)"
    if s.leader_turns:
        # The leader's course changes: the core's manoeuvre re-plan (Engagement._manoeuvre /
        # _replan, a new frame along the leader's course, the instant kept or slipped) and the
        # rotating slot fire, and this loop replicates neither.
        return "a turning leader ([leader] turns)"
    g = s.guidance
    if g.slot_frame == "leader" and min(g.manoeuvre_course_deg, g.manoeuvre_speed) < 1e-6:
        # A straight leader's fitted course and speed change between ticks by rounding only
        # (~1e-12), which never fires the manoeuvre test (Engagement._manoeuvre: re-plan along
        # the leader's course, station keeping on the rotating slot) unless its thresholds are
        # about that small; this loop does not replicate either.
        return "manoeuvre thresholds below 1e-6 (guidance.manoeuvre_course_deg / _speed)"
    return None


TURNING = "a turning leader (montecarlo.leader_turn_deg)"


def turning(part: dict[str, np.ndarray]) -> np.ndarray:
    """The samples of a chunk whose leader turns (a drawn turn with a non-zero angle): not
    covered here (see `unsupported`), each flown by the scalar path; the reason is TURNING."""
    when = part.get("leader_turn_time")
    if when is None:
        return np.zeros(part["leader_x0"].size, dtype=bool)
    return np.isfinite(when) & (part["leader_turn_deg"] != 0.0)


# ---------------------------------------------------------------------------- pieces


def wrap_pi(a):
    """fixed_wing.wrap_pi for arrays with |a| < 5 pi: a - 2 pi m, m the nearest turn count.

    For |a| < 5 pi, |m| <= 2 and a - 2 pi m is exact (Sterbenz), so this differs from
    the scalar fmod(a + pi, 2 pi) - pi by the rounding of its two additions only (one ulp),
    and at a = -pi exactly (-pi here, pi there: a heading error of exactly 180 deg). Four
    array operations instead of numpy's fmod (ten times slower than a multiply)."""
    return a - TWO_PI * np.floor((a + math.pi) * (1.0 / TWO_PI))


def _exp(z):
    return np.exp(np.minimum(z, EXP_MAX))


def project(yf, amp, k, x0, x, y):
    """law.project per sample: 6 Newton steps, each sample stopping where the scalar one does."""

    def g_h(xp):
        ex = amp * _exp(-(xp - x0) / k)
        yp = yf - ex
        d1 = ex / k
        d2 = -d1 / k
        return (xp - x) + (yp - y) * d1, 1.0 + d1 * d1 + (yp - y) * d2

    return _newton(x.copy(), g_h)


def _newton(x, f_df):
    """6 Newton steps per sample, each sample stopping where the scalar loop does: at a
    derivative <= 1e-9 (not stepped) or after a step below 1e-9."""
    live = np.ones(x.shape, dtype=bool)
    for _ in range(6):
        f, df = f_df(x)
        live &= df > 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            step = f / df
        x = np.where(live, x - step, x)
        live &= ~(np.abs(step) < 1e-9)
        if not live.any():
            break
    return x


def _path_y(yf, amp, k, x0, x):
    return yf - amp * _exp(-(x - x0) / k)


def _path_dy(amp, k, x0, x):
    return amp / k * _exp(-(x - x0) / k)


def virtual_target(yf, y0, k, x0, x, y, lead):
    """law.virtual_target per sample: (x_t, y_t, slope at the projection)."""
    amp = yf - y0
    xp = project(yf, amp, k, x0, x, y)
    yp = _path_y(yf, amp, k, x0, xp)
    d1 = _path_dy(amp, k, x0, xp)
    cross = np.hypot(xp - x, yp - y)
    side = (y - yp) - d1 * (x - xp)
    cross = np.copysign(cross, side)
    near = np.abs(cross) < lead
    xt = xp.copy()
    if near.any():
        sel = np.nonzero(near)[0]
        xs, ys, ks, x0s, yfs, amps = x[sel], y[sel], k[sel], x0[sel], yf[sel], amp[sel]
        cs, d1s = cross[sel], d1[sel]
        t = xp[sel] + np.sqrt(lead * lead - cs * cs) / np.sqrt(1.0 + d1s * d1s)

        def f_df(t):
            yt = _path_y(yfs, amps, ks, x0s, t)
            return ((t - xs) ** 2 + (yt - ys) ** 2 - lead * lead,
                    2.0 * (t - xs) + 2.0 * (yt - ys) * _path_dy(amps, ks, x0s, t))  # fmt: skip

        xt[sel] = _newton(t, f_df)
    yt = np.where(near, _path_y(yf, amp, k, x0, xt), yp)
    return xt, yt, d1


def track_command(yf, y0, k, x0, x, y, x_d, v_l, r, kv, lead, v_min, v_max):
    """law.track_command per sample: (course psi, ground speed)."""
    xt, yt, slope_p = virtual_target(yf, y0, k, x0, x, y, lead)
    course = np.arctan2(xt - x, yt - y)
    error = x_d - x
    z = np.clip(-error / kv, -50.0, 50.0)
    v_fx = v_l + (v_l / r) * (1.0 - np.exp(z))
    v_g = v_fx / np.sin(np.arctan2(1.0, slope_p))
    return course, np.minimum(np.maximum(v_g, v_min), v_max)


def airspeed_for_ground_velocity(vg, course_geo, wn, we):
    """law.airspeed_for_ground_velocity, the wind triangle [47]-[48]."""
    va2 = vg**2 + wn**2 + we**2 - 2.0 * vg * (wn * np.cos(course_geo) + we * np.sin(course_geo))
    return np.sqrt(np.maximum(va2, 0.0))


def reanchored_k(x_slot_tf, x, y, yf, eps):
    """law.reanchored_k per sample."""
    gap = np.abs(yf - y)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.maximum(x_slot_tf - x, 1e-6) / np.log(gap / eps)
    return np.where(gap <= eps, np.inf, k)


def pursuit_decay_length(k, lead, lag):
    """law.pursuit_decay_length per sample: k_eff = L e^(-v tau / k) / (1 - e^(-L / k))."""
    return lead * np.exp(-lag / k) / -np.expm1(-lead / k)


def pursuit_corrected_k(k_needed, lead: float, lag, guess):
    """law.pursuit_corrected_k per sample: the k whose pursuit closes the gap as k_needed
    would (pursuit_decay_length(k) = k_needed), by the same fixed-point iteration from the same
    start (guess: last tick's k' ratio times k_needed, nan for the core's None), each sample
    stopping at the step where the scalar one breaks; k_needed itself where it is infinite or
    at most 2 L."""
    out = np.array(k_needed, dtype=float, copy=True)
    sel = np.nonzero(np.isfinite(out) & ~(out <= 2.0 * lead))[0]
    if sel.size == 0:
        return out
    kn, lg, gs = out[sel], lag[sel], guess[sel]
    k = np.where(np.isnan(gs), (kn - 0.5 * lead) + lg, gs)
    k = np.maximum(k, 0.5 * kn)
    live = np.ones(sel.size, dtype=bool)
    for _ in range(12):
        step = kn - pursuit_decay_length(k, lead, lg)
        k = np.where(live, np.maximum(k + step, 0.5 * kn), k)
        live &= ~(np.abs(step) < 1e-10 * kn)
        if not live.any():
            break
    out[sel] = k
    return out


def _allowed_in_frame(k, mask, st, obstacles, x, y, y_final, cs, obstacle_test: str):
    """reanchored_allowed in each sample's core frame (the start's obstacles moved to its
    origin): (k, mask with the samples whose re-anchored path is not clear taken out)."""
    c, sn = cs
    o_x, o_y = st["o_x"], st["o_n"] * sn - st["o_e"] * c
    moved = [(ox - o_x, oy - o_y, r_o) for ox, oy, r_o in obstacles]
    k, clear = reanchored_allowed(k, moved, x, y, y_final, obstacle_test == "exact")
    return k, mask & clear


def reanchored_allowed(k, obstacles, x_c, y_c, y_final, exact: bool):
    """obstacles.reanchored_allowed per sample: (k, clear). `obstacles`: (x, y, radius) of
    each obstacle in the core's current frame, arrays per sample. The test of every sample
    is vectorised ([52] on the shifted, mirrored bounding squares, IntervalSet.contains'
    tolerance at the closed ends); where a k is blocked (rare) the core's own function gives
    the nearest clear k (or None: clear False, the planned path is flown)."""
    from companion.guidance import obstacles as core_obstacles

    k = np.array(k, dtype=float, copy=True)
    clear = np.ones(k.shape, dtype=bool)
    gap = y_final - y_c
    big_y = np.abs(gap)
    if not obstacles:
        return k, clear
    sign = np.where(gap > 0.0, 1.0, -1.0)
    tol = 1e-9 * np.maximum(1.0, np.abs(k))
    blocked = np.zeros(k.shape, dtype=bool)
    for ox, oy, r_o in obstacles:
        sx, sy = ox - x_c, sign * (oy - y_c)
        left, right, bottom, top = sx - r_o, sx + r_o, sy - r_o, sy + r_o
        hind = ~(bottom >= big_y) & ~(right <= 0.0) & ~(top <= 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            k_l = -left / np.log(1.0 - top / big_y)
            k_u = -right / np.log(1.0 - bottom / big_y)
        below = (left > 0.0) & (top < big_y) & (k <= k_l + tol)
        above = (bottom > 0.0) & (k >= k_u - tol)
        blocked |= hind & ~below & ~above
    blocked &= big_y > 0.0
    for i in np.nonzero(blocked)[0].tolist():
        moved = tuple(
            core_obstacles.Obstacle(float(ox[i]), float(oy[i]), r_o) for ox, oy, r_o in obstacles
        )
        got = core_obstacles.reanchored_allowed(
            float(k[i]), moved, float(x_c[i]), float(y_c[i]), float(y_final[i]), exact=exact
        )
        if got is None:
            clear[i] = False
        else:
            k[i] = got
    return k, clear


def crossing_in_step(p0x, p0y, p1x, p1y, eps):
    """simulate._crossing_in_step per sample."""
    dx, dy = p1x - p0x, p1y - p0y
    a = dx * dx + dy * dy
    b = 2.0 * (p0x * dx + p0y * dy)
    c = p0x**2 + p0y**2 - eps * eps
    disc = np.maximum(b * b - 4.0 * a * c, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.minimum(np.maximum((-b - np.sqrt(disc)) / (2.0 * a), 0.0), 1.0)
    return np.where(a <= 0.0, 1.0, s)


def simulator_arrival(prev_x, prev_y, cur_x, cur_y, eps, pending):
    """The arrival that simulate_kinematic reports (t_f,actual), at one physics substep.

    Replicates simulate.py's `if arrival is None and math.hypot(*cur) < eps: arrival = t0 +
    _crossing_in_step(prev, cur, eps) * dt`: cur / prev = (x_l(t) - f_c - x, y_f - y) at the
    end / start of the substep, true (not fitted) follower position, first crossing only.
    Returns (arrived in this substep among `pending`, fraction of the substep at the
    crossing). Kept apart so that a change of the simulator's arrival criterion has one place
    to be mirrored here (the core's own test, which only ends re-anchoring, is core_arrival)."""
    arrived = pending & (np.hypot(cur_x, cur_y) < eps)
    frac = np.zeros(cur_x.shape)
    if arrived.any():
        sel = np.nonzero(arrived)[0]
        frac[sel] = crossing_in_step(prev_x[sel], prev_y[sel], cur_x[sel], cur_y[sel], eps)
    return arrived, frac


def fit_weights(times: np.ndarray) -> np.ndarray:
    """Least-squares weights w with sum(w p) = the fitted line at the newest time (estimator
    LineFit.estimate at `at` = the newest fix), or the newest fix alone where LineFit falls
    back to it (fewer than 3 fixes or less than 0.2 s of them)."""
    n = times.size
    w = np.zeros(n)
    if n < 3 or times[-1] - times[0] < 0.2:
        w[-1] = 1.0
        return w
    t = times - times[-1]
    st, stt = t.sum(), (t * t).sum()
    det = n * stt - st * st
    if det <= 0.0:
        w[-1] = 1.0
        return w
    # p0 = (sum p - v sum t) / n with v = (n sum t p - sum t sum p) / det
    return (1.0 - st * (n * t - st) / det) / n


# ----------------------------------------------------------------- the engagement core
#
# Each function below mirrors one method of engagement.Engagement (or of guidance/turn_in.py)
# for arrays of samples; its docstring names it. The leader of a campaign flies a straight line
# at constant speed, so the core's line estimate at time t is that line: position
# (x_l0 + v_l t, y_l0) in the simulator's frame (origin at the follower's start, X along the
# leader's course chi), velocity v_l along chi. Every frame the core makes has that same course
# (EngagementFrame(north, east, est.course)); they differ by their origin only.


def wrap(a):
    """turn_in.wrap elementwise: angle to (-pi, pi] (np.remainder is Python's float %)."""
    a = np.remainder(a + math.pi, TWO_PI) - math.pi
    return np.where(a == -math.pi, math.pi, a)


def predict_turn(course0, course1, speed, radius: float):
    """turn_in.predict_turn elementwise: (duration, d_north, d_east) of the arc from course0
    onto course1 the short way at `radius` and ground speed `speed`."""
    delta = wrap(course1 - course0)
    none = (speed <= 0.0) | (radius <= 0.0) | (delta == 0.0)
    sign = np.where(delta > 0.0, 1.0, -1.0)
    c1 = course0 + delta
    with np.errstate(divide="ignore", invalid="ignore"):
        duration = np.abs(delta) * radius / speed
    d_north = sign * radius * (np.sin(c1) - np.sin(course0))
    d_east = sign * radius * (np.cos(course0) - np.cos(c1))
    return (
        np.where(none, 0.0, duration),
        np.where(none, 0.0, d_north),
        np.where(none, 0.0, d_east),
    )


def initial_heading_deg(k, y_final, leader_course_deg: float):
    """Plan.initial_heading_deg as make_plan computes it: psi_0 [5] (path.initial_heading)
    turned geographic, % 360 (nan where there is no k)."""
    psi0 = (math.pi / 2.0 - np.arctan(y_final / k)) * DEG
    return np.remainder(psi0 + leader_course_deg - 90.0, 360.0)


PLAN_KEYS = (
    "k",
    "y_final",
    "engagement_time",
    "feasible",
    "degenerate",
    "heading_deg",
    "origin_n",
    "origin_e",
    "leader_x0",
    "leader_y0",
)


def plan_from(s: Scenario, at_n, at_e, t, x_l0, y_l0, v_l, fc, lc, t_req):
    """Engagement._scenario_now(t, at=(at_n, at_e), engagement_time=t_req) + make_plan, by
    ideal.plan (make_plan vectorised; t_req nan: "min"). The frame's origin is the follower's
    (at_n, at_e); the leader's estimate at t is taken to that frame as
    EngagementFrame.to_frame does. Returns arrays of PLAN_KEYS; `degenerate`: the follower
    on the track line there (make_plan's degenerate plan, which ideal.plan does not make)."""
    from companion.offline.montecarlo import ideal

    chi = math.radians(s.leader_course_deg)
    c, sn = math.cos(chi), math.sin(chi)
    x_l = x_l0 + v_l * t
    dn = (x_l * c + y_l0 * sn) - at_n
    de = (x_l * sn - y_l0 * c) - at_e
    x_f, y_f = dn * c + de * sn, dn * sn - de * c
    p = ideal.plan(s, x_f, y_f, v_l, fc, lc, t_req)
    feasible = p["feasible"]
    # make_plan's t_f is the requested time itself ("min": the achievable set's lower end).
    t_f = np.where(np.isnan(t_req), p["engagement_time"], t_req)
    return {
        "k": p["k"],
        "y_final": p["y_final"],
        "engagement_time": np.where(feasible, t_f, np.nan),
        "feasible": feasible,
        "degenerate": p["scalar"].copy(),
        "heading_deg": initial_heading_deg(p["k"], p["y_final"], s.leader_course_deg),
        "origin_n": np.broadcast_to(at_n, x_f.shape).astype(float),
        "origin_e": np.broadcast_to(at_e, x_f.shape).astype(float),
        "leader_x0": x_f,
        "leader_y0": y_f,
    }


def plan_one(s: Scenario, part: dict, i: int, x_l: float, y_l: float, v_l: float, t_req):
    """Engagement._scenario_now + make_plan for sample i of the chunk `part`, one by one: for
    what ideal.plan does not make (the degenerate plan; the achievable set of an infeasible
    one). x_l, y_l: the leader in the new frame; t_req: float, nan or "min"."""
    from dataclasses import replace

    from companion.guidance.plan import make_plan
    from companion.offline.montecarlo.settings import scenario_of

    if not isinstance(t_req, str) and math.isnan(t_req):
        t_req = "min"
    return make_plan(
        replace(
            scenario_of(s, part, i),
            leader_x0=float(x_l),
            leader_y0=float(y_l),
            leader_speed=float(v_l),
            leader_accel=0.0,
            leader_course_deg=s.leader_course_deg,
            engagement_time=t_req if isinstance(t_req, str) else float(t_req),
        )
    )


def _put_plan(q: dict, j: int, pl) -> None:
    """make_plan's Plan into row j of plan_from's arrays (k None: the core's TrackPath 1e12)."""
    q["k"][j] = pl.k if pl.k is not None else 1e12
    q["y_final"][j] = pl.y_final
    q["feasible"][j] = pl.feasible
    q["engagement_time"][j] = pl.engagement_time if pl.feasible else np.nan
    q["heading_deg"][j] = np.nan if pl.initial_heading_deg is None else pl.initial_heading_deg
    q["degenerate"][j] = False


def plan_with_turn(
    s: Scenario, course0, speed, straight: dict, leader: tuple, t_req, part: dict, idx
):
    """Engagement._plan_with_turn at the engagement's start (t = 0, follower at the origin):
    from the follower's measured ground course and speed, the turn onto the path's initial
    heading (turn_in.predict_turn at min_turn_radius), the path planned from the arc's end for
    the time left, up to 4 times (psi_0 depends on k, k on the time after the turn); the
    straight plan when the one after the turn is infeasible. No turn within MIN_TURN_DEG or
    below 1 m/s.

    straight: plan_from's arrays for the plan from here (all feasible). leader: (x_l0, y_l0,
    v_l, fc, lc); idx: the samples' rows in `part`. A plan after the turn that ideal.plan does
    not make (the follower would start on the track line: make_plan's degenerate plan) is made
    by make_plan (plan_one). Returns (plan, turn): the plan's arrays and turn = (has_turn,
    course1, duration, d_north, d_east)."""
    from companion.guidance.turn_in import MIN_TURN_DEG

    radius = s.follower.min_turn_radius
    m = course0.size
    plan = {key: np.array(v, copy=True) for key, v in straight.items()}
    has_turn = np.zeros(m, dtype=bool)
    course1 = np.full(m, np.nan)
    duration, d_north, d_east = np.zeros(m), np.zeros(m), np.zeros(m)
    t_f0 = straight["engagement_time"]
    active = (speed >= 1.0) & plan["feasible"] & ~np.isnan(plan["heading_deg"])
    after_turn = np.zeros(m, dtype=bool)  # planned from an arc's end at least once

    def set_turn(sel, target):
        dur, dn, de = predict_turn(course0[sel], target, speed[sel], radius)
        has_turn[sel] = True
        course1[sel], duration[sel], d_north[sel], d_east[sel] = target, dur, dn, de

    for _ in range(4):
        sel = np.nonzero(active)[0]
        if sel.size == 0:
            break
        target = plan["heading_deg"][sel] * RAD
        small = np.abs(wrap(target - course0[sel]) * DEG) <= MIN_TURN_DEG
        active[sel[small]] = False
        sel, target = sel[~small], target[~small]
        set_turn(sel, target)
        left = np.where(np.isnan(t_req[sel]), np.nan, t_f0[sel] - duration[sel])
        over = left <= 0.0
        active[sel[over]] = False
        sel, target, left = sel[~over], target[~over], left[~over]
        if sel.size == 0:
            break
        after_turn[sel] = True
        q = plan_from(s, d_north[sel], d_east[sel], duration[sel], *(a[sel] for a in leader), left)
        for j in np.nonzero(q["degenerate"])[0]:
            i = sel[j]
            pl = plan_one(
                s, part, int(idx[i]), q["leader_x0"][j], q["leader_y0"][j], leader[2][i], left[j]
            )
            _put_plan(q, j, pl)
        for key in PLAN_KEYS:
            plan[key][sel] = q[key]
        stop = ~q["feasible"]
        active[sel[stop]] = False
        sel, target, new_target = sel[~stop], target[~stop], q["heading_deg"][~stop] * RAD
        converged = np.abs(wrap(new_target - target)) < math.radians(0.01)
        set_turn(sel[converged], new_target[converged])
        active[sel[converged]] = False
    # After the turn the asked time is not achievable, though it is from here: the straight
    # plan, the pursuit law turning.
    back = has_turn & ~plan["feasible"]
    for key in PLAN_KEYS:
        plan[key][back] = straight[key][back]
    has_turn &= ~back
    duration[~has_turn] = 0.0
    plan["after_turn"] = after_turn
    return plan, (has_turn, course1, duration, d_north, d_east)


def engage_times(plan: dict, turn: tuple, t_req):
    """Engagement._engage's times: (t_plan, path_start) from t0 = 0. The arrival is due at
    the turn's duration plus the plan's t_f, or at the requested instant itself when there is
    a turn and t_f was asked for (the iteration leaves ~1e-4 s)."""
    has_turn, _, duration, _, _ = turn
    t_turn = np.where(has_turn, duration, 0.0)
    t_plan = t_turn + plan["engagement_time"]
    t_plan = np.where(has_turn & ~np.isnan(t_req), t_req, t_plan)
    return t_plan, 0.0 + t_turn


def start_state(s: Scenario, p: dict, part: dict, idx):
    """simulate_kinematic's start state of the samples idx: (heading, airspeed), given or
    from the plan's path (its initial heading, the airspeed the law asks for at t = 0)."""
    g, f = s.guidance, s.follower
    chi = math.radians(s.leader_course_deg)
    x_l0, v_l = part["leader_x0"][idx], part["leader_speed"][idx]
    fc = part["forward_clearance"][idx]
    wn, we = part["wind_north"][idx], part["wind_east"][idx]
    y_f, k = p["y_final"][idx], p["k"][idx]
    zeros = np.zeros(idx.size)
    hd = part["initial_heading_deg"][idx]
    psi_path = math.pi / 2.0 - np.arctan(y_f / k)
    heading = np.where(np.isnan(hd), (psi_path + chi) - math.pi / 2.0, hd * RAD)
    spd = part["initial_speed"][idx]
    if np.isnan(spd).any():
        course0, vg0 = track_command(
            y_f,
            zeros,
            k,
            zeros,
            zeros,
            zeros,
            x_l0 - fc,
            v_l,
            g.speed_advantage,
            g.kv,
            g.lead_distance,
            0.0,
            math.inf,
        )
        va0 = airspeed_for_ground_velocity(vg0, (course0 + chi) - math.pi / 2.0, wn, we)
        spd = np.where(np.isnan(spd), va0, spd)
    return heading, np.minimum(np.maximum(spd, f.stall_speed), f.max_speed)


def engagement_start(s: Scenario, p: dict, part: dict, idx, heading, airspeed):
    """Engagement._engage at t = 0 for the samples idx (plan p: ideal.plan of the chunk): the
    follower's first fix carries its ground velocity (FixedWingState.ground_velocity), on
    which the turn-in is planned (plan_with_turn). Returns (plan, turn, t_plan, path_start)."""
    x_l0, y_l0 = part["leader_x0"][idx], part["leader_y0"][idx]
    leader = (
        x_l0,
        y_l0,
        part["leader_speed"][idx],
        part["forward_clearance"][idx],
        part["lateral_clearance"][idx],
    )
    t_req = part["engagement_time"][idx]
    k, y_f, m = p["k"][idx], p["y_final"][idx], idx.size
    vn0 = airspeed * np.cos(heading) + part["wind_north"][idx]
    ve0 = airspeed * np.sin(heading) + part["wind_east"][idx]
    straight = {
        "k": k,
        "y_final": y_f,
        "engagement_time": np.where(np.isnan(t_req), p["engagement_time"][idx], t_req),
        "feasible": np.ones(m, dtype=bool),
        "degenerate": np.zeros(m, dtype=bool),
        "heading_deg": initial_heading_deg(k, y_f, s.leader_course_deg),
        "origin_n": np.zeros(m),
        "origin_e": np.zeros(m),
        "leader_x0": x_l0,
        "leader_y0": y_l0,
    }
    plan, turn = plan_with_turn(
        s, np.arctan2(ve0, vn0), np.hypot(vn0, ve0), straight, leader, t_req, part, idx
    )
    t_plan, path_start = engage_times(plan, turn, t_req)
    return plan, turn, t_plan, path_start


def _use_plan(st, sel, k, y_final, origin_n, origin_e, t, cs):
    """The core's eng.plan/frame/path/path_start set to a plan (a frame is its origin)."""
    c, sn = cs
    st["path_k"][sel] = k
    st["path_yf"][sel] = y_final
    st["o_n"][sel] = origin_n
    st["o_e"][sel] = origin_e
    st["o_x"][sel] = origin_n * c + origin_e * sn
    st["path_start"][sel] = t


def end_turn(st, ending, t, s: Scenario, part: dict, cs) -> None:
    """Engagement._end_turn for the samples `ending` (the first tick at or after path_start):
    plan again from where the follower is for the time left to the same arrival instant
    (Engagement._replan with manoeuvre=False); the new track line through the follower
    (|y_f| <= eps_p): that plan, the X axis as the path; if the instant is not achievable
    from exactly there, the plan made at the start is kept (no slip after a turn-in). The
    feasible re-plans go through ideal.plan at once; the others (rare) through make_plan one
    by one, as the core does."""
    eps = s.guidance.position_tolerance
    sel = np.nonzero(ending)[0]
    st["turning"][sel] = False
    left = st["t_plan"][sel] - t
    leader = tuple(st[key][sel] for key in ("x_l0", "y_l0", "v_l", "fc", "lc"))
    q = plan_from(s, st["north"][sel], st["east"][sel], t, *leader, left)
    ok = q["feasible"] & ~q["degenerate"]
    _use_plan(
        st, sel[ok], q["k"][ok], q["y_final"][ok], q["origin_n"][ok], q["origin_e"][ok], t, cs
    )
    for j in np.nonzero(~ok)[0]:
        i, lf = int(sel[j]), float(left[j])
        pl = plan_one(
            s, part, int(st["idx"][i]), q["leader_x0"][j], q["leader_y0"][j], st["v_l"][i], lf
        )
        if abs(pl.y_final) <= eps:
            # The track line passes through the follower: the X axis, whatever the plan says.
            _use_plan(st, i, 1e12, pl.y_final, q["origin_n"][j], q["origin_e"][j], t, cs)
            continue
        if not pl.feasible:
            # The same instant is not achievable from exactly here: the plan made at the start
            # is kept (re-anchoring absorbs the turn's few metres; no slip after a turn-in).
            continue
        k = pl.k if pl.k is not None else 1e12
        _use_plan(st, i, k, pl.y_final, q["origin_n"][j], q["origin_e"][j], t, cs)


def line_fit_reading(n: int, span: float, rate: np.ndarray) -> np.ndarray:
    """estimator.line_fit_reading for an array of rates (n and span shared): the same
    expressions, element by element."""
    rate = np.asarray(rate, dtype=float)
    x = rate * span / (n - 1) if n > 2 else np.zeros(rate.shape)
    out = np.ones(rate.shape)
    small = (x > 0.0) & (x < 1e-6)
    out[small] = 1.0 - x[small] * x[small] * (n - 1) * (n - 2) / 12.0
    big = x >= 1e-6
    if big.any():
        xb = x[big]
        e1 = np.expm1(xb)
        en = np.expm1(n * xb)
        s0 = en / e1
        s1 = (n * (en + 1.0) * e1 - en * (e1 + 1.0)) / (e1 * e1)
        j_bar = 0.5 * (n - 1)
        reading = s0 / n - j_bar * (s1 - j_bar * s0) / (n * (n * n - 1) / 12.0)
        out[big] = np.where(reading >= 0.5, reading, 1.0)
    return out


def core_distance(st, sel, x, y, x_d, eps, fit, cs):
    """Engagement._setpoint's closing distance for the samples sel: on the fix, replaced near
    the slot (< FIT_NEAR eps_p + 1 m, with >= 5 fixes in the follower's LineFit) by the one on
    the fitted track at the newest fix, its gap to the track line divided by the line's
    reading of the path's decay (line_fit_reading at rate v_l / k of the path). fit(rows) ->
    (north, east, n, span) of the fitted position and of the fit's fixes, or None when the
    fit has fewer than 5 fixes."""
    x_d, x, y, y_f = x_d[sel], x[sel], y[sel], st["path_yf"][sel]
    d = np.hypot(x_d - x, y_f - y)
    near = np.nonzero(d < FIT_NEAR * eps + 1.0)[0]
    if near.size:
        got = fit(sel[near])
        if got is not None:
            fn, fe, n_fit, span = got
            c, sn = cs
            rows = sel[near]
            dn, de = fn - st["o_n"][rows], fe - st["o_e"][rows]
            xs, ys = dn * c + de * sn, dn * sn - de * c
            reading = line_fit_reading(n_fit, span, st["v_l"][rows] / st["path_k"][rows])
            d[near] = np.hypot(x_d[near] - xs, (y_f[near] - ys) / reading)
    return d


def held_velocity(st, rows, start, i_tick, times, ring):
    """engagement._held_velocity per sample: the least-squares ground velocity (north, east)
    through the follower's fixes of ticks start..i_tick (ring columns), summed fix by fix in
    time order as the core does; valid False where it returns None (< 3 fixes, no spread)."""
    t0 = times[start]
    n = np.zeros(rows.size)
    s_t = np.zeros(rows.size)
    s_tt = np.zeros(rows.size)
    s_n = np.zeros(rows.size)
    s_e = np.zeros(rows.size)
    s_tn = np.zeros(rows.size)
    s_te = np.zeros(rows.size)
    hn, he = st["hist_n"][rows], st["hist_e"][rows]
    for tk in range(int(start.min()), i_tick + 1):
        inc = tk >= start
        col = tk % ring
        t = np.where(inc, times[tk] - t0, 0.0)
        fn = np.where(inc, hn[:, col], 0.0)
        fe = np.where(inc, he[:, col], 0.0)
        n += inc
        s_t += t
        s_tt += t * t
        s_n += fn
        s_e += fe
        s_tn += t * fn
        s_te += t * fe
    det = n * s_tt - s_t * s_t
    valid = (n >= 3) & (det > 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        vn = (n * s_tn - s_t * s_n) / det
        ve = (n * s_te - s_t * s_e) / det
    return vn, ve, valid


def arrival_test(st, w, d, t, i_tick, g, chi, times, ring):
    """Engagement._arrival_test for the samples w (after the turn, no arrival yet) with their
    closing distances d: a candidate at the first crossing of eps_p (interpolated in the tick
    from the last distance); dropped when the distance exceeds 2 eps_p (a pass); after
    arrival_hold, the held velocity (held_velocity) against the leader's course and speed
    within eps_psi / eps_v confirms it (st["core_done"]), else the window slides on to the
    next fix within eps_p. Only the confirmation matters here: it ends re-anchoring."""
    eps, hold = g.position_tolerance, g.arrival_hold
    cand, start, last = st["cand"][w], st["hold_start"][w], st["last_d"][w]
    new = np.isnan(cand) & (d < eps)
    if new.any():
        t_prev = times[i_tick - 1] if i_tick > 0 else t
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = (last - eps) / (last - d)
        interp = new & (last > d)  # nan (no last distance) compares False
        cand = np.where(
            new,
            np.where(interp, t_prev + np.minimum(np.maximum(frac, 0.0), 1.0) * (t - t_prev), t),
            cand,
        )
        start = np.where(new, i_tick, start)
    check = ~np.isnan(cand) & (~new | (hold <= 0.0))
    passed = check & (d > 2.0 * eps)
    cand = np.where(passed, np.nan, cand)
    ripe = np.nonzero(check & ~passed & ~(t - cand < hold))[0]
    if ripe.size:
        rows = w[ripe]
        vn, ve, valid = held_velocity(st, rows, start[ripe], i_tick, times, ring)
        d_course = np.abs(wrap(np.arctan2(ve, vn) - chi) * DEG)
        d_speed = np.abs(np.hypot(vn, ve) - st["v_l"][rows])
        slide = valid & ((d_course > g.heading_tolerance_deg) | (d_speed > g.speed_tolerance))
        st["core_done"][rows[~slide]] = True
        if slide.any():
            sl = ripe[slide]
            ticks = np.arange(max(0, i_tick - ring + 1), i_tick + 1)
            dist = st["hist_d"][w[sl]][:, ticks % ring]
            within = (ticks[None, :] > start[sl][:, None]) & (dist < eps)
            first = ticks[np.argmax(within, axis=1)]
            some = within.any(axis=1)
            start[sl] = np.where(some, first, start[sl])
            cand[sl] = np.where(some, times[first], np.nan)
    st["cand"][w] = cand
    st["hold_start"][w] = start


# ---------------------------------------------------------------------------- flight


OUT_FIELDS = KINEMATIC_FLOWN


def fly(
    s: Scenario,
    p: dict[str, np.ndarray],
    part: dict[str, np.ndarray],
    rate_hz: float,
) -> dict[str, np.ndarray]:
    """Fly every feasible, non-scalar sample of the plan `p` (ideal.plan of the chunk `part`)
    through the kinematic closed loop. Returns arrays of OUT_FIELDS and `reached` (nan / False
    for samples not flown), and `scalar`: the samples left to the scalar path (turn-ins among
    obstacles)."""
    g, f = s.guidance, s.follower
    n_all = part["leader_x0"].size
    out = {name: np.full(n_all, np.nan) for name in OUT_FIELDS}
    out["reached"] = np.zeros(n_all, dtype=bool)
    out["scalar"] = np.zeros(n_all, dtype=bool)
    idx = np.nonzero(p["feasible"] & ~p["scalar"])[0]
    if idx.size and s.obstacles:
        # The core moves the obstacles into the frame of every plan it makes after the start
        # (Engagement._scenario_now: from the arc's end of a turn-in, at the turn's end);
        # ideal.plan takes one scenario's obstacles for the whole chunk, so the samples planned
        # from an arc's end are flown by the scalar path.
        heading, airspeed = start_state(s, p, part, idx)
        plan0 = engagement_start(s, p, part, idx, heading, airspeed)[0]
        out["scalar"][idx[plan0["after_turn"]]] = True
        idx = idx[~plan0["after_turn"]]
    if idx.size == 0:
        return out

    eps, r, kv, lead = g.position_tolerance, g.speed_advantage, g.kv, g.lead_distance
    stall, vmax, r_min = f.stall_speed, f.max_speed, f.min_turn_radius
    b_psi, b_va = g.heading_gain, g.airspeed_gain
    chi = math.radians(s.leader_course_deg)
    c, sn = math.cos(chi), math.sin(chi)

    # Per-sample constants (compacted with the state).
    x_l0 = part["leader_x0"][idx]
    y_l0 = part["leader_y0"][idx]
    v_l = part["leader_speed"][idx]
    fc = part["forward_clearance"][idx]
    lc = part["lateral_clearance"][idx]
    y_f = p["y_final"][idx]  # the simulator's (the plan simulate_kinematic is given)
    t_f = p["engagement_time"][idx]
    wn = part["wind_north"][idx]
    we = part["wind_east"][idx]
    m = idx.size

    # Start state (simulate_kinematic), and the core's engagement at t = 0 from its first fix.
    heading, airspeed = start_state(s, p, part, idx)
    plan0, turn, t_plan, path_start = engagement_start(s, p, part, idx, heading, airspeed)
    vn0 = airspeed * np.cos(heading) + wn
    ve0 = airspeed * np.sin(heading) + we
    has_turn, course1 = turn[0], turn[1]

    # heading_for_course's guards (max(V_a, 1e-6), asin's domain) can only act when the stall
    # speed is ~0, the airspeed loop overshoots (b_Va dt > 1) or the wind reaches the stall speed.
    guards = bool(
        stall <= 1e-3
        or b_va * (1.0 / rate_hz) / max(1, round((1.0 / rate_hz) / PHYSICS_DT)) > 1.0
        or np.max(np.hypot(wn, we)) >= 0.999 * stall
    )
    air = (r_min, stall, vmax, b_psi, b_va, guards)
    tick = 1.0 / rate_hz
    steps = max(1, round(tick / PHYSICS_DT))
    dt = tick / steps
    horizon = t_f * 1.5 + 30.0
    n_ticks = np.ceil(horizon / tick).astype(np.int64)

    # Row 0 of the trace: the start state.
    vx, vy = vn0 * c + ve0 * sn, vn0 * sn - ve0 * c
    vg_prev = np.hypot(vx, vy)
    replan = g.replan
    obstacles = [(o.x, o.y, o.radius) for o in s.obstacles]

    state = {
        "x_l0": x_l0,
        "y_l0": y_l0,
        "v_l": v_l,
        "fc": fc,
        "lc": lc,
        "y_f": y_f,
        "t_f": t_f,
        "wn": wn,
        "we": we,
        "heading": heading,
        "airspeed": airspeed,
        "north": np.zeros(m),
        "east": np.zeros(m),
        "n_ticks": n_ticks,
        "course_prev": np.arctan2(vx, vy),
        "vg_prev": vg_prev,
        "d_prev": np.hypot(x_l0 - fc, y_f),
        "max_turn": np.zeros(m),
        "min_vg": vg_prev.copy(),
        "max_vg": vg_prev.copy(),
        "min_va": airspeed.copy(),
        "max_kappa": np.full(m, -np.inf),
        "dcourse_prev": np.zeros(m),
        "term": np.full(m, np.nan),
        "arrival": np.full(m, np.nan),
        "live": np.ones(m, dtype=bool),
        "idx": idx,
        # The core's engagement (_Engaged): its plan's path in its frame (a frame is its
        # origin: o_n, o_e; o_x its X coordinate), the turn, the arrival instant it keeps.
        "path_k": np.array(plan0["k"]),
        "path_yf": np.array(plan0["y_final"]),
        "o_n": np.zeros(m),
        "o_e": np.zeros(m),
        "o_x": np.zeros(m),
        "turning": has_turn.copy(),
        "course1": course1,
        "path_start": path_start,
        "t_plan": t_plan,
        # The core's arrival test (replan only: it ends the re-anchoring).
        "core_done": np.zeros(m, dtype=bool),
        "cand": np.full(m, np.nan),
        "hold_start": np.full(m, -1, dtype=np.int64),
        "last_d": np.full(m, np.nan),
        # eng.k_ratio: last re-anchoring's pursuit-corrected k' / k' (nan: None), a warm start.
        "k_ratio": np.full(m, np.nan),
        # eng.reanchored_k: the k last flown re-anchored (nan: None), kept past t_plan.
        "re_k": np.full(m, np.nan),
    }
    cs = (c, sn)
    _use_plan(
        state,
        slice(None),
        plan0["k"],
        plan0["y_final"],
        plan0["origin_n"],
        plan0["origin_e"],
        path_start,
        cs,
    )

    # The follower's fixes for its line fit and the hold window (replan only): a ring of the
    # last ticks (fix positions and the core's closing distance at each).
    ring = 0
    if replan:
        window = max(FOLLOWER_WINDOW, g.arrival_hold)
        ring = int(math.ceil(window * rate_hz)) + 8
        state["hist_n"] = np.zeros((m, ring))
        state["hist_e"] = np.zeros((m, ring))
        state["hist_d"] = np.full((m, ring), np.inf)
    times = np.arange(int(n_ticks.max()) + 2) * tick  # the fixes' times, i_tick * tick

    def finish(sel, t_last, t_before):
        """Write the outputs of the samples `sel` whose last row is at t_last."""
        st = state
        dx = t_last - t_before
        kap = np.abs(st["dcourse_prev"][sel] / dx) / np.maximum(st["vg_prev"][sel], 1e-6)
        kap = np.maximum(st["max_kappa"][sel], kap)
        term_ = np.where(np.isnan(st["term"][sel]), st["d_prev"][sel], st["term"][sel])
        arr = st["arrival"][sel]
        reached = ~np.isnan(arr)
        j = st["idx"][sel]
        out["engagement_time_actual"][j] = arr
        out["reached"][j] = reached
        out["terminal_error"][j] = term_
        out["terminal_distance"][j] = np.where(reached, eps, st["d_prev"][sel])
        out["max_turn_rate_deg_s"][j] = st["max_turn"][sel]
        out["min_speed"][j] = st["min_vg"][sel]
        out["max_speed"][j] = st["max_vg"][sel]
        out["min_airspeed"][j] = st["min_va"][sel]
        out["max_curvature"][j] = kap

    t_rows = [0.0]  # the trace's time column, common to all samples
    i_tick = 0
    while True:
        st = state
        t = i_tick * tick

        # ---- guidance: Engagement._setpoint at `now` = t
        turning = st["turning"]
        if turning.any():
            ending = turning & (t >= st["path_start"])
            if ending.any():
                end_turn(st, ending, t, s, part, cs)
                turning = st["turning"]
            any_turning = bool(turning.any())
        else:
            any_turning = False
        x_l0, v_l, fc, y_f, t_f = st["x_l0"], st["v_l"], st["fc"], st["y_f"], st["t_f"]
        wn, we = st["wn"], st["we"]
        heading, airspeed, north, east = st["heading"], st["airspeed"], st["north"], st["east"]
        # In the core's frame (EngagementFrame.to_frame of the fix and of the leader's estimate).
        dn_, de_ = north - st["o_n"], east - st["o_e"]
        x = dn_ * c + de_ * sn
        y = dn_ * sn - de_ * c
        x_d = ((x_l0 + v_l * t) - st["o_x"]) - fc
        path_k, path_yf = st["path_k"], st["path_yf"]
        path_x0 = path_y0 = None
        if replan:
            slot = i_tick % ring
            st["hist_n"][:, slot] = north
            st["hist_e"][:, slot] = east
            t_plan = st["t_plan"]
            # (the core's REANCHOR_HOLD_S: no new k' in the last second before t_plan)
            redo = (~st["core_done"]) & (t < t_plan - REANCHOR_HOLD_S) & (np.abs(path_yf - y) > eps)
            if any_turning:
                redo &= ~turning
            if redo.any():
                x_slot_tf = x_d + v_l * (t_plan - t)
                k_needed = reanchored_k(x_slot_tf, x, y, path_yf, eps)
                # The fix's ground velocity (FixedWingState.ground_velocity): v tau of lag.
                lag = (
                    np.hypot(airspeed * np.cos(heading) + wn, airspeed * np.sin(heading) + we)
                    / b_psi
                )
                k_re = pursuit_corrected_k(k_needed, lead, lag, k_needed * st["k_ratio"])
                with np.errstate(divide="ignore", invalid="ignore"):
                    ratio = np.where(np.isfinite(k_re) & (k_needed > 0.0), k_re / k_needed, np.nan)
                st["k_ratio"] = np.where(redo, ratio, st["k_ratio"])
                if obstacles:
                    k_re, redo = _allowed_in_frame(
                        k_re, redo, st, obstacles, x, y, path_yf, (c, sn), g.obstacle_test
                    )
                st["re_k"] = np.where(redo, k_re, st["re_k"])
                path_k = np.where(redo, k_re, path_k)
                path_x0 = np.where(redo, x, 0.0)
                path_y0 = np.where(redo, y, 0.0)
            # In the last second and past t_plan, not yet arrived: the last re-anchored k,
            # through where it is now.
            past = (
                (~st["core_done"]) & (t >= t_plan - REANCHOR_HOLD_S) & (np.abs(path_yf - y) > eps)
                & np.isfinite(st["re_k"])
            )
            if any_turning:
                past &= ~turning
            if past.any():
                k_past = st["re_k"]
                if obstacles:
                    k_past, past = _allowed_in_frame(
                        k_past, past, st, obstacles, x, y, path_yf, (c, sn), g.obstacle_test
                    )
                path_k = np.where(past, k_past, path_k)
                x0_now = np.zeros(x.shape) if path_x0 is None else path_x0
                y0_now = np.zeros(x.shape) if path_y0 is None else path_y0
                path_x0 = np.where(past, x, x0_now)
                path_y0 = np.where(past, y, y0_now)
        if path_x0 is None:
            path_x0 = path_y0 = np.zeros(x.shape)
        psi, vg_cmd = track_command(
            path_yf,
            path_y0,
            path_k,
            path_x0,
            x,
            y,
            x_d,
            np.maximum(v_l, 0.1),
            r,
            kv,
            lead,
            stall,
            vmax,
        )
        course = (psi + chi) - math.pi / 2.0
        if any_turning:
            # The turn-in holds turn.course1 at the law's ground speed on the planned path.
            course = np.where(turning, st["course1"], course)
        va_cmd = airspeed_for_ground_velocity(vg_cmd, course, wn, we)
        va_cmd = np.minimum(np.maximum(va_cmd, stall), vmax)
        # The Setpoint's course_deg = degrees(course) % 360, back in radians (a multiple of
        # 360 deg off at the very edge of the interval changes nothing: every use is periodic).
        deg = course * DEG
        course_cmd = (deg - 360.0 * np.floor(deg * (1.0 / 360.0))) * RAD
        if replan:
            _core_arrival_step(st, x, y, x_d, t, i_tick, g, chi, times, ring, cs)

        # ---- airframe: RK4 substeps with the simulator's arrival test (its own frame: the
        # origin at the follower's start, the plan it was given)
        sin_c, cos_c = np.sin(course_cmd), np.cos(course_cmd)
        cross_num = wn * sin_c - we * cos_c
        va_c = np.minimum(np.maximum(va_cmd, stall), vmax)
        px = north * c + east * sn
        py = north * sn - east * c
        arrival = st["arrival"]
        for j in range(steps):
            t0 = t + j * dt

            north, east, heading, airspeed, dh = airframe_step(
                north, east, heading, airspeed, course_cmd, cross_num, va_c, wn, we, dt, air
            )
            turn_rate = dh
            nx = north * c + east * sn
            ny = north * sn - east * c
            t1 = t0 + dt
            prev_x = ((x_l0 + v_l * t0) - fc) - px
            prev_y = y_f - py
            cur_x = ((x_l0 + v_l * t1) - fc) - nx
            cur_y = y_f - ny
            new, frac = simulator_arrival(prev_x, prev_y, cur_x, cur_y, eps, np.isnan(arrival))
            if new.any():
                arrival = np.where(new, t0 + frac * dt, arrival)
            px, py = nx, ny

        # ---- the trace row at t + tick
        t_row = t + tick
        vn = airspeed * np.cos(heading) + wn
        ve = airspeed * np.sin(heading) + we
        vx, vy = vn * c + ve * sn, vn * sn - ve * c
        course_row = np.arctan2(vx, vy)
        vg = np.hypot(vx, vy)
        d = np.hypot((x_l0 + v_l * t_row) - fc - px, y_f - py)
        dd = course_row - st["course_prev"]
        # np.unwrap's step: dd where |dd| < pi, else dd wrapped into [-pi, pi].
        dcourse = np.where(np.abs(dd) < math.pi, dd, wrap_pi(dd))
        t_before = t_rows[-1]
        if len(t_rows) >= 2:
            # np.gradient's second-order interior formula at the previous row.
            h1, h2 = t_before - t_rows[-2], t_row - t_before
            a_ = -h2 / (h1 * (h1 + h2))
            c_ = h1 / (h2 * (h1 + h2))
            kap = np.abs(-a_ * st["dcourse_prev"] + c_ * dcourse) / np.maximum(st["vg_prev"], 1e-6)
            st["max_kappa"] = np.maximum(st["max_kappa"], kap)
        tf_in = np.isnan(st["term"]) & (t_before <= t_f) & (t_f < t_row)
        if tf_in.any():
            slope_d = (d - st["d_prev"]) / (t_row - t_before)
            st["term"] = np.where(tf_in, slope_d * (t_f - t_before) + st["d_prev"], st["term"])
        st["max_turn"] = np.maximum(st["max_turn"], np.abs(turn_rate * DEG))
        st["min_vg"] = np.minimum(st["min_vg"], vg)
        st["max_vg"] = np.maximum(st["max_vg"], vg)
        st["min_va"] = np.minimum(st["min_va"], airspeed)
        st.update(
            heading=heading,
            airspeed=airspeed,
            north=north,
            east=east,
            arrival=arrival,
            course_prev=course_row,
            vg_prev=vg,
            d_prev=d,
            dcourse_prev=dcourse,
        )
        t_rows.append(t_row)

        # ---- finished samples: held HOLD_AFTER_ARRIVAL s after arrival, or at the horizon
        done = st["live"] & (
            (~np.isnan(arrival) & (t_row > arrival + HOLD_AFTER_ARRIVAL))
            | (i_tick + 1 >= st["n_ticks"])
        )
        if done.any():
            finish(np.nonzero(done)[0], t_row, t_before)
            st["live"] = st["live"] & ~done
            n_live = int(np.count_nonzero(st["live"]))
            if n_live == 0:
                break
            if n_live < 0.9 * st["live"].size:
                keep = st["live"]
                for key, v in list(st.items()):
                    st[key] = v[keep]
        i_tick += 1
    return out


def airframe_step(north, east, heading, airspeed, course_cmd, cross_num, va_c, wn, we, dt, air):
    """fixed_wing.step for every sample: classical RK4 of fixed_wing.derivatives with the
    command held, course-over-ground reference. cross_num = w_n sin(chi_c) - w_e cos(chi_c),
    the numerator of heading_for_course, is the same at every stage of the tick."""
    r_min, stall, vmax, b_psi, b_va, exact_guards = air

    def deriv(h, a, out):
        """fixed_wing.derivatives into out = (p_n', p_e', psi', V_a') (the altitude loop is
        idle); written in place, the four stages side by side for one combination below."""
        if exact_guards:
            cr = np.minimum(np.maximum(cross_num / np.maximum(a, 1e-6), -1.0), 1.0)
        else:
            # Airspeed never below stall_speed > 1e-3 (a stage value lies between the state's
            # and the command's: b_Va dt <= 1) and crosswind below it: both guards of
            # heading_for_course are the identity here, and cost two array operations each.
            cr = cross_num / a
        # wrap(wrap(chi_c + asin(cr)) - h) = wrap(chi_c + asin(cr) - h): one wrap, not two.
        limit = a / r_min
        tr = b_psi * wrap_pi((course_cmd + np.arcsin(cr)) - h)
        np.maximum(-limit, np.minimum(limit, tr), out=out[2])
        np.multiply(a, np.cos(h), out=out[0])
        out[0] += wn
        np.multiply(a, np.sin(h), out=out[1])
        out[1] += we
        np.subtract(va_c, a, out=out[3])
        out[3] *= b_va

    half = dt / 2
    k = np.empty((4, 4) + heading.shape)
    deriv(heading, airspeed, k[0])
    deriv(heading + half * k[0, 2], airspeed + half * k[0, 3], k[1])
    deriv(heading + half * k[1, 2], airspeed + half * k[1, 3], k[2])
    deriv(heading + dt * k[2, 2], airspeed + dt * k[2, 3], k[3])
    # (k1 + 2 k2 + 2 k3 + k4) / 6 as fixed_wing.step sums it, for the four rates at once.
    d = (k[0] + 2 * k[1] + 2 * k[2] + k[3]) / 6.0
    return (
        north + dt * d[0],
        east + dt * d[1],
        wrap_pi(heading + dt * d[2]),
        np.minimum(np.maximum(airspeed + dt * d[3], stall), vmax),
        d[2],
    )


def _core_arrival_step(st, x, y, x_d, t, i_tick, g, chi, times, ring, cs):
    """The core's side of one tick under `replan`, for the samples whose re-anchoring has not
    ended: the closing distance (core_distance, the follower's LineFit of the fixes within
    FOLLOWER_WINDOW s of the newest, the same float test as LineFit.add's cut), the arrival
    test (arrival_test) once their turn is flown, and the distance kept for the next tick's
    interpolation (eng.last_distance). Until the arrival: past t_plan the core keeps the last
    re-anchored k while it has not arrived (Engagement._setpoint), so the test goes on."""
    watch = np.nonzero(~st["core_done"])[0]
    if watch.size == 0:
        return
    eps = g.position_tolerance
    first = max(int(np.searchsorted(times[: i_tick + 1], t - FOLLOWER_WINDOW)), i_tick - ring + 1)

    def fit(rows):
        if i_tick + 1 - first < 5:
            return None
        w = fit_weights(times[first : i_tick + 1])
        cols = np.arange(first, i_tick + 1) % ring
        # Summed column by column (not a BLAS product): each sample's sum in the same order
        # whatever the other samples of its chunk, so results do not depend on the chunking.
        hn, he = st["hist_n"][rows], st["hist_e"][rows]
        fn = np.zeros(rows.size)
        fe = np.zeros(rows.size)
        for wj, cj in zip(w.tolist(), cols.tolist(), strict=True):
            fn += wj * hn[:, cj]
            fe += wj * he[:, cj]
        return fn, fe, i_tick + 1 - first, float(times[i_tick] - times[first])

    d = core_distance(st, watch, x, y, x_d, eps, fit, cs)
    st["hist_d"][watch, i_tick % ring] = d
    after = ~st["turning"][watch]
    if after.any():
        arrival_test(st, watch[after], d[after], t, i_tick, g, chi, times, ring)
    st["last_d"][watch] = d
