"""The leader's coordinated-turn estimate (estimator.TurnFit) against a leader flying a known
circle: exact positions and positions quantised to 1e-7 deg as GLOBAL_POSITION_INT carries."""

from __future__ import annotations

import math

import pytest

from companion.core.estimator import Fix, LineFit, TurnFit

SPEED = 12.0
RATE = math.radians(3.0)  # rad/s, clockwise: a right turn
DEG = 1e-7 * 111_319.49  # metres per 1e-7 deg of latitude
RATE_HZ = 20.0


def circle(t: float, rate: float = RATE, course0: float = 0.3):
    """Position and velocity on a circle flown from the origin at course0 (rad from North)."""
    c = course0 + rate * t
    r = SPEED / rate
    n = r * (math.sin(c) - math.sin(course0))
    e = r * (math.cos(course0) - math.cos(c))
    return n, e, SPEED * math.cos(c), SPEED * math.sin(c), c


def quantise(v: float, step: float) -> float:
    return round(v / step) * step


def fly(fit, until: float, quantised: bool, rate: float = RATE) -> None:
    for i in range(int(until * RATE_HZ) + 1):
        t = i / RATE_HZ
        n, e, vn, ve, _ = circle(t, rate)
        if quantised:
            # longitude steps are shorter by cos(lat) (-35 deg: the stub's home)
            n, e = quantise(n, DEG), quantise(e, DEG * math.cos(math.radians(-35.36)))
            vn, ve = quantise(vn, 0.01), quantise(ve, 0.01)  # cm/s
        fit.add(Fix(t, n, e, -100.0, vn, ve))


@pytest.mark.parametrize(
    ("quantised", "pos_tol", "course_tol_deg", "rate_tol_deg_s"),
    [(False, 1e-3, 1e-3, 1e-3), (True, 0.02, 0.05, 0.05)],
)
def test_circle_state_and_rate(quantised, pos_tol, course_tol_deg, rate_tol_deg_s):
    fit = TurnFit(window=2.0)
    fly(fit, 10.0, quantised)
    for at in (10.0, 10.05):
        est = fit.estimate(at)
        n, e, _, _, c = circle(at)
        assert math.hypot(est.north - n, est.east - e) < pos_tol
        assert abs(math.degrees(est.course - c)) < course_tol_deg
        assert abs(math.degrees(est.course_rate) - 3.0) < rate_tol_deg_s
        assert est.speed == pytest.approx(SPEED, abs=0.01)


def test_left_turn_has_negative_rate():
    fit = TurnFit(window=2.0)
    fly(fit, 6.0, True, rate=-RATE)
    assert math.degrees(fit.estimate(6.0).course_rate) == pytest.approx(-3.0, abs=0.05)


@pytest.mark.parametrize("quantised", [False, True])
def test_dead_reckoning_follows_the_arc(quantised):
    """Silent for 1 s mid-turn: the estimate flies on along the arc, not the tangent (the
    tangent would be off by v omega t^2 / 2 = 0.31 m)."""
    fit = TurnFit(window=2.0)
    fly(fit, 10.0, quantised)
    est = fit.estimate(11.0)
    n, e, _, _, c = circle(11.0)
    assert math.hypot(est.north - n, est.east - e) < 0.03
    assert abs(math.degrees(est.course - c)) < 0.1
    assert est.latest_fix == pytest.approx(10.0)


def test_straight_leader_is_the_line_fit():
    """Within noise (quantised positions of a straight leader) the estimate is the line fit's,
    to the bit: a straight leader is estimated as before."""
    turn, line = TurnFit(window=2.0), LineFit(window=2.0)
    for i in range(200):
        t = i / RATE_HZ
        n = quantise(3.0 + 10.0 * t, DEG)
        e = quantise(-2.0 + 6.6 * t, DEG * 0.8)
        f = Fix(t, n, e, -100.0, 10.0, 6.6)
        turn.add(f)
        line.add(f)
        a, b = turn.estimate(t + 0.02), line.estimate(t + 0.02)
        assert a[:7] == b[:7]
        assert a.course_rate == 0.0


def test_turn_entry_is_seen_within_the_window():
    """The rate shows once the turn has filled part of the window (the straight part before
    biases the fit towards zero, never past the true rate)."""
    fit = TurnFit(window=2.0)
    for i in range(400):
        t = i / RATE_HZ
        if t < 10.0:
            n, e, vn, ve = SPEED * t, 0.0, SPEED, 0.0
        else:
            a, b, vn, ve, _ = circle(t - 10.0, course0=0.0)
            n, e = SPEED * 10.0 + a, b
        fit.add(Fix(t, n, e, -100.0, vn, ve))
        rate = math.degrees(fit.estimate(t).course_rate)
        assert rate <= 3.0 + 0.01
        if t >= 12.0:
            assert rate == pytest.approx(3.0, abs=0.01)
