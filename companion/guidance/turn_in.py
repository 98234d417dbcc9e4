"""The turn onto the path's initial heading, for a follower that is not already flying it.

The method (sections 1-8) starts the follower on the path at psi_0 [5]. A follower found on
another course (circling in GUIDED, as ArduPlane does when it has no target) first turns; that
turn takes time and moves it, so planning from where it is now would be late by about the
turn's duration. Here the turn is predicted as a circular arc at the follower's measured ground
speed and its minimum turn radius (the tightest turn the planner allows, [24]-[27]); the plan is
made from the arc's end, for the time left to the same absolute arrival instant.

Pure functions: no clock, no state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

MIN_TURN_DEG = 1.0  # below this the pursuit law absorbs the difference without a planned turn


@dataclass(frozen=True)
class TurnIn:
    """A predicted turn from course0 onto course1 (rad, geographic, clockwise from North)."""

    course0: float
    course1: float
    speed: float  # m/s over ground
    radius: float  # m
    duration: float  # s
    d_north: float  # displacement over the turn, m
    d_east: float

    @property
    def angle_deg(self) -> float:
        return math.degrees(wrap(self.course1 - self.course0))


def wrap(a: float) -> float:
    """Angle to (-pi, pi]."""
    a = (a + math.pi) % (2.0 * math.pi) - math.pi
    return math.pi if a == -math.pi else a


def predict_turn(course0: float, course1: float, speed: float, radius: float) -> TurnIn:
    """The arc from course0 to course1, turning the short way at `radius`.

    With chi changing at sign * v / R: dN = sign R (sin chi_1 - sin chi_0),
    dE = sign R (cos chi_0 - cos chi_1).
    """
    delta = wrap(course1 - course0)
    if speed <= 0.0 or radius <= 0.0 or delta == 0.0:
        return TurnIn(course0, course1, speed, radius, 0.0, 0.0, 0.0)
    sign = 1.0 if delta > 0.0 else -1.0
    c1 = course0 + delta
    return TurnIn(
        course0,
        course1,
        speed,
        radius,
        abs(delta) * radius / speed,
        sign * radius * (math.sin(c1) - math.sin(course0)),
        sign * radius * (math.cos(course0) - math.cos(c1)),
    )
