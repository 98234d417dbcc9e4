"""Engagement time [31]-[33], Algorithm 1, and the accelerating leader [56]-[59]."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class LeaderMotion:
    """x_l(t) = x_l0 + v_l0 t + a t^2 / 2 along +X; y_l = y_l0 (a non-manoeuvring leader)."""

    x0: float
    y0: float
    speed: float
    accel: float = 0.0

    def x(self, t):
        return self.x0 + self.speed * t + 0.5 * self.accel * t * t

    def velocity(self, t):
        return self.speed + self.accel * t

    def time_to_travel(self, distance: float) -> float:
        """Smallest t >= 0 with v_l0 t + a t^2/2 = distance (inf if never reached)."""
        if distance <= 0.0:
            return 0.0
        a, v = self.accel, self.speed
        if abs(a) < 1e-15:
            return distance / v if v > 0 else math.inf
        disc = v * v + 2.0 * a * distance
        if disc < 0.0:
            return math.inf  # a decelerating leader stops first
        # Citardauq form: no cancellation when a*distance << v^2.
        return 2.0 * distance / (v + math.sqrt(disc))


def engagement_time(
    k: float, big_y: float, forward_clearance: float, leader: LeaderMotion, eps_p: float
) -> float:
    """t_f for a given k: the leader reaches x* + f_c [31].

    Constant speed: t_f = (k ln(Y/eps_p) + f_c - x_l0) / v_l [32]; with acceleration the
    quadratic of [56]-[59] is solved for t_f.
    """
    return leader.time_to_travel(k * math.log(big_y / eps_p) + forward_clearance - leader.x0)


def k_for_engagement_time(
    t_f: float, big_y: float, forward_clearance: float, leader: LeaderMotion, eps_p: float
) -> float:
    """Algorithm 1 / [59]: k = (x_l0 - f_c + v_l0 t_f + (a/2) t_f^2) / ln(Y/eps_p)."""
    return (leader.x(t_f) - forward_clearance) / math.log(big_y / eps_p)
