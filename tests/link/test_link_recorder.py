from __future__ import annotations

import asyncio
import json
from pathlib import Path

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as m2

from companion.link.connection import Link
from companion.link.recorder import EventLog, TlogRecorder, events_path_for

from .conftest import FakeVehicle, free_port


class FakeClock:
    def __init__(self, t: float = 1_700_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def frames(n: int) -> list[bytes]:
    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    return [bytes(m2.MAVLink_attitude_message(i, 0.1, 0.2, 0.3, 0, 0, 0).pack(mav))
            for i in range(n)]


def test_events_path() -> None:
    assert events_path_for("/x/flight.tlog") == Path("/x/flight.events.jsonl")
    assert events_path_for("/x/log") == Path("/x/log.events.jsonl")


def test_flush_interval_with_fake_clock(tmp_path: Path) -> None:
    clk = FakeClock()
    path = tmp_path / "f.tlog"
    rec = TlogRecorder(path, wall_clock=clk, flush_interval_s=0.5)
    fs = frames(10)
    rec.record(fs[0])
    clk.t += 0.2
    rec.record(fs[1])
    assert rec.flushes == 0 and path.stat().st_size == 0  # still buffered
    clk.t += 0.31  # 0.51 s since the last flush
    rec.record(fs[2])
    assert rec.flushes == 1 and path.stat().st_size == 3 * 8 + sum(map(len, fs[:3]))
    clk.t += 0.1
    rec.record(fs[3])
    assert not rec.flush_if_due()  # only 0.1 s
    clk.t += 0.5
    assert rec.flush_if_due() and path.stat().st_size == 4 * 8 + sum(map(len, fs[:4]))
    assert not rec.flush_if_due()  # nothing pending
    rec.close()


async def test_periodic_flush_while_idle(tmp_path: Path) -> None:
    clk = FakeClock()
    rec = TlogRecorder(tmp_path / "p.tlog", wall_clock=clk, flush_interval_s=0.02)
    task = asyncio.create_task(rec.run_periodic_flush())
    rec.record(frames(1)[0])
    clk.t += 0.05
    await asyncio.sleep(0.05)
    assert rec.flushes >= 1 and (tmp_path / "p.tlog").stat().st_size > 0
    rec.close()
    await asyncio.wait_for(task, 1.0)


def test_readback_by_pymavlink(tmp_path: Path) -> None:
    clk = FakeClock()
    path = tmp_path / "r.tlog"
    rec = TlogRecorder(path, wall_clock=clk)
    for f in frames(20):
        rec.record(f)
        clk.t += 0.1
    rec.close()
    conn = mavutil.mavlink_connection(str(path))
    got = []
    while (m := conn.recv_match()) is not None:
        got.append((m.time_boot_ms, m._timestamp))
    conn.close()
    assert [g[0] for g in got] == list(range(20))
    assert [round(g[1] - 1_700_000_000.0, 3) for g in got] == [round(0.1 * i, 3)
                                                                for i in range(20)]


async def test_link_records_received_and_sent(tmp_path: Path,
                                              vehicles: list[FakeVehicle]) -> None:
    path = tmp_path / "flight.tlog"
    rec = TlogRecorder(path, wall_clock=FakeClock())
    port = free_port()
    link = Link(f"udpin:127.0.0.1:{port}", source_system=2, accept_sysids={1}, recorder=rec)
    await link.start(heartbeat_period_s=None)
    veh = FakeVehicle(f"udpout:127.0.0.1:{port}", sysid=1)
    vehicles.append(veh)
    veh.mav.heartbeat_send(1, 3, 0, 0, 4)
    veh.mav.heartbeat_send(1, 3, 0, 0, 4)
    await link.recv(timeout=2)
    await link.recv(timeout=2)
    link.send(link.heartbeat_message())
    link.close()
    rec.close()
    conn = mavutil.mavlink_connection(str(path))
    srcs = []
    while (m := conn.recv_match()) is not None:
        srcs.append((m.get_type(), m.get_srcSystem()))
    conn.close()
    assert srcs == [("HEARTBEAT", 1), ("HEARTBEAT", 1), ("HEARTBEAT", 2)]


def test_event_log_jsonl(tmp_path: Path) -> None:
    clk = FakeClock()
    ev = EventLog.beside(tmp_path / "flight.tlog", wall_clock=clk, flush_interval_s=0.5)
    ev.log("engage", leader=1, follower=2, eta_s=12.5)
    clk.t += 0.6
    ev.log("bad", value=float("nan"))
    assert ev.flushes == 1
    ev.close()
    lines = (tmp_path / "flight.events.jsonl").read_text().splitlines()
    recs = [json.loads(x) for x in lines]
    assert recs[0] == {"t": 1_700_000_000.0, "kind": "engage", "leader": 1, "follower": 2,
                       "eta_s": 12.5}
    assert recs[1]["value"] is None
