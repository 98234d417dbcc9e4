"""Fly a formation (FleetService) against the in-process stub, and read it back from the tlog."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import re
import subprocess
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from companion.config import Config, load
from companion.geo import LocalFrame
from companion.link.tlog import TlogReader
from companion.service import FleetService
from companion.service_cli import _stop_process, formation_stub_config_text, free_udp_ports
from companion.testing.faultproxy import BackgroundProxy, FaultProxy

ROOT = Path(__file__).resolve().parents[2]
FORMATION = ROOT / "configs" / "demo" / "formation.toml"
CROSSING = ROOT / "configs" / "formation" / "crossing.toml"

Action = tuple[float, Callable[[dict, Path], None]]


def formation_config(tmp: Path, path: Path = FORMATION, *, speedup: float = 20.0,
                     formation: dict | None = None, proxied: tuple[int, ...] = (),
                     **mavlink) -> tuple[Config, str, dict[int, FaultProxy]]:
    """The config with every link on a free loopback port, recorded in tmp/flight.tlog; the
    stub TOML that flies it; and a fault proxy (companion.testing.faultproxy) on the link of
    each vehicle in `proxied` (to cut it), between the stub and the service."""
    cfg = load(path)
    sysids = [cfg.mavlink.leader_sysid] + [fc.sysid for fc in cfg.followers]
    ports = dict(zip(sysids, free_udp_ports(len(sysids)), strict=True))
    proxies = {}
    stub_ports = dict(ports)
    for sid, listen in zip(proxied, free_udp_ports(len(proxied)) if proxied else [],
                           strict=True):
        proxies[sid] = FaultProxy(("127.0.0.1", listen), ("127.0.0.1", ports[sid]),
                                  time_scale=1.0 / speedup, max_duration_s=300.0,
                                  name=f"proxy {sid}")
        stub_ports[sid] = listen
    followers = tuple(replace(fc, connection=f"udpin:127.0.0.1:{ports[fc.sysid]}")
                      for fc in cfg.followers)
    leader = cfg.mavlink.leader_sysid
    m = replace(cfg.mavlink, leader=f"udpin:127.0.0.1:{ports[leader]}", takeover=True,
                record=str(tmp / "flight.tlog"), duration=200.0,
                hold_after_arrival=cfg.mavlink.hold_after_arrival or 10.0, **mavlink)
    cfg = replace(cfg, mavlink=m, followers=followers,
                  formation=replace(cfg.formation, **(formation or {})))
    stub = formation_stub_config_text(
        cfg, stub_ports[leader], {fc.sysid: stub_ports[fc.sysid] for fc in followers}, speedup)
    return cfg, stub, proxies


def fly(tmp: Path, cfg: Config, stub_toml: str, actions: list[Action] = (),
        proxies: dict[int, FaultProxy] | None = None, wall_limit: float = 120.0):
    """Run the stub (a subprocess, as `companion demo` does: five vehicles at 20x want a core
    of their own) and the service until the service ends; `actions` run at master telemetry
    times with the proxies (by sysid) as argument."""
    (tmp / "stub.toml").write_text(stub_toml)
    service = FleetService(cfg, install_signals=False, status=None, errors=None)
    proxies = proxies or {}

    async def scripted():
        for at, act in sorted(actions, key=lambda a: a[0]):
            while (service.pipeline.last_follower_time or 0.0) < at:
                if service._done.is_set():
                    return
                await asyncio.sleep(0.002)
            act(proxies, tmp)

    async def main():
        script = asyncio.create_task(scripted())
        try:
            return await asyncio.wait_for(service.run(), wall_limit)
        finally:
            script.cancel()

    log = open(tmp / "stub.log", "w")  # noqa: SIM115 - closed below
    background = BackgroundProxy(*proxies.values()) if proxies else contextlib.nullcontext()
    with background:
        stub = subprocess.Popen(
            [sys.executable, "-m", "sitl_stub", "--config", str(tmp / "stub.toml"),
             "--duration", "400"],
            stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        try:
            report = asyncio.run(main())
        finally:
            _stop_process(stub)
            log.close()
    return report, service


def vehicle_address(tmp: Path, sysid: int) -> tuple[str, int]:
    """A stub vehicle's own UDP address, from the stub's log ("sysid N (...) on ... [local
    HOST:PORT]"): where a second client reaches it."""
    pattern = re.compile(rf"sysid {sysid} \(.*\[local ([0-9.]+):(\d+)\]")
    for line in (tmp / "stub.log").read_text().splitlines():
        m = pattern.search(line)
        if m:
            return m.group(1), int(m.group(2))
    raise AssertionError(f"vehicle {sysid} not in the stub log")


def send_to_vehicle(tmp: Path, sysid: int, build) -> None:
    """A second MAVLink client (sysid 250, a GCS) talking straight to a stub vehicle."""
    host, port = vehicle_address(tmp, sysid)
    conn = mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=250,
                                      source_component=190)
    try:
        conn.mav.send(build(conn.mav))
    finally:
        conn.close()


def events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


class TlogTracks:
    """Every vehicle's recorded positions on one timeline (the first follower's boot clock,
    through SYSTEM_TIME as the service maps them), in the service's local frame."""

    def __init__(self, tlog: Path, frame: LocalFrame, master: int) -> None:
        raw: dict[int, list] = {}
        unix: dict[int, float] = {}
        with TlogReader(tlog, types=["GLOBAL_POSITION_INT", "SYSTEM_TIME"]) as reader:
            for _, m in reader:
                sid = m.get_srcSystem()
                if m.get_srcComponent() != 1:
                    continue
                if m.get_type() == "SYSTEM_TIME":
                    unix.setdefault(sid, m.time_unix_usec / 1e6 - m.time_boot_ms / 1e3)
                else:
                    raw.setdefault(sid, []).append(
                        (m.time_boot_ms / 1e3, m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3))
        self.tracks: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        for sid, rows in raw.items():
            a = np.array(sorted(rows))
            t = a[:, 0] + unix[sid] - unix[master]
            n, e, _ = frame.to_ned(a[:, 1], a[:, 2], a[:, 3])
            self.tracks[sid] = (t, np.asarray(n), np.asarray(e))

    def at(self, sid: int, t):
        tt, n, e = self.tracks[sid]
        return np.interp(t, tt, n), np.interp(t, tt, e)

    def closest_approach(self, t_from: float, t_to: float, sysids=None, dt: float = 0.05):
        """(distance, (a, b), time) of the closest pair over [t_from, t_to], sampled every dt
        within the span every vehicle's telemetry covers."""
        sids = sorted(sysids or self.tracks)
        lo = max([t_from] + [self.tracks[s][0][0] for s in sids])
        hi = min([t_to] + [self.tracks[s][0][-1] for s in sids])
        grid = np.arange(lo, hi, dt)
        pos = {s: self.at(s, grid) for s in sids}
        best = (math.inf, None, None)
        for i, a in enumerate(sids):
            for b in sids[i + 1:]:
                d = np.hypot(pos[a][0] - pos[b][0], pos[a][1] - pos[b][1])
                k = int(np.argmin(d))
                if d[k] < best[0]:
                    best = (float(d[k]), (a, b), float(grid[k]))
        return best


def tracks_from(tmp_or_tlog: Path, evs: list[dict], master: int) -> TlogTracks:
    origin = next(e for e in evs if e["kind"] == "origin")
    tlog = tmp_or_tlog if tmp_or_tlog.suffix == ".tlog" else tmp_or_tlog / "flight.tlog"
    return TlogTracks(tlog, LocalFrame(origin["lat"], origin["lon"], origin["alt"]), master)


def slot_distance(tracks: TlogTracks, eng: dict, sysid: int, leader: int, t: float) -> float:
    """A follower's distance to its slot at telemetry time t, from the recorded positions."""
    ln, le = tracks.at(leader, t)
    fn, fe = tracks.at(sysid, t)
    chi = math.radians(eng["leader_course_deg"])
    fc, lc = eng["forward_clearance"], eng["lateral_clearance"]
    sn = ln - fc * math.cos(chi) - lc * math.sin(chi)
    se = le - fc * math.sin(chi) + lc * math.cos(chi)
    return float(math.hypot(fn - sn, fe - se))
