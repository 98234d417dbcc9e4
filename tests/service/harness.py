"""Fly the service against the in-process stub: the real MAVLink path on loopback."""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from pathlib import Path

from companion.config import Config, load
from companion.geo import LocalFrame
from companion.link.tlog import TlogReader
from companion.service.commands import free_udp_ports, stub_config_text
from companion.service.runner import Service
from sitl_stub.world import BackgroundWorld, World
from tests.harness import (
    ROOT,
    TlogTracks,
    on_loopback,
    read_events,
    run_service,
    send_from_gcs,
    slot_distance,
)

DEMO = ROOT / "configs" / "demo" / "case2.toml"
DEMO_PLANE = ROOT / "configs" / "demo" / "case2-arduplane.toml"

Action = tuple[float, Callable[[World], Awaitable[None] | None]]


def demo_config(tmp: Path, path: Path = DEMO, **mavlink) -> tuple[Config, str]:
    lp, fp = free_udp_ports(2)
    cfg = on_loopback(load(path), tmp, lp, fp, duration=200.0, **mavlink)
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
    with BackgroundWorld(world):
        report = run_service(service, wall_limit, actions, (world,))
    return report, service, world


def send_to_vehicle(world: World, sysid: int, build) -> None:
    """A second MAVLink client (sysid 250, a GCS) talking straight to a stub vehicle."""
    send_from_gcs(world.vehicle(sysid).link.local_address, build)


def events(tmp: Path) -> list[dict]:
    return read_events(tmp / "flight.events.jsonl")


def tlog_messages(tmp: Path, types: list[str]):
    with TlogReader(tmp / "flight.tlog", types=types) as reader:
        return list(reader)


def slot_distance_from_tlog(tlog: Path, evs: list[dict], follower=2, leader=1,
                            at: float | None = None) -> float:
    """The follower's distance to the slot at `at` (default t0 + t_f, the planned arrival), from
    the recorded positions alone."""
    eng = next(e for e in evs if e["kind"] == "engagement")
    t = eng["t0"] + eng["engagement_time"] if at is None else at
    frame = LocalFrame(eng["frame_lat0"], eng["frame_lon0"], eng["frame_alt0"])
    # The leader's boot clock onto the follower's through SYSTEM_TIME, as the service does.
    return slot_distance(TlogTracks(tlog, frame, master=follower), eng, follower, leader, t)
