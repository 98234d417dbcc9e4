"""The vectorised kinematic closed loop against the scalar flight through the engagement core
(scalar.run_one -> simulate_kinematic -> Engagement), sample by sample: arrival within 1e-6 s
and the same verdict (reached / not reached / stall / turn-rate / infeasible) on 610 random
engagements, with wind, arbitrary start headings (so the core's turn-in onto the path, its
re-plan at the turn's end and its fall-back to the straight plan), re-anchoring until the
core's held arrival (confirmed before t_plan in some samples, its window slid in others) and
the path's default start.

Short engagements (t_f 22..40 s) keep the scalar side to a few tens of seconds on two
processes; every verdict occurs in the draw (checked, so the comparison cannot pass empty).
"""

import copy
import math
import tomllib

import numpy as np
import pytest

from companion.config import from_dict
from companion.offline.montecarlo.campaign import _derive, _empty, _put_rows, run_campaign
from companion.offline.montecarlo.kinematic import fit_weights
from companion.offline.montecarlo.scalar import run_many
from companion.offline.montecarlo.settings import draw, parse_section

from .conftest import CASE2

SHORT = dict(
    leader_x0=[25.0, 70.0],
    leader_y0=[30.0, 60.0],
    leader_speed=[10.0, 14.0],
    engagement_time=[22.0, 40.0],
    wind_speed=[0.0, 6.0],
    wind_toward_deg=[0.0, 360.0],
    initial_heading_deg=[0.0, 360.0],
    initial_speed=[8.0, 16.0],
    max_turn_rate_deg_s=45.0,
    min_stall_margin=0.8,
)


def _config(replan=False, path_defaults=False, obstacles=(), still_air=False, **sections):
    raw = tomllib.loads(CASE2.read_text(encoding="utf-8"))
    raw.pop("montecarlo")
    mc = dict(SHORT)
    if obstacles:
        raw["obstacles"] = [dict(x=x, y=y, radius=r) for x, y, r in obstacles]
    if still_air:
        mc["wind_speed"] = 0.0
    # A looser heading tolerance lowers k_min_heading (eps_p / tan eps_psi) so that short
    # engagements are feasible.
    raw["guidance"]["heading_tolerance_deg"] = 0.05
    raw["guidance"]["replan"] = replan
    if path_defaults:
        del mc["initial_heading_deg"], mc["initial_speed"]
        del raw["follower"]["initial_heading_deg"], raw["follower"]["initial_speed"]
    for name, table in sections.items():
        raw[name] = dict(raw.get(name, {}), **table)
    return from_dict(copy.deepcopy(raw)), parse_section(mc)


VARIANTS = {
    "wind_turns_stall": (dict(), 300, 7),
    # A shorter hold and a tighter speed tolerance: the core's held arrival test then both
    # confirms arrivals before t_plan (ending re-anchoring early) and slides its window.
    "replan": (dict(replan=True, guidance=dict(arrival_hold=0.5, speed_tolerance=0.001)), 150, 8),
    "path_defaults": (dict(path_defaults=True), 100, 9),
    # Re-anchoring among obstacles: in still air from the path's own heading there is no
    # turn-in (turn-ins among obstacles go to the scalar path, tested below), and this
    # obstacle blocks some re-anchored paths (the nearest clear k flown, or the planned path).
    "replan_obstacles": (
        dict(replan=True, path_defaults=True, still_air=True, obstacles=[(60.0, 15.0, 5.0)]),
        60,
        1,
    ),
}


def _scalar_arrays(cfg, campaign, samples, n):
    # One process: the module runs in CI's CPU group, beside the flights (tests/conftest.py).
    rows = run_many(cfg, samples, range(n), "kinematic", 20.0, workers=1)
    arrays = _empty(n)
    _put_rows(arrays, rows)
    _derive(arrays, cfg, campaign)
    return arrays


@pytest.fixture(scope="module")
def compared():
    out = {}
    for name, (opts, n, seed) in VARIANTS.items():
        cfg, campaign = _config(**opts)
        vec = run_campaign(cfg, campaign, n, seed, "kinematic", workers=1)
        assert vec.vectorised and vec.scalar_samples == 0
        out[name] = (vec.arrays, _scalar_arrays(cfg, campaign, vec.samples, n))
    return out


VERDICTS = ("fail_infeasible", "fail_not_reached", "fail_stall", "fail_turn_rate")


def test_at_least_500_samples_and_every_verdict_occurs(compared):
    total = sum(a["feasible"].size for a, _ in compared.values())
    assert total >= 500
    for flag in ("reached", *VERDICTS):
        assert sum(int(b[flag].sum()) for _, b in compared.values()) > 0, flag


@pytest.mark.parametrize("name", list(VARIANTS))
def test_same_arrival_and_verdict_as_the_scalar_core(compared, name):
    vec, ref = compared[name]
    np.testing.assert_array_equal(vec["feasible"], ref["feasible"])
    assert list(vec["reason"]) == list(ref["reason"])
    np.testing.assert_array_equal(vec["reached"], ref["reached"])
    for flag in VERDICTS:
        np.testing.assert_array_equal(vec[flag], ref[flag], err_msg=flag)
    arrived = ref["reached"]
    assert arrived.sum() > 0
    err = np.abs(vec["engagement_time_actual"][arrived] - ref["engagement_time_actual"][arrived])
    assert err.max() <= 1e-6, err.max()
    flown = ref["feasible"]
    for key in (
        "terminal_error",
        "max_turn_rate_deg_s",
        "min_airspeed",
        "min_speed",
        "max_speed",
        "max_curvature",
    ):
        np.testing.assert_allclose(vec[key][flown], ref[key][flown], rtol=1e-6, err_msg=key)


def test_an_uncovered_feature_says_so_and_flies_the_scalar_path():
    cfg, campaign = _config(scenario={"leader_accel": 0.02})
    res = run_campaign(cfg, campaign, 6, 3, "kinematic", workers=1)
    assert not res.vectorised and "accelerating" in res.note
    assert res.scalar_samples == 6
    ref = _scalar_arrays(cfg, campaign, draw(cfg, campaign, 6, 3), 6)
    for key in ("engagement_time_actual", "terminal_error", "max_turn_rate_deg_s"):
        np.testing.assert_array_equal(res.arrays[key], ref[key])


def test_samples_the_plan_does_not_vectorise_go_to_the_scalar_path():
    # y_f = y_l0 - l_c = 0: the follower starts on the track line (make_plan's degenerate plan).
    cfg, campaign = _config()
    campaign = parse_section(dict(SHORT, leader_y0=25.0, lateral_clearance=25.0))
    res = run_campaign(cfg, campaign, 4, 1, "kinematic", workers=1)
    assert res.vectorised and res.scalar_samples == 4
    ref = _scalar_arrays(cfg, campaign, res.samples, 4)
    assert list(res.arrays["reason"]) == list(ref["reason"])


def test_turn_ins_among_obstacles_go_to_the_scalar_path():
    # The core moves the obstacles into the frame of the plan from the arc's end; samples
    # planned so fly by the scalar path, the others stay vectorised.
    cfg, campaign = _config(replan=True, obstacles=[(60.0, 15.0, 5.0)])
    res = run_campaign(cfg, campaign, 16, 11, "kinematic", workers=1)
    assert res.vectorised and 0 < res.scalar_samples
    ref = _scalar_arrays(cfg, campaign, res.samples, 16)
    assert list(res.arrays["reason"]) == list(ref["reason"])
    np.testing.assert_array_equal(res.arrays["reached"], ref["reached"])
    arrived = ref["reached"]
    assert arrived.sum() > 0
    np.testing.assert_allclose(
        res.arrays["engagement_time_actual"][arrived],
        ref["engagement_time_actual"][arrived],
        rtol=0.0,
        atol=1e-6,
    )


def test_fit_weights_reproduce_the_line_fit():
    from companion.core.estimator import Fix, LineFit

    times = np.arange(61) * 0.05
    rng = np.random.default_rng(0)
    north = 3.0 + 11.0 * times + 0.3 * np.sin(times) + rng.normal(0, 0.01, times.size)
    fit = LineFit(window=3.0)
    for t, n_ in zip(times, north, strict=True):
        fit.add(Fix(float(t), float(n_), 0.0, 0.0, 0.0, 0.0))
    assert len(fit) == 61
    est = fit.estimate(float(times[-1]))
    assert math.isclose(float(fit_weights(times) @ north), est.north, rel_tol=0, abs_tol=1e-9)
    # Too few fixes: the newest alone, as LineFit extrapolates it.
    assert fit_weights(times[:2]).tolist() == [0.0, 1.0]
