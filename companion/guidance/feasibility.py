"""Feasible leader initial positions: Algorithm 2 [34], the stall bound [35]-[38], and the
follower's speed envelope over the run (beyond the paper).

The follower starts at the engagement-frame origin; its along-track error starts at
e0 = x_d0 = x_l0 - f_c.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from companion.guidance.path import slope, track_line_reach
from companion.guidance.roots import brent_root
from companion.guidance.speed import along_track_speed, error_after, path_speed
from companion.guidance.timing import LeaderMotion, engagement_time


@dataclass(frozen=True)
class SpeedEnvelope:
    """Smallest and largest total follower speed along the ideal run, and when they occur."""

    min_speed: float
    max_speed: float
    t_min: float
    t_max: float


def follower_x(t, leader: LeaderMotion, forward_clearance: float, r: float, kv: float):
    """x(t) = x_d(t) - e(t), with e(t) the exact solution of [23] (speed.error_after)."""
    e0 = leader.x0 - forward_clearance
    travel = leader.x(t) - leader.x0
    return leader.x(t) - forward_clearance - error_after(e0, travel, r, kv)


def time_to_reach(
    x_target: float, leader: LeaderMotion, forward_clearance: float, r: float, kv: float
) -> float:
    """When the ideal follower reaches x = x_target (its x grows monotonically while v_fx > 0)."""
    if x_target <= 0.0:
        return 0.0

    def gap(t: float) -> float:
        return float(follower_x(t, leader, forward_clearance, r, kv)) - x_target

    g0 = gap(0.0)
    if not math.isfinite(g0):
        return math.inf
    if g0 >= 0.0:  # x* within rounding of the start (|y_f| barely above eps_p)
        return 0.0
    hi = 1.0
    while gap(hi) < 0.0:
        hi *= 2.0
        if hi > 1e7:
            return math.inf
    if not math.isfinite(gap(hi)):
        return math.inf
    return brent_root(gap, 0.0, hi, xtol=1e-12)


def arrival_lag(
    x_l0: float,
    k: float,
    big_y: float,
    forward_clearance: float,
    leader: LeaderMotion,
    r: float,
    kv: float,
    eps_p: float,
) -> float:
    """t_follower - t_f of Algorithm 2 for a leader starting at x_l0."""
    lead = replace(leader, x0=x_l0)
    x_star = track_line_reach(k, big_y, eps_p)
    t_f = engagement_time(k, big_y, forward_clearance, lead, eps_p)
    return time_to_reach(x_star, lead, forward_clearance, r, kv) - t_f


def leader_x0_max(
    k: float,
    big_y: float,
    forward_clearance: float,
    leader: LeaderMotion,
    r: float,
    kv: float,
    eps_p: float,
    tolerance_s: float = 1e-4,
) -> float:
    """Algorithm 2 by bisection: the largest x_l0 with |t_f - t_follower| <= tolerance_s.

    Start at x_l0 = x* + f_c (t_f = 0, [34]) and move down; the lag shrinks monotonically as the
    leader starts further back, so the boundary is bracketed by doubling steps and then bisected
    to 1e-9 m, far finer than any fixed step the paper's version would take.
    """
    x_star = track_line_reach(k, big_y, eps_p)
    hi = x_star + forward_clearance

    def too_late(x0: float) -> bool:
        return arrival_lag(x0, k, big_y, forward_clearance, leader, r, kv, eps_p) > tolerance_s

    if not too_late(hi):
        return hi
    step = 1.0
    lo = hi - step
    while too_late(lo):
        step *= 2.0
        lo = hi - step
        if step > 1e7:
            return -math.inf
    while hi - lo > 1e-9 * max(1.0, abs(hi)):
        mid = 0.5 * (lo + hi)
        if too_late(mid):
            hi = mid
        else:
            lo = mid
    return lo


def leader_x0_max_fixed_step(
    k: float,
    big_y: float,
    forward_clearance: float,
    leader: LeaderMotion,
    r: float,
    kv: float,
    eps_p: float,
    step: float,
    tolerance_s: float = 1e-4,
) -> float:
    """Algorithm 2 exactly as the paper states it: step x_l0 down by a fixed step (for tests)."""
    x0 = track_line_reach(k, big_y, eps_p) + forward_clearance
    for _ in range(10_000_000):
        if abs(arrival_lag(x0, k, big_y, forward_clearance, leader, r, kv, eps_p)) <= tolerance_s:
            return x0
        x0 -= step
    return -math.inf


def stall_x_d0_min(
    k: float, big_y: float, leader_speed: float, r: float, kv: float, stall_speed: float
) -> float:
    """Smallest x_d0 with v_f(0) >= v_stall [35]-[37]:

        x_d0 >= -k_v ln((1 + r) - r k v_stall / (v_l sqrt(k^2 + Y^2)))

    Returns +inf when the log's argument is <= 0 (no start position avoids the stall).
    """
    arg = (1.0 + r) - r * k * stall_speed / (leader_speed * math.hypot(k, big_y))
    if arg <= 0.0:
        return math.inf
    return -kv * math.log(arg)


def leader_x0_min(
    k: float,
    big_y: float,
    forward_clearance: float,
    leader_speed: float,
    r: float,
    kv: float,
    stall_speed: float,
) -> float:
    """x_l0,min = x_d0,min + f_c [38]."""
    return stall_x_d0_min(k, big_y, leader_speed, r, kv, stall_speed) + forward_clearance


def speed_envelope(
    k: float,
    y_final: float,
    forward_clearance: float,
    leader: LeaderMotion,
    r: float,
    kv: float,
    t_end: float,
    samples: int = 4001,
) -> SpeedEnvelope:
    """Follower total speed v_f = v_fx sqrt(1 + y'^2) sampled densely over [0, t_end]."""
    t = np.linspace(0.0, max(t_end, 1e-9), samples)
    e0 = leader.x0 - forward_clearance
    e = error_after(e0, leader.x(t) - leader.x0, r, kv)
    x = leader.x(t) - forward_clearance - e
    v = path_speed(along_track_speed(e, leader.velocity(t), r, kv), slope(x, k, abs(y_final)))
    i_min, i_max = int(np.argmin(v)), int(np.argmax(v))
    return SpeedEnvelope(float(v[i_min]), float(v[i_max]), float(t[i_min]), float(t[i_max]))
