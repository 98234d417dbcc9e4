"""The per-tick guidance law: virtual target on the planned path plus the speed profile.

guidance.md section 9: a virtual target moves along the fixed spatial path [1] at lead
distance R ahead of the follower, which steers toward it (pursuit path following, the
"carrot" of Beard and McLain ch. 10); the along-track speed comes from [19] with the current
along-track error, and the ground speed from [46]. After the follower reaches the track line
the path *is* the track line, so the same law keeps station in the slot.

State in, command out; no clocks: the caller passes the telemetry time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import atan2, copysign, exp, expm1, hypot, sin, sqrt
from typing import NamedTuple


def _exp(z: float) -> float:
    """exp clamped below overflow: a follower kilometres behind the start still gets a finite
    (steep) path instead of an exception."""
    return math.exp(min(z, 700.0))


@dataclass(frozen=True)
class TrackPath:
    """The exponential path in the engagement frame, anchored at (x0, y0) [1].

    y = y_f - (y_f - y0) e^(-(x - x0)/k). With (x0, y0) = (0, 0) this is [1]; a re-anchored
    path (guidance.md section 10) starts from the follower's current position.
    """

    k: float
    y_final: float
    x0: float = 0.0
    y0: float = 0.0

    def y(self, x: float) -> float:
        return self.y_final - (self.y_final - self.y0) * _exp(-(x - self.x0) / self.k)

    def dy(self, x: float) -> float:
        return (self.y_final - self.y0) / self.k * _exp(-(x - self.x0) / self.k)

    def d2y(self, x: float) -> float:
        return -self.dy(x) / self.k


class GuidanceCommand(NamedTuple):
    """Desired motion over ground in the engagement frame (a named tuple: one per tick)."""

    course: float  # psi, rad clockwise from +Y (the leader's course is pi/2)
    ground_speed: float  # m/s, [46]
    along_track_speed: float  # v_fx from [19]
    along_track_error: float  # x_d - x, m
    cross_track_error: float  # signed distance to the path, m
    target_x: float
    target_y: float
    path_course: float  # psi of the path at the follower's projection


def project(path: TrackPath, x: float, y: float) -> float:
    """x of the path point nearest (x, y): Newton on d/dx_p [(x_p - x)^2 + (y(x_p) - y)^2]."""
    return _project(path.y_final, path.y_final - path.y0, path.k, path.x0, x, y)


# The per-tick functions below take the path as its numbers (y_f, a = y_f - y0, k, x0) and
# inline TrackPath.y / .dy and _exp, with the same expressions in the same order (so the same
# bits): this runs every tick, up to 14 evaluations of the path, and a method call costs more
# than its arithmetic. `EXP_MAX if z > EXP_MAX else z` is min(z, EXP_MAX), NaN included.
EXP_MAX = 700.0


def _project(yf: float, a: float, k: float, x0: float, x: float, y: float) -> float:
    # One exp per step: y, y' and y'' of the exponential share it.
    xp = x
    for _ in range(6):
        z = -(xp - x0) / k
        ex = a * exp(EXP_MAX if z > EXP_MAX else z)
        yp, d1 = yf - ex, ex / k
        d2 = -d1 / k
        dy = yp - y
        g = (xp - x) + dy * d1
        h = 1.0 + d1 * d1 + dy * d2
        if h <= 1e-9:
            break
        step = g / h
        xp -= step
        if abs(step) < 1e-9:
            break
    return xp


def virtual_target(
    path: TrackPath, x: float, y: float, lead: float
) -> tuple[float, float, float, float, float]:
    """(x_vt, y_vt, cross-track, x_p, y'(x_p)): the path point ahead of the projection x_p at
    distance `lead` from the follower (the projection itself when the follower is further than
    `lead` away), with the projection and the path's slope there."""
    return _virtual_target(path.y_final, path.y_final - path.y0, path.k, path.x0, x, y, lead)


def _virtual_target(
    yf: float, a: float, k: float, x0: float, x: float, y: float, lead: float
) -> tuple[float, float, float, float, float]:
    xp = _project(yf, a, k, x0, x, y)
    ak = a / k  # TrackPath.dy = (a / k) * e
    z = -(xp - x0) / k
    e = exp(EXP_MAX if z > EXP_MAX else z)  # y and y' at x_p share one exp
    yp = yf - a * e
    d1 = ak * e
    cross = hypot(xp - x, yp - y)
    side = (y - yp) - d1 * (x - xp)  # > 0: left of the path
    cross = copysign(cross, side)
    if abs(cross) >= lead:
        return xp, yp, cross, xp, d1
    # Along the tangent first, then Newton on |target - follower| = lead along the curve.
    lead2 = lead * lead
    xt = xp + sqrt(lead2 - cross * cross) / sqrt(1.0 + d1 * d1)
    for _ in range(6):
        z = -(xt - x0) / k
        e = exp(EXP_MAX if z > EXP_MAX else z)
        dx, dy = xt - x, yf - a * e - y  # yt - y
        f = dx**2 + dy**2 - lead2
        df = 2.0 * dx + 2.0 * dy * (ak * e)
        if df <= 1e-9:
            break
        step = f / df
        xt -= step
        if abs(step) < 1e-9:
            break
    z = -(xt - x0) / k
    return xt, yf - a * exp(EXP_MAX if z > EXP_MAX else z), cross, xp, d1


def track_command(
    path: TrackPath,
    x: float,
    y: float,
    x_desired: float,
    leader_speed: float,
    r: float,
    kv: float,
    lead_distance: float,
    min_ground_speed: float = 0.0,
    max_ground_speed: float = math.inf,
) -> GuidanceCommand:
    """One tick: course toward the virtual target, ground speed from [19] and [46].

    v_g,d = v_fx,d / sin(chi_d) [46] uses the path's own course at the projection (always
    between psi_0 and the leader's course, so sin > 0), not the momentary pursuit direction.
    """
    return track_command_on(
        path.k, path.y_final, path.x0, path.y0, x, y, x_desired, leader_speed, r, kv,
        lead_distance, min_ground_speed, max_ground_speed,
    )


def track_command_on(
    k: float,
    y_final: float,
    x0: float,
    y0: float,
    x: float,
    y: float,
    x_desired: float,
    leader_speed: float,
    r: float,
    kv: float,
    lead_distance: float,
    min_ground_speed: float = 0.0,
    max_ground_speed: float = math.inf,
) -> GuidanceCommand:
    """track_command on TrackPath(k, y_final, x0, y0), the path given by its numbers: the
    re-anchored path is a new one every tick, and building the frozen value costs more than
    this function's arithmetic."""
    xt, yt, cross, _, slope_p = _virtual_target(
        y_final, y_final - y0, k, x0, x, y, lead_distance
    )
    course = atan2(xt - x, yt - y)  # psi: clockwise from +Y
    error = x_desired - x
    z = -error / kv
    z = z if z < 50.0 else 50.0  # max(-50, min(50, z)), NaN as they treat it
    z = z if z > -50.0 else -50.0
    v_fx = leader_speed + (leader_speed / r) * (1.0 - exp(z))
    path_course = atan2(1.0, slope_p)
    v_g = v_fx / sin(path_course)
    v_g = min_ground_speed if min_ground_speed > v_g else v_g  # min(max(v_g, lo), hi)
    v_g = max_ground_speed if max_ground_speed < v_g else v_g
    return _new_command(GuidanceCommand, (course, v_g, v_fx, error, cross, xt, yt, path_course))


_new_command = tuple.__new__  # GuidanceCommand(*fields) without the generated __new__'s frame


def airspeed_for_ground_velocity(
    ground_speed: float, course_geo: float, wind_north: float, wind_east: float
) -> float:
    """The wind triangle [47]-[48]: V_a = |v_g - w| for the desired ground velocity.

    V_a,d^2 = v_g^2 + |w|^2 - 2 v_g (w_n cos chi + w_e sin chi), chi geographic.
    """
    # |v_g - w| in components: algebraically [48], but it cannot overflow for any finite wind.
    vg_n = ground_speed * math.cos(course_geo)
    vg_e = ground_speed * math.sin(course_geo)
    return math.hypot(vg_n - wind_north, vg_e - wind_east)


def reanchored_k(x_slot_at_tf: float, x: float, y: float, y_final: float, eps_p: float) -> float:
    """k' = (x_d(t_f) - x_c) / ln(|y_f - y_c| / eps_p): the closed-loop re-anchoring of
    guidance.md section 10, so the path from here reaches the track line at the planned t_f."""
    gap = abs(y_final - y)
    if gap <= eps_p:
        return math.inf
    return max(x_slot_at_tf - x, 1e-6) / math.log(gap / eps_p)


def pursuit_decay_length(k: float, lead: float, lag_distance: float = 0.0) -> float:
    """How fast a pursuing follower really closes the lateral gap of the path k.

    Steering at the virtual target `lead` ahead on y = y_f - a e^(-x/k), it closes the gap
    along the chord, at (1 - e^(-L/k)) / (L/k) of the path's own rate; and with a course
    hold that lags its command by tau, on the chord of lag_distance = v tau back, e^(v tau/k)
    times steeper. The gap decays as e^(-x/k_eff) with
    k_eff = L e^(-v tau/k) / (1 - e^(-L/k))  (-> k as L and v tau -> 0).
    """
    return lead * math.exp(-lag_distance / k) / -math.expm1(-lead / k)


def pursuit_corrected_k(
    k_needed: float, lead: float, lag_distance: float = 0.0, guess: float | None = None
) -> float:
    """The path constant k whose pursuit closes the gap as the path k_needed would:
    pursuit_decay_length(k) = k_needed, by fixed-point iteration (dk_eff/dk is about 1).

    Without it the follower on the re-anchored path reaches eps_p late (11 % slower closing
    for L = 30 m, k = 135 m: +0.058 % on the paper's Case 2) or early (the course lag)."""
    if not math.isfinite(k_needed) or k_needed <= 2.0 * lead:
        return k_needed
    # k_eff is about k + L/2 - v tau; `guess` (last tick's answer, scaled) starts closer.
    k = guess if guess is not None else k_needed - 0.5 * lead + lag_distance
    floor = 0.5 * k_needed
    k = floor if floor > k else k  # max(k, floor), NaN as max treats it
    tol = 1e-10 * k_needed
    for _ in range(12):
        # pursuit_decay_length(k, lead, lag_distance), inlined (the same expression)
        step = k_needed - lead * exp(-lag_distance / k) / -expm1(-lead / k)
        k += step
        k = floor if floor > k else k
        if abs(step) < tol:
            break
    return k
