"""Kinematic fixed-wing guidance model after Beard and McLain, *Small Unmanned Aircraft*, ch. 9.

The autopilot is modelled by its closed loops, not by aerodynamics:

    p_n' = V_a cos(psi) + w_n,   p_e' = V_a sin(psi) + w_e          (psi: heading from North, cw)
    psi' = b_psi * wrap(psi_c - psi),  |psi'| <= V_a / R_min         (heading hold,
                                                                      coordinated-turn limit)
    V_a' = b_Va * (V_a_c - V_a),        V_stall <= V_a <= V_max       (airspeed hold)
    h'   = b_h * (h_c - h),             |h'| <= max_climb_rate        (altitude hold)

A course-over-ground command is turned into a heading command by the autopilot itself with
the wind it knows (the wind triangle), as ArduPlane's GUIDED_CHANGE_HEADING with
HEADING_TYPE_COURSE_OVER_GROUND does. This is the "realistic follower" of the paper's
Section 4 (guidance.md section 9); the same model is flown by the stub over MAVLink and by
`companion simulate --model kinematic` without it.

Pure functions on frozen values: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum


class CourseReference(Enum):
    """What the direction command means: air-relative heading, or course over ground."""

    HEADING = "heading"
    COURSE = "course"


@dataclass(frozen=True)
class FixedWingParams:
    """Airframe and autopilot-loop constants.

    Loop bandwidths follow Beard and McLain's examples for a small UAV (chapter 9 uses first-order
    course and airspeed loops with time constants of a few seconds); the turn limit is the
    coordinated-turn radius.
    """

    min_turn_radius: float = 25.0  # m
    stall_speed: float = 8.0  # m/s, lower airspeed bound
    max_speed: float = 30.0  # m/s, upper airspeed bound
    heading_gain: float = 2.0  # 1/s, b_psi
    airspeed_gain: float = 1.0  # 1/s, b_Va
    altitude_gain: float = 0.5  # 1/s, b_h
    max_climb_rate: float = 5.0  # m/s

    def max_turn_rate(self, airspeed: float) -> float:
        """Largest |psi'| in rad/s: V_a / R_min."""
        return airspeed / self.min_turn_radius


@dataclass(frozen=True)
class FixedWingState:
    """Local NED position (m), heading (rad from North, cw), airspeed (m/s), turn rate (rad/s)."""

    north: float
    east: float
    down: float
    heading: float
    airspeed: float
    turn_rate: float = 0.0
    climb_rate: float = 0.0

    @property
    def altitude(self) -> float:
        return -self.down

    def ground_velocity(self, wind_north: float, wind_east: float) -> tuple[float, float]:
        return (
            self.airspeed * math.cos(self.heading) + wind_north,
            self.airspeed * math.sin(self.heading) + wind_east,
        )


@dataclass(frozen=True)
class FixedWingCommand:
    """What the autopilot's guided loops are asked to hold."""

    direction: float  # rad from North, cw
    airspeed: float  # m/s
    altitude: float  # m above the local origin
    reference: CourseReference = CourseReference.HEADING


def wrap_pi(angle: float) -> float:
    """Angle in (-pi, pi]."""
    a = math.fmod(angle + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def heading_for_course(
    course: float, airspeed: float, wind_north: float, wind_east: float
) -> float:
    """Heading that makes good `course` over ground in the given wind (wind triangle).

    Ground velocity V_g (cos chi, sin chi) = V_a (cos psi, sin psi) + w; its component across
    chi must vanish: V_a sin(psi - chi) = w_n sin chi - w_e cos chi. When the crosswind exceeds
    the airspeed no heading holds the course; the autopilot then points into the crosswind.
    """
    cross = (wind_north * math.sin(course) - wind_east * math.cos(course)) / max(airspeed, 1e-6)
    cross = max(-1.0, min(1.0, cross))
    return wrap_pi(course + math.asin(cross))


def derivatives(
    state: FixedWingState,
    command: FixedWingCommand,
    params: FixedWingParams,
    wind_north: float,
    wind_east: float,
) -> tuple[float, float, float, float, float]:
    """(p_n', p_e', p_d', psi', V_a') of the closed-loop kinematic model."""
    airspeed_cmd = min(max(command.airspeed, params.stall_speed), params.max_speed)
    if command.reference is CourseReference.COURSE:
        heading_cmd = heading_for_course(command.direction, state.airspeed, wind_north, wind_east)
    else:
        heading_cmd = command.direction
    limit = params.max_turn_rate(state.airspeed)
    turn_rate = params.heading_gain * wrap_pi(heading_cmd - state.heading)
    turn_rate = max(-limit, min(limit, turn_rate))
    climb = params.altitude_gain * (command.altitude - state.altitude)
    climb = max(-params.max_climb_rate, min(params.max_climb_rate, climb))
    v_north, v_east = state.ground_velocity(wind_north, wind_east)
    return (
        v_north,
        v_east,
        -climb,
        turn_rate,
        params.airspeed_gain * (airspeed_cmd - state.airspeed),
    )


def step(
    state: FixedWingState,
    command: FixedWingCommand,
    params: FixedWingParams,
    dt: float,
    wind_north: float = 0.0,
    wind_east: float = 0.0,
) -> FixedWingState:
    """Advance the model by dt seconds (classical RK4, command held over the step).

    The saturations make the right-hand side only piecewise smooth, so RK4 is exact to the step
    size chosen by the caller (the stub and the simulator use 10 ms or less).
    """

    # The stages below are `derivatives` written out with plain floats (no intermediate
    # states, no calls per term): the stub runs this for every vehicle at 100 Hz, and the
    # arithmetic is the same expression for expression, so the result is bit for bit that of
    # RK4 over `derivatives` (tests/stub/test_models.py checks it).
    lo, hi = params.stall_speed, params.max_speed
    airspeed_cmd = min(max(command.airspeed, lo), hi)
    course = command.reference is CourseReference.COURSE
    direction = command.direction
    if course:
        cross_wind = wind_north * math.sin(direction) - wind_east * math.cos(direction)
    k_psi, k_va, k_h = params.heading_gain, params.airspeed_gain, params.altitude_gain
    radius, max_climb = params.min_turn_radius, params.max_climb_rate
    altitude_cmd = command.altitude
    cos, sin, asin, pi, two_pi = math.cos, math.sin, math.asin, math.pi, 2.0 * math.pi
    fmod = math.fmod

    def rates(heading: float, airspeed: float, down: float) -> tuple[float, ...]:
        if course:
            cross = cross_wind / max(airspeed, 1e-6)
            cross = max(-1.0, min(1.0, cross))
            a = fmod(direction + asin(cross) + pi, two_pi)  # wrap_pi, inlined
            if a <= 0.0:
                a += two_pi
            heading_cmd = a - pi
        else:
            heading_cmd = direction
        limit = airspeed / radius
        a = fmod(heading_cmd - heading + pi, two_pi)
        if a <= 0.0:
            a += two_pi
        turn_rate = k_psi * (a - pi)
        turn_rate = max(-limit, min(limit, turn_rate))
        climb = k_h * (altitude_cmd - -down)
        climb = max(-max_climb, min(max_climb, climb))
        return (airspeed * cos(heading) + wind_north, airspeed * sin(heading) + wind_east,
                -climb, turn_rate, k_va * (airspeed_cmd - airspeed))

    d0, h0, v0 = state.down, state.heading, state.airspeed
    k1 = rates(h0, v0, d0)
    half = dt / 2
    k2 = rates(h0 + half * k1[3], v0 + half * k1[4], d0 + half * k1[2])
    k3 = rates(h0 + half * k2[3], v0 + half * k2[4], d0 + half * k2[2])
    k4 = rates(h0 + dt * k3[3], v0 + dt * k3[4], d0 + dt * k3[2])
    d = ((k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]) / 6.0,
         (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]) / 6.0,
         (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2]) / 6.0,
         (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3]) / 6.0,
         (k1[4] + 2 * k2[4] + 2 * k3[4] + k4[4]) / 6.0)
    airspeed = min(max(state.airspeed + dt * d[4], params.stall_speed), params.max_speed)
    return FixedWingState(
        north=state.north + dt * d[0],
        east=state.east + dt * d[1],
        down=state.down + dt * d[2],
        heading=wrap_pi(state.heading + dt * d[3]),
        airspeed=airspeed,
        turn_rate=d[3],
        climb_rate=-d[2],
    )
