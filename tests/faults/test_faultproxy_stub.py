"""The proxy between a real `sitl_stub` world and a fake service, both on 127.0.0.1."""

from __future__ import annotations

import asyncio
import time

from fault_helpers import decode
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.testing.faultproxy import BackgroundProxy, FaultProxy, Faults
from sitl_stub.config import parse_config
from sitl_stub.world import BackgroundWorld, World

SPEEDUP = 10.0


def _messages(peer, mtype: str) -> list:
    out = []
    for _, data, _ in peer.datagrams():
        out += [m for m in decode(data)[0] if m.get_type() == mtype]
    return out


def test_stub_through_lossy_delayed_link_with_commands(peers) -> None:
    service = peers(255)
    faults = Faults(loss=0.2, delay_s=0.1, jitter_s=0.05)
    p = FaultProxy(target=service.address, up=faults, down=faults, seed=7,
                   time_scale=1 / SPEEDUP, max_duration_s=30)
    with BackgroundProxy(p):
        cfg = {"speedup": SPEEDUP, "position_rate_hz": 20, "vehicle": [
            {"sysid": 1, "role": "leader",
             "connection": f"udpout:127.0.0.1:{p.listen_address[1]}"}]}
        with BackgroundWorld(World(parse_config(cfg)), duration=60.0):
            deadline = time.monotonic() + 10
            while not _messages(service, "HEARTBEAT") and time.monotonic() < deadline:
                time.sleep(0.02)
            (_, _, src), *_ = service.datagrams()
            assert src == p.source_address
            # commands go down through the faults too: retry like a real sender
            mav = service.mav
            acked = False
            for _ in range(20):
                service.send(mav.command_long_encode(
                    1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100_000, 0, 0, 0, 0, 0).pack(mav),
                    src)
                time.sleep(0.1)
                if _messages(service, "COMMAND_ACK"):
                    acked = True
                    break
            assert acked
            time.sleep(1.0)
    up, down = p.stats["up"], p.stats["down"]
    gpi = _messages(service, "GLOBAL_POSITION_INT")
    assert len(gpi) > 20
    stamps = [m.time_boot_ms for m in gpi]
    assert stamps == sorted(stamps)  # FIFO link: jitter does not reorder
    assert 0.1 < up["dropped"] / up["matched"] < 0.3
    assert down["matched"] >= 1 and up["delayed"] == up["matched"] - up["dropped"]


async def test_in_process_stub_with_leader_link_cut(peers) -> None:
    """The same loop runs the stub and the proxy; a 2 s (vehicle time) cut leaves a gap."""
    service = peers(255)
    async with FaultProxy(target=service.address, time_scale=1 / SPEEDUP,
                          max_duration_s=30) as p:
        world = World(parse_config({"speedup": SPEEDUP, "position_rate_hz": 10, "vehicle": [
            {"sysid": 1, "role": "leader",
             "connection": f"udpout:127.0.0.1:{p.listen_address[1]}"}]}))
        task = asyncio.create_task(world.run(30.0))
        try:
            await asyncio.sleep(0.3)
            p.cut("up", 2.0, msg_ids=["GLOBAL_POSITION_INT"])  # 0.2 s wall
            await asyncio.sleep(0.5)
        finally:
            world.stop()
            await asyncio.wait_for(task, 5)
    await asyncio.sleep(0.1)
    stamps = [m.time_boot_ms for m in _messages(service, "GLOBAL_POSITION_INT")]
    gaps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    assert max(gaps) >= 1500  # ~2 s of vehicle time missing
    assert sorted(gaps)[len(gaps) // 2] <= 200  # otherwise 10 Hz
    assert p.stats["up"]["cut_dropped"] >= 10
    assert _messages(service, "HEARTBEAT")  # only GLOBAL_POSITION_INT was cut
