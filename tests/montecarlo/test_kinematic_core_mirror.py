"""The vectorised loop's copies of the engagement core's methods, each against the core itself
(kinematic.py mirrors them so that the flights agree; these check the pieces directly, where
the flight comparison of test_vectorised_kinematic.py sees them only through arrivals):

- engagement_start / plan_with_turn / engage_times against Engagement._engage fed as
  simulate_kinematic feeds it (the turn-in onto the path's initial heading, or none);
- arrival_test / held_velocity against Engagement._arrival_test on synthetic approaches
  (candidates, passes through the slot, windows slid on a course or speed mismatch);
- pursuit_corrected_k against law.pursuit_corrected_k (cold and warm starts, the k left as
  given at or below 2 L and when infinite), tick after tick with the warm start kept as
  Engagement._setpoint keeps it (eng.k_ratio);
- reanchored_allowed against obstacles.reanchored_allowed (clear, blocked and replaced by the
  nearest clear k, blocked with no clear k).
"""

import math

import numpy as np

from companion.core.engagement import (
    Engagement,
    EngagementSettings,
    FollowerFix,
    FollowerMode,
    FollowerWind,
    LeaderFix,
    _Engaged,
)
from companion.core.estimator import Fix, LineEstimate
from companion.guidance import law
from companion.guidance import obstacles as core_obstacles
from companion.guidance.frame import EngagementFrame
from companion.guidance.law import TrackPath
from companion.guidance.plan import make_plan
from companion.offline.montecarlo import ideal
from companion.offline.montecarlo.kinematic import (
    FOLLOWER_WINDOW,
    arrival_test,
    end_turn,
    engagement_start,
    pursuit_corrected_k,
    reanchored_allowed,
    start_state,
)
from companion.offline.montecarlo.settings import draw, parse_section, sample_scenario
from sitl_stub.models.fixed_wing import FixedWingState

from .test_vectorised_kinematic import SHORT, _config

RATE = 20.0
TICK = 1.0 / RATE


def _core_engaged(s, heading: float, airspeed: float):
    """Engagement after its first setpoint, fed as simulate_kinematic feeds it: the leader
    flying for a second before the start, the follower in GUIDED, then both fixes at t = 0."""
    frame = EngagementFrame(0.0, 0.0, math.radians(s.leader_course_deg))
    leader = make_plan(s).leader

    def leader_fix(t):
        n, e = frame.to_local(leader.x(t), s.leader_y0)
        vn, ve = frame.vector_to_local(leader.velocity(t), 0.0)
        return Fix(t, n, e, -100.0, vn, ve)

    core = Engagement(
        s, EngagementSettings(rate_hz=RATE, leader_timeout=5.0, follower_timeout=5.0)
    )
    for i in range(-int(RATE), 0):
        core.handle(LeaderFix(leader_fix(i * TICK)))
    core.handle(FollowerMode(-TICK, "GUIDED", True))
    core.handle(FollowerWind(-TICK, s.wind_north, s.wind_east))
    core.handle(LeaderFix(leader_fix(0.0)))
    vn, ve = FixedWingState(0.0, 0.0, -100.0, heading, airspeed).ground_velocity(
        s.wind_north, s.wind_east
    )
    core.handle(FollowerFix(Fix(0.0, 0.0, 0.0, -100.0, vn, ve)))
    return core


def _start_cases(cfg, campaign, n, seed):
    samples = draw(cfg, campaign, n, seed)
    s = cfg.scenario
    p = ideal.plan(
        s, samples["leader_x0"], samples["leader_y0"], samples["leader_speed"],
        samples["forward_clearance"], samples["lateral_clearance"], samples["engagement_time"],
    )
    idx = np.nonzero(p["feasible"] & ~p["scalar"])[0]
    heading, airspeed = start_state(s, p, samples, idx)
    plan, turn, t_plan, path_start = engagement_start(s, p, samples, idx, heading, airspeed)
    return samples, idx, heading, airspeed, plan, turn, t_plan, path_start


def test_engagement_start_is_the_cores_turn_in():
    seen = {"turn": 0, "straight_after_turn_infeasible": 0, "within_1_deg": 0}
    light_wind = {
        key: v
        for key, v in dict(SHORT, wind_speed=[0.0, 0.6]).items()
        if key not in ("initial_heading_deg", "initial_speed")
    }
    cases = [
        (*_config(), 80, 21),
        # The path's own heading at the start, in light wind: the course differs from the
        # path's initial heading by the wind's drift only, often by less than MIN_TURN_DEG.
        (_config(path_defaults=True)[0], parse_section(light_wind), 40, 22),
    ]
    for cfg, campaign, n, seed in cases:
        samples, idx, heading, airspeed, plan, turn, t_plan, path_start = _start_cases(
            cfg, campaign, n, seed
        )
        has_turn, course1, duration, _, _ = turn
        for j, i in enumerate(idx):
            core = _core_engaged(sample_scenario(cfg, samples, int(i)), heading[j], airspeed[j])
            eng = core.engaged
            assert eng is not None, core.end_reason
            assert bool(has_turn[j]) == (eng.turn is not None), (i, core.start_notes)
            note = core.start_notes[0]
            if eng.turn is not None:
                seen["turn"] += 1
                assert math.isclose(course1[j], eng.turn.course1, abs_tol=1e-9)
                assert math.isclose(duration[j], eng.turn.duration, abs_tol=1e-9)
            elif "is not planned" in note:
                seen["straight_after_turn_infeasible"] += 1
            elif "measured course" in note:
                seen["within_1_deg"] += 1
            assert math.isclose(t_plan[j], eng.t0 + eng.engagement_time, abs_tol=1e-6)
            assert math.isclose(path_start[j], eng.path_start, abs_tol=1e-9)
            assert math.isclose(plan["k"][j], eng.plan.k, rel_tol=1e-9)
            assert math.isclose(plan["y_final"][j], eng.plan.y_final, abs_tol=1e-9)
            assert math.isclose(plan["origin_n"][j], eng.frame.origin_north, abs_tol=1e-9)
            assert math.isclose(plan["origin_e"][j], eng.frame.origin_east, abs_tol=1e-9)
    assert all(count > 0 for count in seen.values()), seen


def _approach(rng, n_ticks, eps, v_l):
    """A synthetic approach to the slot: a closing distance that dips under eps_p, wanders up
    to ~2.5 eps_p (some passes) and settles, and fixes whose velocity mismatch with the leader
    (along +North at v_l) decays, so that held windows first fail and then hold."""
    t = np.arange(n_ticks) * TICK
    t_cross = rng.uniform(0.5, 2.0)
    wobble = rng.uniform(0.0, 2.0) * np.sin(2 * math.pi * t / rng.uniform(0.4, 1.5)) ** 2
    d = eps * np.where(
        t < t_cross,
        1.0 + 2.0 * (t_cross - t),
        0.5 + wobble * np.exp(-(t - t_cross) / rng.uniform(0.5, 3.0)),
    )
    dv = rng.uniform(0.0, 0.02) * np.exp(-t / rng.uniform(0.3, 2.0))
    dc = rng.uniform(-0.3, 0.3) * math.pi / 180 * np.exp(-t / rng.uniform(0.3, 2.0))
    north = np.cumsum((v_l + dv) * np.cos(dc)) * TICK
    east = np.cumsum((v_l + dv) * np.sin(dc)) * TICK
    return t, d, north, east


def test_arrival_test_is_the_cores():
    cfg, _ = _config(guidance=dict(arrival_hold=0.5, speed_tolerance=0.001))
    s = cfg.scenario
    g = s.guidance
    eps, v_l = g.position_tolerance, 12.0
    plan = make_plan(s)
    est = LineEstimate(0.0, 0.0, 0.0, 0.0, v_l, 0.0, 0.0)  # the leader due North
    rng = np.random.default_rng(5)
    m, n_ticks = 60, 160
    paths = [_approach(rng, n_ticks, eps, v_l) for _ in range(m)]
    times = paths[0][0]

    # The core, one Engagement per approach.
    core_arrival = np.full(m, -1)
    core_cand = np.full((n_ticks, m), np.nan)
    for j, (t, d, north, east) in enumerate(paths):
        core = Engagement(s)
        frame = EngagementFrame(0.0, 0.0, 0.0)
        eng = _Engaged(0.0, plan, frame, TrackPath(1e12, plan.y_final), 100.0, 10.0)
        for i in range(n_ticks):
            fix = Fix(float(t[i]), float(north[i]), float(east[i]), -100.0, v_l, 0.0)
            if eng.arrival is None:
                core._arrival_test(eng, float(t[i]), fix, est, float(d[i]))
                if eng.arrival is not None:
                    core_arrival[j] = i
            eng.last_distance = (float(t[i]), float(d[i]))
            core_cand[i, j] = np.nan if eng.candidate is None else eng.candidate

    # The copy, all approaches at once, as the flight calls it.
    ring = int(math.ceil(max(FOLLOWER_WINDOW, g.arrival_hold) * RATE)) + 8
    st = {
        "cand": np.full(m, np.nan),
        "hold_start": np.full(m, -1, dtype=np.int64),
        "last_d": np.full(m, np.nan),
        "core_done": np.zeros(m, dtype=bool),
        "hist_n": np.zeros((m, ring)),
        "hist_e": np.zeros((m, ring)),
        "hist_d": np.full((m, ring), np.inf),
        "v_l": np.full(m, v_l),
    }
    vec_arrival = np.full(m, -1)
    for i in range(n_ticks):
        slot = i % ring
        st["hist_n"][:, slot] = [p[2][i] for p in paths]
        st["hist_e"][:, slot] = [p[3][i] for p in paths]
        d = np.array([p[1][i] for p in paths])
        w = np.nonzero(~st["core_done"])[0]
        st["hist_d"][w, slot] = d[w]
        arrival_test(st, w, d[w], float(times[i]), i, g, 0.0, times, ring)
        vec_arrival[w[st["core_done"][w]]] = i
        st["last_d"][w] = d[w]
        before = (core_arrival == -1) | (i < core_arrival)  # nan (no candidate) alike
        np.testing.assert_allclose(st["cand"][before], core_cand[i][before], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(vec_arrival, core_arrival)
    # The approaches exercise every branch: arrivals, passes (a candidate dropped), slides.
    assert (core_arrival >= 0).sum() > m // 3
    dropped = np.isnan(core_cand[1:]) & ~np.isnan(core_cand[:-1])
    moved = ~np.isnan(core_cand[1:]) & ~np.isnan(core_cand[:-1]) & (
        core_cand[1:] != core_cand[:-1]
    )
    assert dropped.any() and moved.any()


def test_end_turn_is_the_cores():
    """After the turn the follower is not where the arc was predicted (the autopilot's turn is
    no perfect arc, the wind drifts it): both re-plan from where it is, or keep the first
    plan where the same instant is not achievable from exactly there (no slip after a
    turn-in: the arrival instant never moves)."""
    cfg, campaign = _config()
    samples, idx, heading, airspeed, plan, turn, t_plan, path_start = _start_cases(
        cfg, campaign, 60, 23
    )
    s = cfg.scenario
    has_turn, _, _, d_north, d_east = turn
    sel = np.nonzero(has_turn)[0]
    rng = np.random.default_rng(3)
    # Where the turn really ends: the predicted arc's end, off by up to 20 m.
    north = d_north[sel] + rng.uniform(-20.0, 20.0, sel.size)
    east = d_east[sel] + rng.uniform(-20.0, 20.0, sel.size)
    t_end = np.ceil(path_start[sel] / TICK) * TICK  # the first tick at or after path_start
    chi = math.radians(s.leader_course_deg)
    st = {
        "turning": np.ones(sel.size, dtype=bool),
        "t_plan": t_plan[sel].copy(),
        "x_l0": samples["leader_x0"][idx[sel]],
        "y_l0": samples["leader_y0"][idx[sel]],
        "v_l": samples["leader_speed"][idx[sel]],
        "fc": samples["forward_clearance"][idx[sel]],
        "lc": samples["lateral_clearance"][idx[sel]],
        "north": north,
        "east": east,
        "idx": idx[sel],
        "path_k": plan["k"][sel].copy(),
        "path_yf": plan["y_final"][sel].copy(),
        "o_n": plan["origin_n"][sel].copy(),
        "o_e": plan["origin_e"][sel].copy(),
        "o_x": np.zeros(sel.size),
        "path_start": path_start[sel].copy(),
    }
    seen = {"replanned": 0, "kept": 0}
    for t in np.unique(t_end):
        end_turn(st, t_end == t, float(t), s, samples, (math.cos(chi), math.sin(chi)))
    for j, jj in enumerate(sel):
        i = int(idx[jj])
        sc = sample_scenario(cfg, samples, i)
        core = _core_engaged(sc, heading[jj], airspeed[jj])
        eng = core.engaged
        frame = EngagementFrame(0.0, 0.0, chi)
        leader = make_plan(sc).leader
        n_ticks = int(round(t_end[j] / TICK))
        for k in range(1, n_ticks + 1):
            n_, e_ = frame.to_local(leader.x(k * TICK), sc.leader_y0)
            vn, ve = frame.vector_to_local(leader.velocity(k * TICK), 0.0)
            core.handle(LeaderFix(Fix(k * TICK, n_, e_, -100.0, vn, ve)))
        before = (eng.t0 + eng.engagement_time, eng.plan)
        core.handle(FollowerFix(Fix(n_ticks * TICK, north[j], east[j], -100.0, 10.0, 0.0)))
        assert eng.turn is None
        if eng.plan is before[1]:
            seen["kept"] += 1
            assert st["path_start"][j] == path_start[jj]
        else:
            seen["replanned"] += 1
            assert math.isclose(st["path_start"][j], eng.path_start, abs_tol=1e-9)
            assert math.isclose(st["path_k"][j], eng.plan.k or 1e12, rel_tol=1e-9)
            assert math.isclose(st["path_yf"][j], eng.plan.y_final, abs_tol=1e-9)
            assert math.isclose(st["o_n"][j], eng.frame.origin_north, abs_tol=1e-9)
            assert math.isclose(st["o_e"][j], eng.frame.origin_east, abs_tol=1e-9)
        assert eng.t0 + eng.engagement_time == before[0]
        assert math.isclose(st["t_plan"][j], eng.t0 + eng.engagement_time, abs_tol=1e-6)
    assert all(count > 0 for count in seen.values()), seen


def test_pursuit_corrected_k_is_the_laws():
    rng = np.random.default_rng(5)
    lead = 30.0
    n = 400
    k_needed = rng.uniform(20.0, 800.0, n)  # below 2 L = 60 m too: returned as given
    k_needed[:5] = [math.inf, 60.0, 2.0 * lead + 1e-9, 1e4, 1e6]
    lag = rng.uniform(0.0, 12.0, n)  # v tau: up to 24 m/s with b_psi = 2 / s
    guess = np.where(rng.random(n) < 0.5, np.nan, k_needed * rng.uniform(0.6, 1.4, n))
    got = pursuit_corrected_k(k_needed, lead, lag, guess)
    want = np.array([
        law.pursuit_corrected_k(
            float(kn), lead, float(lg), None if math.isnan(gs) else float(gs)
        )
        for kn, lg, gs in zip(k_needed, lag, guess, strict=True)
    ])
    assert np.isinf(got[0]) and got[1] == 60.0 and (k_needed <= 2 * lead).sum() > 10
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0.0)
    # The correction is no identity where it applies: the pursuit's chord and lag matter.
    corrected = np.isfinite(k_needed) & (k_needed > 2 * lead)
    assert np.all(np.abs(got[corrected] - k_needed[corrected]) > 1e-6)
    # What it solves: the corrected path's pursuit decays the gap as k_needed would.
    back = [law.pursuit_decay_length(float(k), lead, float(lg)) for k, lg in
            zip(got[corrected], lag[corrected], strict=True)]
    np.testing.assert_allclose(back, k_needed[corrected], rtol=1e-8)


def test_pursuit_corrected_k_warm_started_tick_after_tick_as_the_core_does():
    # k' shrinks as the follower closes in; the warm start is last tick's k_corrected / k'
    # (eng.k_ratio), None before the first re-anchoring.
    lead, ticks, m = 30.0, 200, 8
    rng = np.random.default_rng(6)
    k_needed = np.linspace(400.0, 40.0, ticks)[None, :] * rng.uniform(0.5, 2.0, (m, 1))
    lag = rng.uniform(2.0, 8.0, (m, ticks))
    want = np.empty((m, ticks))
    for i in range(m):
        ratio = None
        for j in range(ticks):
            kn, lg = float(k_needed[i, j]), float(lag[i, j])
            k = law.pursuit_corrected_k(kn, lead, lg, kn * ratio if ratio is not None else None)
            ratio = k / kn if math.isfinite(k) and kn > 0.0 else None
            want[i, j] = k
    got = np.empty((m, ticks))
    ratio_vec = np.full(m, np.nan)
    for j in range(ticks):
        got[:, j] = pursuit_corrected_k(k_needed[:, j], lead, lag[:, j], k_needed[:, j] * ratio_vec)
        ratio_vec = got[:, j] / k_needed[:, j]
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0.0)


def test_reanchored_allowed_is_the_obstacles_module():
    rng = np.random.default_rng(7)
    n = 300
    x_c = rng.uniform(-50.0, 300.0, n)
    y_c = rng.uniform(-40.0, 40.0, n)
    y_f = np.where(rng.random(n) < 0.5, 60.0, -60.0)
    k = rng.uniform(20.0, 400.0, n)
    obstacles = [(150.0, 20.0, 12.0), (260.0, -35.0, 15.0), (400.0, 0.0, 30.0)]
    cols = [(np.full(n, ox), np.full(n, oy), r) for ox, oy, r in obstacles]
    got_k, clear = reanchored_allowed(k, cols, x_c, y_c, y_f, exact=False)
    outcomes = {"as given": 0, "replaced": 0, "none": 0}
    for i in range(n):
        want = core_obstacles.reanchored_allowed(
            float(k[i]), tuple(core_obstacles.Obstacle(*o) for o in obstacles),
            float(x_c[i]), float(y_c[i]), float(y_f[i]),
        )
        assert clear[i] == (want is not None), i
        if want is None:
            outcomes["none"] += 1
            continue
        assert math.isclose(float(got_k[i]), want, rel_tol=1e-12), i
        outcomes["as given" if want == k[i] else "replaced"] += 1
    assert min(outcomes.values()) > 0, outcomes
