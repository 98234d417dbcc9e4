"""What every flight of the service against the stub shares (tests/service/harness.py,
tests/reliability/proxied.py, tests/fleet/harness.py): the config on loopback, the run with
actions at telemetry times, a second MAVLink client, and the flight read back from the tlog
and the event log alone. Each of those modules keeps only how its own flights are set up."""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from companion.config import Config
from companion.geo import LocalFrame
from companion.link.tlog import TlogReader

ROOT = Path(__file__).resolve().parents[1]
GCS_SYSID, GCS_COMPID = 250, 190  # a ground station, not the companion (sysid 2, compid 191)

# (telemetry time of the master follower, action): the action's arguments are the flight's own
Action = tuple[float, Callable[..., object]]


def on_loopback(cfg: Config, tmp: Path, leader_port: int, follower_port: int,
                **mavlink) -> Config:
    """`cfg` listening on loopback (udpin) for the leader and the follower, recorded in
    tmp/flight.tlog (and tmp/flight.events.jsonl)."""
    m = replace(cfg.mavlink, leader=f"udpin:127.0.0.1:{leader_port}",
                follower=f"udpin:127.0.0.1:{follower_port}", record=str(tmp / "flight.tlog"),
                **mavlink)
    return replace(cfg, mavlink=m)


def run_service(service, wall_limit: float, actions: Sequence[Action] = (), args: tuple = ()):
    """Run `service` until it ends (asyncio.wait_for: at most `wall_limit` s of wall time).
    Each action is called with `args` once the master follower's telemetry reaches its time,
    in time order; one that returns a coroutine is awaited. Actions not yet due when the
    service ends are not run."""

    async def scripted():
        for at, act in sorted(actions, key=lambda a: a[0]):
            while (service.pipeline.last_follower_time or 0.0) < at:
                if service._done.is_set():
                    return
                await asyncio.sleep(0.002)
            res = act(*args)
            if asyncio.iscoroutine(res):
                await res

    def action_failed(task: asyncio.Task) -> None:
        # An action that raises (a bounded wait that ran out, an assertion) ends the flight at
        # once, and its error is the test's: never a flight that goes on and fails elsewhere.
        if not task.cancelled() and task.exception() is not None:
            service.request_stop(f"test action failed: {task.exception()!r}")

    async def main():
        script = asyncio.create_task(scripted())
        script.add_done_callback(action_failed)
        try:
            report = await asyncio.wait_for(service.run(), wall_limit)
        finally:
            if not script.done():
                script.cancel()
        if not script.cancelled() and script.exception() is not None:
            raise script.exception()
        return report

    return asyncio.run(main())


def assert_reached(report, events: Path | None = None) -> None:
    """The flight reached formation; if not, the failure says how the flight ended: the
    summary's verdicts and, from the event log `events` if given, the story of the flight
    (transitions, failsafes, warnings, notices), so that a failure seen once on a CI machine
    explains itself."""
    s = report.summary
    if s.get("reached"):
        return
    why: dict = {k: s.get(k) for k in (
        "end_reason", "stop_reason", "state", "elapsed", "links", "telemetry_lag",
        "time_rate", "exit", "error")}
    if events is not None and events.exists():
        story = [e for e in read_events(events)
                 if e.get("kind") not in ("stream_request", "stream_ack", "setpoint")]
        why["events"] = [{k: (v if len(str(v)) <= 200 else f"{str(v)[:200]}...")
                          for k, v in e.items() if k not in ("t", "config_text")}
                         for e in story[-15:]]
    raise AssertionError(f"formation not reached: {json.dumps(why, default=str, indent=1)}")


def send_from_gcs(address: tuple[str, int], build) -> None:
    """A second MAVLink client (a GCS) sending `build(mav)` straight to a stub vehicle."""
    host, port = address
    conn = mavutil.mavlink_connection(f"udpout:{host}:{port}", source_system=GCS_SYSID,
                                      source_component=GCS_COMPID)
    try:
        conn.mav.send(build(conn.mav))
    finally:
        conn.close()


def read_events(path: Path) -> list[dict]:
    """An event log (<tlog stem>.events.jsonl), one dict a line."""
    return [json.loads(line) for line in path.read_text().splitlines()]


class TlogTracks:
    """Every vehicle's recorded positions on one timeline (the master follower's boot clock,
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


def slot_distance(tracks: TlogTracks, eng: dict, sysid: int, leader: int, t: float) -> float:
    """A follower's distance to its fixed slot (the `engagement` event's leader course and
    clearances) at telemetry time t, from the recorded positions."""
    ln, le = tracks.at(leader, t)
    fn, fe = tracks.at(sysid, t)
    chi = math.radians(eng["leader_course_deg"])
    fc, lc = eng["forward_clearance"], eng["lateral_clearance"]
    # f_c behind the leader and l_c to its right; right of course chi is (-sin chi, cos chi).
    sn = ln - fc * math.cos(chi) - lc * math.sin(chi)
    se = le - fc * math.sin(chi) + lc * math.cos(chi)
    return float(math.hypot(fn - sn, fe - se))
