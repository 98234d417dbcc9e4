"""The service and the stub with a fault proxy on each link (loopback only, bounded)."""

from __future__ import annotations

import asyncio
import json
from dataclasses import replace
from pathlib import Path

from companion.config import Config, load
from companion.service import Service
from companion.service_cli import free_udp_ports, stub_config_text
from companion.testing.faultproxy import BackgroundProxy, FaultProxy, Faults
from sitl_stub.world import BackgroundWorld, World

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "configs" / "demo" / "case2.toml"
SPEEDUP = 20.0


def fly_proxied(tmp: Path, leader: Faults | None = None, follower: Faults | None = None, *,
                actions=(), cfg: Config | None = None, stub_extra: dict | None = None,
                service_hook=None, wall_limit: float = 90.0):
    """Fly Case 2 over MAVLink with faults; `actions` are (telemetry time, fn(proxies, world))."""
    cfg = cfg or load(DEMO)
    lp, fp = free_udp_ports(2)
    m = replace(cfg.mavlink, leader=f"udpin:127.0.0.1:{lp}", follower=f"udpin:127.0.0.1:{fp}",
                record=str(tmp / "flight.tlog"), duration=180.0)
    cfg = replace(cfg, mavlink=m)
    none = Faults()
    proxies = {
        "leader": FaultProxy("127.0.0.1:0", ("127.0.0.1", lp), up=leader or none,
                             down=leader or none, seed=1, time_scale=1 / SPEEDUP,
                             max_duration_s=wall_limit + 10, name="leader"),
        "follower": FaultProxy("127.0.0.1:0", ("127.0.0.1", fp), up=follower or none,
                               down=follower or none, seed=2, time_scale=1 / SPEEDUP,
                               max_duration_s=wall_limit + 10, name="follower"),
    }
    service = Service(cfg, status=None, install_signals=False)
    if service_hook:
        service_hook(service)
    with BackgroundProxy(*proxies.values()):
        toml = stub_config_text(cfg, proxies["leader"].listen_address[1],
                                proxies["follower"].listen_address[1], speedup=SPEEDUP)
        for sysid, extra in (stub_extra or {}).items():
            marker = f"sysid = {sysid}\n"
            lines = "".join(f"{k} = {json.dumps(v)}\n" for k, v in extra.items())
            toml = toml.replace(marker, marker + lines, 1)
        (tmp / "stub.toml").write_text(toml)
        world = World.from_config(tmp / "stub.toml")

        async def scripted():
            for at, act in sorted(actions, key=lambda a: a[0]):
                while (service.pipeline.last_follower_time or 0.0) < at:
                    if service._done.is_set():
                        return
                    await asyncio.sleep(0.002)
                res = act(proxies, world)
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
    return report, service, world, proxies
