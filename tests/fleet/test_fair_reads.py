"""A formation's links are read in turn after a stall of the process (service.py
FLEET_READS_PER_WAKEUP).

Measured in a formation flight on a loaded host (tlog and events of test_demo_formation_at_20x):
the process stalled, every link held a backlog of seconds of telemetry, and the followers'
links were read out (256 datagrams a wakeup) before the leader's: each follower's core met its
own fixes 4 s newer than the leader's latest and went to failsafe, "leader telemetry lost for
4.0 s", while the leader's fixes were still waiting in its socket. This test makes the same
backlog on real loopback links and reads it as the service's event loop does."""

import asyncio
import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.link.connection import Link
from companion.service import FLEET_READS_PER_WAKEUP

BACKLOG = 100  # datagrams a vehicle sent during the stall (5 s of telemetry at 20 Hz)
HZ = 20.0


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _frames(sysid: int) -> list[bytes]:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return [mav.global_position_int_encode(int(i * 1000 / HZ), 0, 0, 100000, 0, 0, 0, 0, 0)
            .pack(mav) for i in range(BACKLOG)]


async def _read_after_stall(reads_per_wakeup: int) -> list[tuple[int, float]]:
    """Three vehicles (the leader, sysid 1, sending last) each send BACKLOG positions while
    the loop is blocked; then the loop reads. (sysid, time_boot) in the order read."""
    order: list[tuple[int, float]] = []
    ports = {sysid: _free_port() for sysid in (2, 3, 1)}
    links = []
    for port in ports.values():
        link = Link(f"udpin:127.0.0.1:{port}", source_system=250, queue_size=0,
                    max_reads_per_wakeup=reads_per_wakeup)
        link.add_listener(lambda rx: order.append(
            (rx.msg.get_srcSystem(), rx.msg.time_boot_ms / 1e3)))
        await link.start(heartbeat_period_s=None)
        links.append(link)
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        # The stall: nothing awaits while every vehicle sends, so nothing is read (on loopback
        # each datagram is in its socket's buffer when sendto returns).
        for sysid, port in ports.items():
            for frame in _frames(sysid):
                out.sendto(frame, ("127.0.0.1", port))
        deadline = time.monotonic() + 10.0  # a bound against a hang, not a timing
        while len(order) < 3 * BACKLOG and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
    finally:
        out.close()
        for link in links:
            link.close()
    return order


def _worst_lead(order: list[tuple[int, float]]) -> float:
    """How far (s of telemetry) a follower's newest fix read ran ahead of the leader's."""
    newest = {1: 0.0, 2: 0.0, 3: 0.0}  # every vehicle's backlog starts at time 0
    worst = 0.0
    for sysid, t in order:
        newest[sysid] = max(newest[sysid], t)
        worst = max(worst, max(newest[2], newest[3]) - newest[1])
    return worst


async def test_the_links_are_read_in_turn_after_a_stall():
    order = await _read_after_stall(FLEET_READS_PER_WAKEUP)
    assert len(order) == 3 * BACKLOG
    # No follower's fix is read more than a few datagrams ahead of the leader's (0.2 s of
    # telemetry; 256 a wakeup: 4.95 s, the whole backlog): far below leader_timeout (1 s),
    # where the cores would start dead-reckoning a leader that is not lost.
    assert _worst_lead(order) <= 0.5, _worst_lead(order)
