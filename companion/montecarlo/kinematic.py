"""The kinematic closed loop vectorised with numpy across engagements.

The scalar campaign flies each engagement through `simulate.simulate_kinematic`: the service's
own engagement core (engagement.py) computes one setpoint per guidance tick with the law of
guidance/law.py, and sitl_stub's Beard-McLain model (sitl_stub/models/fixed_wing.py) integrates
the follower between ticks. This module runs the same closed loop for a whole chunk of
engagements at once, one numpy operation per step of the scalar code, so that every sample
gives the same answer as its scalar flight (tests/montecarlo/test_vectorised_kinematic.py:
arrival within 1e-6 s and the same verdict on 550 random samples):

- Guidance, per tick and per sample, as Engagement._setpoint does it: the virtual target on the
  exponential path [1] at lead distance R (law.project and law.virtual_target, with their
  Newton iterations and their per-sample early exits), the along-track speed [19] and ground
  speed [46] clamped to [stall, max], the wind triangle [47]-[48] for the airspeed command,
  the course through degrees % 360 as the Setpoint carries it; re-anchoring of the path
  (guidance.md section 10) while `replan` is set, until the core's own arrival.
- The leader's line fit: the leader of a campaign flies a straight line at constant speed, so
  the core's least-squares line through its fixes *is* that line (to rounding); the guidance
  uses x_l(t) = x_l0 + v_l t directly.
- The core's arrival (`core_arrival` below), which only matters with `replan` (it ends the
  re-anchoring): the closing distance on the raw fix, and below 10 eps_p + 1 m on the follower's
  fitted track (LineFit, 3 s window, evaluated at the newest fix), under eps_p.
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

from ..guidance.scenario import Scenario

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
    if s.leader_accel != 0.0:
        # The core plans a constant-speed leader from a 2 s line fit through accelerating
        # fixes: that fit lags the parabola, and only the scalar core reproduces it.
        return "an accelerating leader (scenario.leader_accel != 0)"
    if s.guidance.k is not None:
        return "a fixed k (guidance.k)"
    return None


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
    xp = x.copy()
    live = np.ones(x.shape, dtype=bool)
    for _ in range(6):
        ex = amp * _exp(-(xp - x0) / k)
        yp = yf - ex
        d1 = ex / k
        d2 = -d1 / k
        g = (xp - x) + (yp - y) * d1
        h = 1.0 + d1 * d1 + (yp - y) * d2
        live &= h > 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            step = g / h
        xp = np.where(live, xp - step, xp)
        live &= ~(np.abs(step) < 1e-9)
        if not live.any():
            break
    return xp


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
        live = np.ones(sel.size, dtype=bool)
        for _ in range(6):
            yt = _path_y(yfs, amps, ks, x0s, t)
            f = (t - xs) ** 2 + (yt - ys) ** 2 - lead * lead
            df = 2.0 * (t - xs) + 2.0 * (yt - ys) * _path_dy(amps, ks, x0s, t)
            live &= df > 1e-9
            with np.errstate(divide="ignore", invalid="ignore"):
                step = f / df
            t = np.where(live, t - step, t)
            live &= ~(np.abs(step) < 1e-9)
            if not live.any():
                break
        xt[sel] = t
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


def core_arrival(distance_raw, fit_north, fit_east, frame, x_d, y_f, eps, n_fixes):
    """Engagement._setpoint's arrival test: the closing distance on the raw fix, replaced near
    the slot (< FIT_NEAR eps_p + 1 m, with >= 5 fixes) by the one on the fitted follower track;
    arrived when it is under eps_p. fit_north/east: the fitted position (only read where near).
    """
    c, s = frame
    near = (distance_raw < FIT_NEAR * eps + 1.0) & (n_fixes >= 5)
    xs = fit_north * c + fit_east * s
    ys = fit_north * s - fit_east * c
    d = np.where(near, np.hypot(x_d - xs, y_f - ys), distance_raw)
    return d < eps


# ---------------------------------------------------------------------------- flight


OUT_FIELDS = (
    "engagement_time_actual",
    "terminal_error",
    "terminal_distance",
    "max_turn_rate_deg_s",
    "min_speed",
    "max_speed",
    "min_airspeed",
    "max_curvature",
)


def fly(
    s: Scenario,
    p: dict[str, np.ndarray],
    part: dict[str, np.ndarray],
    rate_hz: float,
) -> dict[str, np.ndarray]:
    """Fly every feasible, non-scalar sample of the plan `p` (ideal.plan of the chunk `part`)
    through the kinematic closed loop. Returns arrays of OUT_FIELDS and `reached` (nan / False
    for samples not flown)."""
    g, f = s.guidance, s.follower
    n_all = part["leader_x0"].size
    out = {name: np.full(n_all, np.nan) for name in OUT_FIELDS}
    out["reached"] = np.zeros(n_all, dtype=bool)
    idx = np.nonzero(p["feasible"] & ~p["scalar"])[0]
    if idx.size == 0:
        return out

    eps, fc_all, r, kv, lead = (
        g.position_tolerance,
        part["forward_clearance"],
        g.speed_advantage,
        g.kv,
        g.lead_distance,
    )
    stall, vmax, r_min = f.stall_speed, f.max_speed, f.min_turn_radius
    b_psi, b_va = g.heading_gain, g.airspeed_gain
    chi = math.radians(s.leader_course_deg)
    c, sn = math.cos(chi), math.sin(chi)

    # Per-sample constants (compacted with the state).
    x_l0 = part["leader_x0"][idx]
    v_l = part["leader_speed"][idx]
    fc = fc_all[idx]
    y_f = p["y_final"][idx]
    k = p["k"][idx]
    t_f = p["engagement_time"][idx]
    wn = part["wind_north"][idx]
    we = part["wind_east"][idx]
    m = idx.size
    zeros = np.zeros(m)

    # Start state (simulate_kinematic): heading and airspeed given or from the path.
    hd = part["initial_heading_deg"][idx]
    psi_path = math.pi / 2.0 - np.arctan(y_f / k)
    heading = np.where(np.isnan(hd), (psi_path + chi) - math.pi / 2.0, hd * RAD)
    spd = part["initial_speed"][idx]
    if np.isnan(spd).any():
        course0, vg0 = track_command(
            y_f, zeros, k, zeros, zeros, zeros, x_l0 - fc, v_l, r, kv, lead, 0.0, math.inf
        )
        va0 = airspeed_for_ground_velocity(vg0, (course0 + chi) - math.pi / 2.0, wn, we)
        spd = np.where(np.isnan(spd), va0, spd)
    airspeed = np.minimum(np.maximum(spd, stall), vmax)
    north = np.zeros(m)
    east = np.zeros(m)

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
    vn0 = airspeed * np.cos(heading) + wn
    ve0 = airspeed * np.sin(heading) + we
    vx, vy = vn0 * c + ve0 * sn, vn0 * sn - ve0 * c
    course_prev = np.arctan2(vx, vy)
    vg_prev = np.hypot(vx, vy)
    d_prev = np.hypot(x_l0 - fc, y_f)
    max_turn = np.zeros(m)
    min_vg = vg_prev.copy()
    max_vg = vg_prev.copy()
    min_va = airspeed.copy()
    max_kappa = np.full(m, -np.inf)
    dcourse_prev = zeros.copy()
    term = np.full(m, np.nan)
    arrival = np.full(m, np.nan)
    replan = g.replan
    core_done = np.zeros(m, dtype=bool)  # the core's own arrival (ends re-anchoring)
    live = np.ones(m, dtype=bool)

    # The follower's fixes for its line fit (replan only): a ring of the last ticks.
    ring = 0
    if replan:
        ring = int(math.ceil(FOLLOWER_WINDOW * rate_hz)) + 4
        hist_n = np.zeros((m, ring))
        hist_e = np.zeros((m, ring))
    hist_t: list[float] = []

    state = {
        "x_l0": x_l0, "v_l": v_l, "fc": fc, "y_f": y_f, "k": k, "t_f": t_f, "wn": wn, "we": we,
        "heading": heading, "airspeed": airspeed, "north": north, "east": east,
        "n_ticks": n_ticks, "course_prev": course_prev, "vg_prev": vg_prev, "d_prev": d_prev,
        "max_turn": max_turn, "min_vg": min_vg, "max_vg": max_vg, "min_va": min_va,
        "max_kappa": max_kappa, "dcourse_prev": dcourse_prev, "term": term,
        "arrival": arrival, "core_done": core_done, "live": live, "idx": idx,
    }
    if replan:
        state["hist_n"], state["hist_e"] = hist_n, hist_e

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
        x_l0, v_l, fc, y_f, k, t_f = st["x_l0"], st["v_l"], st["fc"], st["y_f"], st["k"], st["t_f"]
        wn, we = st["wn"], st["we"]
        heading, airspeed, north, east = st["heading"], st["airspeed"], st["north"], st["east"]
        t = i_tick * tick

        # ---- guidance: Engagement._setpoint at `now` = t
        x = north * c + east * sn
        y = north * sn - east * c
        x_l = x_l0 + v_l * t
        x_d = x_l - fc
        path_k, path_x0, path_y0 = k, 0.0, 0.0
        if replan:
            slot = i_tick % ring
            st["hist_n"][:, slot] = north
            st["hist_e"][:, slot] = east
            hist_t.append(t)
            t_plan = t_f
            redo = (~st["core_done"]) & (t < t_plan) & (np.abs(y_f - y) > eps)
            if redo.any():
                x_slot_tf = x_d + v_l * (t_plan - t)
                k_re = reanchored_k(x_slot_tf, x, y, y_f, eps)
                path_k = np.where(redo, k_re, k)
                path_x0 = np.where(redo, x, 0.0)
                path_y0 = np.where(redo, y, 0.0)
        if np.ndim(path_x0) == 0:
            path_x0 = np.full(x.shape, path_x0)
            path_y0 = np.full(x.shape, path_y0)
        psi, vg_cmd = track_command(
            y_f, path_y0, path_k, path_x0, x, y, x_d, np.maximum(v_l, 0.1), r, kv, lead,
            stall, vmax,
        )
        course = (psi + chi) - math.pi / 2.0
        va_cmd = airspeed_for_ground_velocity(vg_cmd, course, wn, we)
        va_cmd = np.minimum(np.maximum(va_cmd, stall), vmax)
        # The Setpoint's course_deg = degrees(course) % 360, back in radians (a multiple of
        # 360 deg off at the very edge of the interval changes nothing: every use is periodic).
        deg = course * DEG
        course_cmd = (deg - 360.0 * np.floor(deg * (1.0 / 360.0))) * RAD
        if replan:
            _core_arrival_step(st, x, y, x_d, y_f, eps, (c, sn), hist_t, ring, i_tick)

        # ---- airframe: RK4 substeps with the simulator's arrival test
        sin_c, cos_c = np.sin(course_cmd), np.cos(course_cmd)
        cross_num = wn * sin_c - we * cos_c
        va_c = np.minimum(np.maximum(va_cmd, stall), vmax)
        px = x
        py = y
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
            kap = np.abs(-a_ * st["dcourse_prev"] + c_ * dcourse) / np.maximum(
                st["vg_prev"], 1e-6
            )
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
            heading=heading, airspeed=airspeed, north=north, east=east, arrival=arrival,
            course_prev=course_row, vg_prev=vg, d_prev=d, dcourse_prev=dcourse,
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


def _core_arrival_step(st, x, y, x_d, y_f, eps, frame, hist_t, ring, i_tick):
    """Engagement._setpoint's arrival for the `replan` re-anchoring: the fit of the fixes
    within FOLLOWER_WINDOW s of the newest (the same float test as LineFit.add's cut)."""
    pending = ~st["core_done"]
    if not pending.any():
        return
    distance_raw = np.hypot(x_d - x, y_f - y)
    near = pending & (distance_raw < FIT_NEAR * eps + 1.0)
    arrived = pending & (distance_raw < eps)
    cut = hist_t[-1] - FOLLOWER_WINDOW
    first = len(hist_t) - 1
    while first > 0 and not (hist_t[first - 1] < cut) and len(hist_t) - first < ring:
        first -= 1
    if near.any() and len(hist_t) - first >= 5:
        times = np.array(hist_t[first:])
        w = fit_weights(times)
        cols = np.arange(first, len(hist_t)) % ring
        sel = np.nonzero(near)[0]
        # Summed column by column (not a BLAS product): each sample's sum in the same order
        # whatever the other samples of its chunk, so results do not depend on the chunking.
        hn, he = st["hist_n"][sel], st["hist_e"][sel]
        fn = np.zeros(sel.size)
        fe = np.zeros(sel.size)
        for wj, cj in zip(w.tolist(), cols.tolist(), strict=True):
            fn += wj * hn[:, cj]
            fe += wj * he[:, cj]
        hit = core_arrival(
            distance_raw[sel], fn, fe, frame, x_d[sel], y_f[sel], eps, np.full(sel.size, 5)
        )
        arrived[sel] = hit
        arrived &= pending
    st["core_done"] = st["core_done"] | arrived
