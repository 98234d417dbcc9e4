"""Closed-loop re-anchoring (guidance.md section 10), now the default: every re-anchored path
is checked against the obstacles before it is flown, and its k is corrected for how a pursuing
follower with a lagging course hold really closes the gap."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.config import load
from companion.guidance.law import pursuit_corrected_k, pursuit_decay_length
from companion.guidance.obstacles import Obstacle, reanchored_allowed, square_limits
from companion.guidance.plan import make_plan
from companion.guidance.scenario import GuidanceParams
from companion.offline.simulate import simulate_kinematic

PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper"


def path_enters_square(k, x_c, y_c, y_f, o: Obstacle) -> bool:
    x = np.linspace(x_c, x_c + 20.0 * k, 200_001)
    y = y_f - (y_f - y_c) * np.exp(-(x - x_c) / k)
    inside = (np.abs(x - o.x) < o.radius) & (np.abs(y - o.y) < o.radius)
    return bool(inside.any())


def test_replan_is_the_default():
    assert GuidanceParams().replan is True


@pytest.mark.parametrize("y_sign", [1.0, -1.0])
def test_reanchored_path_through_a_square_is_moved_clear_of_it(y_sign):
    """Anchored at (40, 10) with the track line at 75 (mirrored too): a square in the way
    of k = 150 is avoided by the nearest clear k, which truly misses it."""
    o = Obstacle(140.0, y_sign * 45.0, 6.0)
    x_c, y_c, y_f = 40.0, y_sign * 10.0, y_sign * 75.0
    assert path_enters_square(150.0, x_c, y_c, y_f, o)
    k = reanchored_allowed(150.0, (o,), x_c, y_c, y_f)
    assert k != 150.0
    assert not path_enters_square(k, x_c, y_c, y_f, o)
    # the nearest: one of the square's own limits [52] in the shifted frame
    lim = square_limits(Obstacle(o.x - x_c, y_sign * (o.y - y_c), o.radius), 65.0)
    assert k == pytest.approx(lim.k_l) or k == pytest.approx(lim.k_u)
    # a clear k is kept as it is; an obstacle behind the follower is no hindrance
    assert reanchored_allowed(k, (o,), x_c, y_c, y_f) == k
    assert reanchored_allowed(150.0, (Obstacle(20.0, 40.0, 5.0),), x_c, y_c, y_f) == 150.0


def test_case3_replanned_flight_stays_out_of_every_square():
    """Case 3 (three obstacles, t_f = 200 s): re-anchoring without the check dipped into a
    square; with it the flown track keeps out of all of them."""
    s = load(PAPER / "case3-three-obstacles-200.toml").scenario
    res = simulate_kinematic(make_plan(s))
    for o in s.obstacles:
        outside = np.maximum(np.abs(res.trace.x - o.x), np.abs(res.trace.y - o.y)) - o.radius
        assert float(outside.min()) > 0.0


def test_case2_kinematic_arrival_error_within_002_percent():
    """The paper's Case 2 on the kinematic model with re-planning (the default): |e_t| <= 0.02 %
    (+0.18 % open loop; +0.058 % re-anchored without the pursuit correction)."""
    s = load(PAPER / "case2.toml").scenario
    res = simulate_kinematic(make_plan(s))
    assert abs(res.engagement_time_error_pct) <= 0.02
    open_loop = simulate_kinematic(
        make_plan(replace(s, guidance=replace(s.guidance, replan=False)))
    )
    assert abs(res.engagement_time_error_pct) < abs(open_loop.engagement_time_error_pct)


@pytest.mark.parametrize(("k", "lead", "lag"), [(135.0, 30.0, 0.0), (135.0, 30.0, 6.0),
                                                 (400.0, 10.0, 3.0), (70.0, 30.0, 6.0)])
def test_pursuit_correction_inverts_the_decay_length(k, lead, lag):
    kc = pursuit_corrected_k(k, lead, lag)
    assert pursuit_decay_length(kc, lead, lag) == pytest.approx(k, rel=1e-9)
    assert pursuit_decay_length(k, 1e-9, 0.0) == pytest.approx(k, rel=1e-6)


def test_pursuit_correction_leaves_what_it_cannot_correct():
    assert pursuit_corrected_k(50.0, 30.0) == 50.0
    assert math.isinf(pursuit_corrected_k(math.inf, 30.0))
