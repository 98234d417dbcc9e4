"""The along-track speed profile [19]-[21] and its exact closed-loop solution [22]-[23].

e = x_d - x is the along-track error (positive: the follower is behind its slot).
"""

from __future__ import annotations

import math

import numpy as np


def along_track_speed(error, leader_speed, r: float, kv: float):
    """v_fx = v_l + (v_l / r)(1 - e^(-(x_d - x)/k_v)) [19].

    Bounded above by v_l (r+1)/r; for a follower ahead of its slot it falls without bound,
    which is the stall risk handled by [35]-[38].
    """
    return leader_speed + (leader_speed / r) * (1.0 - np.exp(-np.asarray(error, dtype=float) / kv))


def path_speed(v_fx, slope_dy_dx):
    """Total speed on the path v_f = v_fx / sin(psi) = v_fx sqrt(1 + (dy/dx)^2)."""
    return v_fx * np.sqrt(1.0 + np.asarray(slope_dy_dx, dtype=float) ** 2)


def kv_min(
    position_tolerance: float, speed_tolerance: float, r: float, leader_speed: float
) -> float:
    """k_v,min = -eps_p / ln(1 - eps_v r / v_l) [20]-[21]: (v_fx - v_l) <= eps_v at error eps_p.

    Returns inf when eps_v r >= v_l (no k_v meets the terminal speed tolerance).
    """
    if not leader_speed > 0.0:
        return math.inf
    ratio = speed_tolerance * r / leader_speed
    if not 0.0 < ratio < 1.0:
        return math.inf
    # log1p: for a fast leader the ratio is tiny and log(1 - ratio) would round to exactly 0.
    return -position_tolerance / math.log1p(-ratio)


def error_after(e0: float, leader_travel, r: float, kv: float):
    """Exact along-track error after the leader has travelled s = x_l(t) - x_l0.

    [23] with [19] gives de/dt = -(v_l(t)/r)(1 - e^(-e/k_v)), separable for any leader speed
    history: k_v ln|e^(e/k_v) - 1| = const - s(t)/r. Hence

        e(t) = k_v ln(1 + (e^(e0/k_v) - 1) exp(-s(t)/(r k_v)))

    which is the ideal dynamics integrated in closed form (no step size, no drift). Written with
    log1p/expm1 and in a form that cannot overflow for large e0/k_v.
    """
    s = np.asarray(leader_travel, dtype=float)
    decay = s / (r * kv)
    z = e0 / kv
    if z >= 0.0:
        if z > 30.0:
            # e^z - 1 ~ e^z: e = kv ln(1 + exp(z - decay)), stably.
            return kv * np.logaddexp(0.0, z - decay)
        return kv * np.log1p(np.expm1(z) * np.exp(-decay))
    # Follower ahead (z < 0): 1 + (e^z - 1) e^-d = e^-d (expm1(d) + e^z), a sum of positives,
    # so nothing cancels while d is small; once d is large the first form is exact again.
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        near = -decay + np.logaddexp(np.log(np.expm1(np.minimum(decay, 30.0))), z)
        far = np.log1p(np.expm1(z) * np.exp(-decay))
    return kv * np.where(decay < 30.0, near, far)
