"""The pure method of guidance.md section 11: per-follower plans, T, S, assignment, refusals."""

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from companion.config import load
from companion.guidance.formation import (
    FollowerSpec,
    FormationSettings,
    follower_scenario,
    ideal_positions,
    plan_formation,
    planned_k,
    ranked_assignments,
)
from companion.guidance.plan import make_plan
from companion.guidance.scenario import FollowerLimits
from companion.guidance.separation import Track, separation, separation_at
from companion.offline.simulate import simulate_ideal

from .conftest import CONFIGS, ROOT

LIMITS = FollowerLimits(25.0, 8.0, 30.0)


def _v4(path="v4.toml"):
    cfg = load(CONFIGS / path)
    return cfg.scenario, [f.spec() for f in cfg.followers], cfg.formation


# --------------------------------------------------------------------- per follower, T


def test_first_follower_at_the_origin_gets_the_one_follower_plan():
    base, specs, settings = _v4()
    fplan = plan_formation(base, specs, settings)
    assert fplan.feasible, fplan.refusal
    # v4's first follower is the paper's Case 2 follower: its plan is make_plan's own.
    case2 = make_plan(load(ROOT / "configs/paper/case2.toml").scenario)
    assert fplan.followers[0].plan.scenario == case2.scenario
    assert fplan.followers[0].plan == case2
    assert fplan.followers[0].plan.k == pytest.approx(case2.k, rel=1e-12)


def test_common_set_is_the_intersection_of_each_followers_own_set():
    base, specs, settings = _v4("obstacle.toml")
    fplan = plan_formation(base, specs, settings)
    own = [make_plan(follower_scenario(base, s, "min")).feasible_engagement_time for s in specs]
    expected = own[0]
    for t in own[1:]:
        expected = expected.intersect(t)
    assert fplan.common_set == expected
    assert len(expected.intervals) == 2  # the obstacle's gap survives the intersection
    assert fplan.feasible and fplan.engagement_time == 65.0
    assert all(fp.plan.engagement_time == 65.0 for fp in fplan.followers)
    assert fplan.arrival_spread_s == 0.0


def test_requested_time_outside_one_followers_set_names_that_follower():
    base, specs, settings = _v4("obstacle.toml")
    fplan = plan_formation(base, specs, replace(settings, engagement_time=100.0))
    assert not fplan.feasible
    assert fplan.binding == ("follower 2",)
    assert "[42.186 s, 69.699 s] U [169.995 s, inf)" in fplan.refusal


def test_min_is_the_lowest_common_time_when_separation_holds():
    base, specs, settings = _v4()
    fplan = plan_formation(base, specs, replace(settings, engagement_time="min"))
    assert fplan.feasible
    assert fplan.engagement_time == pytest.approx(fplan.common_set.lower, abs=1e-12)
    # the binding follower is the one with the largest t_f,min: the (50, 50) slot here
    mins = [make_plan(follower_scenario(base, s, "min")).engagement_time_min for s in specs]
    assert fplan.engagement_time == pytest.approx(max(mins), abs=1e-9)


# --------------------------------------------------------------- trajectories and S


def test_planned_trajectory_is_the_ideal_simulators():
    base, specs, settings = _v4()
    fplan = plan_formation(base, specs, settings)
    for fp in fplan.followers:
        run = simulate_ideal(fp.plan)
        x, y = ideal_positions(fp.plan, fp.spec, planned_k(fp.plan, 100.0), run.trace.t)
        assert np.max(np.abs(x - (run.trace.x + fp.spec.x0))) < 1e-9
        assert np.max(np.abs(y - (run.trace.y + fp.spec.y0))) < 1e-9


def _two(bx=-20.0, by=150.0):
    # follower 2 crosses the leader's track to its left slot; follower 3 comes the other way
    return [FollowerSpec(2, 25.0, -25.0, LIMITS), FollowerSpec(3, 25.0, 25.0, LIMITS, bx, by)]


def _brute_min(fplan_or_plans, specs, base, t_f, hold=10.0):
    """Closest approach of every pair from simulate_ideal's own traces (an independent path)."""
    plans = [make_plan(follower_scenario(base, s, t_f)) for s in specs]
    runs = [simulate_ideal(p, sample_dt=0.005, t_end=t_f + hold) for p in plans]
    t = runs[0].trace.t
    pos = [(r.trace.x + s.x0, r.trace.y + s.y0) for r, s in zip(runs, specs, strict=True)]
    leader = (base.leader_x0 + base.leader_speed * t, np.full_like(t, base.leader_y0))
    pos = [leader] + pos
    best = math.inf
    for a, b in itertools.combinations(pos, 2):
        best = min(best, float(np.min(np.hypot(a[0] - b[0], a[1] - b[1]))))
    return best


def test_separation_set_boundary_is_where_the_closest_approach_meets_d_min():
    base = load(ROOT / "configs/paper/case2.toml").scenario
    specs = _two()
    s = FormationSettings(engagement_time="min", min_separation=15.0)
    fplan = plan_formation(base, specs, s)
    assert fplan.feasible
    ((lo, hi),) = fplan.separation_feasible.intervals
    assert lo == pytest.approx(fplan.common_set.lower)
    assert hi < fplan.separation_window[1]  # a boundary inside T, found by bisection
    # on either side of the boundary the independent brute force agrees with S
    assert _brute_min(None, specs, base, hi - 0.01) >= 15.0 - 1e-3
    assert _brute_min(None, specs, base, hi + 0.01) < 15.0
    late = plan_formation(base, specs, replace(s, engagement_time=hi + 5.0))
    assert not late.feasible
    assert set(late.binding) == {"follower 2", "follower 3"}
    assert f"[{lo:.3f} s, {hi:.3f} s]" in late.refusal


def test_refusal_reports_the_true_closest_approach():
    base, specs, settings = _v4("crossing.toml")
    fplan = plan_formation(base, specs, settings)
    assert not fplan.feasible
    assert fplan.binding == ("follower 2", "follower 4")
    c = fplan.planned_separation.closest
    assert c.distance == pytest.approx(_brute_min(None, specs, base, 100.0), abs=0.05)
    # they meet on the leader's track line, mid-way between their starts (by symmetry)
    assert c.y == pytest.approx(100.0, abs=0.5)
    assert "follower 2 and follower 4 come within" in fplan.refusal
    assert f"t = {c.time:.2f} s" in fplan.refusal


def test_without_the_separation_check_the_crossing_is_accepted():
    """What the check prevents: the same request passes T alone and collides."""
    base, specs, settings = _v4("crossing.toml")
    unchecked = plan_formation(base, specs, replace(settings, check_separation=False))
    assert unchecked.feasible
    assert unchecked.planned_separation.distance < settings.min_separation
    assert "separation NOT checked (test-only override)" in unchecked.warnings


def test_slots_closer_than_d_min_are_refused_statically():
    base = load(ROOT / "configs/paper/case2.toml").scenario
    specs = [FollowerSpec(2, 25.0, 25.0, LIMITS), FollowerSpec(3, 30.0, 30.0, LIMITS, -5, -5)]
    fplan = plan_formation(base, specs, FormationSettings(engagement_time=100.0))
    assert not fplan.feasible
    assert fplan.binding == ("slot of follower 2", "slot of follower 3")
    assert "7.07 m apart" in fplan.refusal


# ------------------------------------------------------------------------ assignment


def test_auto_assignment_undoes_the_crossing():
    base, specs, settings = _v4("crossing-auto.toml")
    fplan = plan_formation(base, specs, settings)
    assert fplan.feasible, fplan.refusal
    by_sysid = {fp.spec.sysid: fp.spec.slot for fp in fplan.followers}
    assert by_sysid[2] == (25.0, 25.0) and by_sysid[4] == (25.0, -25.0)
    assert fplan.planned_separation.distance >= settings.min_separation


@settings(max_examples=60, deadline=None)
@given(
    st.integers(2, 5).flatmap(
        lambda n: st.lists(
            st.lists(st.integers(0, 20), min_size=n, max_size=n), min_size=n, max_size=n
        )
    )
)
def test_murty_ranks_every_assignment_in_cost_order(rows):
    cost = np.array(rows, dtype=float)
    n = len(rows)
    ranked = list(ranked_assignments(cost))
    brute = sorted(
        (sum(cost[i, p[i]] for i in range(n)), p) for p in itertools.permutations(range(n))
    )
    assert [round(t, 9) for _, t in ranked] == [round(t, 9) for t, _ in brute]
    assert sorted(a for a, _ in ranked) == sorted(p for _, p in brute)


def test_murty_skips_forbidden_entries():
    big = 1e15
    cost = np.array([[1.0, big], [big, 1.0]])
    assert [a for a, _ in ranked_assignments(cost)] == [(0, 1)]


# ------------------------------------------------------------------------ separation


def test_closest_approach_of_straight_tracks_matches_the_closed_form():
    # a: (0, 0) + (10, 0) t; b: (100, 30) + (-8, 1) t: CPA at t* = -(r.v)/|v|^2
    t = np.arange(0.0, 20.0 + 1e-9, 0.5)
    a = Track("a", 10.0 * t, 0.0 * t)
    b = Track("b", 100.0 - 8.0 * t, 30.0 + 1.0 * t)
    r0, v = np.array([100.0, 30.0]), np.array([-18.0, 1.0])
    t_star = -float(r0 @ v) / float(v @ v)
    d_star = float(np.linalg.norm(r0 + v * t_star))
    rep = separation(t, [a, b], 40.0)
    c = rep.closest
    assert c.time == pytest.approx(t_star, abs=1e-9)
    assert c.distance == pytest.approx(d_star, abs=1e-9)
    assert c.x == pytest.approx(0.5 * (10 * t_star + 100 - 8 * t_star), abs=1e-9)
    assert not rep.ok and rep.breaches == (c,)
    d = np.hypot(100.0 - 18.0 * t, 30.0 + t)
    assert c.first_breach == t[np.argmax(d < 40.0)]


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.tuples(*[st.floats(-50.0, 50.0) for _ in range(6)]), min_size=2, max_size=6),
    st.floats(1.0, 60.0),
)
def test_every_pair_in_a_report_is_that_pair_measured_alone(coeffs, limit):
    """The vectorised report over n tracks agrees, pair by pair, with the pair on its own; its
    refined minimum is never above the sampled one (refining may only lower the estimate)."""
    t = np.linspace(0.0, 10.0, 41)
    tracks = [
        Track(f"v{n}", a + b * t + c * t * t / 10.0, d + e * t + f * t * t / 10.0)
        for n, (a, b, c, d, e, f) in enumerate(coeffs)
    ]
    rep = separation(t, tracks, limit)
    for p in rep.pairs:
        ta, tb = (next(tr for tr in tracks if tr.name == name) for name in p.pair)
        alone = separation(t, [ta, tb], limit).pairs[0]
        assert alone == p
        sampled = float(np.min(np.hypot(ta.x - tb.x, ta.y - tb.y)))
        assert p.distance <= sampled + 1e-12
        assert (p.first_breach is None) == (sampled >= limit)


@settings(max_examples=40, deadline=None)
@given(st.tuples(*[st.floats(-100.0, 100.0) for _ in range(4)]), st.floats(-20.0, 20.0))
@example(r_v=(1.0, 0.0, -4.0, 0.0), vy=0.0)  # CPA between the first two samples: argmin = 0
def test_refined_minimum_is_exact_for_straight_tracks(r_v, vy):
    """Relative motion linear in t: d^2 is a parabola, so the refinement is the exact CPA."""
    rx, ry, vx, _ = r_v
    t = np.linspace(0.0, 10.0, 21)
    rep = separation(t, [Track("a", 0 * t, 0 * t), Track("b", rx + vx * t, ry + vy * t)], 1.0)
    v2 = vx * vx + vy * vy
    t_star = min(max(-(rx * vx + ry * vy) / v2, 0.0), 10.0) if v2 > 0 else 0.0
    exact = math.hypot(rx + vx * t_star, ry + vy * t_star)
    assert rep.closest.distance == pytest.approx(exact, abs=1e-6)


def test_one_sample_is_a_live_instant():
    t = np.array([12.0])
    tracks = [
        Track("leader", np.array([0.0]), np.array([0.0])),
        Track("follower 2", np.array([3.0]), np.array([4.0])),
        Track("follower 3", np.array([30.0]), np.array([40.0])),
    ]
    rep = separation(t, tracks, 10.0)
    assert [round(p.distance, 12) for p in rep.pairs] == [5.0, 50.0, 45.0]
    assert rep.closest.pair == ("leader", "follower 2") and rep.closest.time == 12.0
    assert rep.closest.first_breach == 12.0 and not rep.ok


def test_separation_at_one_instant_names_the_pair():
    rep = separation_at(
        3.5,
        {"leader": (0.0, 0.0), "follower 2": (-20.0, -20.0), "follower 3": (-28.0, -26.0)},
        15.0,
    )
    assert rep.closest.pair == ("follower 2", "follower 3")
    assert rep.closest.distance == pytest.approx(10.0) and rep.closest.time == 3.5
    assert [b.pair for b in rep.breaches] == [("follower 2", "follower 3")]
    # the plain-float live path gives what the array path gives over one sample
    names = ("leader", "follower 2", "follower 3")
    xs, ys = (0.0, -20.0, -28.0), (0.0, -20.0, -26.0)
    tracks = [Track(n, np.array([x]), np.array([y])) for n, x, y in zip(names, xs, ys, strict=True)]
    assert rep == separation(np.array([3.5]), tracks, 15.0, refine=False)


@settings(max_examples=15, deadline=None)
@given(
    by=st.floats(120.0, 260.0),
    bx=st.floats(-45.0, 0.0),
    t_f=st.floats(50.0, 120.0),
)
@example(by=124.0, bx=0.0, t_f=51.0)  # paths through one point: d ~ 0, where sqrt magnifies
def test_planned_closest_approach_matches_an_independent_brute_force(by, bx, t_f):
    """The planner's d_ij (0.05 s samples, refined) against simulate_ideal's traces at 5 ms.

    Compared in d^2 (m^2): the sampling error of either side is an error in d^2 (at most
    v_rel^2 dt^2 / 4 for the brute force: 2.5e-3 m^2 at 20 m/s), which near d = 0 is a large
    error in d but near d_min (15 m) a tiny one (1e-4 m).
    """
    base = load(ROOT / "configs/paper/case2.toml").scenario
    specs = _two(bx, by)
    fplan = plan_formation(
        base, specs, FormationSettings(engagement_time=t_f, check_separation=False)
    )
    if not fplan.feasible:  # outside T for this geometry: nothing to compare
        return
    planned = fplan.planned_separation.distance
    brute = _brute_min(None, specs, base, t_f)
    assert planned**2 == pytest.approx(brute**2, abs=0.01)


def test_fewer_than_two_vehicles_is_trivially_separated():
    rep = separation(np.array([0.0]), [Track("a", np.zeros(1), np.zeros(1))], 10.0)
    assert rep.ok and rep.distance == math.inf and rep.closest is None
