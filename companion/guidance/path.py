"""The exponential spatial path and its curvature, [1]-[18].

All functions work in the *mirrored* engagement frame where the track line is at y = Y > 0
(guidance.md section 1); `frame.py` does the mirroring. Scalars or numpy arrays are accepted
wherever x is.
"""

from __future__ import annotations

import math

import numpy as np

from companion.guidance.roots import brent_root

SQRT2 = math.sqrt(2.0)
CURV_CONST = 2.0 / (3.0 * math.sqrt(3.0))  # 2/(3*sqrt(3)), the peak of [9] in units of 1/k


def _has_path(k: float | None) -> bool:
    """No k (None, inf, <= 0: no feasible plan, or a plan without a path) means the track line."""
    return k is not None and math.isfinite(k) and k > 0.0


def lateral(x, k: float | None, y_final: float, x0: float | None = None,
            y0: float | None = None):
    """The planned path y(x), vectorised: y_f (1 - e^(-x/k)) [1]; anchored at (x0, y0), the
    re-anchored path of guidance.md section 10, y_f - (y_f - y0) e^(-(x - x0)/k) (what
    `law.TrackPath.y` evaluates per tick, one scalar at a time). Without a k: y = y_f.

    The one implementation for figures, reports and the replay analysis; [1] is evaluated in
    its own form when no anchor is given, so results are bit-for-bit those of [1]."""
    x = np.asarray(x, dtype=float)
    if not _has_path(k):
        return np.full_like(x, y_final)
    if x0 is None and y0 is None:
        return y_final * (1.0 - np.exp(-x / k))
    x0, y0 = x0 or 0.0, y0 or 0.0
    return y_final - (y_final - y0) * np.exp(-(x - x0) / k)


def slope(x, k: float, y_final: float):
    """dy/dx = (y_f/k) e^(-x/k) [3]."""
    return (y_final / k) * np.exp(-np.asarray(x, dtype=float) / k)


def initial_heading(k: float, y_final: float) -> float:
    """psi_0 = atan(k / y_f) in rad, clockwise from +Y [5] (valid for either sign of y_f)."""
    return math.pi / 2.0 - math.atan(y_final / k)


def track_line_reach(k: float, y_final: float, position_tolerance: float) -> float:
    """x* = k ln(|y_f| / eps_p): where |y_f - y| = eps_p (guidance.md section 2, used by [31])."""
    return k * math.log(abs(y_final) / position_tolerance)


def k_min_heading(position_tolerance: float, heading_tolerance_rad: float) -> float:
    """k_min,psi = eps_p / tan(eps_psi) [6]-[7] (reconstructed): the path angle left at x* is
    atan(eps_p / k), which must not exceed eps_psi."""
    return position_tolerance / math.tan(heading_tolerance_rad)


def curvature(x, k: float | None, y_final: float):
    """C(x) = k u / (k^2 + u^2)^(3/2) with u = |y_f| e^(-x/k) [9]; 0 without a k (the track
    line)."""
    x = np.asarray(x, dtype=float)
    if not _has_path(k):
        return np.zeros_like(x)
    u = abs(y_final) * np.exp(-x / k)
    return k * u / (k * k + u * u) ** 1.5


def x_max_curvature(k: float, y_final: float) -> float:
    """Where C peaks: x = (k/2) ln(2 Y^2 / k^2) [11], [14]; negative when k > sqrt(2) Y."""
    return 0.5 * k * math.log(2.0 * y_final * y_final / (k * k))


def max_curvature(k: float, y_final: float) -> float:
    """C_max over x >= 0: 2/(3 sqrt(3) k) if k <= sqrt(2) Y [13], else C(0) [15]-[17]."""
    big_y = abs(y_final)
    if big_y == 0.0:
        return 0.0
    if k <= SQRT2 * big_y:
        return CURV_CONST / k
    return k * big_y / (k * k + big_y * big_y) ** 1.5


def k_min_curvature(min_turn_radius: float, y_final: float) -> float:
    """Smallest k whose C_max does not exceed C_UAV = 1/R_min [18].

    Closed form 2 R_min / (3 sqrt 3) when that lies on the first branch (<= sqrt(2) Y);
    otherwise the root of k Y / (k^2 + Y^2)^(3/2) = 1/R_min on k > sqrt(2) Y, where C(0) falls
    monotonically in k, so the root is unique.
    """
    big_y = abs(y_final)
    closed = CURV_CONST * min_turn_radius
    if big_y == 0.0 or closed <= SQRT2 * big_y:
        return closed
    c_uav = 1.0 / min_turn_radius
    lo = SQRT2 * big_y
    hi = lo
    while max_curvature(hi, big_y) > c_uav:
        hi *= 2.0
    return brent_root(lambda k: max_curvature(k, big_y) - c_uav, lo, hi, xtol=1e-12)
