"""What each flight mode asks of the airframe's loops: pure functions, no clock, no I/O.

The stub's modes (AUTO, GUIDED, LOITER, RTL) all end up as a `FixedWingCommand` for the
closed-loop kinematic model (models/fixed_wing.py); this module says how.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl_stub.models.fixed_wing import CourseReference, FixedWingCommand, FixedWingParams

ORBIT_GAIN = 2.0  # k_orbit of the orbit-following vector field (dimensionless)


@dataclass(frozen=True)
class Loiter:
    """Circle (north, east) at `radius` m; direction +1 clockwise (ArduPlane's default), -1 ccw."""

    north: float
    east: float
    radius: float
    direction: int = 1


@dataclass(frozen=True)
class Velocity:
    """ArduCopter GUIDED velocity target (NED, m/s), as set by SET_POSITION_TARGET_*."""

    north: float
    east: float
    down: float


@dataclass(frozen=True)
class Course:
    """ArduPlane GUIDED_CHANGE_HEADING target: course over ground or heading, rad cw from North."""

    direction: float
    reference: CourseReference


@dataclass(frozen=True)
class Leg:
    """AUTO: fly the straight leg from (a_north, a_east) to (b_north, b_east)."""

    a_north: float
    a_east: float
    b_north: float
    b_east: float


GuidedTarget = Loiter | Velocity | Course | Leg


def orbit_course(north: float, east: float, loiter: Loiter) -> float:
    """Course command of the orbit-following vector field (Beard and McLain, ch. 10, eq. 10.13).

    chi_c = gamma + lambda (pi/2 + atan(k (d - rho) / rho)), gamma the bearing from the centre.
    Far from the centre (d >> rho) this points at the centre, so the same law flies "home, then
    loiter" for RTL, and "to the new point, then circle it" for DO_REPOSITION.
    """
    dn, de = north - loiter.north, east - loiter.east
    d = math.hypot(dn, de)
    gamma = math.atan2(de, dn)
    rho = max(loiter.radius, 1.0)
    return gamma + loiter.direction * (math.pi / 2 + math.atan(ORBIT_GAIN * (d - rho) / rho))


def air_vector_for_ground(
    v_north: float, v_east: float, wind_north: float, wind_east: float
) -> tuple[float, float]:
    """(heading, airspeed) whose air vector plus the wind is the ground velocity (v_n, v_e)."""
    an, ae = v_north - wind_north, v_east - wind_east
    return math.atan2(ae, an), math.hypot(an, ae)


def velocity_command(
    target: Velocity,
    altitude: float,
    params: FixedWingParams,
    wind_north: float,
    wind_east: float,
) -> FixedWingCommand:
    """A velocity setpoint on the fixed-wing model: course and ground-speed command.

    The course is the setpoint's direction (kept over ground with the wind triangle); the airspeed
    is the one that gives the requested ground speed along it, clamped by the model to
    [stall_speed, max_speed]; the turn rate is limited by the model to V / R_min.
    """
    course = math.atan2(target.east, target.north)
    _, airspeed = air_vector_for_ground(target.north, target.east, wind_north, wind_east)
    airspeed = min(max(airspeed, params.stall_speed), params.max_speed)
    return FixedWingCommand(course, airspeed, altitude, CourseReference.COURSE)
