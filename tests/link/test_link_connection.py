from __future__ import annotations

import asyncio
import socket
import statistics
import time

import pytest

from companion.link.connection import (
    DEFAULT_COMPONENT_ID,
    Link,
    LinkClosed,
    open_links,
    parse_endpoint,
)

from .conftest import FakeVehicle, free_port


@pytest.mark.parametrize(
    ("text", "kind", "host", "port", "device", "baud"),
    [
        ("udpin:127.0.0.1:14550", "udpin", "127.0.0.1", 14550, None, None),
        ("udpout:127.0.0.1:14551", "udpout", "127.0.0.1", 14551, None, None),
        ("udp:127.0.0.1:14552", "udpin", "127.0.0.1", 14552, None, None),
        ("tcp:localhost:5760", "tcp", "localhost", 5760, None, None),
        ("tcpin:0.0.0.0:5761", "tcpin", "0.0.0.0", 5761, None, None),
        ("/dev/ttyUSB0,57600", "serial", None, None, "/dev/ttyUSB0", 57600),
        ("/dev/ttyACM0:115200", "serial", None, None, "/dev/ttyACM0", 115200),
        ("/dev/serial/by-id/usb-ArduPilot", "serial", None, None,
         "/dev/serial/by-id/usb-ArduPilot", 57600),
    ],
)
def test_parse_valid(text: str, kind: str, host: str | None, port: int | None,
                     device: str | None, baud: int | None) -> None:
    ep = parse_endpoint(text)
    assert (ep.kind, ep.host, ep.port, ep.device, ep.baud) == (kind, host, port, device, baud)


@pytest.mark.parametrize(
    "text",
    ["", "udpin:127.0.0.1", "udpin::14550", "udp:127.0.0.1:0", "udp:127.0.0.1:70000",
     "udp:127.0.0.1:abc", "foo:1.2.3.4:5", "ttyUSB0", "/dev/ttyUSB0,fast", "127.0.0.1:14550",
     "tcp:bad host:5760"],
)
def test_parse_invalid_names_string_and_forms(text: str) -> None:
    with pytest.raises(ValueError) as ei:
        parse_endpoint(text)
    msg = str(ei.value)
    assert repr(text) in msg and "udpin:HOST:PORT" in msg and "/dev/ttyUSB0,57600" in msg


async def test_udpin_roundtrip_heartbeat_and_sysid_filter(vehicles: list[FakeVehicle]) -> None:
    port = free_port()
    clock_t = [100.0]
    link = Link(f"udpin:127.0.0.1:{port}", source_system=2, accept_sysids={1, 2},
                clock=lambda: clock_t[0])
    await link.start(heartbeat_period_s=0.05)
    try:
        veh = FakeVehicle(f"udpout:127.0.0.1:{port}", sysid=1)
        other = FakeVehicle(f"udpout:127.0.0.1:{port}", sysid=7)
        vehicles += [veh, other]
        other.mav.heartbeat_send(2, 3, 0, 0, 4)
        veh.mav.heartbeat_send(2, 3, 0, 4, 4)
        rx = await link.recv(timeout=2)
        assert rx.msg.get_type() == "HEARTBEAT" and rx.msg.get_srcSystem() == 1
        assert rx.receive_time == 100.0
        await asyncio.sleep(0.02)
        assert link.stats.filtered_sysid[7] == 1
        # the companion's heartbeat reaches the vehicle: MAVLink 2, sysid 2, compid 191
        hb = await veh.recv("HEARTBEAT")
        assert hb is not None
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (2, DEFAULT_COMPONENT_ID)
        assert (hb.type, hb.autopilot) == (18, 8)  # ONBOARD_CONTROLLER, AUTOPILOT_INVALID
        assert hb.get_msgbuf()[0] == 0xFD
    finally:
        link.close()
    with pytest.raises(LinkClosed):
        await link.recv(timeout=0.1)


async def test_heartbeat_is_periodic_and_1hz_by_default(vehicles: list[FakeVehicle]) -> None:
    vport = free_port()
    veh = FakeVehicle(f"udpin:127.0.0.1:{vport}", sysid=1)
    vehicles.append(veh)
    link = Link(f"udpout:127.0.0.1:{vport}", source_system=1)
    import inspect

    # The MAVLink heartbeat protocol's 1 Hz is the default; a shorter period keeps this quick.
    assert inspect.signature(Link.start).parameters["heartbeat_period_s"].default == 1.0
    period = 0.2
    await link.start(heartbeat_period_s=period)
    try:
        deadline = time.monotonic() + 30.0  # bounds a hang only
        got = []
        while len(got) < 4:
            assert time.monotonic() < deadline, got
            m = await veh.recv("HEARTBEAT", timeout=0.1)
            if m is not None:
                got.append(time.monotonic())
        # A sleep never returns early: heartbeats are at least a period apart (never a burst).
        # How late they may be is the machine's load, not the link's behaviour.
        gaps = [b - a for a, b in zip(got, got[1:], strict=False)]
        assert all(g > 0.5 * period for g in gaps), gaps
    finally:
        link.close()


async def test_udpout_and_recv_timeout(vehicles: list[FakeVehicle]) -> None:
    vport = free_port()
    veh = FakeVehicle(f"udpin:127.0.0.1:{vport}", sysid=1)
    vehicles.append(veh)
    link = Link(f"udpout:127.0.0.1:{vport}", source_system=1)
    await link.start(heartbeat_period_s=None)
    try:
        with pytest.raises(TimeoutError):
            await link.recv(timeout=0.05)
        link.send(link.heartbeat_message())
        hb = await veh.recv("HEARTBEAT")
        assert hb is not None
        veh.mav.sys_status_send(0, 0, 0, 500, 12000, 100, 90, 0, 0, 0, 0, 0, 0)
        rx = await link.recv(timeout=2)
        assert rx.msg.get_type() == "SYS_STATUS"
        assert link.stats.sent == 1
    finally:
        link.close()


async def test_tcp_client_to_tcpin_vehicle(vehicles: list[FakeVehicle]) -> None:
    port = free_port(socket.SOCK_STREAM)
    veh = FakeVehicle(f"tcpin:127.0.0.1:{port}", sysid=1)
    vehicles.append(veh)
    link = Link(f"tcp:127.0.0.1:{port}", source_system=1)
    await link.start(heartbeat_period_s=0.05)
    try:
        hb = await veh.recv("HEARTBEAT")  # accept happens inside recv
        assert hb is not None and hb.get_srcComponent() == 191
        for i in range(5):
            veh.mav.global_position_int_send(i, -353621474, 1491651746, 584000, 1000, 0, 0,
                                             0, 65535)
        got = [await link.recv(timeout=2) for _ in range(5)]
        gpi = [r.msg for r in got if r.msg.get_type() == "GLOBAL_POSITION_INT"]
        assert [m.time_boot_ms for m in gpi] == list(range(5))
    finally:
        link.close()


async def test_tcpin_link_accepts_vehicle(vehicles: list[FakeVehicle]) -> None:
    port = free_port(socket.SOCK_STREAM)
    link = Link(f"tcpin:127.0.0.1:{port}", source_system=1)
    await link.start(heartbeat_period_s=0.05)
    try:
        veh = FakeVehicle(f"tcp:127.0.0.1:{port}", sysid=1)
        vehicles.append(veh)
        veh.mav.heartbeat_send(1, 3, 0, 0, 4)
        rx = await link.recv(timeout=2)
        assert rx.msg.get_type() == "HEARTBEAT"
        assert await veh.recv("HEARTBEAT") is not None
    finally:
        link.close()


async def test_open_links_shared_and_separate(vehicles: list[FakeVehicle]) -> None:
    port = free_port()
    ls = await open_links(f"udpin:127.0.0.1:{port}", f"udpin:127.0.0.1:{port}",
                          leader_sysid=1, follower_sysid=2, heartbeat_period_s=None)
    try:
        assert ls.shared and ls.leader is ls.follower
        assert ls.follower.source_system == 2 and ls.follower.accept_sysids == {1, 2}
    finally:
        ls.close()
    p1, p2 = free_port(), free_port()
    ls = await open_links(f"udpin:127.0.0.1:{p1}", f"udpin:127.0.0.1:{p2}",
                          leader_sysid=1, follower_sysid=2, heartbeat_period_s=None)
    try:
        assert not ls.shared and ls.leader is not ls.follower
        assert ls.leader.accept_sysids == {1} and ls.follower.accept_sysids == {2}
        assert ls.leader.source_system == ls.follower.source_system == 2
        lead = FakeVehicle(f"udpout:127.0.0.1:{p1}", sysid=1)
        vehicles.append(lead)
        lead.mav.heartbeat_send(1, 3, 0, 0, 4)
        rx = await ls.leader.recv(timeout=2)
        assert rx.msg.get_srcSystem() == 1
    finally:
        ls.close()
    with pytest.raises(ValueError, match="bogus"):
        await open_links("bogus", f"udpin:127.0.0.1:{p1}", leader_sysid=1, follower_sysid=2)


async def test_self_echo_is_dropped(vehicles: list[FakeVehicle]) -> None:
    port = free_port()
    link = Link(f"udpin:127.0.0.1:{port}", source_system=2)
    await link.start(heartbeat_period_s=None)
    try:
        echo = FakeVehicle(f"udpout:127.0.0.1:{port}", sysid=2, compid=191)
        vehicles.append(echo)
        echo.mav.heartbeat_send(18, 8, 0, 0, 4)
        await asyncio.sleep(0.05)
        assert link.stats.self_echo == 1 and link.recv_nowait() is None
    finally:
        link.close()


async def test_receive_latency_p50(vehicles: list[FakeVehicle]) -> None:
    """Datagram sent on 127.0.0.1 -> message in the consumer coroutine."""
    port = free_port()
    link = Link(f"udpin:127.0.0.1:{port}", source_system=2, clock=time.perf_counter)
    await link.start(heartbeat_period_s=None)
    veh = FakeVehicle(f"udpout:127.0.0.1:{port}", sysid=1)
    vehicles.append(veh)
    frame = veh.mav.global_position_int_encode(0, -353621474, 1491651746, 584000, 0, 0, 0,
                                               0, 0).pack(veh.mav)
    sock = veh.conn.port
    lat_total, lat_reader = [], []
    try:
        for _ in range(300):
            t0 = time.perf_counter()
            sock.sendto(frame, ("127.0.0.1", port))
            rx = await link.recv(timeout=2)
            t1 = time.perf_counter()
            lat_total.append(t1 - t0)
            lat_reader.append(rx.receive_time - t0)
            await asyncio.sleep(0.0005)
    finally:
        link.close()
    p50 = statistics.median(lat_total) * 1e3
    p50_reader = statistics.median(lat_reader) * 1e3
    p99 = sorted(lat_total)[int(0.99 * len(lat_total))] * 1e3
    print(f"\nlatency send->consumer p50 {p50:.3f} ms p99 {p99:.3f} ms; "
          f"send->reader-parsed p50 {p50_reader:.3f} ms")
    # Every datagram reached the consumer, stamped when the reader parsed it (between send
    # and consumer). The latency figure is tests/benchmarks/bench_service.py's to report: a
    # timing asserted in a test fails on a loaded machine and proves nothing.
    assert len(lat_total) == 300
    assert all(0.0 <= r <= t for r, t in zip(lat_reader, lat_total, strict=True))


async def _backlog_skew(max_reads: int | None, vehicles: list[FakeVehicle]) -> int:
    """Two links (a leader's and a follower's), a backlog of N frames queued on each while
    the event loop is held up, interleaved in the order they were sent; returns the largest
    lead one link's processed frames took over the other's while the backlog was worked
    off."""
    n = 120
    kw = {} if max_reads is None else {"max_reads_per_wakeup": max_reads}
    order: list[int] = []
    links = []
    for sysid in (1, 2):
        port = free_port()
        link = Link(f"udpin:127.0.0.1:{port}", source_system=200 + sysid, queue_size=0, **kw)
        await link.start(heartbeat_period_s=None)
        link.add_listener(lambda rx: order.append(rx.msg.get_srcSystem()))
        links.append((link, FakeVehicle(f"udpout:127.0.0.1:{port}", sysid=sysid)))
    vehicles += [v for _, v in links]
    try:
        for i in range(n):  # no await: the loop is held up while both backlogs build
            for _, veh in links:
                veh.mav.system_time_send(i, i)
        deadline = time.monotonic() + 10.0
        while len(order) < 2 * n and time.monotonic() < deadline:
            await asyncio.sleep(0.005)
        assert len(order) == 2 * n, f"only {len(order)} of {2 * n} frames arrived"
        seen = {1: 0, 2: 0}
        skew = 0
        for src in order:
            seen[src] += 1
            skew = max(skew, abs(seen[1] - seen[2]))
        return skew
    finally:
        for link, _ in links:
            link.close()


async def test_links_work_off_a_backlog_in_arrival_order(vehicles: list[FakeVehicle]) -> None:
    """A backlog on two links is worked off in arrival order across them, to within one
    read batch: the core never sees one vehicle's telemetry leap ahead of another's (at 20x
    the old 256-datagram batch put a follower 4 s ahead of its leader: a false "leader
    telemetry lost"). The old batch size, measured the same way, shows the leap."""
    from companion.link.connection import MAX_READS_PER_WAKEUP

    assert await _backlog_skew(None, vehicles) <= 2 * MAX_READS_PER_WAKEUP
    assert await _backlog_skew(256, vehicles) >= 100  # one link drained whole first


async def test_skip_unused_records_frames_in_their_place_and_parses_the_rest() -> None:
    """Link.skip_unused: in a datagram of [GLOBAL_POSITION_INT, ATTITUDE, HEARTBEAT] (the stub
    sends several frames in one datagram), ATTITUDE is recorded in its place and
    heard by the listener, never parsed; the other two are dispatched in order. A skipped
    frame with a bad CRC counts as bad data and is neither recorded nor heard."""
    from pymavlink.dialects.v20 import ardupilotmega as m2

    tx = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    gpi = m2.MAVLink_global_position_int_message(1000, 1, 2, 3, 4, 5, 6, 7, 8).pack(tx)
    att = m2.MAVLink_attitude_message(1000, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(tx)
    hb = m2.MAVLink_heartbeat_message(1, 3, 0, 0, 4, 3).pack(tx)
    bad = bytearray(att)
    bad[-1] ^= 0xFF

    class Recorder:
        frames: list[bytes] = []

        def record(self, msgbuf, when=None):
            self.frames.append(bytes(msgbuf))

    rec, dispatched, skipped = Recorder(), [], []
    port = free_port()
    link = Link(f"udpin:127.0.0.1:{port}", source_system=2, recorder=rec)
    await link.start(heartbeat_period_s=None)
    link.add_listener(lambda rx: dispatched.append(rx.msg.get_type()))
    link.skip_unused({30}, lambda sysid, msgid, t: skipped.append((sysid, msgid)))
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.sendto(gpi + att + hb, ("127.0.0.1", port))
        s.sendto(bytes(bad) + hb, ("127.0.0.1", port))
        deadline = asyncio.get_running_loop().time() + 5.0
        while len(dispatched) < 3:
            assert asyncio.get_running_loop().time() < deadline, dispatched
            await asyncio.sleep(0.005)
    finally:
        s.close()
        link.close()
    assert dispatched == ["GLOBAL_POSITION_INT", "HEARTBEAT", "HEARTBEAT"]
    assert skipped == [(1, 30)]
    assert rec.frames == [gpi, att, hb, hb]
    assert link.stats.skipped == 1 and link.stats.bad_data == 1
    assert link.stats.frames_received == 4
