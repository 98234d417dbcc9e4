"""The service and the stub with a fault proxy on each link (loopback only, bounded)."""

from __future__ import annotations

import json
from pathlib import Path

from companion.config import Config, load
from companion.service.commands import free_udp_ports, stub_config_text
from companion.service.runner import Service
from companion.testing.faultproxy import BackgroundProxy, FaultProxy, Faults
from sitl_stub.world import BackgroundWorld, World
from tests.harness import ROOT, on_loopback, run_service

DEMO = ROOT / "configs" / "demo" / "case2.toml"
# Service, stub world and both proxies share this process (one GIL): at 20x they need 3.5 s
# of CPU per 5.6 s flight on a quiet 2-vCPU host, and with the other vCPU busy (CI's CPU-bound
# tests, even niced or SCHED_IDLE) the same work took 5.2 s: the flight fell behind and the lag
# failsafe ended it (CI failures of the dup/reorder and signed flights, reproduced beside two
# busy loops). At 10x it keeps half a core of headroom, and 1 s of max_telemetry_lag is 100 ms
# of wall time instead of 50.
SPEEDUP = 10.0


def fly_proxied(tmp: Path, leader: Faults | None = None, follower: Faults | None = None, *,
                actions=(), cfg: Config | None = None, stub_extra: dict | None = None,
                service_hook=None, wall_limit: float = 90.0):
    """Fly Case 2 over MAVLink with faults; `actions` are (telemetry time, fn(proxies, world))."""
    lp, fp = free_udp_ports(2)
    cfg = on_loopback(cfg or load(DEMO), tmp, lp, fp, duration=180.0)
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
        with BackgroundWorld(world):
            report = run_service(service, wall_limit, actions, (proxies, world))
    return report, service, world, proxies
