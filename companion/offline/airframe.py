"""The follower's airframe in the offline simulator: sitl_stub's two models behind one face.

`follower.model` picks the model, with the values of the stub's own `model` key, so that
`companion simulate --model kinematic` flies the very dynamics the stub flies over MAVLink:

- `fixed_wing` (sitl_stub/models/fixed_wing.py): the Beard-McLain closed loops, fed as the
  `arduplane` output feeds ArduPlane: course over ground and airspeed (GUIDED_CHANGE_HEADING
  with HEADING_TYPE_COURSE_OVER_GROUND, GUIDED_CHANGE_SPEED) and the altitude;
- `multirotor` (sitl_stub/models/multirotor.py): a point mass that holds a ground-velocity
  demand within AC_WPNav's limits, fed as the `velocity` output feeds ArduCopter GUIDED: the
  Setpoint's NED velocity (SET_POSITION_TARGET_LOCAL_NED, ModeGuided::velaccel_control_run),
  facing the direction of travel above 1 m/s as the stub's ArduCopter face does
  (sitl_stub/multirotor_flight.py, WP_YAW_BEHAVIOR 2).

The stub's multirotor takes its top speed from the vehicle's max_speed (WPNAV_SPEED) and its
acceleration, climb and descent limits from the AC_WPNav defaults; the same here, from
`follower.max_speed` and MultirotorParams' defaults. Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.core.engagement import Setpoint
from companion.guidance.scenario import FollowerLimits, GuidanceParams
from sitl_stub.models import fixed_wing as fw
from sitl_stub.models import multirotor as mr

FACE_SPEED = 1.0  # m/s: above it the multirotor turns to face its travel (multirotor_flight.py)


@dataclass(frozen=True)
class FixedWing:
    """The fixed wing, steered by course over ground and airspeed (its own wind triangle)."""

    params: fw.FixedWingParams
    name: str = "fixed_wing"

    def start(self, heading: float, airspeed: float, altitude: float) -> fw.FixedWingState:
        speed = min(max(airspeed, self.params.stall_speed), self.params.max_speed)
        return fw.FixedWingState(0.0, 0.0, -altitude, heading, speed)

    def command(self, sp: Setpoint) -> fw.FixedWingCommand:
        return fw.FixedWingCommand(
            math.radians(sp.course_deg), sp.airspeed, sp.altitude, fw.CourseReference.COURSE
        )

    def step(self, state: fw.FixedWingState, command: fw.FixedWingCommand, dt: float,
             wind_north: float, wind_east: float) -> fw.FixedWingState:
        return fw.step(state, command, self.params, dt, wind_north, wind_east)


@dataclass(frozen=True)
class Multirotor:
    """The multirotor, steered by a ground-velocity demand; it can stop and hover."""

    params: mr.MultirotorParams
    name: str = "multirotor"

    def start(self, heading: float, ground_speed: float, altitude: float) -> mr.MultirotorState:
        speed = min(max(ground_speed, 0.0), self.params.max_speed)
        return mr.MultirotorState(
            0.0, 0.0, -altitude, speed * math.cos(heading), speed * math.sin(heading), 0.0,
            heading, airspeed=speed,
        )

    def command(self, sp: Setpoint) -> mr.MultirotorCommand:
        face = (
            math.atan2(sp.v_east, sp.v_north)
            if math.hypot(sp.v_north, sp.v_east) > FACE_SPEED
            else None
        )
        return mr.MultirotorCommand(sp.v_north, sp.v_east, sp.v_down, face)

    def step(self, state: mr.MultirotorState, command: mr.MultirotorCommand, dt: float,
             wind_north: float, wind_east: float) -> mr.MultirotorState:
        return mr.step(state, command, self.params, dt, wind_north, wind_east)


Airframe = FixedWing | Multirotor


def airframe_for(
    follower: FollowerLimits, guidance: GuidanceParams, heading_gain: float | None = None
) -> Airframe:
    """The model `follower.model` names, with the follower's limits and the loop gains."""
    if follower.model == "multirotor":
        return Multirotor(mr.MultirotorParams(max_speed=follower.max_speed))
    return FixedWing(
        fw.FixedWingParams(
            min_turn_radius=follower.min_turn_radius,
            stall_speed=follower.stall_speed,
            max_speed=follower.max_speed,
            heading_gain=heading_gain if heading_gain is not None else guidance.heading_gain,
            airspeed_gain=guidance.airspeed_gain,
        )
    )
