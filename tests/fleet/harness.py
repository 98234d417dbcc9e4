"""Fly a formation (FleetService) against the in-process stub, and read it back from the tlog."""

from __future__ import annotations

import contextlib
import math
import os
import re
import subprocess
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from companion.config import Config, load
from companion.geo import LocalFrame
from companion.link.tlog import TlogReader
from companion.service.commands import _stop_process, formation_stub_config_text, free_udp_ports
from companion.service.runner import FleetService
from companion.testing.faultproxy import BackgroundProxy, FaultProxy
from tests.harness import ROOT, TlogTracks, read_events, run_service, send_from_gcs
from tests.harness import slot_distance as slot_distance  # re-exported for the tests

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
            report = run_service(service, wall_limit, actions, (proxies, tmp))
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
    send_from_gcs(vehicle_address(tmp, sysid), build)


events = read_events


def tracks_from(tmp_or_tlog: Path, evs: list[dict], master: int) -> TlogTracks:
    origin = next(e for e in evs if e["kind"] == "origin")
    tlog = tmp_or_tlog if tmp_or_tlog.suffix == ".tlog" else tmp_or_tlog / "flight.tlog"
    return TlogTracks(tlog, LocalFrame(origin["lat"], origin["lon"], origin["alt"]), master)


class TlogTracks3D(TlogTracks):
    """TlogTracks with each vehicle's altitude too (GLOBAL_POSITION_INT `alt`, AMSL): the
    separation in space, for a failsafe with altitude layers."""

    def __init__(self, tlog: Path, frame: LocalFrame, master: int) -> None:
        super().__init__(tlog, frame, master)
        rows: dict[int, list] = {}
        with TlogReader(tlog, types=["GLOBAL_POSITION_INT"]) as reader:
            for _, m in reader:
                if m.get_srcComponent() == 1:
                    rows.setdefault(m.get_srcSystem(), []).append(
                        (m.time_boot_ms / 1e3, m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3))
        self.down = {}
        for sid, r in rows.items():
            a = np.array(sorted(r))
            _, _, d = frame.to_ned(a[:, 1], a[:, 2], a[:, 3])
            self.down[sid] = np.asarray(d)  # same rows, same order as self.tracks[sid]

    def at3(self, sid: int, t):
        tt, n, e = self.tracks[sid]
        return np.interp(t, tt, n), np.interp(t, tt, e), np.interp(t, tt, self.down[sid])

    def closest_approach_3d(self, t_from: float, t_to: float, sysids, dt: float = 0.05):
        """(distance, (a, b), time) of the closest pair in space over [t_from, t_to]: every
        vehicle's recorded fixes interpolated at the same instants (every dt, within the span
        every one's telemetry covers)."""
        sids = sorted(sysids)
        lo = max([t_from] + [self.tracks[s][0][0] for s in sids])
        hi = min([t_to] + [self.tracks[s][0][-1] for s in sids])
        grid = np.arange(lo, hi, dt)
        pos = {s: self.at3(s, grid) for s in sids}
        best = (math.inf, None, None)
        for i, a in enumerate(sids):
            for b in sids[i + 1:]:
                d = np.sqrt(sum((pos[a][k] - pos[b][k]) ** 2 for k in range(3)))
                k = int(np.argmin(d))
                if d[k] < best[0]:
                    best = (float(d[k]), (a, b), float(grid[k]))
        return best


def tracks3d_from(tmp: Path, evs: list[dict], master: int) -> TlogTracks3D:
    origin = next(e for e in evs if e["kind"] == "origin")
    return TlogTracks3D(tmp / "flight.tlog", LocalFrame(origin["lat"], origin["lon"],
                                                        origin["alt"]), master)
