"""Obstacles [51]-[54]: per-obstacle limits, every special case, and sampled-path checks."""

import math

import numpy as np
import pytest

from companion.guidance.obstacles import Obstacle, clearance, exact_limits, square_limits
from companion.guidance.path import lateral
from companion.guidance.plan import make_plan
from companion.guidance.scenario import Scenario

Y = 75.0


def enters_square(k, o):
    x = np.linspace(max(o.x - o.radius, 0.0), o.x + o.radius, 20001)
    y = lateral(x, k, Y)
    # The open square: a path through a corner (k = k_l or k_u exactly) grazes, not enters.
    return bool(np.any((y > o.y - o.radius + 1e-9) & (y < o.y + o.radius - 1e-9)))


def test_eq52_values_case3():
    lim = square_limits(Obstacle(200, 55, 10), Y)
    assert lim.k_l == pytest.approx(-190 / math.log(1 - 65 / 75))
    assert lim.k_u == pytest.approx(-210 / math.log(1 - 45 / 75))


@pytest.mark.parametrize(
    "obstacle, hindrance, has_l, has_u",
    [
        (Obstacle(125, 85, 8), False, False, False),  # beyond the track line
        (Obstacle(-50, 30, 10), False, False, False),  # behind the start
        (Obstacle(100, -30, 10), False, False, False),  # below the start
        (Obstacle(5, 30, 10), True, False, True),  # spans x = 0: cannot pass above
        (Obstacle(200, 70, 10), True, False, True),  # reaches past the track line
        (Obstacle(200, 5, 10), True, True, False),  # spans y = 0: cannot pass below
        (Obstacle(200, 55, 10), True, True, True),
    ],
)
def test_every_no_hindrance_and_side_unavailable_case(obstacle, hindrance, has_l, has_u):
    lim = square_limits(obstacle, Y)
    assert lim.hindrance is hindrance
    assert (lim.k_l is not None) is has_l
    assert (lim.k_u is not None) is has_u


@pytest.mark.parametrize(
    "obstacles",
    [
        (Obstacle(200, 55, 10),),
        (Obstacle(125, 85, 8), Obstacle(200, 55, 10), Obstacle(400, 35, 15)),
        (Obstacle(200, 50, 20),),
        (Obstacle(5, 30, 10), Obstacle(300, 60, 5)),
    ],
)
def test_sampled_paths_inside_the_set_miss_every_square_and_just_outside_hit(obstacles):
    plan = make_plan(Scenario(engagement_time="min", obstacles=obstacles))
    ks = plan.feasible_k
    assert not ks.empty
    for lo, hi in ks.intervals:
        top = hi if math.isfinite(hi) else lo * 20
        for k in np.geomspace(lo, top, 60):
            assert not any(enters_square(float(k), o) for o in obstacles), k
    # Just outside each obstacle's allowed set (inside (k_l, k_u)) the path enters the square.
    for lim in plan.obstacle_limits:
        if not lim.hindrance:
            continue
        if lim.k_l is not None:
            assert enters_square(lim.k_l * 1.001, lim.obstacle)
        if lim.k_u is not None:
            assert enters_square(lim.k_u * 0.999, lim.obstacle)


def test_exact_test_is_wider_and_clears_the_circle():
    o = Obstacle(200, 55, 10)
    sq = square_limits(o, Y)
    ex = exact_limits(o, Y, 1.0, 1e5)
    assert sq.k_l < ex.k_l < ex.k_u < sq.k_u
    assert clearance(ex.k_l, o, Y) == pytest.approx(0.0, abs=1e-6)
    assert clearance(ex.k_u, o, Y) == pytest.approx(0.0, abs=1e-6)
    assert clearance(ex.k_l * 1.01, o, Y) < 0 and clearance(ex.k_u * 0.99, o, Y) < 0
    assert clearance(sq.k_l, o, Y) > 0 and clearance(sq.k_u, o, Y) > 0


def test_engagement_time_intervals_union_eq53_54():
    plan = make_plan(Scenario(engagement_time=50.0, obstacles=(Obstacle(200, 55, 10),)))
    t = plan.feasible_engagement_time.intervals
    assert len(t) == 2 and t[0][0] == pytest.approx(42.186, abs=1e-3)
    assert t[0][1] == pytest.approx(69.699, abs=1e-3) and math.isinf(t[1][1])
    assert make_plan(Scenario(engagement_time=100.0, obstacles=(Obstacle(200, 55, 10),))).feasible is False


def test_obstacles_mirror_with_negative_y_final():
    o = Obstacle(200, 55, 10)
    up = make_plan(Scenario(engagement_time=50.0, obstacles=(o,)))
    down = make_plan(
        Scenario(leader_y0=-100.0, lateral_clearance=-25.0, engagement_time=50.0,
                 obstacles=(Obstacle(200, -55, 10),))
    )
    assert down.y_final == -75.0
    assert down.feasible_engagement_time == up.feasible_engagement_time
