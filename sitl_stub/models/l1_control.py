"""L1 lateral guidance for straight legs, after ArduPilot's AP_L1_Control::update_waypoint.

Park, Deyst and How, "A New Nonlinear Guidance Logic for Trajectory Tracking" (AIAA 2004-4900),
as ArduPilot implements it: a reference point L1 ahead on the leg, with

    L1   = (1/pi) * damping * period * V_g
    K_L1 = 4 * damping^2
    Nu   = Nu1 + Nu2,  sin(Nu1) = crosstrack / L1 (limited to +-45 deg capture),
                       Nu2 = angle of the ground velocity to the leg
    a_lat = K_L1 * V_g^2 / L1 * sin(Nu),  Nu limited to +-90 deg

and the two special cases: far behind the start point (a 135 deg arc) fly to the start point;
more than 3 s past the end point fly back to it. Tunables, as AP_L1_Control documents them:

- NAVL1_PERIOD (s, default 20 in the library, 17 in ArduPlane's defaults): the primary control
  of how aggressively the aircraft turns onto the leg; larger for less responsive airframes,
  about 15 for small agile ones; change it in small steps (much too small -> radical turns).
- NAVL1_DAMPING (default 0.75): raise in 0.05 steps if the track overshoots; 0.7..0.85.

The crosstrack integrator (NAVL1_XTRACK_I) is left out: the kinematic model has no trim
error for it to remove. Pure function, no clock: positions in metres NE, velocity in m/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

DEFAULT_PERIOD = 17.0  # s, ArduPlane's NAVL1_PERIOD default (AP_L1_Control's own: 20)
DEFAULT_DAMPING = 0.75


@dataclass(frozen=True)
class L1Output:
    lateral_accel: float  # m/s^2, positive = turn right (clockwise seen from above)
    crosstrack: float  # m, positive = left of the leg
    along_track: float  # m from the start point along the leg
    leg_length: float  # m


def _cross(ax: float, ay: float, bx: float, by: float) -> float:
    return ax * by - ay * bx  # Vector2f operator% in ArduPilot


def update_waypoint(
    north: float, east: float, v_north: float, v_east: float,
    a_north: float, a_east: float, b_north: float, b_east: float,
    period: float = DEFAULT_PERIOD, damping: float = DEFAULT_DAMPING,
) -> L1Output:
    """The lateral acceleration that flies the leg A -> B (AP_L1_Control::update_waypoint)."""
    k_l1 = 4.0 * damping * damping
    vg = math.hypot(v_north, v_east)
    if vg < 0.1:
        vg = 0.1
        v_north, v_east = vg, 0.0
    l1 = max(0.3183099 * damping * period * vg, 0.1)
    abn, abe = b_north - a_north, b_east - a_east
    ab_len = math.hypot(abn, abe)
    if ab_len < 1e-6:
        abn, abe = b_north - north, b_east - east
        if math.hypot(abn, abe) < 1e-6:
            abn, abe = v_north, v_east
    norm = math.hypot(abn, abe)
    abn, abe = abn / norm, abe / norm
    an, ae = north - a_north, east - a_east
    crosstrack = _cross(an, ae, abn, abe)
    a_dist = math.hypot(an, ae)
    along = an * abn + ae * abe
    if a_dist > l1 and along / max(a_dist, 1.0) < -0.7071:
        un, ue = -an / a_dist, -ae / a_dist  # towards A
        nu = math.atan2(_cross(v_north, v_east, un, ue), v_north * un + v_east * ue)
    elif along > ab_len + vg * 3.0:
        bn, be = north - b_north, east - b_east
        d = max(math.hypot(bn, be), 1e-9)
        un, ue = -bn / d, -be / d  # towards B
        nu = math.atan2(_cross(v_north, v_east, un, ue), v_north * un + v_east * ue)
    else:
        nu2 = math.atan2(_cross(v_north, v_east, abn, abe), v_north * abn + v_east * abe)
        sine_nu1 = max(-0.7071, min(0.7071, crosstrack / l1))
        nu = math.asin(sine_nu1) + nu2
    nu = max(-math.pi / 2, min(math.pi / 2, nu))
    # ArduPilot's sign: a positive demand rolls right (clockwise); right of the leg the
    # crosstrack is negative, so Nu1 < 0 turns left, back onto the leg
    accel = k_l1 * vg * vg / l1 * math.sin(nu)
    return L1Output(accel, crosstrack, along, ab_len)
