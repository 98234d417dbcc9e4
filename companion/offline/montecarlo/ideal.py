"""The ideal model [22]-[23] vectorised with numpy across engagements.

Same answers as `make_plan` + `simulate_ideal` sample by sample (tests/montecarlo checks a few
hundred: arrival within 1e-6 s), without a Python loop over samples:

- Plan (Algorithm 1 with the bounds of make_plan): k_min by [7] and [18] (the numeric branch
  of [18] by vectorised bisection); the catch-up bound of Algorithm 2 in closed form (below);
  the stall bound [37] in closed form; the follower's maximum speed in closed form where the
  ideal speed falls monotonically (constant-speed leader, follower behind its slot: the peak
  is at t = 0) and on make_plan's own 801-point envelope otherwise; obstacles by the square
  test [52] in closed form.
- Flight: e(t) is the exact solution of [23] (speed.error_after, written here elementwise); the
  closing distance hypot(e, Y e^(-x/k)) is strictly decreasing in time while v_fx > 0 (|e|
  falls, x grows), so its crossing of eps_p is unique and found by 64 bisection steps on
  [0, t_f + 10 s], to the float resolution. Maximum turn rate and speed extrema over the same
  horizon come from a 256-point grid refined by golden-section search in the best cell.

Catch-up bound in closed form: with leader travel s and Delta = s(t_f + tau) - s(t_f) (tau =
1e-4 s), the follower reaches x* by t_f + tau iff e(s_f + Delta) <= Delta, and e(s) = Delta at
s_th = r k_v (ln expm1(e0/k_v) - ln expm1(Delta/k_v)); with s_f = k ln(Y/eps_p) - e0 that is
k >= (s_th - Delta + e0) / ln(Y/eps_p).

Samples this module does not vectorise (follower on the track line, decelerating leader,
`obstacle_test = "exact"`, a follower whose along-track speed starts <= 0) are flagged
`scalar` for the caller to run through make_plan + simulate_ideal.
"""

from __future__ import annotations

import math

import numpy as np

from companion.guidance.path import CURV_CONST, SQRT2, k_min_heading
from companion.guidance.plan import RefusalCode
from companion.guidance.scenario import Scenario
from companion.offline.montecarlo.fields import IDEAL_FLOWN

TAU = 1e-4  # s, Algorithm 2's tolerance (plan._catch_up_bound)
HOLD = 10.0  # s simulated after t_f (simulate.HOLD_AFTER_ARRIVAL)
K_SEARCH_MAX = 1e6
GRID = 256
GOLDEN = 0.5 * (math.sqrt(5.0) - 1.0)
# make_plan's refusal codes (plan.RefusalCode) as the strings the per-sample arrays hold; the
# degenerate one (engagement_time) never occurs here: those samples go to the scalar path.
K_MIN, CATCH_UP, STALL, MAX_SPEED, OBSTACLES = (
    c.value
    for c in (
        RefusalCode.K_MIN,
        RefusalCode.CATCH_UP,
        RefusalCode.STALL,
        RefusalCode.MAX_SPEED,
        RefusalCode.OBSTACLES,
    )
)
REASONS = (K_MIN, CATCH_UP, STALL, MAX_SPEED, OBSTACLES)


# ---------------------------------------------------------------------------- pieces


def error_after(e0, travel, r, kv):
    """speed.error_after elementwise over arrays of e0 (broadcast against travel)."""
    z = np.asarray(e0, dtype=float) / kv
    decay = np.asarray(travel, dtype=float) / (r * kv)
    z, decay = np.broadcast_arrays(z, decay)
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        big = np.logaddexp(0.0, z - decay)
        pos = np.log1p(np.expm1(z) * np.exp(-decay))
        near = -decay + np.logaddexp(np.log(np.expm1(np.minimum(decay, 30.0))), z)
        out = np.where(z >= 0.0, np.where(z > 30.0, big, pos), np.where(decay < 30.0, near, pos))
    return kv * out


def travel(t, v, a):
    """Leader travel s(t) = v t + a t^2 / 2."""
    return v * t + 0.5 * a * t * t


def time_to_travel(distance, v, a):
    """timing.LeaderMotion.time_to_travel elementwise (a >= 0 here)."""
    d = np.maximum(distance, 0.0)
    if a == 0.0:
        return np.where(distance <= 0.0, 0.0, d / v)
    disc = v * v + 2.0 * a * d
    return np.where(distance <= 0.0, 0.0, 2.0 * d / (v + np.sqrt(disc)))


def _log_expm1(z):
    """ln(e^z - 1) for z > 0, stable for large z."""
    z = np.asarray(z, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return np.where(z > 30.0, z + np.log1p(-np.exp(-z)), np.log(np.expm1(z)))


def k_min_curvature(r_min: float, big_y):
    """path.k_min_curvature elementwise: closed form, else bisection of C(0) = 1/R_min."""
    big_y = np.asarray(big_y, dtype=float)
    closed = CURV_CONST * r_min
    out = np.full(big_y.shape, closed)
    num = (big_y > 0.0) & (closed > SQRT2 * big_y)
    if np.any(num):
        y = big_y[num]
        lo = SQRT2 * y
        hi = np.maximum(lo, np.sqrt(r_min * y)) * 1.0000001  # C(0) <= Y/k^2 <= 1/R_min there
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            c = mid * y / (mid * mid + y * y) ** 1.5
            above = c > 1.0 / r_min
            lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
        out[num] = 0.5 * (lo + hi)
    return out


def _path_speed(e, x, v_l, k, big_y, r, kv):
    v_fx = v_l + (v_l / r) * (1.0 - np.exp(-e / kv))
    slope = (big_y / k) * np.exp(-x / k)
    return v_fx * np.sqrt(1.0 + slope * slope), v_fx, slope


def max_speed_sampled(k, e0, big_y, f_c, x_l0, v, a, r, kv, eps, samples=801):
    """feasibility.speed_envelope(...).max_speed on make_plan's grid (plan._max_speed_bound)."""
    L = np.log(big_y / eps)
    t_end = time_to_travel(k * L + f_c - x_l0, v, a)
    t_end = np.where(np.isfinite(t_end), np.minimum(t_end, 1e5), 1e3)
    t = np.linspace(0.0, 1.0, samples)[None, :] * np.maximum(t_end, 1e-9)[:, None]
    s = travel(t, v[:, None], a)
    e = error_after(e0[:, None], s, r, kv)
    x = e0[:, None] + s - e
    speed, _, _ = _path_speed(e, x, (v[:, None] + a * t), k[:, None], big_y[:, None], r, kv)
    return speed.max(axis=1)


# ------------------------------------------------------------------------------ plan


def plan(s: Scenario, x_l0, y_l0, v, f_c, l_c, t_req) -> dict[str, np.ndarray]:
    """Algorithm 1 and make_plan's feasibility for every sample (t_req nan: "min")."""
    g, f = s.guidance, s.follower
    a = float(s.leader_accel)
    r, kv, eps = g.speed_advantage, g.kv, g.position_tolerance
    n = x_l0.size
    y_f = y_l0 - l_c
    sign = np.where(y_f < 0.0, -1.0, 1.0)
    big_y = np.abs(y_f)
    e0 = x_l0 - f_c
    scalar = big_y <= eps
    if a < 0.0 or (s.obstacles and g.obstacle_test == "exact"):
        scalar[:] = True
    yy = np.where(scalar, 1.0, big_y)  # placeholder geometry for the scalar samples
    L = np.log(yy / eps)

    k_psi = k_min_heading(eps, math.radians(g.heading_tolerance_deg))
    k_min = np.maximum(k_psi, k_min_curvature(f.min_turn_radius, yy))

    def t_of_k(k):
        return time_to_travel(k * L - e0, v, a)

    def catch_up(k_guess):
        """Smallest k with arrival lag <= tau (closed form; fixed point for a != 0)."""
        k = k_guess
        for _ in range(1 if a == 0.0 else 6):
            t_f = t_of_k(np.where(np.isfinite(k), k, k_min))
            delta = v * TAU if a == 0.0 else travel(t_f + TAU, v, a) - travel(t_f, v, a)
            with np.errstate(invalid="ignore"):
                s_th = r * kv * (_log_expm1(e0 / kv) - _log_expm1(delta / kv))
                k = np.where(e0 > delta, (s_th - delta + e0) / L, -np.inf)
        return k

    k_cu = catch_up(k_min)
    k_cu = np.where(k_cu > K_SEARCH_MAX, np.inf, k_cu)
    catch_lo = np.maximum(k_min, k_cu)

    # Stall [37] as plan._stall_bound: k <= q Y / sqrt(1 - q^2).
    if f.stall_speed <= 0.0:
        stall_lo, stall_hi = np.zeros(n), np.full(n, np.inf)
    else:
        with np.errstate(over="ignore", invalid="ignore"):
            q = (1.0 + r - np.exp(-e0 / kv)) * v / (r * f.stall_speed)
            hi = q * yy / np.sqrt(np.maximum(1.0 - q * q, 1e-300))
        stall_lo = np.where(q <= 0.0, np.inf, 0.0)
        stall_hi = np.where(q >= 1.0, np.inf, np.where(q <= 0.0, np.inf, hi))
    k_lo = np.maximum(np.maximum(k_min, catch_lo), stall_lo)

    # Obstacles, square test [52], in the mirrored frame.
    obs = []
    for o in s.obstacles:
        yo = sign * o.y
        left, right, bottom, top = o.x - o.radius, o.x + o.radius, yo - o.radius, yo + o.radius
        hind = ~((bottom >= yy) | (right <= 0.0) | (top <= 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            kl = np.where((left > 0.0) & (top < yy), -left / np.log(1.0 - top / yy), np.nan)
            ku = np.where(bottom > 0.0, -right / np.log(1.0 - bottom / yy), np.nan)
        obs.append((hind, kl, ku))

    def obstacles_ok(k):
        ok = np.ones(n, dtype=bool)
        for hind, kl, ku in obs:
            with np.errstate(invalid="ignore"):
                side = (k <= kl) | (k >= ku)  # nan compares False: that side is unavailable
            ok &= ~hind | side
        return ok

    def speed_ok(k, idx):
        """max speed <= v_max at k for samples idx (closed form where monotone)."""
        kk, ee = k[idx], e0[idx]
        v_fx0 = v[idx] + (v[idx] / r) * (1.0 - np.exp(-ee / kv))
        vmax = v_fx0 * np.sqrt(1.0 + (yy[idx] / kk) ** 2)
        gen = ~((a == 0.0) & (ee >= 0.0))
        if np.any(gen):
            sel = np.nonzero(gen)[0]
            i = idx[sel]
            vmax[sel] = max_speed_sampled(
                kk[sel], e0[i], yy[i], f_c[i], x_l0[i], v[i], a, r, kv, eps
            )
        return vmax <= f.max_speed

    # The max-speed lower bound (plan._max_speed_bound), needed as a k only for "min".
    live = ~scalar & np.isfinite(k_lo)
    ms_lo = k_lo.copy()
    want_min = np.isnan(t_req) if g.k is None else np.zeros(n, dtype=bool)
    need = np.nonzero(live & want_min)[0]
    if need.size:
        ok = speed_ok(np.where(live, k_lo, 1.0), need)
        bad = need[~ok]
        if bad.size:
            lo, hi = k_lo[bad].copy(), k_lo[bad] * 2.0
            for _ in range(60):  # bracket by doubling, as make_plan
                grow = ~speed_ok(_put(k_lo, bad, hi), bad) & (hi <= K_SEARCH_MAX)
                if not np.any(grow):
                    break
                lo, hi = np.where(grow, hi, lo), np.where(grow, hi * 2.0, hi)
            never = hi > K_SEARCH_MAX
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                fine = speed_ok(_put(k_lo, bad, mid), bad)
                lo, hi = np.where(fine, lo, mid), np.where(fine, mid, hi)
                if np.all((hi - lo) <= 1e-9 * hi):
                    break
            ms_lo[bad] = np.where(never, np.inf, hi)

    # The k of each sample.
    if g.k is not None:
        k = np.full(n, float(g.k))
    else:
        k_req = (x_l0 + travel(np.nan_to_num(t_req), v, a) - f_c) / L
        # "min": the smallest member of [ms_lo, stall_hi] minus the obstacles' gaps.
        lo_min = np.maximum(k_lo, ms_lo)
        cands = [lo_min] + [np.where(ku >= lo_min, ku, np.nan) for _, _, ku in obs]
        best = np.full(n, np.inf)
        for c in cands:
            good = np.isfinite(c) & (c <= stall_hi) & obstacles_ok(c)
            best = np.where(good & (c < best), c, best)
        k = np.where(want_min, best, k_req)

    # Feasibility of k, with the first bound it violates (make_plan's order).
    reason = np.full(n, "", dtype=object)
    kk = np.where(np.isfinite(k), k, np.nan)
    with np.errstate(invalid="ignore"):
        checks = [
            (K_MIN, ~(kk >= k_min)),
            (CATCH_UP, ~(kk >= catch_lo)),
            (STALL, ~((kk >= stall_lo) & (kk <= stall_hi))),
        ]
    for name, bad in checks:
        reason = np.where((reason == "") & bad, name, reason)
    pending = np.nonzero((reason == "") & ~scalar)[0]
    if pending.size:
        ok = speed_ok(np.where(np.isfinite(kk), kk, 1.0), pending)
        reason[pending[~ok]] = MAX_SPEED
    reason = np.where((reason == "") & ~obstacles_ok(kk), OBSTACLES, reason)
    if np.any(want_min):
        # An empty feasible set: name the bound that empties it (as plan._refusal_code does).
        empty = want_min & ~np.isfinite(k)
        named = np.where(
            ~np.isfinite(k_min),
            K_MIN,
            np.where(
                ~np.isfinite(catch_lo),
                CATCH_UP,
                np.where(
                    ~np.isfinite(stall_lo) | (stall_hi < np.maximum(k_lo, ms_lo)),
                    STALL,
                    np.where(~np.isfinite(ms_lo), MAX_SPEED, OBSTACLES),
                ),
            ),
        )
        reason = np.where(empty, named, reason)
    feasible = (reason == "") & ~scalar
    t_f = np.where(feasible, t_of_k(np.where(feasible, k, 1.0)), np.nan)
    return {
        "k": np.where(np.isfinite(k), k, np.nan),
        "k_min": k_min,
        "engagement_time": t_f,
        "feasible": feasible,
        "reason": reason,
        "scalar": scalar,
        "y_final": y_f,
        "big_y": big_y,
        "e0": e0,
    }


def _put(base, idx, values):
    out = np.array(base, dtype=float, copy=True)
    out[idx] = values
    return out


# ---------------------------------------------------------------------------- flight


def fly(s: Scenario, p: dict[str, np.ndarray], v, f_c) -> dict[str, np.ndarray]:
    """Arrival and flight statistics of the feasible samples of `p` (others: nan)."""
    g = s.guidance
    a = float(s.leader_accel)
    r, kv, eps = g.speed_advantage, g.kv, g.position_tolerance
    n = p["k"].size
    out = {name: np.full(n, np.nan) for name in IDEAL_FLOWN}
    out["reached"] = np.zeros(n, dtype=bool)
    out["scalar"] = p["scalar"].copy()
    idx = np.nonzero(p["feasible"])[0]
    if idx.size == 0:
        return out
    k, big_y, e0 = p["k"][idx], p["big_y"][idx], p["e0"][idx]
    vv, t_f = v[idx], p["engagement_time"][idx]
    v_fx0 = vv + (vv / r) * (1.0 - np.exp(-e0 / kv))
    nonmono = v_fx0 <= 0.0  # x would fall at first: the crossing may not be unique
    out["scalar"][idx[nonmono]] = True
    horizon = t_f + HOLD

    def state(t, sel=slice(None)):
        s_ = travel(t, vv[sel], a)
        e = error_after(e0[sel], s_, r, kv)
        x = e0[sel] + s_ - e
        return e, x

    def distance(t):
        e, x = state(t)
        return np.hypot(e, big_y * np.exp(-x / k))

    d_end = distance(horizon)
    reached = (d_end < eps) & ~nonmono
    lo, hi = np.zeros(idx.size), horizon.copy()
    for _ in range(64):
        mid = 0.5 * (lo + hi)
        below = distance(mid) < eps
        lo, hi = np.where(below, lo, mid), np.where(below, mid, hi)
    arrival = np.where(reached, hi, np.nan)
    d_tf = distance(t_f)

    # Extrema over [0, horizon] on a grid, refined in the best cell.
    def fields(t):
        kk, yy, ee, vl = (q[:, None] if t.ndim == 2 else q for q in (k, big_y, e0, vv))
        s_ = travel(t, vl, a)
        e = error_after(ee, s_, r, kv)
        x = ee + s_ - e
        speed, v_fx, slope = _path_speed(e, x, vl + a * t, kk, yy, r, kv)
        turn = np.degrees(np.abs((slope / kk) * v_fx / (1.0 + slope * slope)))
        return speed, turn, x

    tg = np.linspace(0.0, 1.0, GRID)[None, :] * horizon[:, None]
    speed_g, turn_g, x_g = fields(tg)

    def refine(values, which, sign):
        """Golden-section search for the extreme of sign * fields()[which] in the best cell."""

        def h(t):
            return sign * fields(t)[which]

        j = np.argmax(sign * values, axis=1)
        rows = np.arange(values.shape[0])
        best = sign * values[rows, j]
        lo_, hi_ = tg[rows, np.maximum(j - 1, 0)], tg[rows, np.minimum(j + 1, GRID - 1)]
        c = hi_ - GOLDEN * (hi_ - lo_)
        d = lo_ + GOLDEN * (hi_ - lo_)
        fc_, fd_ = h(c), h(d)
        for _ in range(40):
            left = fc_ > fd_
            hi_ = np.where(left, d, hi_)
            lo_ = np.where(left, lo_, c)
            c_new = np.where(left, hi_ - GOLDEN * (hi_ - lo_), d)
            d_new = np.where(left, c, lo_ + GOLDEN * (hi_ - lo_))
            fp = h(np.where(left, c_new, d_new))
            fc_, fd_ = np.where(left, fp, fd_), np.where(left, fc_, fp)
            c, d = c_new, d_new
        return sign * np.maximum(best, np.maximum(fc_, fd_))

    max_speed = refine(speed_g, 0, 1.0)
    min_speed = refine(speed_g, 0, -1.0)
    max_turn = refine(turn_g, 1, 1.0)
    # Curvature [9] peaks at x_Cmax [11] when that is on the flown part [0, x_end].
    x_end = x_g[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        x_c = 0.5 * k * np.log(2.0 * big_y * big_y / (k * k))

    def curv(x):
        u = big_y * np.exp(-x / k)
        return k * u / (k * k + u * u) ** 1.5

    inside = (x_c >= 0.0) & (x_c <= x_end)
    c_max = np.where(inside, CURV_CONST / k, np.maximum(curv(np.zeros_like(k)), curv(x_end)))

    ok = ~nonmono
    put = idx[ok]
    out["reached"][put] = reached[ok]
    out["engagement_time_actual"][put] = arrival[ok]
    out["terminal_error"][put] = d_tf[ok]
    out["terminal_distance"][put] = np.where(reached, eps, d_end)[ok]
    out["max_turn_rate_deg_s"][put] = max_turn[ok]
    out["min_speed"][put] = min_speed[ok]
    out["max_speed"][put] = max_speed[ok]
    out["max_curvature"][put] = c_max[ok]
    return out
