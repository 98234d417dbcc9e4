"""Fly the service against the in-process stub: the real MAVLink path on loopback."""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import Awaitable, Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from companion.config import Config, load
from companion.geo import LocalFrame
from companion.link.tlog import TlogReader
from companion.service import Service
from companion.service_cli import free_udp_ports, stub_config_text
from sitl_stub.world import BackgroundWorld, World

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "configs" / "demo" / "case2.toml"
DEMO_PLANE = ROOT / "configs" / "demo" / "case2-arduplane.toml"

Action = tuple[float, Callable[[World], Awaitable[None] | None]]


def demo_config(tmp: Path, path: Path = DEMO, **mavlink) -> tuple[Config, str]:
    cfg = load(path)
    lp, fp = free_udp_ports(2)
    m = replace(cfg.mavlink, leader=f"udpin:127.0.0.1:{lp}", follower=f"udpin:127.0.0.1:{fp}",
                record=str(tmp / "flight.tlog"), duration=200.0, **mavlink)
    cfg = replace(cfg, mavlink=m)
    return cfg, stub_config_text(cfg, lp, fp, speedup=20.0)


def fly(tmp: Path, cfg: Config, stub_toml: str, actions: list[Action] = (),
        wall_limit: float = 60.0, prepare: Callable[[Service], None] | None = None,
        **service_kw):
    """Run stub + service until the service ends; `actions` run at telemetry times;
    `prepare(service)` runs before the service starts (to inject faults)."""
    (tmp / "stub.toml").write_text(stub_toml)
    world = World.from_config(tmp / "stub.toml")
    service_kw.setdefault("status", None)
    service = Service(cfg, install_signals=False, **service_kw)
    if prepare is not None:
        prepare(service)

    async def scripted():
        for at, act in sorted(actions, key=lambda a: a[0]):
            while (service.pipeline.last_follower_time or 0.0) < at:
                if service._done.is_set():
                    return
                await asyncio.sleep(0.002)
            res = act(world)
            if asyncio.iscoroutine(res):
                await res

    async def main():
        script = asyncio.create_task(scripted())
        try:
            return await asyncio.wait_for(service.run(), wall_limit)
        finally:
            script.cancel()

    with BackgroundWorld(world):
        report = asyncio.run(main())
    return report, service, world


def send_to_vehicle(world: World, sysid: int, build) -> None:
    """A second MAVLink client (sysid 250, a GCS) talking straight to a stub vehicle."""
    host, port = world.vehicle(sysid).link.local_address
    conn = mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=250,
                                      source_component=190)
    try:
        conn.mav.send(build(conn.mav))
    finally:
        conn.close()


def events(tmp: Path) -> list[dict]:
    return [json.loads(line) for line in (tmp / "flight.events.jsonl").read_text().splitlines()]


def tlog_messages(tmp: Path, types: list[str]):
    with TlogReader(tmp / "flight.tlog", types=types) as reader:
        return list(reader)


def slot_distance_from_tlog(tlog: Path, evs: list[dict], follower=2, leader=1,
                            at: float | None = None) -> float:
    """The follower's distance to the slot at `at` (default t0 + t_f, the planned arrival), from
    the recorded positions alone."""
    eng = next(e for e in evs if e["kind"] == "engagement")
    t_plan = eng["t0"] + eng["engagement_time"] if at is None else at
    pos = {leader: [], follower: []}
    unix = {}
    with TlogReader(tlog, types=["GLOBAL_POSITION_INT", "SYSTEM_TIME"]) as reader:
        for _, m in reader:
            sid = m.get_srcSystem()
            if m.get_srcComponent() != 1 or sid not in pos:
                continue
            if m.get_type() == "SYSTEM_TIME":
                unix[sid] = m.time_unix_usec / 1e6 - m.time_boot_ms / 1e3
            else:
                pos[sid].append((m.time_boot_ms / 1e3, m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3))
    frame = LocalFrame(eng["frame_lat0"], eng["frame_lon0"], eng["frame_alt0"])

    def at(sid, t):
        a = np.array(pos[sid])
        n, e, _ = frame.to_ned(a[:, 1], a[:, 2], a[:, 3])
        return np.interp(t, a[:, 0], n), np.interp(t, a[:, 0], e)

    # The leader's boot clock onto the follower's through SYSTEM_TIME, as the service does.
    t_leader = t_plan + unix[follower] - unix[leader]
    ln, le = at(leader, t_leader)
    fn, fe = at(follower, t_plan)
    chi = math.radians(eng["leader_course_deg"])
    fc, lc = eng["forward_clearance"], eng["lateral_clearance"]
    # f_c behind the leader and l_c to its right; right of course chi is (-sin chi, cos chi).
    sn = ln - fc * math.cos(chi) - lc * math.sin(chi)
    se = le - fc * math.sin(chi) + lc * math.cos(chi)
    return math.hypot(fn - sn, fe - se)
