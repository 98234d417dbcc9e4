"""[19]-[23], [31]-[33], [56]-[59]: the speed profile, its exact solution, engagement time."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from companion.guidance import speed
from companion.guidance.timing import LeaderMotion, engagement_time, k_for_engagement_time


def test_speed_profile_eq19_limits():
    v_l, r, kv = 12.0, 10.0, 1.0
    assert speed.along_track_speed(0.0, v_l, r, kv) == pytest.approx(v_l)
    assert speed.along_track_speed(1e4, v_l, r, kv) == pytest.approx(v_l * (r + 1) / r)
    assert speed.along_track_speed(-5.0, v_l, r, kv) < v_l


def test_kv_min_eq21_paper_example():
    # guidance.md section 4: r = 10, v_l = 12 m/s gives 1.195 (the paper picks kv = 1).
    assert speed.kv_min(0.01, 0.01, 10.0, 12.0) == pytest.approx(1.195, abs=5e-4)
    assert speed.kv_min(0.01, 2.0, 10.0, 12.0) == math.inf  # eps_v r >= v_l


def test_total_speed_on_path():
    assert speed.path_speed(12.0, 0.0) == 12.0
    assert speed.path_speed(12.0, 1.0) == pytest.approx(12 * math.sqrt(2))


@pytest.mark.parametrize("e0, accel", [(5.0, 0.0), (-20.0, 0.0), (60.0, 0.01), (-3.0, 0.05)])
def test_exact_error_solution_integrates_eq22_with_eq19(e0, accel):
    """speed.error_after solves d(x_d - x)/dt = v_l(t) - v_fx(x_d - x) exactly ([22] with [19])."""
    r, kv = 10.0, 1.0
    leader = LeaderMotion(30.0, 100.0, 12.0, accel)

    def rhs(t, s):
        return [leader.velocity(t) - float(speed.along_track_speed(s[0], leader.velocity(t), r, kv))]

    ts = np.linspace(0, 60, 61)
    sol = solve_ivp(rhs, (0, 60), [e0], t_eval=ts, rtol=1e-12, atol=1e-13, method="Radau")
    exact = speed.error_after(e0, leader.x(ts) - leader.x0, r, kv)
    np.testing.assert_allclose(sol.y[0], exact, atol=1e-7)


@pytest.mark.parametrize("e0", [5.0, 30.0])
def test_three_state_form_eq23_agrees(e0):
    """The state form (x_d - x, psi, v_fx) of [23] on the invariant manifold v_fx = [19](e)."""
    v_l, r, kv, k, yf = 12.0, 10.0, 1.0, 81.25, 75.0

    def rhs(t, s):
        e, psi, vfx = s
        return [
            v_l - vfx,
            vfx * math.sin(psi) * math.cos(psi) / k,
            (v_l / (r * kv)) * math.exp(-e / kv) * (v_l - vfx),
        ]

    psi0 = math.atan2(k, yf)  # [5]
    vfx0 = float(speed.along_track_speed(e0, v_l, r, kv))
    ts = np.linspace(0, 40, 41)
    sol = solve_ivp(rhs, (0, 40), [e0, psi0, vfx0], t_eval=ts, rtol=1e-12, atol=1e-12,
                    method="DOP853")
    exact = speed.error_after(e0, v_l * ts, r, kv)
    np.testing.assert_allclose(sol.y[0], exact, atol=1e-5)
    # psi follows the path: tan(psi) = k / (y_f e^(-x/k)) [4], with x = v_l t - (e - e0).
    x = v_l * ts - (exact - e0)
    np.testing.assert_allclose(np.tan(sol.y[1]), k / (yf * np.exp(-x / k)), rtol=1e-6)
    # The unique equilibrium (0, 90 deg, v_l) [24] is approached.
    assert sol.y[2][-1] == pytest.approx(v_l, abs=1e-6)


def test_exact_error_is_stable_for_extreme_starts():
    for e0 in (-500.0, -40.0, 0.0, 40.0, 500.0):
        e = speed.error_after(e0, np.array([0.0, 1.0, 100.0, 1e4]), 10.0, 1.0)
        assert np.all(np.isfinite(e))
        assert e[0] == pytest.approx(e0, abs=1e-9)
        assert abs(e[-1]) < 1e-12


def test_case1_engagement_times_eq32_and_algorithm1():
    leader = LeaderMotion(30.0, 100.0, 12.0)
    eps = 0.01
    # paper-cases.md: k = 81.254, 135.049, 202.294 for 60, 100, 150 s.
    for t_f, k_ref in ((60.0, 81.254), (100.0, 135.049), (150.0, 202.294)):
        k = k_for_engagement_time(t_f, 75.0, 25.0, leader, eps)
        assert k == pytest.approx(k_ref, abs=5e-4)
        assert engagement_time(k, 75.0, 25.0, leader, eps) == pytest.approx(t_f, abs=1e-12)
    # [33]: t_f,min = 42.19 s at k_min = 57.2958 m.
    assert engagement_time(57.2957795, 75.0, 25.0, leader, eps) == pytest.approx(42.19, abs=5e-3)


def test_accelerating_leader_eq59_roundtrip():
    leader = LeaderMotion(30.0, 100.0, 12.0, 0.01)
    for t_f in (50.0, 100.0, 300.0):
        k = k_for_engagement_time(t_f, 75.0, 25.0, leader, 0.01)
        # [59] literally:
        assert k == pytest.approx((30 - 25 + 12 * t_f + 0.005 * t_f**2) / math.log(7500))
        assert engagement_time(k, 75.0, 25.0, leader, 0.01) == pytest.approx(t_f, rel=1e-12)
    assert LeaderMotion(0, 0, 10.0, -1.0).time_to_travel(100.0) == math.inf  # stops first
