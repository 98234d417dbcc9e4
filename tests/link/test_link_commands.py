from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m2

from companion.link import commands as C
from companion.link.connection import Link
from companion.link.telemetry import CommandAck, TelemetryDecoder

from .conftest import FakeVehicle, free_port


def roundtrip(msg: Any) -> Any:
    mav = m2.MAVLink(None, srcSystem=2, srcComponent=191)
    return m2.MAVLink(None).decode(bytearray(msg.pack(mav)))


def test_velocity_ned_masks_and_fields() -> None:
    m = roundtrip(C.velocity_ned(1, 1, 3.5, -2.25, 0.5, time_boot_ms=1234))
    assert m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert (m.target_system, m.target_component, m.coordinate_frame) == (1, 1, 1)
    assert m.type_mask == 0x0DC7 == 3527
    assert (m.vx, m.vy, m.vz) == (3.5, -2.25, 0.5) and m.time_boot_ms == 1234
    m = roundtrip(C.velocity_ned(1, 1, 1.0, 2.0, 3.0, yaw_rad=1.5))
    assert m.type_mask == 0x09C7 == 2503  # same as MAVSDK set_velocity_ned
    assert m.yaw == pytest.approx(1.5)
    # ArduCopter: pos ignored (bits 0-2), vel used (bits 3-5 clear), accel ignored, no force
    assert m.type_mask & 0b111 == 0b111 and m.type_mask & 0b111000 == 0
    assert m.type_mask & 0b111000000 == 0b111000000 and not m.type_mask & (1 << 9)
    with pytest.raises(ValueError):
        C.velocity_ned(1, 1, math.nan, 0, 0)


def test_guided_change_speed() -> None:
    m = roundtrip(C.guided_change_speed(1, 1, 22.0, accel_mps2=1.5))
    assert m.get_type() == "COMMAND_INT" and m.command == 43000
    assert (m.param1, m.param2, m.param3) == (0.0, 22.0, 1.5)  # SPEED_TYPE_AIRSPEED
    with pytest.raises(ValueError):
        C.guided_change_speed(1, 1, -1.0)


def test_guided_change_altitude() -> None:
    m = roundtrip(C.guided_change_altitude(1, 1, 120.0, frame=m2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                           climb_rate_mps=-2.0))
    assert m.get_type() == "COMMAND_INT" and m.command == 43001
    assert (m.frame, m.z, m.param3) == (m2.MAV_FRAME_GLOBAL_RELATIVE_ALT, 120.0, 2.0)
    for bad in (0.0, -1.0, math.inf):
        with pytest.raises(ValueError):
            C.guided_change_altitude(1, 1, bad)


def test_guided_change_heading_wraps() -> None:
    m = roundtrip(C.guided_change_heading(1, 1, -90.0, max_lateral_accel_mps2=3.0))
    assert m.get_type() == "COMMAND_INT" and m.command == 43002
    assert (m.param1, m.param2, m.param3) == (0.0, 270.0, 3.0)
    m = roundtrip(C.guided_change_heading(1, 1, 360.0, heading_type=m2.HEADING_TYPE_HEADING))
    assert (m.param1, m.param2) == (1.0, 0.0)


@pytest.mark.parametrize(("mav_type", "mode", "num"),
                         [(m2.MAV_TYPE_FIXED_WING, "GUIDED", 15),
                          (m2.MAV_TYPE_QUADROTOR, "guided", 4),
                          (m2.MAV_TYPE_FIXED_WING, "RTL", 11)])
def test_do_set_mode(mav_type: int, mode: str, num: int) -> None:
    m = roundtrip(C.do_set_mode(1, 1, mode, mav_type))
    assert m.get_type() == "COMMAND_LONG" and m.command == m2.MAV_CMD_DO_SET_MODE
    assert (m.param1, m.param2) == (1.0, float(num))


def test_do_set_mode_unknown() -> None:
    with pytest.raises(ValueError, match="unknown mode"):
        C.do_set_mode(1, 1, "WARP", m2.MAV_TYPE_FIXED_WING)


def test_set_message_interval_and_statustext() -> None:
    m = roundtrip(C.set_message_interval(1, 1, 33, 100_000))
    assert (m.command, m.param1, m.param2) == (511, 33.0, 100000.0)
    t = roundtrip(C.statustext("formation: engaged " * 5, m2.MAV_SEVERITY_NOTICE))
    assert t.severity == m2.MAV_SEVERITY_NOTICE and len(t.text) == 50
    assert t.text.startswith("formation: engaged")


# --- CommandSender over a real UDP socket pair ------------------------------------------

@contextlib.asynccontextmanager
async def companion(vehicles: list[FakeVehicle]) -> AsyncIterator[tuple[Link, Any, Any]]:
    vport = free_port()
    veh = FakeVehicle(f"udpin:127.0.0.1:{vport}", sysid=1)
    vehicles.append(veh)
    link = Link(f"udpout:127.0.0.1:{vport}", source_system=2, accept_sysids={1})
    await link.start(heartbeat_period_s=None)
    sender = C.CommandSender(link, timeout_s=0.1, retries=2)
    dec = TelemetryDecoder()

    async def pump() -> None:
        async for rx in link:
            v = dec.decode(rx.msg, rx.receive_time)
            if isinstance(v, CommandAck):
                sender.handle_ack(v)

    task = asyncio.create_task(pump())
    try:
        yield link, sender, veh
    finally:
        link.close()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def ack(veh: FakeVehicle, cmd: int, result: int, target: int = 2) -> None:
    veh.mav.command_ack_send(cmd, result, 0, 0, target, 191)


async def vehicle_acks(veh: FakeVehicle, answer_on: int, results: list[int]) -> list[Any]:
    """Ack the ``answer_on``-th copy of a command with ``results`` (in order)."""
    seen = []
    while len(seen) < answer_on:
        m = await veh.recv(["COMMAND_LONG", "COMMAND_INT"], timeout=2.0)
        assert m is not None
        seen.append(m)
    for r in results:
        ack(veh, seen[-1].command, r)
        await asyncio.sleep(0.05)
    return seen


async def test_ack_first_try(vehicles: list[FakeVehicle]) -> None:
    async with companion(vehicles) as (_link, sender, veh):
        cmd = C.do_set_mode(1, 1, "GUIDED", m2.MAV_TYPE_FIXED_WING)
        vt = asyncio.create_task(vehicle_acks(veh, 1, [m2.MAV_RESULT_ACCEPTED]))
        a = await sender.send_checked(cmd)
        assert a.result == m2.MAV_RESULT_ACCEPTED and a.command == m2.MAV_CMD_DO_SET_MODE
        seen = await vt
        assert seen[0].param2 == 15.0 and seen[0].get_srcComponent() == 191
        assert sender.outstanding() == []


async def test_retry_increments_confirmation_then_ack(vehicles: list[FakeVehicle]) -> None:
    async with companion(vehicles) as (_link, sender, veh):
        cmd = C.set_message_interval(1, 1, 33, 100_000)
        vt = asyncio.create_task(vehicle_acks(veh, 3, [m2.MAV_RESULT_ACCEPTED]))
        a = await sender.send(cmd)
        assert a.result == m2.MAV_RESULT_ACCEPTED
        seen = await vt
        assert [m.confirmation for m in seen] == [0, 1, 2]
        assert cmd.confirmation == 0  # caller's message untouched


async def test_timeout_after_retries(vehicles: list[FakeVehicle]) -> None:
    async with companion(vehicles) as (_link, sender, veh):
        cmd = C.guided_change_speed(1, 1, 20.0)
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        with pytest.raises(C.CommandTimeout) as ei:
            await sender.send(cmd)
        assert ei.value.attempts == 3 and ei.value.command == 43000
        assert 0.28 < loop.time() - t0 < 0.6
        copies = 0
        while await veh.recv("COMMAND_INT", timeout=0.05) is not None:
            copies += 1
        assert copies == 3


async def test_in_progress_extends_wait_and_denied_result(vehicles: list[FakeVehicle]) -> None:
    async with companion(vehicles) as (_link, sender, veh):
        cmd = C.guided_change_heading(1, 1, 45.0)

        async def slow_vehicle() -> None:
            m = await veh.recv("COMMAND_INT")
            assert m is not None
            for _ in range(3):  # 0.24 s of IN_PROGRESS > 0.1 s timeout, no resend needed
                ack(veh, m.command, m2.MAV_RESULT_IN_PROGRESS)
                await asyncio.sleep(0.08)
            ack(veh, m.command, m2.MAV_RESULT_DENIED)

        vt = asyncio.create_task(slow_vehicle())
        with pytest.raises(C.CommandFailed) as ei:
            await sender.send_checked(cmd)
        await vt
        assert ei.value.ack.result_name == "MAV_RESULT_DENIED"
        assert await veh.recv("COMMAND_INT", timeout=0.05) is None  # never retransmitted


async def test_ack_for_other_gcs_ignored(vehicles: list[FakeVehicle]) -> None:
    async with companion(vehicles) as (_link, sender, veh):
        cmd = C.do_set_mode(1, 1, "GUIDED", m2.MAV_TYPE_QUADROTOR)

        async def vehicle() -> None:
            m = await veh.recv("COMMAND_LONG")
            assert m is not None
            ack(veh, m.command, m2.MAV_RESULT_ACCEPTED, target=255)  # for the GCS
            await asyncio.sleep(0.02)
            ack(veh, m.command, m2.MAV_RESULT_FAILED, target=2)

        vt = asyncio.create_task(vehicle())
        a = await sender.send(cmd)
        await vt
        assert a.result == m2.MAV_RESULT_FAILED


def test_sender_rejects_non_commands() -> None:
    class Dummy:
        source_system = 2

        def send(self, msg: Any) -> None:  # pragma: no cover
            pass

    s = C.CommandSender(Dummy())
    with pytest.raises(ValueError):
        asyncio.run(s.send(C.statustext("x")))
