"""The slot in the leader's frame, and station keeping on it through turns (guidance.md §12).

The slot rotates with the leader's course chi, as AP_Follow's offsets do with
FOLL_OFS_TYPE = 1 (libraries/AP_Follow/AP_Follow.cpp, update_estimates(): the FRD offset
rotated by the estimated heading):

    s = p_L + r,   r = -f_c u(chi) + l_c n(chi),   u = (cos chi, sin chi), n = (-sin chi, cos chi)

in (north, east); n is u's right normal, so the slot is f_c behind and l_c to the right.

Turn terms. With omega = dchi/dt (clockwise seen from above, i.e. a rotation about Down), the
offset turns with the course: dr/dt = omega (dr/dchi) = omega (-r_e, r_n), which is the cross
product omega_vec x r with omega_vec = (0, 0, omega) in NED. So the slot's own velocity is

    v_s = v_L + omega x r                                                      (slot velocity)

and station keeping commands v_s plus a correction on the slot error, v = v_s + K (s - p_F).
On a turn the slot flies a circle about the leader's centre of turn, radius
|v_s| / |omega|; for a purely lateral slot on the outside of the turn (leader turning away from
the slot's side) |v_s| = v (1 + l_c |omega| / v) and the radius is (v/|omega|)(1 + l_c |omega|/v),
on the inside both shrink by the same factor. When that speed exceeds the follower's maximum or
falls below its stall speed, or that radius is tighter than its own R_min, the follower cannot
hold the slot: `slot_limits` names which.

AP_Follow (after ArduPilot PR 33038, update_estimates()) adds to the offset velocity
`offset_cross * offset_length_m * heading_rate` with offset_cross = offset x (0, 0, 1):
that is (r_e, -r_n) |r| omega, the derivative above with the opposite sign and an extra factor
|r| as we read it; this module uses the derivative. Its defaults we take for the baseline
(tests/benchmarks/bench_follow_baseline.py): FOLL_POS_P = 0.1 (AP_FOLLOW_POS_P_DEFAULT).

Pure functions; named tuples because they are built on every tick.
"""

from __future__ import annotations

import math
from typing import NamedTuple

# Correction gain on the slot error (1/s). With a first-order course hold of bandwidth b
# (2 /s in the kinematic model) the lateral error obeys y'' + b y' + b K y = 0: K = 0.5 gives
# damping sqrt(b / 4K) = 1, and the same K on the airspeed loop (1 /s) 0.7.
STATION_GAIN = 0.5


class Slot(NamedTuple):
    north: float
    east: float
    v_north: float  # the slot's own velocity v_s
    v_east: float
    course: float  # the leader's course chi, rad from North
    course_rate: float  # omega, rad/s clockwise


def offset(course: float, forward: float, lateral: float) -> tuple[float, float]:
    """r = -f_c u(chi) + l_c n(chi): f_c behind the leader, l_c to its right."""
    c, s = math.cos(course), math.sin(course)
    return -forward * c - lateral * s, -forward * s + lateral * c


def turn_velocity(course_rate: float, r_north: float, r_east: float) -> tuple[float, float]:
    """omega x r for omega about Down: the velocity of an offset turning with the course."""
    return -course_rate * r_east, course_rate * r_north


def rotating_slot(
    north: float,
    east: float,
    v_north: float,
    v_east: float,
    course: float,
    course_rate: float,
    forward: float,
    lateral: float,
) -> Slot:
    """The slot and its velocity v_s = v_L + omega x r for the leader's state."""
    rn, re = offset(course, forward, lateral)
    wn, we = turn_velocity(course_rate, rn, re)
    return Slot(north + rn, east + re, v_north + wn, v_east + we, course, course_rate)


def station_keeping_velocity(
    slot: Slot, north: float, east: float, gain: float = STATION_GAIN
) -> tuple[float, float]:
    """v = v_s + K (s - p_F): the slot's velocity as feed-forward, a P correction on its error."""
    return (slot.v_north + gain * (slot.north - north), slot.v_east + gain * (slot.east - east))


def slot_limits(
    slot: Slot, stall_speed: float, max_speed: float, min_turn_radius: float
) -> str | None:
    """Why the follower cannot fly the slot's own motion, or None when it can."""
    speed = math.hypot(slot.v_north, slot.v_east)
    if speed > max_speed:
        return f"the slot needs {speed:.1f} m/s, above the follower's max_speed {max_speed:g}"
    if speed < stall_speed:
        return f"the slot needs {speed:.1f} m/s, below the follower's stall_speed {stall_speed:g}"
    if abs(slot.course_rate) > 1e-6:
        radius = speed / abs(slot.course_rate)
        if radius < min_turn_radius:
            return (
                f"the slot turns on a {radius:.1f} m radius, tighter than the follower's "
                f"min_turn_radius {min_turn_radius:g}"
            )
    return None
