"""Kinematic multirotor: a point mass whose autopilot holds a velocity, within limits.

Like fixed_wing.py this models the closed loops, not the aerodynamics. ArduCopter's position
controller (AC_PosControl) turns every mode into a velocity demand shaped by a square-root
controller, and its velocity loop reaches the demand with a bounded acceleration:

    v' = clamp(b_v * (v_c - v), |a| <= a_max)           (horizontal, a_max = WPNAV_ACCEL)
    w' = clamp(b_v * (w_c - w), |a_z| <= a_max_z)        (vertical)
    |v_c| <= WPNAV_SPEED,  -WPNAV_SPEED_DN <= climb <= WPNAV_SPEED_UP
    psi' = clamp(b_psi * wrap(psi_c - psi), |psi'| <= yaw_rate_max)

It can stop and hover (v_c = 0), which a fixed wing cannot. The velocity is over ground: the
autopilot flies its position estimate, so the wind shows only in the reported airspeed and
attitude. `position_velocity` is the square-root position controller (AC_PosControl
sqrt_controller): v = min(k_p d, sqrt(2 a d)) towards the target, capped at the speed limit.

Pure functions on frozen values: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl_stub.models.fixed_wing import wrap_pi


@dataclass(frozen=True)
class MultirotorParams:
    """Limits (AC_WPNav defaults: 10 m/s, 2.5 m/s up, 1.5 m/s down, 2.5 m/s^2) and loop gains."""

    max_speed: float = 10.0  # m/s horizontal (WPNAV_SPEED 1000 cm/s)
    max_climb: float = 2.5  # m/s (WPNAV_SPEED_UP 250 cm/s)
    max_descent: float = 1.5  # m/s (WPNAV_SPEED_DN 150 cm/s)
    max_accel: float = 2.5  # m/s^2 horizontal (WPNAV_ACCEL 250 cm/s/s)
    max_accel_z: float = 2.5  # m/s^2 vertical (PILOT_ACCEL_Z 250 cm/s/s)
    velocity_gain: float = 2.0  # 1/s, b_v of the velocity loop
    position_gain: float = 1.0  # 1/s, k_p of the position loop (PSC_POSXY_P 1.0)
    heading_gain: float = 2.0  # 1/s
    max_yaw_rate: float = math.radians(90.0)  # rad/s (ATC_RATE_Y_MAX is higher; AUTO yaw slower)


@dataclass(frozen=True)
class MultirotorState:
    """Local NED position and ground velocity (m, m/s), heading (rad from North, cw)."""

    north: float
    east: float
    down: float
    v_north: float
    v_east: float
    v_down: float
    heading: float
    yaw_rate: float = 0.0
    airspeed: float = 0.0  # |ground velocity - wind|, for VFR_HUD and the attitude

    @property
    def altitude(self) -> float:
        return -self.down

    @property
    def climb_rate(self) -> float:
        return -self.v_down

    @property
    def turn_rate(self) -> float:
        return self.yaw_rate

    def ground_velocity(self, wind_north: float = 0.0,
                        wind_east: float = 0.0) -> tuple[float, float]:
        return self.v_north, self.v_east


@dataclass(frozen=True)
class MultirotorCommand:
    """A ground-velocity demand (NED, m/s) and a heading to hold (None: keep the heading)."""

    v_north: float
    v_east: float
    v_down: float
    heading: float | None = None


def _limit(x: float, y: float, limit: float) -> tuple[float, float]:
    n = math.hypot(x, y)
    if n > limit > 0:
        return x * limit / n, y * limit / n
    return x, y


def position_velocity(dn: float, de: float, params: MultirotorParams,
                      speed: float | None = None) -> tuple[float, float]:
    """Horizontal velocity demand towards a point (dn, de) m away: the square-root controller."""
    d = math.hypot(dn, de)
    if d < 1e-6:
        return 0.0, 0.0
    cap = min(speed if speed is not None else params.max_speed, params.max_speed)
    v = min(params.position_gain * d, math.sqrt(2.0 * params.max_accel * d), cap)
    return dn / d * v, de / d * v


def climb_velocity(d_alt: float, params: MultirotorParams,
                   climb: float | None = None) -> float:
    """Vertical velocity demand (down positive) to close d_alt m of altitude error."""
    up = min(climb if climb is not None else params.max_climb, params.max_climb)
    v = math.copysign(min(params.position_gain * abs(d_alt),
                          math.sqrt(2.0 * params.max_accel_z * abs(d_alt))), d_alt)
    return -max(-params.max_descent, min(up, v))


def step(state: MultirotorState, command: MultirotorCommand, params: MultirotorParams,
         dt: float, wind_north: float = 0.0, wind_east: float = 0.0) -> MultirotorState:
    """Advance by dt (semi-implicit Euler: the velocity first, then the position with it)."""
    vn_c, ve_c = _limit(command.v_north, command.v_east, params.max_speed)
    vd_c = max(-params.max_climb, min(params.max_descent, command.v_down))
    an, ae = _limit(params.velocity_gain * (vn_c - state.v_north),
                    params.velocity_gain * (ve_c - state.v_east), params.max_accel)
    ad = max(-params.max_accel_z, min(params.max_accel_z,
                                      params.velocity_gain * (vd_c - state.v_down)))
    # never overshoot the demand within one step
    vn = state.v_north + an * dt if abs(an * dt) < abs(vn_c - state.v_north) else vn_c
    ve = state.v_east + ae * dt if abs(ae * dt) < abs(ve_c - state.v_east) else ve_c
    vd = state.v_down + ad * dt if abs(ad * dt) < abs(vd_c - state.v_down) else vd_c
    yaw_rate = 0.0
    if command.heading is not None:
        yaw_rate = params.heading_gain * wrap_pi(command.heading - state.heading)
        yaw_rate = max(-params.max_yaw_rate, min(params.max_yaw_rate, yaw_rate))
    return MultirotorState(
        north=state.north + vn * dt,
        east=state.east + ve * dt,
        down=state.down + vd * dt,
        v_north=vn,
        v_east=ve,
        v_down=vd,
        heading=wrap_pi(state.heading + yaw_rate * dt),
        yaw_rate=yaw_rate,
        airspeed=math.hypot(vn - wind_north, ve - wind_east),
    )
