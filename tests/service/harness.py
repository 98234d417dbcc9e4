"""Fly the service against the in-process stub: the real MAVLink path on loopback."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Awaitable, Callable
from dataclasses import replace
from pathlib import Path

from pymavlink import mavutil

from companion.config import Config, load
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
