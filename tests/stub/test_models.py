"""The models' numerics: the fixed wing's fast step is RK4 over `derivatives`, bit for bit
(so `companion simulate` and the stub fly exactly what the equations say); the multirotor
holds its limits and hovers."""

from __future__ import annotations

import math
from dataclasses import replace

from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_stub.models import fixed_wing as fw
from sitl_stub.models import multirotor as mr


def reference_step(state, command, params, dt, wn, we):
    """Classical RK4 over fw.derivatives, the textbook way (the model's definition)."""
    def f(s):
        return fw.derivatives(s, command, params, wn, we)

    def nudge(d, h):
        return replace(state, north=state.north + h * d[0], east=state.east + h * d[1],
                       down=state.down + h * d[2], heading=state.heading + h * d[3],
                       airspeed=state.airspeed + h * d[4])

    k1 = f(state)
    k2 = f(nudge(k1, dt / 2))
    k3 = f(nudge(k2, dt / 2))
    k4 = f(nudge(k3, dt))
    d = tuple((a + 2 * b + 2 * c + e) / 6.0 for a, b, c, e in zip(k1, k2, k3, k4, strict=True))
    airspeed = min(max(state.airspeed + dt * d[4], params.stall_speed), params.max_speed)
    return fw.FixedWingState(state.north + dt * d[0], state.east + dt * d[1],
                             state.down + dt * d[2], fw.wrap_pi(state.heading + dt * d[3]),
                             airspeed, d[3], -d[2])


angles = st.floats(-7.0, 7.0)
speeds = st.floats(8.0, 30.0)


@settings(max_examples=400, deadline=None)
@given(angles, speeds, st.floats(-200, 200), angles, st.floats(0, 40), st.floats(-100, 100),
       st.booleans(), st.floats(-12, 12), st.floats(-12, 12), st.sampled_from([0.01, 0.005]))
def test_fast_step_is_rk4_over_derivatives_bit_for_bit(heading, airspeed, down, direction,
                                                      airspeed_cmd, altitude, by_course, wn,
                                                      we, dt):
    params = fw.FixedWingParams()
    state = fw.FixedWingState(10.0, -20.0, down, heading, airspeed)
    ref = fw.CourseReference.COURSE if by_course else fw.CourseReference.HEADING
    command = fw.FixedWingCommand(direction, airspeed_cmd, altitude, ref)
    assert fw.step(state, command, params, dt, wn, we) == reference_step(
        state, command, params, dt, wn, we)


def test_multirotor_hovers_and_respects_its_limits():
    p = mr.MultirotorParams(max_speed=10.0, max_accel=2.5)
    s = mr.MultirotorState(0, 0, -20, 0, 0, 0, 0.0)
    worst_accel = 0.0
    for _ in range(2000):  # 20 s: go east at full speed
        n = mr.step(s, mr.MultirotorCommand(0.0, 25.0, 0.0), p, 0.01, 3.0, 0.0)
        worst_accel = max(worst_accel, math.hypot(n.v_north - s.v_north,
                                                  n.v_east - s.v_east) / 0.01)
        s = n
    assert math.isclose(s.v_east, 10.0) and worst_accel <= 2.5 + 1e-9  # WPNAV_SPEED/_ACCEL
    assert math.isclose(s.airspeed, math.hypot(3.0, 10.0))  # ground velocity minus the wind
    for _ in range(3000):  # then stop at a point ahead and hover there
        vn, ve = mr.position_velocity(0.0 - s.north, 250.0 - s.east, p)
        s = mr.step(s, mr.MultirotorCommand(vn, ve, 0.0), p, 0.01)
    assert abs(s.east - 250.0) < 0.05 and math.hypot(s.v_north, s.v_east) < 0.01
    assert s.altitude == 20.0  # altitude held exactly with no climb demand
