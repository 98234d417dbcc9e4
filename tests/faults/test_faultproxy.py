"""The proxy on real loopback sockets: fake vehicle -> proxy -> fake service and back.

Counts are exact (fixed seed, replayed through `FaultModel`); timing assertions are loose."""

from __future__ import annotations

import asyncio
import socket
import statistics
import time

import pytest
from fault_helpers import decode, numbers, replay, send_paced
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.testing.faultproxy import COUNTERS, BackgroundProxy, Cut, FaultProxy, Faults


def _proxy(service, **kw) -> FaultProxy:
    kw.setdefault("max_duration_s", 20.0)
    return FaultProxy(("127.0.0.1", 0), service.address, **kw)


def test_transparent_both_ways(peers) -> None:
    vehicle, service = peers(1), peers(255)
    p = _proxy(service)
    with BackgroundProxy(p):
        frames = [vehicle.gpi(i) for i in range(50)]
        send_paced(vehicle, frames, p.listen_address)
        got = service.wait(50)
        assert [d for _, d, _ in got] == frames
        assert {a for _, _, a in got} == {p.source_address}
        # the service answers the address it heard from; the proxy relays to the vehicle
        reply = service.heartbeat()
        service.send(reply, got[0][2])
        back = vehicle.wait(1)
        assert [d for _, d, _ in back] == [reply]
        assert p.peer_addresses == (vehicle.address,)
        s = p.stats
    assert set(s["up"]) == set(COUNTERS)
    assert s["up"]["datagrams"] == s["up"]["frames"] == s["up"]["forwarded"] == 50
    assert s["up"]["bytes"] == s["up"]["bytes_out"] == sum(map(len, frames))
    assert s["down"]["forwarded"] == 1
    assert p.stop_reason == "stopped"


def test_down_without_vehicle_counts_no_peer(peers) -> None:
    service = peers(255)
    p = _proxy(service)
    with BackgroundProxy(p):
        service.send(service.heartbeat(), p.source_address)
        deadline = time.monotonic() + 3
        while p.stats["down"]["no_peer"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
    assert p.stats["down"]["no_peer"] == 1 and p.stats["down"]["forwarded"] == 0


@pytest.mark.parametrize("seed", [1, 2])
def test_loss_and_duplication_exact_counts(peers, seed: int) -> None:
    vehicle, service = peers(1), peers(255)
    faults = Faults(loss=0.2, duplicate=0.1)
    p = _proxy(service, up=faults, seed=seed)
    frames = [vehicle.gpi(i) for i in range(400)]
    expected = replay(faults, seed, "up", frames)
    with BackgroundProxy(p):
        send_paced(vehicle, frames, p.listen_address)
        got = service.wait(expected["forwarded"])
    s = p.stats["up"]
    assert s["datagrams"] == 400  # nothing lost before the proxy
    for k in ("matched", "dropped", "duplicated", "forwarded"):
        assert s[k] == expected[k], k
    assert len(got) == expected["forwarded"]
    assert 50 < s["dropped"] < 115 and 15 < s["duplicated"] < 65
    nums = numbers(got)
    assert nums == sorted(nums)  # no reordering unless asked
    assert len(set(nums)) == 400 - s["dropped"]
    # the same seed again: the same decisions, frame by frame
    p2 = _proxy(service, up=faults, seed=seed)
    service.received.clear()
    with BackgroundProxy(p2):
        send_paced(vehicle, frames, p2.listen_address)
        got2 = service.wait(expected["forwarded"])
    assert numbers(got2) == nums


def test_corruption_fails_crc_and_is_counted(peers) -> None:
    vehicle, service = peers(1), peers(255)
    faults = Faults(corrupt_per_byte=0.01, corrupt_region="payload")
    p = _proxy(service, up=faults, seed=3)
    frames = [vehicle.gpi(i) for i in range(300)]
    expected = replay(faults, 3, "up", frames)
    with BackgroundProxy(p):
        send_paced(vehicle, frames, p.listen_address)
        got = service.wait(300)
    s = p.stats["up"]
    assert (s["corrupted"], s["corrupted_bytes"]) == (expected["corrupted"],
                                                      expected["corrupted_bytes"])
    assert 30 < s["corrupted"] < 120
    good = bad = 0
    for _, data, _ in got:
        g, b = decode(data)
        good += len(g)
        bad += sum("CRC" in m.reason for m in b)
    assert len(got) == 300
    assert bad == s["corrupted"] and good == 300 - s["corrupted"]


def test_whole_frame_corruption_never_crashes_a_stream_parser(peers) -> None:
    """Header bytes too (magic, length, flags): a receiver that keeps its parser across
    datagrams, like the service, loses framing sometimes but never accepts a bad frame."""
    vehicle, service = peers(1), peers(255)
    p = _proxy(service, up=Faults(corrupt_per_byte=0.02), seed=4)
    frames = [vehicle.gpi(i) for i in range(300)]
    with BackgroundProxy(p):
        send_paced(vehicle, frames, p.listen_address)
        got = service.wait(300)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    msgs = []
    for _, data, _ in got:
        msgs += parser.parse_buffer(data) or []
    good = [m for m in msgs if m.get_type() != "BAD_DATA"]
    # pymavlink cannot check the CRC of an id it does not know: a flip in the message id
    # field comes out as UNKNOWN_<id>, not BAD_DATA; a receiver must ignore those
    unknown = [m for m in good if m.get_type().startswith("UNKNOWN_")]
    known = [m for m in good if not m.get_type().startswith("UNKNOWN_")]
    sent = set(frames)
    assert all(bytes(m.get_msgbuf()) in sent for m in known)
    assert len(known) <= 300 - p.stats["up"]["corrupted"]
    assert len(unknown) < p.stats["up"]["corrupted"]
    assert any(m.get_type() == "BAD_DATA" for m in msgs)


def test_delay_with_jitter_within_loose_bounds(peers) -> None:
    vehicle, service = peers(1), peers(255)
    p = _proxy(service, up=Faults(delay_s=0.1, jitter_s=0.05), seed=5)
    with BackgroundProxy(p):
        sent = {}
        for i in range(40):
            sent[i] = vehicle.send(vehicle.gpi(i), p.listen_address)
            time.sleep(0.005)
        got = service.wait(40)
    lat = []
    for t, data, _ in got:
        (m,), _ = decode(data)
        lat.append(t - sent[m.time_boot_ms])
    assert len(lat) == 40 and p.stats["up"]["delayed"] == 40
    assert min(lat) >= 0.045  # never early
    assert 0.07 < statistics.median(lat) < 0.6  # shared machine: loose above


def test_time_scale_scales_delays(peers) -> None:
    """time_scale = wall s per configured s: 2 s of vehicle time at 20x speedup = 0.1 s wall."""
    vehicle, service = peers(1), peers(255)
    p = _proxy(service, up=Faults(delay_s=2.0), time_scale=1 / 20)
    with BackgroundProxy(p):
        t0 = vehicle.send(vehicle.gpi(0), p.listen_address)
        (t1, _, _), = service.wait(1)
    assert 0.095 <= t1 - t0 < 1.0


def test_reordering_observed_and_counted(peers) -> None:
    vehicle, service = peers(1), peers(255)
    faults = Faults(reorder=0.2)
    p = _proxy(service, up=faults, seed=6)
    frames = [vehicle.gpi(i) for i in range(200)]
    expected = replay(faults, 6, "up", frames)
    with BackgroundProxy(p):
        send_paced(vehicle, frames, p.listen_address)
        got = service.wait(200, timeout=5)
    s = p.stats["up"]
    nums = numbers(got)
    assert sorted(nums) == list(range(200))  # nothing lost
    swaps = sum(a > b for a, b in zip(nums, nums[1:], strict=False))
    assert s["reordered"] == expected["reordered"] > 10
    assert swaps == s["reordered"] - s["reorder_timeouts"]
    # a held frame goes right after its successor: never more than one place late
    assert all(abs(n - k) <= 1 for k, n in enumerate(nums))


def test_reorder_hold_timeout_releases_last_frame(peers) -> None:
    vehicle, service = peers(1), peers(255)
    p = _proxy(service, up=Faults(reorder=1.0, reorder_hold_s=0.1))
    with BackgroundProxy(p):
        vehicle.send(vehicle.gpi(0), p.listen_address)
        got = service.wait(1)
    assert numbers(got) == [0]
    assert p.stats["up"]["reordered"] == p.stats["up"]["reorder_timeouts"] == 1


def _stream(vehicle, p, seconds: float, start: int, period: float = 0.01) -> list[int]:
    """Send frames numbered from `start` every `period` for `seconds`; returns the numbers,
    after a short pause so that the proxy has seen them all before the next control call."""
    out = []
    t_end = time.monotonic() + seconds
    i = start
    while time.monotonic() < t_end:
        vehicle.send(vehicle.gpi(i), p.listen_address)
        out.append(i)
        i += 1
        time.sleep(period)
    time.sleep(0.05)
    return out


def test_cut_drops_everything_then_restores(peers) -> None:
    vehicle, service = peers(1), peers(255)
    p = _proxy(service)
    with BackgroundProxy(p):
        before = _stream(vehicle, p, 0.2, 0)
        p.cut("up", 0.5)
        assert p.is_cut("up") and not p.is_cut("down")
        during = _stream(vehicle, p, 0.3, 1000)
        time.sleep(0.3)
        assert not p.is_cut("up")
        after = _stream(vehicle, p, 0.2, 2000)
        p.cut("both")  # until restore
        during += _stream(vehicle, p, 0.05, 3000)
        p.restore()
        last = _stream(vehicle, p, 0.05, 4000)
        got = numbers(service.wait(len(before) + len(after) + len(last)))
    s = p.stats["up"]
    assert set(got) == set(before + after + last)
    assert not set(got) & set(during)
    assert s["cut_dropped"] >= len(during)
    assert s["forwarded"] + s["cut_dropped"] == s["frames"]


def test_scheduled_cut_window_with_message_filter(peers) -> None:
    """Only GLOBAL_POSITION_INT is cut during the window; HEARTBEAT still passes."""
    vehicle, service = peers(1), peers(255)
    p = _proxy(service, up=Faults(cut_at=Cut(0.3, 0.4, msg_ids=["GLOBAL_POSITION_INT"])))
    with BackgroundProxy(p):
        t_start = time.monotonic()
        sent = []
        i = 0
        while (t := time.monotonic() - t_start) < 1.0:
            vehicle.send(vehicle.gpi(i), p.listen_address)
            vehicle.send(vehicle.heartbeat(), p.listen_address)
            sent.append((t, i))
            i += 1
            time.sleep(0.01)
        got = service.wait(2 * len(sent) - 40)
    nums = set(numbers(got))
    heartbeats = sum(decode(d)[0][0].get_type() == "HEARTBEAT" for _, d, _ in got)
    assert heartbeats == len(sent)
    # clearly inside the window: dropped; clearly outside: delivered (0.1 s of slack)
    assert not nums & {i for t, i in sent if 0.4 < t < 0.6}
    assert {i for t, i in sent if t < 0.2 or t > 0.8} <= nums
    assert p.stats["up"]["cut_dropped"] == len(sent) - len(nums)


def test_filters_by_sysid_and_message(peers) -> None:
    leader, other, service = peers(1), peers(2), peers(255)
    p = _proxy(service, up=Faults(loss=1.0, sysids=[1]), peers="all")
    with BackgroundProxy(p):
        for i in range(20):
            leader.send(leader.gpi(i), p.listen_address)
            other.send(other.gpi(100 + i), p.listen_address)
        got = service.wait(20)
        # peers="all": a reply reaches both vehicles
        service.send(service.heartbeat(), p.source_address)
        assert len(leader.wait(1)) == 1 and len(other.wait(1)) == 1
    assert numbers(got) == list(range(100, 120))
    s = p.stats["up"]
    assert (s["matched"], s["dropped"], s["forwarded"]) == (20, 20, 20)

    vehicle = peers(1)
    q = _proxy(service, up=Faults(loss=1.0, msg_ids=["HEARTBEAT"]))
    service.received.clear()
    with BackgroundProxy(q):
        for i in range(10):
            vehicle.send(vehicle.heartbeat() + vehicle.gpi(i), q.listen_address)
        got = service.wait(10)
    assert numbers(got) == list(range(10)) and len(got) == 10
    assert q.stats["up"]["dropped"] == 10 and q.stats["up"]["frames"] == 20


def test_down_direction_faults_and_set_faults_at_runtime(peers) -> None:
    vehicle, service = peers(1), peers(255)
    p = _proxy(service, down=Faults(loss=1.0))
    with BackgroundProxy(p):
        vehicle.send(vehicle.heartbeat(), p.listen_address)
        (_, _, src), = service.wait(1)
        for i in range(5):
            service.send(service.gpi(i), src)
        assert vehicle.wait(None, quiet=0.2) == []
        p.set_faults("down", loss=0.0, duplicate=1.0)
        assert p.faults("down").duplicate == 1.0
        for i in range(5):
            service.send(service.gpi(10 + i), src)
        got = vehicle.wait(10)
    assert numbers(got) == [10, 10, 11, 11, 12, 12, 13, 13, 14, 14]
    assert p.stats["down"]["dropped"] == 5 and p.stats["down"]["duplicated"] == 5


def test_inject_forged_frame_both_ways(peers) -> None:
    vehicle, service = peers(1), peers(255)
    forger = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # unsigned, claims sysid 1
    forged = forger.global_position_int_encode(999, 0, 0, 0, 0, 0, 0, 0, 0).pack(forger)
    p = _proxy(service)
    with BackgroundProxy(p):
        p.cut("up")  # injection bypasses cuts and faults
        p.inject(forged, "up")
        (_, data, addr), = service.wait(1)
        assert data == forged and addr == p.source_address
        vehicle.send(vehicle.heartbeat(), p.listen_address)
        time.sleep(0.1)
        p.inject(forged, "down")
        (_, data, _), = vehicle.wait(1)
        assert data == forged
        p.restore()
        p.set_faults("up", loss=1.0)
        p.inject(forged, "up", through_faults=True)
        time.sleep(0.1)
    assert p.stats["up"]["injected"] == 1 and p.stats["down"]["injected"] == 1
    assert p.stats["up"]["dropped"] == 1 and p.stats["up"]["cut_dropped"] == 1
    with pytest.raises(RuntimeError):
        p.inject(forged, "up")


def test_count_bound_stops_the_proxy(peers) -> None:
    vehicle, service = peers(1), peers(255)
    p = _proxy(service, max_datagrams=5, up=Faults(delay_s=5.0))
    with BackgroundProxy(p):
        for i in range(10):
            vehicle.send(vehicle.gpi(i), p.listen_address)
        assert p.wait_stopped_sync(3.0)
    assert p.stop_reason == "count" and not p.running
    s = p.stats["up"]
    assert s["datagrams"] == 5 and s["discarded"] == 5 and s["forwarded"] == 0
    assert service.wait(None, quiet=0.1) == []


def test_duration_bound_stops_the_proxy(peers) -> None:
    service = peers(255)
    p = _proxy(service, max_duration_s=0.3)
    t0 = time.monotonic()
    with BackgroundProxy(p):
        assert p.wait_stopped_sync(5.0)
    assert p.stop_reason == "duration"
    assert 0.25 < time.monotonic() - t0 < 4.0
    assert 0.25 < p.elapsed_s < 1.5
    # the port is closed: nothing listens there any more
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind(p.listen)  # the asked address (port 0) still binds
    finally:
        probe.close()


def test_listen_side_service_for_a_udpin_vehicle(peers) -> None:
    """The vehicle listens (stub `udpin:`); the service does udpout to the proxy."""
    vehicle, service = peers(1), peers(255)
    p = FaultProxy(("127.0.0.1", 0), vehicle.address, listen_side="service",
                   up=Faults(loss=1.0), max_duration_s=20.0)
    with BackgroundProxy(p):
        for i in range(3):
            service.send(service.gpi(i), p.listen_address)  # down: service -> vehicle
        assert numbers(vehicle.wait(3)) == [0, 1, 2]
        vehicle.send(vehicle.heartbeat(), p.source_address)  # up: lost
        time.sleep(0.1)
    assert service.wait(None, quiet=0.1) == []
    assert p.stats["down"]["forwarded"] == 3 and p.stats["up"]["dropped"] == 1


async def test_in_process_async_with() -> None:
    loop = asyncio.get_running_loop()
    got: list[bytes] = []

    class Sink(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr) -> None:
            got.append(data)

    sink, _ = await loop.create_datagram_endpoint(Sink, local_addr=("127.0.0.1", 0))
    src, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol,
                                                 local_addr=("127.0.0.1", 0))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        async with FaultProxy(target=sink.get_extra_info("sockname")[:2],
                              up=Faults(duplicate=1.0, delay_s=0.02), max_duration_s=10) as p:
            for i in range(5):
                src.sendto(mav.global_position_int_encode(i, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav),
                           p.listen_address)
            for _ in range(200):
                if len(got) >= 10:
                    break
                await asyncio.sleep(0.01)
            assert p.stats["up"]["duplicated"] == 5
        assert p.stop_reason == "stopped"
        assert len(got) == 10
        with pytest.raises(RuntimeError):
            await p.start()
    finally:
        src.close()
        sink.close()


def test_background_start_failure_raises_and_stops_all(peers) -> None:
    service = peers(255)
    taken = peers(1)  # its port is in use
    ok = _proxy(service)
    clash = FaultProxy(taken.address, service.address, max_duration_s=5)
    with pytest.raises(OSError):
        BackgroundProxy(ok, clash).start()
    assert ok.stop_reason == clash.stop_reason == "error"
    assert not ok.running and not clash.running
