"""[1]-[18]: path, heading, curvature, C_max on both branches, k_min."""

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from companion.guidance import path
from companion.guidance.roots import brent_root, golden_minimum


def test_case1_reference_k_min_values():
    # paper-cases.md Case 1: k_min,C = 9.62 m (R_min = 25 m), k_min,psi = 57.2958 m.
    assert path.k_min_curvature(25.0, 75.0) == pytest.approx(9.6225, abs=5e-5)
    assert path.k_min_heading(0.01, math.radians(0.01)) == pytest.approx(57.2958, abs=5e-5)


def test_path_and_slope_agree_with_eq1_and_eq3():
    x = np.linspace(0, 500, 10001)
    k, yf = 81.25, 75.0
    y = path.lateral(x, k, yf)
    assert y[0] == 0.0
    np.testing.assert_allclose(path.slope(x, k, yf), (yf - y) / k, rtol=1e-12)  # [3]
    np.testing.assert_allclose(np.gradient(y, x, edge_order=2), path.slope(x, k, yf), rtol=2e-2)


def test_initial_heading_eq5():
    # Case 1, t_f = 60 s: psi_0 = 47.29 deg.
    assert math.degrees(path.initial_heading(81.254, 75.0)) == pytest.approx(47.29, abs=5e-3)
    # y_f < 0 mirrors: heading beyond 90 deg by the same angle.
    assert math.degrees(path.initial_heading(81.254, -75.0)) == pytest.approx(180 - 47.29, abs=5e-3)


def test_curvature_eq9_matches_differential_geometry():
    k, yf = 60.0, 75.0
    x = np.linspace(0, 300, 301)
    d1 = path.slope(x, k, yf)
    d2 = -d1 / k
    np.testing.assert_allclose(path.curvature(x, k, yf), np.abs(d2) / (1 + d1**2) ** 1.5, rtol=1e-12)


@pytest.mark.parametrize("k", [10.0, 50.0, 100.0, 106.0])  # first branch: k <= sqrt(2) Y = 106.07
def test_cmax_first_branch_eq13(k):
    yf = 75.0
    assert k <= math.sqrt(2) * yf
    x_peak = path.x_max_curvature(k, yf)  # [11], [14]
    assert x_peak >= 0
    assert path.curvature(x_peak, k, yf) == pytest.approx(2 / (3 * math.sqrt(3) * k), rel=1e-12)
    assert path.max_curvature(k, yf) == pytest.approx(2 / (3 * math.sqrt(3) * k), rel=1e-12)


@pytest.mark.parametrize("k", [107.0, 200.0, 1000.0])
def test_cmax_second_branch_eq15_17(k):
    yf = 75.0
    c0 = float(path.curvature(0.0, k, yf))
    assert path.max_curvature(k, yf) == pytest.approx(c0, rel=1e-12)
    psi0 = path.initial_heading(k, yf)
    assert c0 == pytest.approx(yf * math.sin(psi0) ** 3 / k**2, rel=1e-12)  # [17]
    xs = np.linspace(0, 20 * k, 200001)
    assert np.max(path.curvature(xs, k, yf)) <= c0 * (1 + 1e-12)


def test_cmax_decreases_monotonically_in_k():
    ks = np.geomspace(1, 5000, 2000)
    c = np.array([path.max_curvature(k, 75.0) for k in ks])
    assert np.all(np.diff(c) < 0)


@pytest.mark.parametrize(
    "r_min, y_final",
    [(25.0, 75.0), (100.0, 75.0), (25.0, 5.0), (60.0, 8.0), (300.0, 20.0)],
)
def test_curvature_limit_holds_for_k_at_least_k_min_c_and_fails_just_below(r_min, y_final):
    """Acceptance: along densely sampled paths C <= 1/R_min for k >= k_min,C, and k slightly
    below k_min,C exceeds it (closed form [18] and the numeric branch)."""
    k_c = path.k_min_curvature(r_min, y_final)
    closed = 2 * r_min / (3 * math.sqrt(3))
    numeric = closed > math.sqrt(2) * y_final
    assert (k_c == pytest.approx(closed)) != numeric
    for k in (k_c, k_c * 1.001, k_c * 2, k_c * 10):
        xs = np.linspace(0, 30 * k, 400001)
        assert np.max(path.curvature(xs, k, y_final)) <= (1 / r_min) * (1 + 1e-9)
    k = k_c * 0.995
    xs = np.linspace(0, 30 * k, 400001)
    assert np.max(path.curvature(xs, k, y_final)) > 1 / r_min


def test_numeric_branch_solves_eq15():
    k = path.k_min_curvature(300.0, 20.0)
    assert k > math.sqrt(2) * 20
    assert k * 20 / (k * k + 400) ** 1.5 == pytest.approx(1 / 300.0, rel=1e-10)


def test_brent_root_matches_scipy():
    def f(x):
        return math.cos(x) - x**3

    assert brent_root(f, 0, 1, xtol=1e-14) == pytest.approx(brentq(f, 0, 1, xtol=1e-14), abs=1e-13)
    with pytest.raises(ValueError):
        brent_root(f, 2, 3)
    x, fx = golden_minimum(lambda x: (x - 0.3) ** 2 + 1, -1, 2)
    assert x == pytest.approx(0.3, abs=1e-7) and fx == pytest.approx(1.0)
