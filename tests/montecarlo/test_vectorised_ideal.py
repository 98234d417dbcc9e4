"""The vectorised ideal model against the scalar make_plan + simulate_ideal, sample by sample."""

import numpy as np
import pytest

from companion.config import from_dict
from companion.guidance.plan import make_plan
from companion.offline.montecarlo import ideal
from companion.offline.montecarlo.settings import draw, parse_section, sample_scenario
from companion.offline.simulate import simulate_ideal

OBSTACLES = [
    {"x": 125.0, "y": 85.0, "radius": 8.0},
    {"x": 200.0, "y": 55.0, "radius": 10.0},
    {"x": 400.0, "y": 35.0, "radius": 15.0},
]


def _variants(base):
    def v(mc, **sections):
        raw = {k: dict(t) if isinstance(t, dict) else t for k, t in base.items()}
        for name, table in sections.items():
            raw[name] = table if isinstance(table, list) else dict(raw.get(name, {}), **table)
        raw["montecarlo"] = mc
        return raw

    return {
        "case2": (v(dict(base["montecarlo"])), False),
        "catch_up_and_max_speed": (
            v(
                {
                    "leader_x0": [20.0, 400.0],
                    "leader_y0": [50.0, 400.0],
                    "engagement_time": [20.0, 200.0],
                },
                follower={"max_speed": 14.0},
            ),
            False,
        ),
        "obstacles_accelerating_leader": (
            v(
                {"leader_x0": [10.0, 300.0], "engagement_time": [30.0, 250.0]},
                scenario={"leader_accel": 0.01},
                obstacles=OBSTACLES,
            ),
            False,
        ),
        "min_wide_geometry": (
            v(
                {
                    "leader_x0": [-5.0, 900.0],
                    "leader_y0": [-150.0, 150.0],
                    "leader_speed": [8.0, 16.0],
                    "engagement_time": "min",
                }
            ),
            True,
        ),
        "min_max_speed_bound": (
            v(
                {"leader_x0": [23.0, 30.0], "leader_y0": [50.0, 400.0], "engagement_time": "min"},
                follower={"max_speed": 14.0},
            ),
            True,
        ),
        "min_obstacles": (
            v(
                {"leader_x0": [10.0, 300.0], "leader_y0": [60.0, 140.0], "engagement_time": "min"},
                scenario={"leader_accel": 0.01},
                obstacles=OBSTACLES,
            ),
            True,
        ),
        "min_numeric_curvature_branch": (
            v(
                {"leader_y0": [25.5, 40.0], "leader_x0": [25.0, 40.0], "engagement_time": "min"},
                follower={"min_turn_radius": 300.0},
            ),
            True,
        ),
    }


@pytest.mark.parametrize(
    "name",
    [
        "case2",
        "catch_up_and_max_speed",
        "obstacles_accelerating_leader",
        "min_wide_geometry",
        "min_max_speed_bound",
        "min_obstacles",
        "min_numeric_curvature_branch",
    ],
)
def test_vectorised_matches_scalar(case2_raw, name):
    raw, is_min = _variants(case2_raw)[name]
    campaign = parse_section(raw.pop("montecarlo"))
    cfg = from_dict(raw)
    # make_plan costs ~70 ms with obstacles (it also runs the exact test): fewer samples there.
    n = 40 if cfg.scenario.obstacles else 200
    s = draw(cfg, campaign, n, seed=7)
    p = ideal.plan(
        cfg.scenario,
        s["leader_x0"],
        s["leader_y0"],
        s["leader_speed"],
        s["forward_clearance"],
        s["lateral_clearance"],
        s["engagement_time"],
    )
    fl = ideal.fly(cfg.scenario, p, s["leader_speed"], s["forward_clearance"])
    compared = 0
    for i in range(n):
        assert not fl["scalar"][i]
        plan = make_plan(sample_scenario(cfg, s, i))
        assert plan.feasible == p["feasible"][i], (i, plan.refusal, p["reason"][i])
        if not plan.feasible:
            assert plan.refusal_code == p["reason"][i], (i, plan.refusal)
            continue
        res = simulate_ideal(plan)
        assert res.reached == fl["reached"][i]
        if is_min:
            # make_plan's own bounds are found to 1e-9 (catch-up) and 1e-6 m (max speed).
            assert p["k"][i] == pytest.approx(plan.k, abs=2e-6)
            err = res.engagement_time_actual - plan.engagement_time
            err_v = fl["engagement_time_actual"][i] - p["engagement_time"][i]
            assert err_v == pytest.approx(err, abs=1e-6)
        else:
            assert p["k"][i] == pytest.approx(plan.k, rel=1e-12)
            assert p["engagement_time"][i] == pytest.approx(plan.engagement_time, rel=1e-12)
            assert fl["engagement_time_actual"][i] == pytest.approx(
                res.engagement_time_actual, abs=1e-6
            )
        # Extrema: the scalar samples every 10 ms, the vectorised model refines its grid.
        assert fl["max_turn_rate_deg_s"][i] == pytest.approx(res.max_turn_rate_deg_s, rel=1e-4)
        assert fl["min_speed"][i] == pytest.approx(res.min_speed, rel=1e-5)
        assert fl["max_speed"][i] == pytest.approx(res.max_speed, rel=1e-5)
        assert fl["max_curvature"][i] == pytest.approx(res.max_curvature, rel=1e-5)
        compared += 1
    assert compared >= 5


def test_error_after_matches_the_scalar_closed_form():
    from companion.guidance.speed import error_after

    travel = np.linspace(0.0, 3000.0, 301)
    for e0 in (-40.0, -3.0, -1e-6, 0.0, 1e-6, 2.0, 29.0, 31.0, 500.0):
        want = error_after(e0, travel, 10.0, 1.0)
        got = ideal.error_after(np.full_like(travel, e0), travel, 10.0, 1.0)
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-300)


def test_k_min_curvature_matches_scalar():
    from companion.guidance.path import k_min_curvature

    ys = np.array([0.5, 3.0, 6.0, 6.9, 50.0, 200.0])
    got = ideal.k_min_curvature(25.0, ys)
    for y, k in zip(ys, got, strict=True):
        assert k == pytest.approx(k_min_curvature(25.0, float(y)), rel=1e-12)
    assert np.isfinite(got).all()
