"""Mixin of Vehicle: what each mode asks of the multirotor model (models/multirotor.py).

ArduCopter's modes all end in its position controller, so here each becomes a velocity demand:
- GUIDED velocity target: the demand itself (ModeGuided::velaccel_control_run); a position
  target, LOITER, BRAKE, CIRCLE, POSHOLD, ALT_HOLD: hold the point (the stub has no pilot
  sticks, so the last three hold position too);
- AUTO scripted line: the scheduled ground velocity (course rate-limited as the fixed wing's),
  with the speed due one loop time constant ahead, so an accelerating leader keeps its plan;
- AUTO mission legs: to the leg's end at WPNAV_SPEED (or DO_CHANGE_SPEED), slowing with the
  square-root controller; loiter items hold the point;
- RTL (ArduCopter mode_rtl.cpp): climb to RTL_ALT above home if lower, return, then land;
- LAND (mode_land.cpp): descend at WPNAV_SPEED_DN down to 10 m (LAND_ALT_LOW), then at
  LAND_SPEED, touch down and disarm; a take-off climbs at WPNAV_SPEED_UP.
The heading follows the direction of travel above 1 m/s (WP_YAW_BEHAVIOR 2, "face next
waypoint"), and is held otherwise.
"""

from __future__ import annotations

import math

from sitl_stub.flavours.base import BEHAVIOUR
from sitl_stub.models import multirotor as mr
from sitl_stub.navigation import Leg, Loiter, Velocity

LAND_ALT_LOW = 10.0  # m, ArduCopter LAND_ALT_LOW default (1000 cm)
HOME_REACHED = 2.0  # m: RTL starts its descent this close to home


class MultirotorFlight:
    """Mixin of Vehicle for vehicles with `model = "multirotor"`."""

    def multirotor_params(self) -> mr.MultirotorParams:
        pr = self.params
        key = (pr["WPNAV_SPEED"], pr["WPNAV_SPEED_UP"], pr["WPNAV_SPEED_DN"], pr["WPNAV_ACCEL"])
        if key != getattr(self, "_mr_key", None):
            self._mr_key = key
            # any finite value is stored; the model flies sane ones
            self._mr_params = mr.MultirotorParams(
                max_speed=max(key[0] * 0.01, 0.2), max_climb=max(key[1] * 0.01, 0.1),
                max_descent=max(key[2] * 0.01, 0.1), max_accel=max(key[3] * 0.01, 0.5))
        return self._mr_params

    def _hold(self, p: mr.MultirotorParams, north: float, east: float,
              speed: float | None = None) -> tuple[float, float]:
        return mr.position_velocity(north - self.state.north, east - self.state.east, p, speed)

    def multirotor_command(self, dt: float) -> mr.MultirotorCommand:
        p = self.multirotor_params()
        s = self.state
        alt = self.alt_target
        behaviour = BEHAVIOUR[self.mode]
        climb = None
        vn = ve = 0.0
        if self.taking_off is not None:
            vn, ve = self._hold(p, *self.taking_off[:2])
            alt = self.taking_off[2]
        elif behaviour == "LAND" or self.landing is not None:
            n, e = self.landing if self.landing is not None else (s.north, s.east)
            vn, ve = self._hold(p, n, e)
            if math.hypot(n - s.north, e - s.east) < HOME_REACHED:
                above = s.altitude - self.ground_altitude()
                rate = p.max_descent if above > LAND_ALT_LOW else self.params["LAND_SPEED"] * 0.01
                return mr.MultirotorCommand(vn, ve, max(rate, 0.05), None)
            alt = s.altitude  # get there first
        elif behaviour == "RTL":
            hn, he, _ = self.home_ned
            rtl_alt = self.ground_altitude() + self.params["RTL_ALT"] * 0.01
            if s.altitude < rtl_alt - 0.5 and math.hypot(hn - s.north, he - s.east) > HOME_REACHED:
                alt = rtl_alt  # climb first (mode_rtl climb_start)
                if s.altitude < rtl_alt - 2.0:
                    return mr.MultirotorCommand(0.0, 0.0, mr.climb_velocity(alt - s.altitude, p))
            else:
                alt = max(s.altitude, rtl_alt) if s.altitude < rtl_alt else s.altitude
            vn, ve = self._hold(p, hn, he)
            if math.hypot(hn - s.north, he - s.east) < HOME_REACHED:
                self.land_at(hn, he)  # final descent (RTL_ALT_FINAL 0: land)
        elif self.mode == "AUTO" and not self.runner.active(self):
            vn, ve = self._scripted_velocity(dt, p)
        else:
            target = self.target
            if isinstance(target, Velocity):
                vn, ve = target.north, target.east
                return mr.MultirotorCommand(vn, ve, target.down, self._face(vn, ve))
            if isinstance(target, Leg):
                vn, ve = self._hold(p, target.b_north, target.b_east, self.airspeed_override)
            elif isinstance(target, Loiter):
                vn, ve = self._hold(p, target.north, target.east)
        vd = mr.climb_velocity(alt - s.altitude, p, climb)
        return mr.MultirotorCommand(vn, ve, vd, self._face(vn, ve))

    def _face(self, vn: float, ve: float) -> float | None:
        return math.atan2(ve, vn) if math.hypot(vn, ve) > 1.0 else None

    def _scripted_velocity(self, dt: float, p: mr.MultirotorParams) -> tuple[float, float]:
        desired = self.auto.course(self.t)
        speed = self.auto.speed(self.t)
        limit = (math.radians(self.cfg.turn_rate_deg_s) if self.cfg.turn_rate_deg_s
                 else 0.8 * max(speed, 0.1) / self.cfg.min_turn_radius) * dt
        self.auto_course_cmd += max(-limit, min(limit, desired - self.auto_course_cmd))
        c = self.auto_course_cmd
        ahead = self.auto.speed(self.t + 1.0 / p.velocity_gain)  # feed-forward of the ramp
        return ahead * math.cos(c), ahead * math.sin(c)
