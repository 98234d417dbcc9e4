"""`companion replay` of a formation tlog (guidance.md section 11; interfaces.md "Several
followers"): the leader and every follower of one `companion run`/`demo` with `[[followers]]`.

A formation log is recognised by its config (recorded in the events file, or `--config`):
`[[followers]]` makes it one, exactly as it makes `companion run` start the FleetService. Its
stages mirror the one-follower replay's (replay.py): one pass over the file that collects the
tracks and the recorded setpoints and feeds the re-run -> every vehicle's track on one
timeline -> per follower the engagement as the tracks show it and the setpoint comparison ->
the formation's line -> the report.

The re-run is the live service's receive path for a formation: ``TelemetryDecoder().decode``
then ``FleetPipeline.feed`` -> ``fleet.Fleet`` (one engagement core per follower, one leader
estimate, one start), fed every recorded input frame in file order from the first record, with
the recorded receive times. Three inputs of the live run are not frames, and are taken from the
events file at the record time they happened (events and tlog share the wall clock):

* the formation's plan (``plan_formation``) is made off the service's event loop and applied
  when it is done (``Fleet.planned``): the re-run plans synchronously when the fleet asks and
  applies the plan at the ``formation_plan`` event;
* the takeover's release waits for every follower's ACK of GUIDED (``Fleet.mode_accepted``):
  re-fed at each ``mode_ack`` event, the release instant being the recorded one (the
  ``formation released`` notice's telemetry ``time``: the service read it from the wall clock
  when it processed the ACK, which no frame records);
* a Stop (signal, duration) at its recorded transition, as in the one-follower replay;
* the service's watchdog Ticks: where a core's watchdog spoke (leader telemetry stale or
  lost, follower telemetry lost: its notices and transitions name the follower and carry the
  telemetry time), that follower's core is ticked at that time (fleet.Fleet.tick). A flight
  that a loaded machine sent into failsafe so re-runs too, setpoint for setpoint.

Without an events file the plan is applied when asked and the release is at the clock's
estimate of the ACK, so the setpoints may differ from the live ones by that instant. Without a
config (none recorded, none given) a log whose companion sent setpoints to two or more vehicles
while exactly one other sends positions is a formation's (that one the leader): its tracks and
separations are reported, with no re-run.

Not re-run: a LinkLag (TIMESYNC round trips are timed on the service's monotonic clock); a
frame a link dropped for its sysid is recorded and fed (the tlog does not say which link it
came in on): with links that each carry only their own vehicles, as `companion demo` and the
deployments of the README have them, there is none.

The formation line is measured from the tlog, not from the re-run: every vehicle's fixes on the
first follower's timeline (SYSTEM_TIME, else the least-delay receive offset), interpolated onto
the first follower's fix times, every pair's distance, and the closest pair over the engagement
(from the release to the end of the log).
"""

from __future__ import annotations

import csv
import math
from array import array
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import Config
from companion.core.engagement import ACTIVE, Setpoint, State, Stop, Transition
from companion.core.estimator import line_fit_reading
from companion.core.fleet import Fleet, Member, PlanRequest
from companion.core.outputs import PlaneCommands
from companion.core.pipeline import FleetPipeline
from companion.geo import LocalFrame
from companion.guidance.formation import LEADER, plan_formation
from companion.guidance.path import lateral
from companion.link.telemetry import TelemetryDecoder
from companion.link.tlog import message_ids
from companion.offline.replay_scan import COMPANION_COMPID, DECODED
from companion.offline.replay_scan import scan as scan_log

# The recorded ends a core or the fleet reaches by itself (not re-fed as a Stop).
_OWN_ENDS = ("station kept", "follower left GUIDED", "refused", "in formation",
             "formation abort", "formation ended", "failsafe:",
             "follower telemetry lost")  # fmt: skip
# What a core's watchdog says (Engagement._watchdog): live, on a follower fix or on the
# service's watchdog Tick, which no frame records; re-fed as a Tick to that follower's core at
# the recorded time (after a fix that already did it, a Tick changes nothing).
_WATCHDOG = ("leader telemetry", "follower telemetry lost", "failsafe: leader telemetry lost")
LEADER_FIT_S = 2.0  # the leader's line fit window (estimator.LineFit's default)
FOLLOWER_FIT_S = 3.0  # the follower's near the slot (Engagement.follower_fit)


# ---------------------------------------------------------------------- who is who


@dataclass(frozen=True)
class Layout:
    """The formation's vehicles, from the config or, without one, from the log."""

    leader: int
    followers: tuple[int, ...]
    min_separation: float | None
    abort: float | None
    output: str | None
    source: str  # "config" or "detected"


def layout_of(cfg: Config) -> Layout:
    return Layout(cfg.mavlink.leader_sysid, tuple(f.sysid for f in cfg.followers),
                  cfg.formation.min_separation, cfg.formation.abort_distance,
                  cfg.mavlink.output, "config")  # fmt: skip


def detect_layout(setpoint_targets: Any, vehicles: Any) -> Layout | None:
    """A log without a config: a formation when the companion sent setpoints to two or more
    of the vehicles and exactly one other sends positions (the leader)."""
    targets = sorted(t for t in setpoint_targets if t in vehicles)
    others = [v for v in vehicles if v not in targets]
    if len(targets) >= 2 and len(others) == 1:
        return Layout(others[0], tuple(targets), None, None, None, "detected")
    return None


# ------------------------------------------------------------------ the events file


@dataclass(frozen=True)
class FormationEvents:
    """What the events file says of the live run's inputs that are not frames."""

    plans_us: tuple[float, ...]  # a plan was applied at each of these record times (us)
    acks: tuple[tuple[float, int, str], ...]  # (record us, follower, mode) ACCEPTED
    release_time: float | None  # telemetry time of the release (the notice's)
    stops: tuple[tuple[float, float, str], ...]  # (record us, core time, reason)
    ticks: tuple[tuple[float, int, float], ...]  # (record us, follower, core time)
    end_us: float | None  # the formation ended here (live, nothing was fed after it)
    takeover: bool  # the live run took the followers over (mode commands "takeover = true")
    held_until: dict[int, float]  # follower -> telemetry time it ended "station kept for ..."
    live: dict[str, Any] | None  # the end event's summary


def formation_events(events: list[dict[str, Any]]) -> FormationEvents:
    release = live = end_us = None
    plans_us = []
    takeover = False
    held: dict[int, float] = {}
    acks, stops, ticks = [], [], []
    for ev in events:
        kind, t = ev.get("kind"), ev.get("t")
        if not isinstance(t, int | float):
            continue
        text = str(ev.get("text") or ev.get("reason") or "")
        if (kind in ("notice", "transition") and isinstance(ev.get("follower"), int)
                and isinstance(ev.get("time"), int | float) and text.startswith(_WATCHDOG)):
            ticks.append((t * 1e6, ev["follower"], float(ev["time"])))
        if (kind == "transition" and isinstance(ev.get("follower"), int)
                and text.startswith("station kept for hold_after_arrival")
                and isinstance(ev.get("time"), int | float)):
            held.setdefault(ev["follower"], float(ev["time"]))
        if kind == "mode_command" and ev.get("reason") == "takeover = true":
            takeover = True
        if (kind == "transition" and "follower" not in ev and end_us is None
                and text.startswith("formation ended")):
            end_us = t * 1e6
        if kind == "formation_plan":  # one per start decision (a start over plans again)
            plans_us.append(t * 1e6)
        elif (kind == "mode_ack" and ev.get("result") == "MAV_RESULT_ACCEPTED"
              and isinstance(ev.get("follower"), int) and ev.get("mode") != "reposition"):
            acks.append((t * 1e6, ev["follower"], str(ev.get("mode"))))
        elif (kind == "notice" and release is None
              and str(ev.get("text", "")).startswith("formation released")
              and isinstance(ev.get("time"), int | float)):
            release = float(ev["time"])
        elif (kind == "transition" and ev.get("new") in ("ended", "failsafe")
              and isinstance(ev.get("time"), int | float)
              and not str(ev.get("reason") or "").startswith(_OWN_ENDS)):
            stops.append((t * 1e6, float(ev["time"]), str(ev.get("reason") or "")))
        elif kind == "end" and isinstance(ev.get("summary"), dict):
            live = ev["summary"]
    return FormationEvents(tuple(plans_us), tuple(acks), release, tuple(sorted(stops)[:1]),
                           tuple(ticks), end_us, takeover, held, live)


# ------------------------------------------------------------------------- re-run


# per follower, what each re-run setpoint row holds (replay.SETPOINT_COLUMNS, then the
# follower's own time_boot_ms the live service stamped the velocity setpoint with)
FLEET_SETPOINT_COLUMNS = ("time", "v_north", "v_east", "v_down", "course_deg", "ground_speed",
                          "airspeed", "altitude", "along_track_error", "cross_track_error",
                          "closing_distance", "own_time")  # fmt: skip


def _as_flown(settings: Any, ev: FormationEvents) -> Any:
    """The settings the live run had where the events show the recorded config's text was
    overridden (`companion demo` takes over and sets hold_after_arrival whatever the file
    says). The hold: a core ends at the first fix with now - arrival >= hold, so the least
    (end - arrival) over the followers is a hold that ends each at its recorded fix."""
    if ev.takeover and not settings.takeover:
        settings = replace(settings, takeover=True)
    if settings.hold_after_arrival is None and ev.held_until and ev.live:
        arrival = {f.get("sysid"): f.get("arrival_time") for f in ev.live.get("followers", [])
                   if isinstance(f, dict)}  # fmt: skip
        spans = [t - arrival[s] for s, t in ev.held_until.items()
                 if isinstance(arrival.get(s), int | float)]
        if spans:
            settings = replace(settings, hold_after_arrival=min(spans))
    return settings


class FleetRerun:
    """FleetService's receive path (decoder -> FleetPipeline -> Fleet -> output profiles)."""

    def __init__(self, cfg: Config, settings: Any, ev: FormationEvents | None) -> None:
        if ev is not None:
            settings = _as_flown(settings, ev)
        self.members = tuple(
            Member(f.sysid, f.forward_clearance, f.lateral_clearance, f.limits, f.output)
            for f in cfg.followers
        )
        self.fleet = Fleet(cfg.scenario, self.members, cfg.formation, settings,
                           defer_planning=True)  # fmt: skip
        self.sysids = tuple(f.sysid for f in cfg.followers)
        self.leader = cfg.mavlink.leader_sysid
        self.pipeline = FleetPipeline(self.fleet, self.leader, self.sysids)
        self.decoder = TelemetryDecoder()
        self.output = {f.sysid: f.output for f in cfg.followers}
        self.planes = {s: PlaneCommands() for s in self.sysids}
        self.setpoints = {s: array("d") for s in self.sysids}
        self.plane_cmds: dict[int, list[tuple[str, float, float]]] = {s: [] for s in self.sysids}
        self.transitions: dict[int | None, list[dict[str, Any]]] = {}
        self.engage_ts: dict[int, int] = {}
        self.events = ev
        self.actions: list[tuple[float, str, Any]] = []
        if ev is not None:
            self.actions += [(us, "plan", None) for us in ev.plans_us]
            self.actions += [(us, "ack", (s, m)) for us, s, m in ev.acks]
            self.actions += [(us, "stop", (t, why)) for us, t, why in ev.stops]
            self.actions += [(us, "tick", (s, t)) for us, s, t in ev.ticks]
            self.actions.sort(key=lambda a: a[0])
        self.request: PlanRequest | None = None
        self.plan: Any = None
        # plans to apply as soon as they are made: as many as the events say were applied
        # by now; without a record of them, every one
        self.plans_due = math.inf if ev is None or not ev.plans_us else 0
        self.now_ts = 0
        self.fed = 0
        self.done = False

    def feed(self, ts: int, msg: Any) -> None:
        if self.events is not None and self.events.end_us is not None and (
                ts > self.events.end_us):
            # Live the service stopped here. The recorded config is the file's text, and a
            # caller may have overridden its end (`companion demo` sets hold_after_arrival
            # and duration): the recorded end is what was flown.
            self.done = True
            return
        while self.actions and self.actions[0][0] < ts:
            self._act(*self.actions.pop(0))
        v = self.decoder.decode(msg, ts / 1e6)
        if v is None:
            return
        self.fed += 1
        self.now_ts = ts
        self.handle(self.pipeline.feed(v))

    def finish(self) -> None:
        """The end of the log: actions recorded after the last frame still happen."""
        while self.actions and not self.done:
            self._act(*self.actions.pop(0))

    def _act(self, us: float, what: str, arg: Any) -> None:
        if what == "plan":
            self.plans_due += 1
            self._apply_plan()
        elif what == "ack":
            sysid, mode = arg
            clock = self.pipeline.clock
            rel = self.events.release_time if self.events is not None else None
            now = rel if rel is not None else (clock.now(us / 1e6) if clock.started else 0.0)
            self.handle(self.fleet.mode_accepted(sysid, mode, now))
        elif what == "stop":
            t, why = arg
            self.handle(self.fleet.handle(Stop(t, why)))
        elif what == "tick":
            sysid, t = arg
            self.handle(self.fleet.tick([sysid], t))

    def _apply_plan(self) -> None:
        if self.plans_due > 0 and self.request is not None and self.plan is not None:
            req, plan = self.request, self.plan
            self.request = None
            self.plans_due -= 1
            self.handle(self.fleet.planned(req, plan))

    def handle(self, outputs: list[Any]) -> None:
        for sysid, out in outputs:
            if isinstance(out, Setpoint):
                self._sent(sysid, out)
            elif isinstance(out, Transition):
                self.transitions.setdefault(sysid, []).append(
                    {"old": out.old.value, "new": out.new.value, "time": out.time,
                     "reason": out.reason}  # fmt: skip
                )
                if sysid is not None and out.new is State.ENGAGING:
                    self.engage_ts.setdefault(sysid, self.now_ts)
            elif isinstance(out, PlanRequest):
                # Live, this is planned in a worker thread and applied when done (the
                # formation_plan event); the plan itself is a pure function of the request.
                self.request = out
                self.plan = plan_formation(out.base, out.specs, out.settings)
                self._apply_plan()
        if self.fleet.done:
            self.done = True

    def _sent(self, sysid: int, sp: Setpoint) -> None:
        f = self.fleet.followers[sysid]
        if f.core.state not in ACTIVE or f.loiter is not None:
            return  # as FleetService._send_fleet_setpoint: nothing overrides a loiter
        own_ms = int(round(self.pipeline.own_time(sysid, sp.time) * 1000.0))
        self.setpoints[sysid].extend((
            sp.time, sp.v_north, sp.v_east, sp.v_down, sp.course_deg, sp.ground_speed,
            sp.airspeed, sp.altitude, sp.along_track_error, sp.cross_track_error,
            sp.closing_distance, own_ms / 1000.0))  # fmt: skip
        if self.output[sysid] != "velocity":
            frame = self.pipeline.frame
            for pc in self.planes[sysid].update(sp):
                value = pc.value
                if pc.kind == "altitude" and frame is not None:
                    value = frame.alt0 + value
                self.plane_cmds[sysid].append((pc.kind, value, pc.time))

    def setpoint_array(self, sysid: int) -> np.ndarray:
        return np.frombuffer(self.setpoints[sysid], dtype=np.float64).reshape(
            -1, len(FLEET_SETPOINT_COLUMNS))


# ---------------------------------------------------------------------------- scan


@dataclass(frozen=True)
class FleetScan:
    """What the one pass over the file collected."""

    tracks: dict[int, np.ndarray]  # sysid -> (n, NF) int64 of replay_scan.TRACK_FIELDS
    first_fix: dict[int, Any]
    unix_offset: dict[int, float]
    rec_vel: dict[int, np.ndarray]  # target -> (n, 5): ts, time_boot_ms, vx, vy, vz
    rec_plane: dict[int, tuple[tuple[str, float, int], ...]]  # target -> (kind, value, ts)
    first_ts: int | None
    last_ts: int | None
    stats: Any
    rerun: FleetRerun | None


class _Feed:
    """The formation replay's side of the one pass (`replay_scan.scan`): the re-run is fed
    every frame but the companion's own, from the first record until the fleet is done."""

    def __init__(self, rerun: FleetRerun | None) -> None:
        self.rerun = rerun

    @property
    def fixes_from(self) -> float:
        return -math.inf if self.rerun is not None and not self.rerun.done else math.inf

    def begin(self, first_ts: int, seen: Any) -> None:
        pass

    def record(self, n: int, ts: int, typ: str, src: int, comp: int, msg: Any) -> None:
        if comp == COMPANION_COMPID and typ != "GLOBAL_POSITION_INT":
            return  # never fed: live the service never decoded its own frames
        if self.rerun is not None and not self.rerun.done:
            self.rerun.feed(ts, msg)

    def end(self) -> None:
        if self.rerun is not None:
            self.rerun.finish()  # actions recorded after the last frame


def scan(path: Path, rerun: FleetRerun | None, progress: Any) -> FleetScan:
    """Stage 1: one pass: every vehicle's positions, the companion's own frames (the
    recorded setpoints, never fed back: live it never read them), the re-run fed the rest."""
    from companion.offline.replay import _open_reader

    log = scan_log(_open_reader(path, message_ids(DECODED)), _Feed(rerun), progress)
    vel, targets = log.own_velocity, log.own_velocity[:, 1]
    rec_plane: dict[int, list] = {}
    for _, target, kind, value, ts in log.own_plane:
        rec_plane.setdefault(target, []).append((kind, value, ts))
    return FleetScan(
        tracks=log.tracks, first_fix=log.first_fix, unix_offset=log.unix_offset(lambda s: True),
        rec_vel={int(t): vel[targets == t][:, 2:] for t in sorted(set(targets.tolist()))},
        rec_plane={t: tuple(v) for t, v in rec_plane.items()},
        first_ts=log.first_ts, last_ts=log.last_ts, stats=log.stats, rerun=rerun,
    )  # fmt: skip


# ---------------------------------------------------------------------- tracks


@dataclass(frozen=True)
class VehicleTrack:
    """One vehicle's fixes on the master timeline (the first follower's boot clock), local
    NED of the formation's frame."""

    t: np.ndarray
    north: np.ndarray
    east: np.ndarray
    v_north: np.ndarray
    v_east: np.ndarray
    alignment: str  # "master", "SYSTEM_TIME" or "receive time"

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated at t (NaN outside the track)."""
        inside = (t >= self.t[0]) & (t <= self.t[-1])
        n = np.where(inside, np.interp(t, self.t, self.north), np.nan)
        e = np.where(inside, np.interp(t, self.t, self.east), np.nan)
        return n, e


def vehicle_tracks(sc: FleetScan, sysids: list[int], master: int,
                   frame: LocalFrame) -> dict[int, VehicleTrack]:  # fmt: skip
    """Stage 2: every vehicle's track on the master's timeline: SYSTEM_TIME of both (as the
    service's clock maps them), else the least-delay offset between receive and boot time."""
    from companion.offline.replay import _track

    out: dict[int, VehicleTrack] = {}
    uo = sc.unix_offset
    raw = {s: _track(sc, s) for s in sysids if s in sc.tracks}
    raw = {s: a for s, a in raw.items() if len(a)}
    if master not in raw:
        return out

    def latency_offset(a: np.ndarray) -> float:
        return float(np.min(a[:, 0] / 1e6 - a[:, 1] / 1000.0))

    m_lat = latency_offset(raw[master])
    for s, a in raw.items():
        if s == master:
            offset, how = 0.0, "master"
        elif s in uo and master in uo:
            offset, how = uo[s] - uo[master], "SYSTEM_TIME"
        else:
            offset, how = latency_offset(a) - m_lat, "receive time"
        t = a[:, 1] / 1000.0 + offset
        order = np.argsort(t, kind="stable")
        a, t = a[order], t[order]
        n, e, _ = frame.to_ned(a[:, 2] * 1e-7, a[:, 3] * 1e-7, a[:, 4] * 1e-3)
        out[s] = VehicleTrack(t, np.asarray(n, dtype=float), np.asarray(e, dtype=float),
                              a[:, 6] * 0.01, a[:, 7] * 0.01, how)  # fmt: skip
    return out


def _line_velocity(t: np.ndarray, n: np.ndarray, e: np.ndarray) -> tuple[float, float] | None:
    """Least-squares ground velocity through the fixes (engagement._held_velocity's line)."""
    if len(t) < 3 or np.ptp(t) <= 1e-9:
        return None
    a = np.vstack([t - t[0], np.ones(len(t))]).T
    (vn, _), (ve, _) = (np.linalg.lstsq(a, y, rcond=None)[0] for y in (n, e))
    return float(vn), float(ve)


def held_arrival(t: np.ndarray, distance: np.ndarray, north: np.ndarray, east: np.ndarray,
                 leader: VehicleTrack, t0: float, guidance: Any) -> float | None:  # fmt: skip
    """The arrival instant by the engagement core's definition (Engagement._arrival_test),
    on the recorded tracks: the first crossing of eps_p (interpolated between fixes) after
    which the distance stays <= 2 eps_p, and course and ground speed (a line through the
    follower's fixes over the hold) are within tolerance of the leader's (a line through its
    fixes over the LEADER_FIT_S before), for arrival_hold. A pass is no arrival."""
    eps, hold = guidance.position_tolerance, guidance.arrival_hold
    cand: float | None = None
    win: list[int] = []
    last: int | None = None
    for k in np.nonzero(t >= t0)[0]:
        d = distance[k]
        if not math.isfinite(d):
            continue
        prev, last = last, int(k)
        if cand is None:
            if d >= eps:
                continue
            cand = float(t[k])
            if prev is not None and distance[prev] > d:
                frac = (distance[prev] - eps) / (distance[prev] - d)
                cand = float(t[prev] + min(max(frac, 0.0), 1.0) * (t[k] - t[prev]))
            win = [int(k)]
            if hold > 0.0:
                continue
        else:
            win.append(int(k))
        if d > 2.0 * eps:
            cand, win = None, []
            continue
        if t[k] - cand < hold:
            continue
        w = np.array(win)
        v = _line_velocity(t[w], north[w], east[w])
        if v is not None:
            sel = (leader.t > t[k] - LEADER_FIT_S) & (leader.t <= t[k])
            lv = _line_velocity(leader.t[sel], leader.north[sel], leader.east[sel])
            if lv is not None:
                d_course = abs(math.degrees(
                    (math.atan2(v[1], v[0]) - math.atan2(lv[1], lv[0]) + math.pi)
                    % (2 * math.pi) - math.pi))
                d_speed = abs(math.hypot(*v) - math.hypot(*lv))
                if d_course > guidance.heading_tolerance_deg or d_speed > guidance.speed_tolerance:
                    win = win[1:]
                    while win and distance[win[0]] >= eps:
                        win.pop(0)
                    cand = float(t[win[0]]) if win else None
                    continue
        return cand
    return None


# ------------------------------------------------------------------ per follower


def _fits_at(tr: VehicleTrack, times: np.ndarray,
             window: float) -> tuple[np.ndarray, ...]:  # fmt: skip
    """Positions at `times` from lines through the fixes of the `window` seconds up to each
    (the core's LineFit, evaluated at the instant): (north, east, ok, n, span), the last two
    the number of fixes in each line and the seconds they span. Vectorised over the instants
    in blocks, each window centred on its instant (no precision lost on long logs)."""
    lo = np.searchsorted(tr.t, times - window, side="right")
    hi = np.searchsorted(tr.t, times, side="right")
    north = np.full(len(times), np.nan)
    east = np.full(len(times), np.nan)
    ok = np.zeros(len(times), dtype=bool)
    count = hi - lo
    spans = np.where(hi > lo, tr.t[np.maximum(hi - 1, 0)] - tr.t[np.minimum(lo, len(tr.t) - 1)],
                     0.0) if len(tr.t) else np.zeros(len(times))  # fmt: skip
    if not len(times):
        return north, east, ok, count, spans
    width = int((hi - lo).max())
    step = max(1, (1 << 18) // max(width, 1))  # about 2 MB a block and array
    for b in range(0, len(times), step):
        sl = slice(b, b + step)
        l_, h_ = lo[sl], hi[sl]
        idx = l_[:, None] + np.arange(width)[None, :]
        inside = idx < h_[:, None]
        idx = np.minimum(idx, len(tr.t) - 1)
        w = inside.astype(float)
        dt = np.where(inside, tr.t[idx] - times[sl, None], 0.0)
        n = w.sum(axis=1)
        st, stt = (w * dt).sum(axis=1), (w * dt * dt).sum(axis=1)
        det = n * stt - st * st
        span = np.where(h_ > l_, tr.t[np.maximum(h_ - 1, 0)] - tr.t[np.minimum(l_, len(tr.t) - 1)],
                        0.0)  # fmt: skip
        good = (n >= 3) & (span >= 0.2) & (det > 1e-12)
        safe = np.where(good, det, 1.0)
        for y, out in ((tr.north, north), (tr.east, east)):
            yy = np.where(inside, y[idx], 0.0)
            sy, sty = yy.sum(axis=1), (dt * yy).sum(axis=1)
            slope = (n * sty - st * sy) / safe
            out[sl] = np.where(good, (sy - slope * st) / np.where(n > 0, n, 1.0), np.nan)
        ok[sl] = good
    return north, east, ok, count, spans


def slot_distance(tr: VehicleTrack, lt: VehicleTrack, eng: Any,
                  eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The follower's distance to its slot at each of its fixes, and its (x, y) in the
    engagement frame: the leader interpolated at the fix; near the slot (within 10 eps_p +
    1 m, as the core) both from line fits over their last 3 s / LEADER_FIT_S, as the
    engagement core measures it (Engagement: follower_fit, the leader's LineFit)."""
    ln, le = lt.at(tr.t)
    x, y = eng.frame.to_frame(tr.north, tr.east)
    lx, _ = eng.frame.to_frame(ln, le)
    f_c, y_f = eng.plan.scenario.forward_clearance, eng.plan.y_final
    closing = np.hypot(lx - f_c - x, y_f - y)
    near = np.nonzero(np.isfinite(closing) & (closing < 10.0 * eps + 1.0))[0]
    fn, fe, f_ok, f_n, f_span = _fits_at(tr, tr.t[near], FOLLOWER_FIT_S)
    ln_, le_, l_ok, _, _ = _fits_at(lt, tr.t[near], LEADER_FIT_S)
    good = f_ok & l_ok
    xs, ys = eng.frame.to_frame(fn[good], fe[good])
    lxs, _ = eng.frame.to_frame(ln_[good], le_[good])
    # The gap to the track line divided by the line's reading of the path's decay, as the core
    # does (estimator.line_fit_reading at the leader's speed over the path's k).
    v_l = eng.plan.scenario.leader_speed
    reading = np.array([line_fit_reading(int(n), float(sp), v_l / eng.path.k)
                        for n, sp in zip(f_n[good], f_span[good], strict=True)])
    closing[near[good]] = np.hypot(lxs - f_c - xs, (y_f - ys) / reading)
    return closing, np.asarray(x), np.asarray(y)


@dataclass(frozen=True)
class FollowerReplay:
    """One follower: its track against the re-run's plan, and its setpoints."""

    sysid: int
    fields: dict[str, Any]  # the JSON object's keys for this follower
    rows: dict[str, np.ndarray]  # figure series on its fix times


def _follower_analysis(sysid: int, rerun: FleetRerun | None, tracks: dict[int, VehicleTrack],
                       leader: int, sc: FleetScan, live: dict[int, dict]) -> FollowerReplay:
    from companion.offline.replay import _compare_plane, _compare_velocity

    tr = tracks.get(sysid)
    rec_v = sc.rec_vel.get(sysid, np.zeros((0, 5)))
    rec_p = sc.rec_plane.get(sysid, ())
    if rerun is not None:
        output = rerun.output[sysid]
    else:  # what the log shows was sent
        output = "arduplane" if len(rec_p) and not len(rec_v) else (
            "velocity" if len(rec_v) else None)
    fields: dict[str, Any] = {"sysid": sysid, "output": output,
                              "samples": 0 if tr is None else len(tr.t)}  # fmt: skip
    rows: dict[str, np.ndarray] = {}
    fields["setpoints_recorded"] = len(rec_p) if output == "arduplane" else len(rec_v)
    fields["setpoints_computed"] = 0
    if rerun is None:
        return FollowerReplay(sysid, fields, rows)
    core = rerun.fleet.followers[sysid].core
    s = core.summary()
    for k in ("state", "k", "engagement_time", "engagement_time_actual",
              "engagement_time_error_s", "engagement_time_error_pct", "terminal_distance",
              "end_reason", "refusal"):  # fmt: skip
        fields[k] = s.get(k)
    fields["reached"] = bool(s["reached"])
    fields["transitions"] = rerun.transitions.get(sysid, [])
    eng = core.engaged
    fields["engagement_start_time"] = eng.t0 if eng is not None else None
    fields["arrival_time"] = eng.arrival if eng is not None else None
    comp = rerun.setpoint_array(sysid)
    if output == "arduplane":
        cmp = _compare_plane(rec_p, rerun.plane_cmds[sysid])
        fields["setpoints_computed"] = len(rerun.plane_cmds[sysid])
    else:
        # _compare_velocity matches on time_boot_ms: column 0 is then the follower's own time
        cmp = _compare_velocity(rec_v, comp[:, [11, 1, 2, 3]]) if len(rec_v) else {}
        fields["setpoints_computed"] = len(comp)
    fields["ticks_computed"] = len(comp)
    fields.update(cmp)
    lv = live.get(sysid)
    if lv is not None:
        fields["live_engagement_time_actual"] = lv.get("engagement_time_actual")
        fields["live_reached"] = lv.get("reached")
        fields["live_setpoints_sent"] = lv.get("setpoints_sent")
        a, b = fields["engagement_time_actual"], lv.get("engagement_time_actual")
        fields["arrival_difference_s"] = (a - b) if a is not None and b is not None else None
    lt = tracks.get(leader)
    if eng is None or tr is None or lt is None:
        fields["engagement_time_actual_tracks"] = None
        return FollowerReplay(sysid, fields, rows)
    sc_ = eng.plan.scenario
    closing, x, y = slot_distance(tr, lt, eng, sc_.guidance.position_tolerance)
    p = eng.path
    path_y = lateral(x, p.k, p.y_final, p.x0, p.y0)
    arrival = held_arrival(tr.t, closing, tr.north, tr.east, lt, eng.t0, sc_.guidance)
    fields["arrival_time_tracks"] = arrival
    fields["engagement_time_actual_tracks"] = arrival - eng.t0 if arrival is not None else None
    during = (tr.t >= eng.t0) & (tr.t <= (eng.arrival if eng.arrival is not None else tr.t[-1]))
    dev = np.abs(y - path_y)[during]
    dev = dev[np.isfinite(dev)]
    fields["max_path_deviation"] = float(dev.max()) if len(dev) else None
    fields["position_tolerance"] = sc_.guidance.position_tolerance
    rows = {"t": tr.t - eng.t0, "closing_distance": closing, "x": x, "y": y}
    return FollowerReplay(sysid, fields, rows)


# ---------------------------------------------------------------- the formation


def separations(tracks: dict[int, VehicleTrack], leader: int, master: int,
                t_from: float) -> tuple[np.ndarray, dict[tuple[str, str], np.ndarray]]:  # fmt: skip
    """Every pair's distance at the master's fixes from t_from on (NaN where a vehicle's
    track does not cover the instant), named as the live monitor names them."""
    t = tracks[master].t
    t = t[t >= t_from]
    names = {s: (LEADER if s == leader else f"follower {s}") for s in tracks}
    order = [leader] + sorted(s for s in tracks if s != leader) if leader in tracks else sorted(
        tracks)
    pos = {s: tracks[s].at(t) for s in order}
    pairs: dict[tuple[str, str], np.ndarray] = {}
    for i, a in enumerate(order):
        for b in order[i + 1:]:
            pairs[(names[a], names[b])] = np.hypot(pos[a][0] - pos[b][0], pos[a][1] - pos[b][1])
    return t, pairs


def _formation_fields(lay: Layout, rerun: FleetRerun | None, per: list[FollowerReplay],
                      tracks: dict[int, VehicleTrack], leader: int, master: int,
                      ev: FormationEvents | None) -> tuple[dict[str, Any], Any]:  # fmt: skip
    fleet = rerun.fleet if rerun is not None else None
    release = fleet.release_time if fleet is not None else None
    form: dict[str, Any] = {
        "followers": len(lay.followers),
        "leader_sysid": leader,
        "follower_sysids": list(lay.followers),
        "state": fleet.state.value if fleet is not None else None,
        "engagement_time": fleet.engagement_time if fleet is not None else None,
        "release_time": release,
        "release_time_recorded": ev.release_time if ev is not None else None,
        "arrival_due": fleet.arrival_due if fleet is not None else None,
        "refusal": fleet.refusal if fleet is not None else None,
        "aborted": fleet.aborted if fleet is not None else None,
        "end_reason": fleet.end_reason if fleet is not None else None,
    }
    for key, src in (("", "arrival_time"), ("_tracks", "arrival_time_tracks")):
        arr = [f.fields.get(src) for f in per if f.fields.get(src) is not None]
        form["reached" + key] = len(arr)
        form["arrival_spread_s" + key] = (max(arr) - min(arr)) if arr else None
    plan = fleet.plan if fleet is not None else None
    planned = plan.planned_separation if plan is not None else None
    measured = None
    sep = None
    if master in tracks and len(tracks) >= 2:
        t_from = release if release is not None else -math.inf
        t, pairs = separations(tracks, leader, master, t_from)
        sep = (t, pairs)
        best = (math.inf, None, None)
        for pair, d in pairs.items():
            if np.isfinite(d).any():
                k = int(np.nanargmin(d))
                if d[k] < best[0]:
                    best = (float(d[k]), list(pair), float(t[k]))
        if best[1] is not None:
            measured = {"distance": best[0], "pair": best[1], "time": best[2],
                        "from": float(t[0]) if len(t) else None,
                        "to": float(t[-1]) if len(t) else None}  # fmt: skip
    limit = lay.min_separation
    form["min_separation"] = {
        "limit": limit,
        "abort": lay.abort,
        "planned": ({"distance": planned.closest.distance,
                     "pair": [planned.closest.a, planned.closest.b],
                     "time": planned.closest.time}
                    if planned is not None and planned.closest is not None else None),
        "measured": measured,
        "measured_below_limit": (measured["distance"] < limit)
        if measured and limit is not None else None,
    }  # fmt: skip
    live = (ev.live or {}).get("formation") if ev is not None else None
    if isinstance(live, dict):
        form["live_arrival_spread_s"] = live.get("arrival_spread_s")
        lm = (live.get("min_separation") or {}).get("measured")
        form["live_min_separation"] = lm
    # over the followers sent or computed any (one refused at its hand-over has none)
    within = [f.fields.get("setpoints_within_float32", False) for f in per
              if f.fields.get("setpoints_recorded") or f.fields.get("setpoints_computed")]
    form["setpoints_within_float32"] = bool(within) and all(w is True for w in within)
    return form, sep


# ---------------------------------------------------------------------- the driver


def replay_formation(args: Any, path: Path, cfg: Config | None, cfg_source: str | None,
                     events_path: Path, events: list[dict[str, Any]], progress: Any,
                     layout: Layout | None = None) -> tuple[dict[str, Any], Any]:  # fmt: skip
    """Stages 1-5 for a formation: the JSON object and what the figures need. Without a
    config (`layout` detected from the log) only the tracks: no re-run, no arrivals."""
    from companion.offline.replay import EXIT_UNMET, ReplayError, _absent, log_result, settings_for

    lay = layout_of(cfg) if cfg is not None else layout
    ev = formation_events(events) if events and cfg is not None else None
    rerun = FleetRerun(cfg, settings_for(cfg), ev) if cfg is not None else None
    sc = scan(path, rerun, progress)
    if sc.first_ts is None:
        from companion.offline.replay import EXIT_USAGE

        raise ReplayError(EXIT_USAGE, f"TLOG {path}: no MAVLink record in the file")
    leader = lay.leader
    sysids = list(lay.followers)
    for s, what in [(leader, "leader")] + [(s, f"follower {s}") for s in sysids]:
        if s not in sc.tracks:
            raise ReplayError(EXIT_UNMET, _absent(s, what, sc))
    master = sysids[0]
    frame = rerun.pipeline.frame if rerun is not None else None
    if frame is None:
        first = sc.first_fix[master]
        frame = LocalFrame(first.lat, first.lon, first.alt_msl)
    tracks = vehicle_tracks(sc, [leader] + sysids, master, frame)
    live = {}
    if ev is not None and ev.live:
        live = {f.get("sysid"): f for f in ev.live.get("followers", []) if isinstance(f, dict)}
    per = [_follower_analysis(s, rerun, tracks, leader, sc, live) for s in sysids]
    form, sep = _formation_fields(lay, rerun, per, tracks, leader, master, ev)
    first = per[0].fields
    starts = [rerun.engage_ts[s] for s in sysids if s in rerun.engage_ts] if rerun else []
    res = log_result(
        sc, leader, master,
        setpoints_recorded=sum(f.fields["setpoints_recorded"] for f in per),
        setpoints_computed=sum(f.fields["setpoints_computed"] for f in per),
        engagement_start_s=(min(starts) - sc.first_ts) / 1e6 if starts else None,
        engagement_time_actual=first.get("engagement_time_actual"),
        reached=all(f.fields.get("reached") for f in per),
    )  # fmt: skip
    res |= {
        "output": lay.output,
        "time_alignment": {str(s): t.alignment for s, t in tracks.items()},
        "state": form["state"],
        "engagement_time": form["engagement_time"],
        "setpoints_within_float32": form["setpoints_within_float32"],
        "leader_sysid": leader,
        "follower_sysid": master,
        "sysid_source": lay.source,
        "config_source": cfg_source,
        "events_file": str(events_path) if events else None,
        "engagement_source": "events" if ev is not None else ("re-run" if rerun else None),
        "followers": [f.fields for f in per],
        "formation": form,
    }
    warnings: list[str] = []
    if rerun is None:
        warnings.append("no config recorded or given: the formation's tracks only, no re-run "
                        "(pass --config)")
    elif ev is None:
        warnings.append("no events file: the plan is applied when made and the release at the "
                        "clock's estimate, so setpoints may differ from the live ones")
    elif ev.release_time is not None and form["release_time"] is not None and (
            form["release_time"] != ev.release_time):
        warnings.append(f"re-run released at t = {form['release_time']:.6f} s, the live run at "
                        f"{ev.release_time:.6f} s")
    ms = form["min_separation"]
    if ms["measured_below_limit"]:
        m = ms["measured"]
        below, limit = (("separation_abort", ms["abort"]) if m["distance"] < ms["abort"]
                        else ("min_separation", ms["limit"]))  # fmt: skip
        warnings.append(f"{m['pair'][0]} and {m['pair'][1]} came within {m['distance']:.2f} m "
                        f"at t = {m['time']:.2f} s, below {below} {limit:g} m")
    for f in per:
        if f.fields.get("setpoints_within_float32") is False:
            warnings.append(f"follower {f.sysid}: re-run setpoints differ from the recorded "
                            f"ones by up to {f.fields.get('max_setpoint_difference')}")
    res["warnings"] = warnings
    return res, (tracks, per, sep, leader)


# ------------------------------------------------------------------------- outputs


def report_text(path: Path, r: dict[str, Any]) -> str:
    def f(v, fmt=".3f", unit=""):
        return "-" if v is None else f"{v:{fmt}}{unit}"

    form = r["formation"]
    kinds = ", ".join(f"{k} {v}" for k, v in r["bad_frame_kinds"].items()) or "none"
    lines = [
        f"{path}: {r['messages']:,} messages over {r['duration_s']:.1f} s; bad frames "
        f"{r['bad_frames']} ({kinds})",
        f"formation: leader sysid {r['leader_sysid']} ({r['leader_samples']} positions), "
        f"followers {', '.join(map(str, form['follower_sysids']))}; config: "
        f"{r['config_source'] or 'none'}; release at t = {f(form['release_time'])} s "
        f"(recorded {f(form['release_time_recorded'])} s), t_f {f(form['engagement_time'])} s",
    ]
    for fo in r["followers"]:
        match = ""
        if "setpoints_matched" in fo:
            match = (f", matched {fo['setpoints_matched']}, largest difference "
                     f"{f(fo.get('max_setpoint_difference'), '.3g')} ("
                     f"{'within' if fo.get('setpoints_within_float32') else 'NOT within'} "
                     "float32 rounding)")  # fmt: skip
        lines.append(
            f"follower {fo['sysid']} [{fo['output']}]: {fo.get('state') or '-'}; planned "
            f"{f(fo.get('engagement_time'))} s, k {f(fo.get('k'))} m; re-run arrival "
            f"{f(fo.get('engagement_time_actual'))} s"
            + (f" (live {f(fo['live_engagement_time_actual'])} s)"
               if "live_engagement_time_actual" in fo else "")  # fmt: skip
            + f"; from the tracks {f(fo.get('engagement_time_actual_tracks'))} s; setpoints "
            f"recorded {fo['setpoints_recorded']}, computed {fo['setpoints_computed']}{match}"
        )
    ms = form["min_separation"]
    m = ms["measured"]
    sep = "-" if m is None else (f"{m['distance']:.2f} m ({m['pair'][0]}, {m['pair'][1]}) at "
                                 f"t = {m['time']:.2f} s")  # fmt: skip
    lines.append(
        f"formation: {form['reached']} of {form['followers']} in their slots, arrival spread "
        f"{f(form['arrival_spread_s'])} s (tracks {f(form['arrival_spread_s_tracks'])} s); "
        f"minimum separation measured {sep}"
        + (f", limit {ms['limit']:g} m" if ms["limit"] is not None else "")
    )
    for w in r["warnings"]:
        lines.append(f"warning: {w}")
    for p in r.get("files", []):
        lines.append(f"wrote {p}")
    return "\n".join(lines)


def write_outputs(out: Path, r: dict[str, Any], extra: Any) -> list[Path]:
    """replay_formation.csv (every vehicle and pair on the master's fix times) and figures:
    every track, every pair's separation with min_separation, each follower's closing
    distance."""
    tracks, per, sep, leader = extra
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    master = r["follower_sysid"]
    if master not in tracks:
        return files
    t = tracks[master].t
    cols: dict[str, np.ndarray] = {"t_s": t}
    for s, tr in tracks.items():
        name = "leader" if s == leader else f"f{s}"
        n, e = tr.at(t)
        cols[f"{name}_north"], cols[f"{name}_east"] = n, e
    if sep is not None:
        st, pairs = sep
        for (a, b), d in pairs.items():
            col = np.full(len(t), np.nan)
            col[len(t) - len(st):] = d
            cols[f"sep_{a.replace('follower ', 'f')}_{b.replace('follower ', 'f')}"] = col
    csv_path = out / "replay_formation.csv"
    with open(csv_path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(list(cols))
        arr = [np.asarray(c, dtype=np.float64) for c in cols.values()]
        for i in range(len(t)):
            w.writerow(["" if not math.isfinite(c[i]) else f"{c[i]:.9g}" for c in arr])
    files.append(csv_path)
    files += _figures(out, r, tracks, per, sep, leader)
    return files


def _figures(out: Path, r: dict[str, Any], tracks: dict[int, VehicleTrack],
             per: list[FollowerReplay], sep: Any, leader: int) -> list[Path]:  # fmt: skip
    from companion.figures.formation import COLOURS, PAIR_COLOURS
    from companion.figures.report import figure, finish, save

    files: list[Path] = []
    form = r["formation"]
    release = form.get("release_time") or 0.0
    fig, ax = figure()
    if leader in tracks:
        lt = tracks[leader]
        ax.plot(lt.east, lt.north, color="tab:blue", label="leader")
    for i, fo in enumerate(per):
        tr = tracks.get(fo.sysid)
        if tr is None:
            continue
        ax.plot(tr.east, tr.north, color=COLOURS[i % len(COLOURS)], label=f"follower {fo.sysid}")
        arr = fo.fields.get("arrival_time")
        if arr is not None:
            n, e = tr.at(np.array([arr]))
            ax.plot(e, n, "o", color=COLOURS[i % len(COLOURS)], ms=5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("replay: every track (local NED; dots: re-run arrival)")
    ax.legend(fontsize=8)
    files.append(save(fig, out / "replay_formation_tracks.png"))
    if sep is not None:
        t, pairs = sep
        fig, ax = figure()
        for i, ((a, b), d) in enumerate(pairs.items()):
            ls = "--" if LEADER in (a, b) else "-"
            ax.plot(t - release, d, ls=ls, lw=1, color=PAIR_COLOURS[i % len(PAIR_COLOURS)],
                    label=f"{a} / {b}")  # fmt: skip
        ms = form["min_separation"]
        if ms["limit"] is not None:  # known from the config only
            ax.axhline(ms["limit"], color="k", ls="--", lw=1, label="min_separation")
            ax.axhline(ms["abort"], color="k", ls=":", lw=1, label="separation_abort")
        m = ms["measured"]
        if m is not None:
            ax.plot([m["time"] - release], [m["distance"]], "kx")
        ax.set_yscale("log")
        files.append(finish(fig, ax, out / "replay_formation_separation.png",
                            xlabel="time since the release (s)", ylabel="distance (m)",
                            title="replay: separation of every pair (from the tlog)"))
    if any(fo.rows for fo in per):
        fig, ax = figure()
        for i, fo in enumerate(per):
            if not fo.rows:
                continue
            sel = fo.rows["t"] >= 0
            ax.semilogy(fo.rows["t"][sel], np.maximum(fo.rows["closing_distance"][sel], 1e-4),
                        color=COLOURS[i % len(COLOURS)], label=f"follower {fo.sysid}")
        if form.get("engagement_time"):
            ax.axvline(form["engagement_time"], color="k", ls=":", lw=1, label="planned t_f")
        eps = next((fo.fields["position_tolerance"] for fo in per
                    if fo.fields.get("position_tolerance")), None)  # fmt: skip
        if eps:
            ax.axhline(eps, color="0.4", ls="--", lw=1, label="eps_p")
        files.append(finish(fig, ax, out / "replay_formation_closing.png",
                            xlabel="time since the follower's engagement (s)",
                            ylabel="closing distance (m)",
                            title="replay: each follower's distance to its slot"))
    return files


__all__ = ["FleetRerun", "FormationEvents", "Layout", "detect_layout", "held_arrival",
           "replay_formation", "report_text", "write_outputs"]
