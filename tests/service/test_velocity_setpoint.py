"""outputs.VelocitySetpoint: the formation's velocity setpoint, made and packed with less work,
must be link/commands.velocity_ned's datagram to the byte (the tlog and the vehicle see no
difference), on a plain, a signed and a MAVLink 1 link."""

from __future__ import annotations

import math
import random

import pytest

from companion.core.outputs import VelocitySetpoint
from companion.link import commands as cmd
from companion.link._mav import mavlink2


class _Wire:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf) -> None:
        self.frames.append(bytes(buf))


def _pair(signed: bool = False):
    out = []
    for _ in range(2):
        wire = _Wire()
        mav = mavlink2.MAVLink(wire, srcSystem=7, srcComponent=191)
        if signed:
            mav.signing.secret_key = bytes(range(32))
            mav.signing.link_id = 3
            mav.signing.timestamp = 123_456
            mav.signing.sign_outgoing = True
        out.append((mav, wire))
    return out


def _values(rnd: random.Random) -> tuple[float, float, float]:
    pick = (0.0, -0.0, 1e-45, 3.4e38, -12.5, 25.0)
    return tuple(rnd.choice(pick) if rnd.random() < 0.3 else rnd.uniform(-60.0, 60.0)
                 for _ in range(3))  # type: ignore[return-value]


@pytest.mark.parametrize("signed", [False, True])
def test_same_datagram_as_velocity_ned(signed):
    (ma, wa), (mb, wb) = _pair(signed)
    rnd = random.Random(11)
    for _ in range(3000):
        vn, ve, vd = _values(rnd)
        boot_ms = rnd.choice((0, 1, 2**32 - 1, 2**32 + 5, rnd.randrange(0, 2**32)))
        target = rnd.randrange(0, 256)
        a = cmd.velocity_ned(target, 1, vn, ve, vd, time_boot_ms=boot_ms)
        b = VelocitySetpoint.make(target, 1, vn, ve, vd, boot_ms)
        ma.send(a)
        mb.send(b)
        assert b.get_msgbuf() == a.get_msgbuf()
        assert (b.get_crc(), b.get_payload()) == (a.get_crc(), a.get_payload())
        assert b.get_header().seq == a.get_header().seq
    assert wb.frames == wa.frames
    assert ma.seq == mb.seq


def test_mavlink1_link_packs_as_pymavlink():
    (ma, wa), (mb, wb) = _pair()
    a = cmd.velocity_ned(3, 1, 1.5, -2.25, 0.5, time_boot_ms=777)
    b = VelocitySetpoint.make(3, 1, 1.5, -2.25, 0.5, 777)
    ma.send(a, force_mavlink1=True)
    mb.send(b, force_mavlink1=True)
    assert wb.frames == wa.frames


def test_decodes_to_the_fields_given():
    (mav, wire), _ = _pair()
    mav.send(VelocitySetpoint.make(9, 1, 3.0, -4.0, 0.25, 2**32 + 40))
    parser = mavlink2.MAVLink(None)
    (m,) = parser.parse_buffer(wire.frames[0])
    assert m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert (m.target_system, m.target_component, m.time_boot_ms) == (9, 1, 40)
    assert (m.vx, m.vy, m.vz) == (3.0, -4.0, 0.25)
    assert m.type_mask == cmd.TYPE_MASK_VELOCITY


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_refused_as_velocity_ned(bad):
    for i in range(3):
        v = [1.0, 2.0, 3.0]
        v[i] = bad
        with pytest.raises(ValueError) as ours:
            VelocitySetpoint.make(2, 1, *v, 0)
        with pytest.raises(ValueError) as theirs:
            cmd.velocity_ned(2, 1, *v)
        assert str(ours.value) == str(theirs.value)
