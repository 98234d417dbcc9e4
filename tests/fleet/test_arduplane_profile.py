"""The arduplane output profile (companion/core/outputs.py PlaneCommands): a change of heading or
speed smaller than the step is held at most MAX_HOLD_S (issue 11: held until the 1 s refresh,
it put the ArduPlane faces of the formation demo millimetres off their path, +0.1 to +0.27 %
late), and a heading command allows the follower's own turn."""

import math

import pytest

from companion.core.engagement import Setpoint
from companion.core.outputs import (
    COURSE_STEP_DEG,
    MAX_HOLD_S,
    REFRESH_S,
    SPEED_STEP,
    PlaneCommands,
)

DT = 0.05  # s: 20 Hz


def _sp(t: float, course: float, airspeed: float, altitude: float = 100.0) -> Setpoint:
    return Setpoint(t, 0.0, 0.0, 0.0, course, airspeed, airspeed, altitude, 0.0, 0.0, 1.0)


def _kinds(cmds):
    return [c.kind for c in cmds]


def test_small_corrections_wait_at_most_the_hold():
    """The tail of the exponential: the course turns by a thousandth of a degree a tick and the
    airspeed by a fraction of a mm/s, both far below the step. They are sent every MAX_HOLD_S
    (not at the 1 s refresh), each with that tick's own value."""
    pc = PlaneCommands()
    pc.update(_sp(0.0, 95.0, 10.0))
    sent = []
    for i in range(1, 15):  # within one refresh period
        t = i * DT
        course, airspeed = 95.0 - 0.001 * i, 10.0 + 0.0004 * i
        cmds = pc.update(_sp(t, course, airspeed))
        if cmds:
            assert _kinds(cmds) == ["heading", "speed"], (i, cmds)
            assert cmds[0].value == course and cmds[1].value == airspeed
            sent.append(t)
    hold = round(MAX_HOLD_S / DT)
    assert sent == [pytest.approx(k * hold * DT) for k in range(1, len(sent) + 1)]
    assert len(sent) == 14 // hold


def test_an_unchanged_value_waits_for_the_refresh():
    """ArduPlane drops a repeat of the value it flies (is_equal in
    handle_command_int_guided_slew_commands): nothing is re-sent until the refresh."""
    pc = PlaneCommands()
    assert _kinds(pc.update(_sp(0.0, 90.0, 10.0))) == ["heading", "speed", "altitude"]
    n = int(round(REFRESH_S / DT))
    for i in range(1, n):
        assert pc.update(_sp(i * DT, 90.0, 10.0)) == [], i
    assert _kinds(pc.update(_sp(n * DT, 90.0, 10.0))) == ["heading", "speed", "altitude"]


def test_a_change_below_the_step_waits_a_change_above_does_not():
    """Crossing north counts the short way round."""
    pc = PlaneCommands()
    pc.update(_sp(0.0, 90.0, 10.0))
    assert pc.update(_sp(DT, 90.0 + 0.4 * COURSE_STEP_DEG, 10.0 + 0.4 * SPEED_STEP)) == []
    assert _kinds(pc.update(_sp(2 * DT, 90.0 + 1.2 * COURSE_STEP_DEG, 10.0))) == ["heading"]
    pc = PlaneCommands()
    pc.update(_sp(0.0, 0.0, 10.0))
    assert pc.update(_sp(DT, 360.0 - 0.4 * COURSE_STEP_DEG, 10.0)) == []
    assert _kinds(pc.update(_sp(DT + MAX_HOLD_S, 360.0 - 0.4 * COURSE_STEP_DEG, 10.0))) == [
        "heading"]


def test_a_course_just_below_north_is_sent_as_0_not_360():
    """359.9999999 deg packs to 360.0 as a float32, which ArduPlane denies (param2 >= 360,
    handle_command_int_guided_slew_commands): the command says 0."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from companion.link import commands as C

    mav = mavlink.MAVLink(None, 1, 191)
    for course in (360.0 - 1e-6, -1e-9, 360.0):
        raw = C.guided_change_heading(2, 1, course).pack(mav)
        m = mav.decode(bytearray(raw))
        assert 0.0 <= m.param2 < 360.0, (course, m.param2)


def test_a_heading_command_allows_the_followers_own_turn():
    """param3 is the lateral acceleration limit: ArduPlane banks at most atan(param3 / g)
    (mode_guided.cpp), and 0 means its floor of 0.05 m/s^2, 0.3 deg of bank. The limit is
    V_a^2 / R_min: a turn of the follower's minimum radius at the commanded airspeed."""
    pc = PlaneCommands(min_turn_radius=25.0)
    heading = next(c for c in pc.update(_sp(0.0, 90.0, 10.0)) if c.kind == "heading")
    assert heading.lateral_accel == 10.0**2 / 25.0
    bank = math.degrees(math.atan(heading.lateral_accel / 9.80665))
    assert 20.0 < bank < 25.0  # a real turn, not ArduPlane's 0.3 deg floor
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from companion.link import commands as C

    mav = mavlink.MAVLink(None, 1, 191)
    msg = C.guided_change_heading(2, 1, heading.value, max_lateral_accel_mps2=heading.lateral_accel)
    assert mav.decode(bytearray(msg.pack(mav))).param3 == 4.0
