"""`companion replay TLOG`: post-flight analysis and open-loop re-run of the guidance.

One streaming pass over the tlog (`replay_scan.scan`, the pass the formation replay makes too,
over companion.link.tlog.TlogReader: memory-mapped, every frame's CRC checked, only the needed
message ids decoded, damaged records counted and skipped):

* every GLOBAL_POSITION_INT of every system goes into a compact int64 array (80 bytes a
  sample; the tracks of the analysis), a block of the file at a time with numpy;
* the frames the companion SENT (srcComponent 191) are the "setpoints recorded"; they are
  never fed back as inputs (the live service never decodes its own frames);
* the open-loop re-run feeds the recorded inputs, ``TelemetryDecoder().decode(msg, ts/1e6)``
  then ``Pipeline.feed`` in file order -- the very calls the live service made, with the
  very receive times (the recorder stores them) -- to a fresh engagement core, and turns its
  Setpoints into what the output profile sends (velocity: SET_POSITION_TARGET_LOCAL_NED;
  arduplane: outputs.PlaneCommands). Before the engagement the core's state depends on a
  bounded recent history only (2 s leader line fit, 64-sample clock filters, the latest mode,
  wind and SYSTEM_TIME), so the re-run starts a warm-up of >= 200 fixes of each vehicle before
  the engagement (from a ring buffer) instead of at the first record, and stops once the core
  has ENDED; that is what keeps a long log fast. The local frame is anchored, as live, at the
  follower's first accepted fix in the whole log.

The engagement is found from this project's events file (``<stem>.events.jsonl``: the
recorded config, the ``engaging`` transition), else from the first recorded setpoint, else
from ``--start S`` (seconds after the first record: a synthetic FollowerMode GUIDED is fed at
that instant, the follower's own HEARTBEAT modes are not fed). Without any of them, and for a
log without a config, only the tracks are analysed.

Not recorded, so not re-run: the service's watchdog Ticks (they matter for timeouts and the
failsafe only, not for the setpoints of a normal flight); a Stop (signal, duration) is re-fed
from the events file at its recorded time.

Exit status: 0 ok; 2 bad usage, invalid config, not a tlog, --start without a config; 3 the
request cannot be met: leader/follower ambiguous or a requested sysid absent from the log,
the engagement time not inside the log; 1 anything else.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import stat
import sys
import time
import tomllib
from array import array
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import Config, ConfigError, from_dict, load
from companion.core.engagement import (
    ACTIVE,
    Engagement,
    FollowerMode,
    Setpoint,
    State,
    Stop,
    Transition,
    settings_from_config,
)
from companion.core.outputs import PlaneCommands
from companion.core.pipeline import Pipeline
from companion.geo import LocalFrame
from companion.guidance.path import lateral
from companion.link._mav import mavutil
from companion.link.recorder import events_path_for
from companion.link.telemetry import TelemetryDecoder, VehicleStatus, mode_name
from companion.link.tlog import NotATlogError, message_ids
from companion.offline.replay_scan import (  # noqa: F401 - _FastDecoder, _light_class: the tests' names
    COMPANION_COMPID,
    DECODED,
    NF,
    PLANE_KIND,
    TRACK_FIELDS,
    LogScan,
    Seen,
    _FastDecoder,
    _Gpi,
    _light_class,
    open_reader,
    scan,
)

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_UNMET = 0, 1, 2, 3

WARMUP_FIXES = 200  # per vehicle, > the 64-sample clock filters + the 2 s leader line fit
RING_SIZE = 8192  # relevant messages kept for the warm-up
ENGAGE_MARGIN_US = 1_000_000  # start feeding this long (wall) before the recorded engagement
RING_WINDOW_US = 300_000_000  # with the engagement known beforehand, fixes older are not kept
GCS_SYSID = 255

class ReplayError(Exception):
    """A message for stderr and an exit status."""

    def __init__(self, code: int, text: str) -> None:
        super().__init__(text)
        self.code = code


# ------------------------------------------------------------------------------ CLI


def _arg(convert: Any, ok: Any, not_a: str, must: str) -> Any:
    """An argparse type: `convert` the text, then check `ok(value)`; one line for each error."""

    def parse(text: str) -> Any:
        try:
            v = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {not_a}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"{text!r}: {must}")
        return v

    return parse


_positive = _arg(float, lambda v: math.isfinite(v) and v > 0, "a number", "must be > 0")
_nonneg = _arg(float, lambda v: math.isfinite(v) and v >= 0, "a number of seconds",
               "must be >= 0 s")  # fmt: skip
_sysid = _arg(int, lambda v: 1 <= v <= 255, "an integer", "a MAVLink system id is 1..255")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("tlog", metavar="TLOG", help="tlog (MAVProxy/QGC/Mission Planner/companion)")
    p.add_argument("--config", metavar="CONFIG",
                   help="companion config for the re-run (default: the one recorded in the "
                        "events file beside the tlog)")  # fmt: skip
    p.add_argument("--leader-sysid", type=_sysid, metavar="N")
    p.add_argument("--follower-sysid", type=_sysid, metavar="M")
    p.add_argument("--start", type=_nonneg, metavar="S",
                   help="engagement start, seconds after the log's first record (for logs "
                        "that do not record it)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--out", metavar="DIR", help="write replay.csv and PNG figures here")
    p.add_argument("--live", metavar="URL",
                   help="stream the recorded frames with their timing to a pymavlink "
                        "connection string (e.g. udpout:127.0.0.1:14550) instead")  # fmt: skip
    p.add_argument("--rate", type=_positive, metavar="X",
                   help="--live time scale (2 = twice as fast; default 1); only with --live")


# pymavlink connection strings --live can stream to (mavutil.mavlink_connection's prefixes
# for network links); anything else would be taken for a log file or a serial port.
LIVE_SCHEMES = ("udpout", "udpin", "udp", "udpbcast", "tcp", "tcpin")


def _check_live_url(url: str) -> None:
    """SCHEME:HOST:PORT with a known scheme and a port 0..65535, or an existing serial device
    (a character device): pymavlink's own errors for anything else are raw Python messages."""
    allowed = (f"allowed {', '.join(s + ':HOST:PORT' for s in LIVE_SCHEMES)} "
               "or a serial device")  # fmt: skip
    parts = url.split(":")
    if parts[0] in LIVE_SCHEMES:
        if len(parts) != 3 or not parts[1]:
            raise ReplayError(EXIT_USAGE, f"--live {url}: {allowed}")
        if not parts[2].isdigit() or not 0 <= int(parts[2]) <= 65535:
            raise ReplayError(EXIT_USAGE, f"--live {url}: the port must be 0..65535; {allowed}")
        return
    dev = url.split(",")[0]  # pymavlink's DEVICE,BAUD
    try:
        is_char = stat.S_ISCHR(Path(dev).stat().st_mode)
    except OSError:
        is_char = False
    if not is_char:
        raise ReplayError(EXIT_USAGE, f"--live {url}: {allowed}")


def _refuse_options(given: list[tuple[str, Any]], why: str) -> None:
    """ReplayError(2) naming the first of the (option, value) pairs that was given."""
    for option, value in given:
        if value is not None:
            raise ReplayError(EXIT_USAGE, f"{option} {value}: {why}")


def _check_usage(args: argparse.Namespace) -> None:
    """Options that would otherwise be silently ignored."""
    if args.live:
        _check_live_url(args.live)
        _refuse_options([("--out", args.out), ("--config", args.config),
                         ("--start", args.start), ("--leader-sysid", args.leader_sysid),
                         ("--follower-sysid", args.follower_sysid)],
                        "not used with --live (which only streams the frames); allowed with "
                        "--live: --rate, --json")  # fmt: skip
    elif args.rate is not None:
        raise ReplayError(
            EXIT_USAGE, f"--rate {args.rate:g}: the time scale of --live; pass --live URL or "
            "drop --rate"
        )


def run(args: argparse.Namespace) -> int:
    try:
        _check_usage(args)
        if args.live:
            return _run_live(args)
        return _run_replay(args)
    except ReplayError as exc:
        text = f"companion replay: {exc}"
        print(text, file=sys.stderr)
        if args.json:  # the one JSON object --json promises, on every exit
            print(json.dumps({"error": text, "exit_code": exc.code}))
        return exc.code


# ----------------------------------------------------------------------- the reader


def _open_reader(path: Path, msg_ids: Any = None, fast: bool = True) -> Any:
    """A TlogReader (the fast decoder; every id without `msg_ids`), or ReplayError(2)."""
    try:
        reader = open_reader(path, msg_ids, fast)
    except NotATlogError as exc:
        raise ReplayError(EXIT_USAGE, str(exc)) from None
    except OSError as exc:
        raise ReplayError(EXIT_USAGE, f"TLOG {path}: {exc.strerror or exc}") from None
    return reader


# --------------------------------------------------------------------------- events


def _read_events(tlog: Path) -> tuple[Path, list[dict[str, Any]]]:
    p = events_path_for(tlog)
    events: list[dict[str, Any]] = []
    if not p.exists():
        return p, events
    with open(p, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn last line of a crashed run
            if isinstance(rec, dict) and "kind" in rec:
                events.append(rec)
    return p, events


def _resolve_config(args, events: list[dict[str, Any]]) -> tuple[Config | None, str | None]:
    """(Config or None, where it came from)."""
    if args.config:
        return load(args.config), "argument"
    for ev in events:
        if ev.get("kind") == "start" and isinstance(ev.get("config_text"), str):
            src = f"recorded config ({ev.get('config') or 'events'})"
            try:
                raw = tomllib.loads(ev["config_text"])
            except tomllib.TOMLDecodeError as exc:
                raise ConfigError("recorded config", src, f"valid TOML ({exc})") from None
            return from_dict(raw, source=src), "recorded"
    return None, None


def settings_for(cfg: Config) -> Any:
    """EngagementSettings from a Config, exactly as the live service builds them."""
    return settings_from_config(cfg)


# --------------------------------------------------------------------- stage values


@dataclass(frozen=True)
class ScanPlan:
    """What the scan needs to know before reading the file (from arguments and events)."""

    cfg: Config | None
    leader: int | None
    follower: int | None
    trigger_us: int | None = None  # start the re-run at this record time (absolute us)
    start_offset_us: int | None = None  # --start: microseconds after the first record
    trigger_on_setpoint: bool = False  # start the re-run at the first recorded setpoint
    stops: tuple[tuple[int, float, str], ...] = ()  # (record us, core time, reason)
    companion_sysid: int | None = None
    engagement_source: str | None = None


@dataclass(frozen=True)
class Rerun:
    """What the open-loop re-run produced (the engagement core's own values, kept as is)."""

    leader: int
    follower: int
    output: str
    state: State
    summary: dict[str, Any]  # Engagement.summary(), the live service's summary keys
    engaged: Any  # the core's engaged plan (plan, path, frame, t0, arrival) or None
    frame: LocalFrame | None
    transitions: tuple[dict[str, Any], ...]
    engage_ts: int | None
    setpoints: np.ndarray  # (n, 11): SETPOINT_COLUMNS
    plane_cmds: tuple[tuple[str, float, float], ...]  # (kind, value sent, time)


# what each re-run setpoint row holds, in order
SETPOINT_COLUMNS = ("time", "v_north", "v_east", "v_down", "course_deg", "ground_speed",
                    "airspeed", "altitude", "along_track_error", "cross_track_error",
                    "closing_distance")  # fmt: skip


@dataclass(frozen=True)
class Scan:
    """Everything the one pass over the file collected."""

    tracks: dict[int, np.ndarray]  # sysid -> (n, NF) int64 of TRACK_FIELDS, file order
    first_fix: dict[int, Any]  # sysid -> first accepted PositionSample
    unix_offset: dict[int, float]  # sysid -> UNIX - boot time (SYSTEM_TIME)
    guided: frozenset[int]
    heartbeat_sysids: frozenset[int]
    autopilot_sysids: frozenset[int]
    companion: frozenset[tuple[int, int]]
    sp_targets: dict[int, int]  # setpoints of the re-run's companion, by target system
    # setpoints of a companion component under another sysid than the one re-run (for the
    # sysid warning: swapped --leader-sysid/--follower-sysid filter the log's own)
    other_sp_targets: dict[int, int]
    first_ts: int | None
    last_ts: int | None
    decoded: int
    rec_vel: np.ndarray  # (n, 5): ts, time_boot_ms, vx, vy, vz of the recorded setpoints
    rec_plane: tuple[tuple[str, float, int], ...]  # (kind, value, ts)
    rerun: Rerun | None
    sysid_source: str | None
    detected_at_start: tuple[int, int] | None
    stats: Any  # TlogStats
    start_ts: int | None


@dataclass(frozen=True)
class Tracks:
    """The leader's and follower's positions on the follower's timeline, local NED."""

    follower: np.ndarray  # (n, NF) int64, filtered and in time order
    frame: LocalFrame
    time_alignment: str | None
    rows: dict[str, np.ndarray]  # the CSV columns so far, one row per follower fix


@dataclass(frozen=True)
class EngagementAnalysis:
    """The engagement as the tracks show it, in its own frame (paper Figure 2)."""

    start_time: float
    arrival_from_tracks: float | None
    max_path_deviation: float | None
    position_tolerance: float
    rows: dict[str, np.ndarray]  # t_engagement_s, x, y, leader_x/y, slot, path, distance


@dataclass(frozen=True)
class Comparison:
    """Recorded vs re-run setpoints."""

    recorded: int
    computed: int = 0
    ticks: int | None = None
    fields: tuple[tuple[str, Any], ...] = ()  # matched/unmatched counts, differences
    rows: tuple[tuple[str, np.ndarray], ...] = ()  # computed_* and recorded_* columns


# ------------------------------------------------------------------------- re-run


class _Rerun:
    """The live service's receive path (decoder -> pipeline -> core -> output profile)."""

    def __init__(self, cfg: Config, leader: int, follower: int, synthetic_mode: bool) -> None:
        self.core = Engagement(cfg.scenario, settings_for(cfg))
        self.pipeline = Pipeline(self.core, leader, follower)
        self.decoder = TelemetryDecoder()
        self.leader, self.follower = leader, follower
        self.synthetic_mode = synthetic_mode
        self.output = cfg.mavlink.output
        self.plane = PlaneCommands()
        self.setpoints = array("d")  # SETPOINT_COLUMNS, flat
        self.plane_cmds: list[tuple[str, float, float]] = []
        self.transitions: list[dict[str, Any]] = []
        self.engage_ts: int | None = None
        self.fed = 0
        self.done = False
        self.now_ts = 0

    def feed(self, ts: int, msg: Any) -> None:
        v = self.decoder.decode(msg, ts / 1e6)
        if v is None:
            return
        if self.synthetic_mode and isinstance(v, VehicleStatus) and v.sysid == self.follower:
            return  # --start: the engagement is ours, not the recorded mode's
        self.fed += 1
        self.now_ts = ts
        self.handle(self.pipeline.feed(v))

    def handle(self, outputs: list[Any]) -> None:
        st = self.core.state
        for out in outputs:
            if isinstance(out, Transition):
                self.transitions.append(
                    {"old": out.old.value, "new": out.new.value, "time": out.time,
                     "reason": out.reason}  # fmt: skip
                )
                if out.new is State.ENGAGING and self.engage_ts is None:
                    self.engage_ts = self.now_ts
                if out.new in (State.ENDED, State.FAILSAFE):
                    self.done = True
            elif isinstance(out, Setpoint) and st in ACTIVE:
                self._sent(out)

    def _sent(self, sp: Setpoint) -> None:
        self.setpoints.extend((sp.time, sp.v_north, sp.v_east, sp.v_down, sp.course_deg,
                               sp.ground_speed, sp.airspeed, sp.altitude, sp.along_track_error,
                               sp.cross_track_error, sp.closing_distance))  # fmt: skip
        if self.output != "velocity":
            frame = self.pipeline.frame
            for pc in self.plane.update(sp):
                value = pc.value
                if pc.kind == "altitude" and frame is not None:
                    value = frame.alt0 + value
                self.plane_cmds.append((pc.kind, value, pc.time))

    def mode(self, ts: int, mode: str) -> None:
        self.now_ts = ts
        now = self.pipeline.clock.now(ts / 1e6)
        self.handle(self.core.handle(FollowerMode(now, mode, True)))

    def stop(self, time: float, reason: str) -> None:
        if self.core.state not in (State.ENDED, State.FAILSAFE):
            self.handle(self.core.handle(Stop(time, reason)))

    def warm_up(self, ring: Any, hist: dict, first_fix: Any, stops: list) -> None:
        """Feed the tail of the ring holding >= WARMUP_FIXES fixes of each vehicle, after the
        latest mode, wind and SYSTEM_TIME older than that tail, in file order."""
        p = self.pipeline
        p.frame = LocalFrame(first_fix.lat, first_fix.lon, first_fix.alt_msl)
        p.first_time = first_fix.time_boot_s
        items = list(ring)
        lead = fol = 0
        start = 0
        for i in range(len(items) - 1, -1, -1):
            m = items[i][2]
            if m.__class__ is _Gpi:
                s = m._src
                if s == self.leader:
                    lead += 1
                elif s == self.follower:
                    fol += 1
                if lead >= WARMUP_FIXES and fol >= WARMUP_FIXES:
                    start = i
                    break
        start_n = items[start][0] if items else -1
        feed = items[start:]
        for h in hist.values():
            older = [e for e in h if e[0] < start_n]
            if older:
                feed.append(older[-1])
            feed += [e for e in h if e[0] >= start_n]
        feed.sort(key=lambda e: e[0])
        for _, ts, m in feed:
            while stops and ts > stops[0][0]:
                _, t_stop, why = stops.pop(0)
                self.stop(t_stop, why)
            self.feed(ts, m)

    def result(self) -> Rerun:
        return Rerun(
            leader=self.leader, follower=self.follower, output=self.output,
            state=self.core.state, summary=self.core.summary(), engaged=self.core.engaged,
            frame=self.pipeline.frame, transitions=tuple(self.transitions),
            engage_ts=self.engage_ts,
            setpoints=np.frombuffer(self.setpoints, dtype=np.float64).reshape(
                -1, len(SETPOINT_COLUMNS)),
            plane_cmds=tuple(self.plane_cmds),
        )  # fmt: skip


# ---------------------------------------------------------------------------- scan


def _detect(scan: Any, leader: int | None, follower: int | None) -> tuple[int, int]:
    """(leader, follower) from what the log shows (a Scan or the scanner so far), or
    ReplayError(3)."""
    vehicles = sorted(s for s in scan.tracks if s != GCS_SYSID)
    if leader is not None and follower is not None:
        return leader, follower
    cands = set(vehicles)
    if follower is None:
        by_target = [t for t in scan.sp_targets if t in cands and t != leader]
        by_mode = [s for s in scan.guided if s in cands and s != leader]
        others = [s for s in vehicles if s != leader]
        if len(by_target) == 1:
            follower = by_target[0]
        elif leader is not None and len(others) == 1:
            follower = others[0]
        elif len(by_mode) == 1 and len(vehicles) == 2:
            follower = by_mode[0]
    if leader is None and follower is not None:
        others = [s for s in vehicles if s != follower]
        if len(others) == 1:
            leader = others[0]
    if leader is None or follower is None:
        listed = ", ".join(map(str, vehicles)) or "none"
        raise ReplayError(
            EXIT_UNMET,
            f"cannot tell the leader from the follower: systems sending positions: {listed} "
            "(no setpoints to one of them, no single GUIDED one); pass --leader-sysid and "
            "--follower-sysid",
        )
    return leader, follower


_DECODED = DECODED  # the bench's name
_STATEFUL = ("HEARTBEAT", "SYSTEM_TIME", "WIND")  # the core/clock keep only their latest
_SETPOINT_TYPES = ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_INT")


class _Scanner:
    """The one-follower replay's side of the one pass (`replay_scan.scan`), in three phases:
    collect (the companion's own setpoints, modes), before the re-run keep the recent history
    for its warm-up, once it starts feed the re-run until the core has ENDED."""

    def __init__(self, plan: ScanPlan) -> None:
        self.plan = plan
        self.cfg = plan.cfg
        self.leader, self.follower = plan.leader, plan.follower
        self.csys = plan.companion_sysid
        self.trigger_at = None if plan.trigger_us is None else plan.trigger_us - ENGAGE_MARGIN_US
        self.on_setpoint = plan.trigger_on_setpoint
        self.stops = list(plan.stops)
        self.pending_mode_us: int | None = None
        self.ring: deque = deque(maxlen=RING_SIZE)
        self.hist: dict[tuple[int, str], deque] = {}  # HEARTBEAT/SYSTEM_TIME/WIND, apart
        self.ring_from = -1  # GLOBAL_POSITION_INTs older than this are not kept for warm-up
        self.tried: tuple[int, int, int] | None = None  # what the last failed detection saw
        self.rerun: _Rerun | None = None
        self.feeding = False
        self.finished = plan.cfg is None  # nothing to re-run without a config
        self.seen: Seen | None = None
        # what is collected
        self.guided: set[int] = set()
        self.heartbeat_sysids: set[int] = set()
        self.autopilot_sysids: set[int] = set()
        self.companion: set[tuple[int, int]] = set()
        self.sp_targets: dict[int, int] = {}
        self.other_sp_targets: dict[int, int] = {}
        self.sysid_source: str | None = None
        self.detected_at_start: tuple[int, int] | None = None
        self.start_ts: int | None = None

    def run(self, path: Path, progress: Any) -> Scan:
        return self._result(scan(_open_reader(path, message_ids(DECODED)), self, progress))

    # --- replay_scan.Consumer -------------------------------------------------------
    @property
    def fixes_from(self) -> float:
        if self.finished:
            return math.inf  # the tracks are all the scan needs to collect
        if self.feeding or self.trigger_at is None:
            return -math.inf  # every fix: fed, or kept (the engagement not known yet)
        return self.ring_from

    @property
    def tracks(self) -> set[int]:
        """The systems that have sent fixes so far (what `_detect` reads)."""
        return self.seen.systems()

    def begin(self, first_ts: int, seen: Seen) -> None:
        self.seen = seen
        if self.plan.start_offset_us is not None:
            self.trigger_at = self.pending_mode_us = first_ts + self.plan.start_offset_us
        if self.trigger_at is not None:
            self.ring_from = self.trigger_at - RING_WINDOW_US

    def record(self, n: int, ts: int, typ: str, src: int, comp: int, msg: Any) -> None:
        if typ == "GLOBAL_POSITION_INT" and comp != COMPANION_COMPID:
            if self.finished:
                return
            if not self.feeding and (self.trigger_at is None or ts < self.trigger_at):
                if ts >= self.ring_from:
                    self.ring.append((n, ts, msg))
                return
        elif typ == "GLOBAL_POSITION_INT":
            pass
        elif comp == COMPANION_COMPID and (self.csys is None or src == self.csys):
            if not self._own_setpoint(ts, typ, msg):
                return
        else:
            self._collect(typ, src, comp, msg)
        if self.finished:
            return
        if not self.feeding and self.trigger_at is not None and ts >= self.trigger_at:
            self._try_start(ts)
        if self.feeding:
            self._feed(ts, msg, src, comp)
        elif typ in _STATEFUL:
            h = self.hist.get((src, typ))
            if h is None:
                h = self.hist[(src, typ)] = deque(maxlen=RING_SIZE // 8)
            h.append((n, ts, msg))
        else:
            self.ring.append((n, ts, msg))

    def end(self) -> None:
        if self.feeding and self.pending_mode_us is not None:
            self.rerun.mode(self.pending_mode_us, "GUIDED")

    # --- phases ------------------------------------------------------------------
    def _own(self, src: int) -> bool:
        """Are component-191 frames of `src` this re-run's companion's?"""
        return self.csys is None or src == self.csys

    def _own_setpoint(self, ts: int, typ: str, msg: Any) -> bool:
        """A frame the companion sent (recorded by the scan if it is a setpoint): True if it
        is the one that starts the re-run (the engagement known from the first recorded
        setpoint)."""
        self.companion.add((msg.get_srcSystem(), COMPANION_COMPID))
        if not (typ == "SET_POSITION_TARGET_LOCAL_NED"
                or (typ == "COMMAND_INT" and msg.command in PLANE_KIND)):  # fmt: skip
            return False
        self.sp_targets[msg.target_system] = self.sp_targets.get(msg.target_system, 0) + 1
        if self.on_setpoint and not self.feeding and not self.finished:
            self.trigger_at = ts  # engage now: the ring holds the message that caused it
            self.on_setpoint = False
            return True
        return False

    def _collect(self, typ: str, src: int, comp: int, msg: Any) -> None:
        if comp == COMPANION_COMPID and typ in _SETPOINT_TYPES:
            t_ = msg.target_system
            self.other_sp_targets[t_] = self.other_sp_targets.get(t_, 0) + 1
        elif typ == "HEARTBEAT":
            self.heartbeat_sysids.add(src)
            if comp == 1 and msg.autopilot != 8:  # MAV_AUTOPILOT_INVALID
                self.autopilot_sysids.add(src)
                if src not in self.guided and _is_guided(msg):
                    self.guided.add(src)

    def _resolve_sysids(self) -> None:
        """The engagement may start before the log has shown enough (at the first record, no
        track at all): try again whenever it shows more; never resolved, the end of the log
        decides (and names the systems)."""
        m_ = self.cfg.mavlink
        if (self.leader is None and self.follower is None and m_.leader_sysid in self.tracks
                and m_.follower_sysid in self.tracks):  # fmt: skip
            self.leader, self.follower = m_.leader_sysid, m_.follower_sysid
            self.sysid_source = "config"
            return
        seen = (len(self.tracks), len(self.sp_targets), len(self.guided))
        if seen == self.tried:
            return
        self.tried = seen
        try:
            found = _detect(self, self.leader, self.follower)
        except ReplayError:
            return
        self.detected_at_start = found
        self.leader, self.follower = found
        self.sysid_source = "detected"

    def _try_start(self, ts: int) -> None:
        if self.leader is None or self.follower is None:
            self._resolve_sysids()
        origin = None if self.follower is None else self.seen.first_fix(self.follower)
        if self.leader is None or origin is None:
            return  # nothing happens before the origin fix
        self.rerun = _Rerun(self.cfg, self.leader, self.follower,
                            synthetic_mode=self.plan.start_offset_us is not None)
        self.rerun.warm_up(self.ring, self.hist, origin, self.stops)
        self.ring.clear()
        self.hist.clear()
        self.start_ts = ts
        self.feeding = True

    def _feed(self, ts: int, msg: Any, src: int, comp: int) -> None:
        rerun = self.rerun
        while self.stops and ts > self.stops[0][0]:
            _, t_stop, why = self.stops.pop(0)
            rerun.stop(t_stop, why)
        if self.pending_mode_us is not None and ts >= self.pending_mode_us:
            rerun.mode(self.pending_mode_us, "GUIDED")
            self.pending_mode_us = None
        if comp != COMPANION_COMPID or not self._own(src):
            rerun.feed(ts, msg)  # never the companion's own frames: live it never read them
        if rerun.done:
            self.finished = True
            self.feeding = False

    def _result(self, log: LogScan) -> Scan:
        own = self._own
        return Scan(
            tracks=log.tracks, first_fix=log.first_fix, unix_offset=log.unix_offset(own),
            guided=frozenset(self.guided), heartbeat_sysids=frozenset(self.heartbeat_sysids),
            autopilot_sysids=frozenset(self.autopilot_sysids),
            companion=frozenset(self.companion), sp_targets=self.sp_targets,
            other_sp_targets=self.other_sp_targets, first_ts=log.first_ts,
            last_ts=log.last_ts, decoded=log.decoded, rec_vel=log.own_velocity_of(own),
            rec_plane=tuple((k, v, t) for s, _, k, v, t in log.own_plane if own(s)),
            rerun=self.rerun.result() if self.rerun is not None else None,
            sysid_source=self.sysid_source, detected_at_start=self.detected_at_start,
            stats=log.stats, start_ts=self.start_ts,
        )  # fmt: skip


def _scan(path: Path, plan: ScanPlan, progress: Any) -> Scan:
    """Stage 1: the one pass over the file (collect, warm up, re-run)."""
    return _Scanner(plan).run(path, progress)


def _is_guided(msg: Any) -> bool:
    """mode_name is total over a HEARTBEAT's integer fields (an unknown type or mode number
    gives "Mode(n)"/"UNKNOWN"), and TlogReader already drops frames that do not decode, so
    nothing is expected to raise here: an exception is a decoder bug and propagates."""
    return mode_name(msg.type, msg.autopilot, msg.base_mode, msg.custom_mode) == "GUIDED"


# ------------------------------------------------------------------------- driver


def _choose(sc: Scan, args, cfg: Config | None) -> tuple[int, int, str]:
    """(leader, follower, how chosen): arguments, then the config's sysids when the log
    has both, else detection."""
    lead, fol = args.leader_sysid, args.follower_sysid
    if lead is not None and fol is not None:
        return lead, fol, "argument"
    if lead is None and fol is None and cfg is not None:
        m = cfg.mavlink
        if m.leader_sysid in sc.tracks and m.follower_sysid in sc.tracks:
            return m.leader_sysid, m.follower_sysid, "config"
    lead, fol = _detect(sc, lead, fol)
    return lead, fol, "detected"


# events whose end the core reaches by itself in the re-run (not re-fed as a Stop)
_OWN_ENDS = ("station kept", "follower left GUIDED", "refused", "in formation")


def _plan_scan(args, cfg: Config | None, events: list[dict[str, Any]]) -> ScanPlan:
    """Stage 0: when the re-run starts and what stops it, from the arguments and events."""
    if cfg is None:
        return ScanPlan(None, args.leader_sysid, args.follower_sysid)
    m = cfg.mavlink
    leader, follower = args.leader_sysid, args.follower_sysid
    if leader is None and follower is None and events:
        leader, follower = m.leader_sysid, m.follower_sysid
    base = ScanPlan(cfg, leader, follower,
                    companion_sysid=m.source_system or (args.follower_sysid or m.follower_sysid))
    if args.start is not None:
        return replace(base, start_offset_us=round(args.start * 1e6), engagement_source="start")
    trigger_us = None
    stops = []
    for ev in events:
        if ev.get("kind") != "transition" or not isinstance(ev.get("t"), int | float):
            continue
        if ev.get("new") == "engaging" and trigger_us is None:
            trigger_us = round(ev["t"] * 1e6)
        elif ev.get("new") in ("ended", "failsafe") and isinstance(ev.get("time"), int | float):
            reason = str(ev.get("reason") or "")
            if not reason.startswith(_OWN_ENDS):
                stops.append((round(ev["t"] * 1e6), float(ev["time"]), reason))
    if trigger_us is None and not events:
        return replace(base, trigger_on_setpoint=True)
    # with events but no engagement: a companion log that never engaged, re-run it all
    return replace(base, trigger_us=0 if trigger_us is None else trigger_us,
                   stops=tuple(sorted(stops)), engagement_source="events")


def _run_replay(args) -> int:
    path = Path(args.tlog)
    if not path.is_file():
        raise ReplayError(EXIT_USAGE, f"TLOG {path}: no such file")
    events_path, events = _read_events(path)
    cfg, cfg_source = _resolve_config(args, events)
    if args.start is not None and cfg is None:
        raise ReplayError(
            EXIT_USAGE,
            f"--start {args.start:g}: the re-run needs a configuration and the log records "
            "none; pass --config CONFIG",
        )
    if cfg is not None and cfg.followers:
        return _run_formation_replay(args, path, cfg, cfg_source, events_path, events)
    plan = _plan_scan(args, cfg, events)
    progress = _progress(args)
    try:
        sc = _scan(path, plan, progress)
    finally:
        if progress is not None:
            progress.close()
    if sc.first_ts is None:
        raise ReplayError(EXIT_USAGE, f"TLOG {path}: no MAVLink record in the file")
    if cfg is None and args.leader_sysid is None and args.follower_sysid is None:
        from companion.offline.replay_formation import detect_layout

        targets = set(sc.sp_targets) | set(sc.other_sp_targets)
        layout = detect_layout(targets, sorted(s for s in sc.tracks if s != GCS_SYSID))
        if layout is not None:  # several followers commanded: a formation's log
            return _run_formation_replay(args, path, None, None, events_path, events, layout)
    leader, follower, how, warnings = _sysids(sc, args, plan)
    tracks = _tracks(sc, leader, follower)
    rerun = sc.rerun
    analysis = (_analyse_engagement(tracks, rerun.engaged)
                if tracks is not None and rerun is not None and rerun.engaged is not None
                else None)  # fmt: skip
    comparison = _compare(sc, rerun, tracks)
    result = _result(sc, cfg, tracks, analysis, comparison, args, leader, follower)
    result["leader_sysid"], result["follower_sysid"], result["sysid_source"] = (
        leader, follower, how)  # fmt: skip
    result["config_source"] = cfg_source
    result["events_file"] = str(events_path) if events else None
    result["engagement_source"] = (
        plan.engagement_source or ("setpoints" if plan.trigger_on_setpoint and rerun
                                   else None))  # fmt: skip
    _add_live_summary(result, events)
    warnings += _no_setpoints_warning(sc, rerun, result, leader, follower)
    result["warnings"] = warnings
    rows = _rows(tracks, analysis, comparison)
    if args.out:
        files = _write_outputs(Path(args.out), rows, result)
        result["files"] = [str(f) for f in files]
    if args.json:
        print(json.dumps(_clean(result), allow_nan=False))
    else:
        print(_report_text(path, result))
    return EXIT_OK


def _progress(args) -> Any:
    if args.json or not sys.stderr.isatty():
        return None
    from tqdm import tqdm  # only for a terminal

    return tqdm(desc="replay", unit=" msg", unit_scale=True, file=sys.stderr)


def _run_formation_replay(args, path: Path, cfg: Config | None, cfg_source: str | None,
                          events_path: Path, events: list[dict[str, Any]],
                          layout: Any = None) -> int:  # fmt: skip
    """A formation's log ([[followers]] in the config, or without a config several followers
    commanded): replay_formation.py."""
    from companion.offline import replay_formation as rf

    _refuse_options([("--leader-sysid", args.leader_sysid),
                     ("--follower-sysid", args.follower_sysid), ("--start", args.start)],
                    "not used for a formation log (the config's [[followers]] and "
                    "mavlink.leader_sysid name every vehicle); allowed: --config, --json, "
                    "--out")  # fmt: skip
    progress = _progress(args)
    try:
        result, extra = rf.replay_formation(args, path, cfg, cfg_source, events_path, events,
                                            progress, layout)  # fmt: skip
    finally:
        if progress is not None:
            progress.close()
    if args.out:
        result["files"] = [str(f) for f in rf.write_outputs(Path(args.out), result, extra)]
    if args.json:
        print(json.dumps(_clean(result), allow_nan=False))
    else:
        print(rf.report_text(path, result))
    return EXIT_OK


def _sysids(sc: Scan, args, plan: ScanPlan) -> tuple[int, int, str, list[str]]:
    """Stage 2a: leader and follower (as the re-run used them, else chosen now), checked
    against the log; the warnings about them."""
    rerun = sc.rerun
    for s, what in ((args.leader_sysid, "leader"), (args.follower_sysid, "follower")):
        if s is not None and s not in sc.tracks:  # before detection: the cause, not a symptom
            raise ReplayError(EXIT_UNMET, _absent(s, what, sc))
    if rerun is not None:
        leader, follower = rerun.leader, rerun.follower
        if args.leader_sysid is not None and args.follower_sysid is not None:
            how = "argument"
        else:
            how = sc.sysid_source or "config"
    else:
        leader, follower, how = _choose(sc, args, plan.cfg)
    warnings: list[str] = []
    if rerun is None and plan.cfg is not None and plan.engagement_source == "start":
        raise ReplayError(
            EXIT_UNMET,
            f"--start {args.start:g} s is past the end of the log "
            f"({(sc.last_ts - sc.first_ts) / 1e6:.3f} s)",
        )
    for s, what in ((leader, "leader"), (follower, "follower")):
        if s not in sc.tracks:
            raise ReplayError(EXIT_UNMET, _absent(s, what, sc))
    if sc.detected_at_start is not None:
        try:
            final = _detect(sc, args.leader_sysid, args.follower_sysid)
        except ReplayError:
            final = None
        if final != sc.detected_at_start:
            warnings.append(
                f"leader/follower chosen at the engagement start ({leader}/{follower}) would "
                "be ambiguous or different over the whole log; pass the sysids to be sure"
            )
    if plan.cfg is None:
        warnings.append("no config recorded or given: tracks only, no re-run (pass --config)")
    elif plan.engagement_source is None and rerun is None:
        warnings.append("no engagement recorded (no events, no setpoints): pass --start S")
    return leader, follower, how, warnings


def _add_live_summary(result: dict[str, Any], events: list[dict[str, Any]]) -> None:
    live = next((e.get("summary") for e in events if e.get("kind") == "end"), None)
    if isinstance(live, dict):
        result["live_engagement_time_actual"] = live.get("engagement_time_actual")
        result["live_reached"] = live.get("reached")
        result["live_setpoints_sent"] = live.get("setpoints_sent")
        a, b = result["engagement_time_actual"], live.get("engagement_time_actual")
        result["arrival_difference_s"] = (a - b) if a is not None and b is not None else None


def _absent(sysid: int, what: str, sc: Scan) -> str:
    return (f"no GLOBAL_POSITION_INT from the {what} (sysid {sysid}) in the log; systems with "
            f"positions: {', '.join(map(str, sorted(sc.tracks))) or 'none'}")  # fmt: skip


def _no_setpoints_warning(sc: Scan, rerun: Rerun | None, result: dict[str, Any],
                          leader: int, follower: int) -> list[str]:  # fmt: skip
    """A re-run that computed no setpoints although the log's companion sent some (to another
    system, or the live run counted them), or that never engaged nor ended, most likely has
    the wrong sysids (swapped ones plan from the wrong vehicle and are refused): say so, and
    where the log's own setpoints went."""
    if rerun is None or result.get("setpoints_computed"):
        return []
    targets = dict(sc.other_sp_targets)
    for t, n in sc.sp_targets.items():
        targets[t] = targets.get(t, 0) + n
    elsewhere = {t: n for t, n in targets.items() if t != follower}
    live_sent = result.get("live_setpoints_sent") or 0
    ended = rerun.state in (State.ENDED, State.FAILSAFE)
    if ended and not elsewhere and not live_sent:
        return []  # nothing was sent live either: a refused or stopped engagement
    hint = ""
    if elsewhere:
        listed = ", ".join(f"{n} to sysid {t}" for t, n in sorted(elsewhere.items()))
        hint = f"; the log's setpoints went {listed}, not to the follower"
    elif live_sent:
        hint = f"; the live run sent {live_sent}"
    return [
        f"the re-run computed no setpoints (engagement core {rerun.state.value}) with "
        f"leader sysid {leader}, follower sysid {follower}{hint}: check --leader-sysid and "
        "--follower-sysid"
    ]


def _clean(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    if hasattr(o, "item"):  # numpy scalar
        return _clean(o.item())
    return o


# ------------------------------------------------------------------------ analysis


def _track(sc: Scan, sysid: int) -> np.ndarray:
    a = sc.tracks[sysid]
    lat, lon, alt = a[:, 2] * 1e-7, a[:, 3] * 1e-7, a[:, 4] * 1e-3
    v = a[:, 6:9] * 0.01
    ok = (
        (np.abs(lat) <= 90) & (np.abs(lon) <= 180) & ~((lat == 0) & (lon == 0))
        & (alt >= -1000) & (alt <= 30000) & (np.sqrt((v * v).sum(axis=1)) <= 300)
    )  # fmt: skip
    a = a[ok]
    return a[np.argsort(a[:, 0], kind="stable")]


def _tracks(sc: Scan, leader: int, follower: int) -> Tracks | None:
    """Stage 2b: both tracks in the local frame, the leader on the follower's timeline (None
    without a frame or a follower fix)."""
    f = _track(sc, follower)
    lt = _track(sc, leader)
    first = sc.first_fix.get(follower)
    rerun = sc.rerun
    frame = rerun.frame if rerun is not None and rerun.frame else (
        LocalFrame(first.lat, first.lon, first.alt_msl) if first is not None else None)
    if frame is None or len(f) == 0:
        return None
    fn, fe, fd = frame.to_ned(f[:, 2] * 1e-7, f[:, 3] * 1e-7, f[:, 4] * 1e-3)
    ft = f[:, 1] / 1000.0
    fvn, fve = f[:, 6] * 0.01, f[:, 7] * 0.01
    rows: dict[str, np.ndarray] = {
        "t_log_s": (f[:, 0] - sc.first_ts) / 1e6, "t_s": ft,
        "follower_north": fn, "follower_east": fe, "follower_down": fd,
        "follower_speed": np.hypot(fvn, fve),
        "follower_course_deg": np.degrees(np.arctan2(fve, fvn)) % 360.0,
    }  # fmt: skip
    alignment = None
    if len(lt):
        alignment, leader_rows = _leader_on_follower_time(sc, leader, follower, lt, f, frame)
        rows.update(leader_rows)
    else:
        nan = np.full(len(f), np.nan)
        for k in ("leader_north", "leader_east", "leader_down", "leader_speed",
                  "leader_course_deg"):  # fmt: skip
            rows[k] = nan
    return Tracks(f, frame, alignment, rows)


def _leader_on_follower_time(sc: Scan, leader: int, follower: int, lt: np.ndarray,
                             f: np.ndarray, frame: LocalFrame,
                             ) -> tuple[str, dict[str, np.ndarray]]:  # fmt: skip
    """Leader time on the follower's timeline: SYSTEM_TIME of both (as clock.py does), else
    the least-delay receive-time offset; the leader interpolated at the follower's fixes."""
    ft = f[:, 1] / 1000.0
    uo = sc.unix_offset
    if leader in uo and follower in uo:
        offset = uo[leader] - uo[follower]
        alignment = "SYSTEM_TIME"
    else:
        lt_recv = np.interp(lt[:, 0], f[:, 0], ft)
        offset = float(np.min(lt_recv - lt[:, 1] / 1000.0))
        alignment = "receive time"
    lt_t = lt[:, 1] / 1000.0 + offset
    order = np.argsort(lt_t, kind="stable")
    lt, lt_t = lt[order], lt_t[order]
    ln, le, ld = frame.to_ned(lt[:, 2] * 1e-7, lt[:, 3] * 1e-7, lt[:, 4] * 1e-3)
    inside = (ft >= lt_t[0]) & (ft <= lt_t[-1] + 1.0)

    def at_f(x: np.ndarray) -> np.ndarray:
        return np.where(inside, np.interp(ft, lt_t, x), np.nan)

    lvn, lve = at_f(lt[:, 6] * 0.01), at_f(lt[:, 7] * 0.01)
    return alignment, {
        "leader_north": at_f(ln), "leader_east": at_f(le), "leader_down": at_f(ld),
        "leader_speed": np.hypot(lvn, lve),
        "leader_course_deg": np.degrees(np.arctan2(lve, lvn)) % 360.0,
    }  # fmt: skip


def _analyse_engagement(tr: Tracks, eng: Any) -> EngagementAnalysis:
    """Stage 3: the recorded follower against the re-run's plan, in the engagement frame."""
    sc_ = eng.plan.scenario
    g = sc_.guidance
    rows, ft = tr.rows, tr.rows["t_s"]
    x, y = eng.frame.to_frame(rows["follower_north"], rows["follower_east"])
    lx, ly = eng.frame.to_frame(rows["leader_north"], rows["leader_east"])
    slot_x = lx - sc_.forward_clearance
    p = eng.path
    path_y = lateral(x, p.k, p.y_final, p.x0, p.y0)
    closing = np.hypot(slot_x - x, eng.plan.y_final - y)
    out = {"t_engagement_s": ft - eng.t0, "x": x, "y": y, "leader_x": lx, "leader_y": ly,
           "slot_x": slot_x, "slot_y": np.full(len(ft), eng.plan.y_final), "path_y": path_y,
           "path_deviation": y - path_y, "closing_distance": closing}  # fmt: skip
    after = (ft >= eng.t0) & np.isfinite(closing)
    hit = np.nonzero(after & (closing < g.position_tolerance))[0]
    during = after & (ft <= (eng.arrival if eng.arrival is not None else ft[-1]))
    return EngagementAnalysis(
        start_time=eng.t0,
        arrival_from_tracks=float(ft[hit[0]] - eng.t0) if len(hit) else None,
        max_path_deviation=(float(np.nanmax(np.abs(out["path_deviation"][during])))
                            if during.any() else None),  # fmt: skip
        position_tolerance=g.position_tolerance,
        rows=out,
    )


def _by_fix(fms: np.ndarray, ms: np.ndarray, values: np.ndarray) -> np.ndarray:
    """`values` placed at the follower fixes whose time_boot_ms equals `ms` (NaN elsewhere)."""
    idx = np.clip(np.searchsorted(fms, ms), 0, max(len(fms) - 1, 0))
    hit = fms[idx] == ms
    col = np.full(len(fms), np.nan)
    col[idx[hit]] = values[hit]
    return col


_COMPUTED = ((1, "v_north"), (2, "v_east"), (3, "v_down"), (4, "course_deg"),
             (5, "ground_speed"), (6, "airspeed"), (8, "along_track_error"),
             (9, "cross_track_error"), (10, "closing_distance"))  # fmt: skip


def _compare(sc: Scan, rerun: Rerun | None, tr: Tracks | None) -> Comparison | None:
    """Stage 4: recorded vs computed setpoints: counts, the largest difference, float32
    agreement. None without tracks (nothing to place them on)."""
    if tr is None:
        return None
    rec = sc.rec_vel
    plane = rerun is not None and rerun.output != "velocity"
    recorded = len(sc.rec_plane) if plane else len(rec)
    if rerun is None:
        return Comparison(recorded)
    comp = rerun.setpoints
    fms = tr.follower[:, 1]
    rows: list[tuple[str, np.ndarray]] = []
    if len(comp):
        cms = np.rint(comp[:, 0] * 1000.0).astype(np.int64)
        rows += [("computed_" + name, _by_fix(fms, cms, comp[:, j])) for j, name in _COMPUTED]
    if len(rec):
        rms = rec[:, 1].astype(np.int64)
        rows += [("recorded_" + name, _by_fix(fms, rms, rec[:, j]))
                 for j, name in enumerate(("vx", "vy", "vz"), start=2)]  # fmt: skip
    fields = (_compare_plane(sc.rec_plane, rerun.plane_cmds) if plane
              else _compare_velocity(rec, comp))  # fmt: skip
    return Comparison(recorded, len(rerun.plane_cmds) if plane else len(comp), len(comp),
                      tuple(fields.items()), tuple(rows))


def _compare_velocity(rec: np.ndarray, comp: np.ndarray) -> dict[str, Any]:
    """Each recorded SET_POSITION_TARGET_LOCAL_NED against the re-run's at the same
    time_boot_ms, to float32 rounding (the wire format)."""
    if not len(rec):
        return {}
    cms = np.rint(comp[:, 0] * 1000.0).astype(np.int64)
    if not len(cms):
        return {"setpoints_matched": 0}
    rms = rec[:, 1].astype(np.int64)
    order = np.argsort(cms, kind="stable")
    pos = np.clip(np.searchsorted(cms[order], rms), 0, len(cms) - 1)
    m = cms[order][pos] == rms
    ci = order[pos][m]
    c = comp[ci][:, 1:4]
    diff = np.abs(rec[m][:, 2:5] - c)
    ulp = np.spacing(np.abs(c.astype(np.float32))).astype(np.float64)
    out: dict[str, Any] = {
        "setpoints_matched": int(m.sum()),
        "setpoints_unmatched_recorded": int((~m).sum()),
        "setpoints_unmatched_computed": int(len(comp) - len(set(ci.tolist()))),
    }
    if not len(diff):
        return out | {"max_setpoint_difference": None, "setpoints_within_float32": False}
    return out | {
        "max_setpoint_difference": float(diff.max()),
        "max_setpoint_difference_by_axis": {
            "v_north": float(diff[:, 0].max()), "v_east": float(diff[:, 1].max()),
            "v_down": float(diff[:, 2].max())},
        "max_setpoint_difference_ulp": float((diff / ulp).max()),
        "setpoints_within_float32": bool((diff <= ulp).all()),
    }  # fmt: skip


def _compare_plane(recorded: Any, computed: Any) -> dict[str, Any]:
    """ArduPlane commands kind by kind, in order (they are sent on change, not per tick)."""
    worst: dict[str, float] = {}
    ok, matched, unmatched = True, 0, 0
    for kind in ("heading", "speed", "altitude"):
        r = np.array([v for k, v, _ in recorded if k == kind], dtype=np.float64)
        c = np.array([v for k, v, _ in computed if k == kind], dtype=np.float64)
        n = min(len(r), len(c))
        unmatched += abs(len(r) - len(c))
        if n:
            d = np.abs(r[:n] - c[:n])
            ulp = np.spacing(np.abs(c[:n].astype(np.float32))).astype(np.float64)
            worst[kind] = float(d.max())
            ok = ok and bool((d <= ulp).all())
            matched += n
    return {"setpoints_matched": matched, "setpoints_unmatched": unmatched,
            "max_setpoint_difference_by_kind": worst,
            "max_setpoint_difference": max(worst.values()) if worst else None,
            "setpoints_within_float32": bool(worst) and ok and unmatched == 0}  # fmt: skip


def _rows(tr: Tracks | None, an: EngagementAnalysis | None,
          cmp: Comparison | None) -> dict[str, np.ndarray]:  # fmt: skip
    """The CSV table: the tracks, the engagement frame, the setpoints, one row per fix."""
    rows = dict(tr.rows) if tr is not None else {}
    if an is not None:
        rows.update(an.rows)
    if cmp is not None:
        rows.update(cmp.rows)
    return rows


def log_result(sc: Any, leader: int, follower: int, **engagement: Any) -> dict[str, Any]:
    """The keys every replay's JSON object starts with (a Scan or a FleetScan), in the
    README's order: the log's counts, `engagement`'s keys, the damage and the systems."""
    st = sc.stats
    kinds = {k: int(v) for k, v in st.counters.items() if v}
    return {
        "messages": int(st.records),
        "leader_samples": len(sc.tracks[leader]),
        "follower_samples": len(sc.tracks[follower]),
        **engagement,
        "bad_frames": int(st.bad_frames),
        "bad_frame_kinds": {k: kinds[k] for k in ("crc_mismatch", "garbage", "truncated")
                            if k in kinds},  # fmt: skip
        "counters": kinds,
        "duration_s": (sc.last_ts - sc.first_ts) / 1e6,
        "systems": sorted(sc.tracks),
    }


def _result(sc: Scan, cfg: Config | None, tr: Tracks | None, an: EngagementAnalysis | None,
            cmp: Comparison | None, args, leader: int, follower: int) -> dict[str, Any]:
    """Stage 5: the JSON object (the keys the README lists), from the stages' values."""
    res = log_result(sc, leader, follower, setpoints_recorded=0, setpoints_computed=0,
                     engagement_start_s=None, engagement_time_actual=None, reached=False)
    res["output"] = cfg.mavlink.output if cfg is not None else None
    if tr is None:
        return res
    if tr.time_alignment is not None:
        res["time_alignment"] = tr.time_alignment
    rerun = sc.rerun
    if rerun is not None:
        s = rerun.summary
        for k in ("state", "k", "engagement_time", "engagement_time_error_s",
                  "engagement_time_error_pct", "terminal_distance", "end_reason",
                  "refusal"):  # fmt: skip
            res[k] = s.get(k)
        res["engagement_time_actual"] = s["engagement_time_actual"]
        res["reached"] = bool(s["reached"])
        res["transitions"] = list(rerun.transitions)
        if rerun.engage_ts is not None:
            res["engagement_start_s"] = (rerun.engage_ts - sc.first_ts) / 1e6
        res["rerun_start_s"] = ((sc.start_ts - sc.first_ts) / 1e6 if sc.start_ts is not None
                                else None)  # fmt: skip
    if args.start is not None and res["engagement_start_s"] is None:
        res["engagement_start_s"] = args.start
    if an is not None:
        res["engagement_start_time"] = an.start_time
        res["engagement_time_actual_analysis"] = an.arrival_from_tracks
        if an.max_path_deviation is not None:
            res["max_path_deviation"] = an.max_path_deviation
        res["position_tolerance"] = an.position_tolerance
    if cmp is not None:
        res["setpoints_recorded"] = cmp.recorded
        if cmp.ticks is not None:
            res["setpoints_computed"] = cmp.computed
            res["ticks_computed"] = cmp.ticks
        res.update(cmp.fields)
    return res


# ------------------------------------------------------------------------- outputs


def _report_text(path: Path, r: dict[str, Any]) -> str:
    def f(v, fmt=".3f", unit=""):
        return "-" if v is None else f"{v:{fmt}}{unit}"

    kinds = ", ".join(f"{k} {v}" for k, v in r["bad_frame_kinds"].items()) or "none"
    other = {k: v for k, v in r["counters"].items() if k in ("unknown_msgid",
             "timestamp_backwards", "mavlink1", "signed")}  # fmt: skip
    lines = [
        f"{path}: {r['messages']:,} messages over {r['duration_s']:.1f} s; bad frames "
        f"{r['bad_frames']} ({kinds})"
        + ("".join(f"; {k.replace('_', ' ')} {v}" for k, v in other.items())),
        f"leader sysid {r['leader_sysid']} ({r['leader_samples']} positions), follower sysid "
        f"{r['follower_sysid']} ({r['follower_samples']} positions), chosen by "
        f"{r['sysid_source']}",
        f"config: {r['config_source'] or 'none'}; engagement from: "
        f"{r['engagement_source'] or 'none'}; start {f(r['engagement_start_s'])} s into the log",
    ]
    if r.get("engagement_time") is not None:
        lines.append(
            f"planned t_f {f(r['engagement_time'])} s, k {f(r.get('k'))} m; re-run arrival "
            f"{f(r['engagement_time_actual'])} s"
            + (f" (live {f(r['live_engagement_time_actual'])} s)"
               if "live_engagement_time_actual" in r else "")  # fmt: skip
            + f"; from the tracks {f(r.get('engagement_time_actual_analysis'))} s"
            + f"; reached {r['reached']}"
        )
    if r.get("max_path_deviation") is not None:
        lines.append(f"largest deviation from the planned path {r['max_path_deviation']:.2f} m")
    lines.append(
        f"setpoints recorded {r['setpoints_recorded']}, computed {r['setpoints_computed']}"
        + (f", matched {r['setpoints_matched']}, largest difference "
           f"{f(r.get('max_setpoint_difference'), '.3g')}"
           f" ({'within' if r.get('setpoints_within_float32') else 'NOT within'} float32 "
           "rounding)" if "setpoints_matched" in r else "")  # fmt: skip
    )
    for w in r["warnings"]:
        lines.append(f"warning: {w}")
    for p in r.get("files", []):
        lines.append(f"wrote {p}")
    return "\n".join(lines)


def _write_outputs(out: Path, rows: dict[str, Any], r: dict[str, Any]) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    csv_path = out / "replay.csv"
    names = list(rows)
    with open(csv_path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        if names:
            cols = [np.asarray(rows[k], dtype=np.float64) for k in names]
            for i in range(len(cols[0])):
                w.writerow(["" if not math.isfinite(c[i]) else f"{c[i]:.9g}" for c in cols])
    files.append(csv_path)
    if names:
        files += _figures(out, rows, r)
    return files


def _figures(out: Path, rows: dict[str, Any], r: dict[str, Any]) -> list[Path]:
    from companion.figures.report import figure, finish, save  # matplotlib: only with --out

    files: list[Path] = []
    eng = "x" in rows
    t = rows["t_engagement_s"] if eng else rows["t_log_s"]
    tlabel = "time since engagement (s)" if eng else "time since the first record (s)"
    fig, ax = figure()
    if eng:
        ax.plot(rows["leader_x"], rows["leader_y"], color="tab:blue", label="leader")
        ax.plot(rows["x"], rows["y"], color="tab:red", label="follower (recorded)")
        sel = t >= 0
        ax.plot(rows["x"][sel], rows["path_y"][sel], color="k", ls=":", lw=1,
                label="planned path [1]")  # fmt: skip
        ax.axhline(rows["slot_y"][0], color="0.4", ls="--", lw=1, label="track line")
        ax.set_xlabel("x (m, along the leader's course)")
        ax.set_ylabel("y (m)")
    else:
        ax.plot(rows["leader_east"], rows["leader_north"], color="tab:blue", label="leader")
        ax.plot(rows["follower_east"], rows["follower_north"], color="tab:red", label="follower")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
    ax.set_title("replay: tracks" + (" in the engagement frame" if eng else " (local NED)"))
    ax.legend(fontsize=8)
    files.append(save(fig, out / "replay_tracks.png"))

    if eng:
        fig, (a1, a2) = figure(nrows=2, ncols=1, sharex=True)
        sel = t >= 0
        a1.semilogy(t[sel], np.maximum(rows["closing_distance"][sel], 1e-4), color="tab:purple")
        if r.get("position_tolerance"):
            a1.axhline(r["position_tolerance"], color="0.4", ls="--", lw=1, label="eps_p")
        if r.get("engagement_time"):
            a1.axvline(r["engagement_time"], color="k", ls=":", lw=1, label="planned t_f")
        a1.set_ylabel("closing distance (m)")
        a1.legend(fontsize=8)
        a2.plot(t[sel], rows["path_deviation"][sel], color="tab:red")
        a2.set_ylabel("y - planned path y (m)")
        a2.set_xlabel(tlabel)
        a1.set_title("replay: closing distance and deviation from the planned path")
        files.append(save(fig, out / "replay_closing_distance.png"))

    fig, (a1, a2) = figure(nrows=2, ncols=1, sharex=True)
    a1.plot(t, rows["follower_speed"], color="tab:red", label="follower")
    a1.plot(t, rows["leader_speed"], color="tab:blue", label="leader")
    a1.set_ylabel("ground speed (m/s)")
    a1.legend(fontsize=8)
    a2.plot(t, rows["follower_course_deg"], color="tab:red", lw=1)
    a2.plot(t, rows["leader_course_deg"], color="tab:blue", lw=1)
    a2.set_ylabel("course (deg)")
    a2.set_xlabel(tlabel)
    a1.set_title("replay: speeds and course over ground")
    files.append(save(fig, out / "replay_speeds.png"))

    if "computed_v_north" in rows:
        fig, ax = figure()
        for name, rec, colour in (("v_north", "recorded_vx", "tab:blue"),
                                  ("v_east", "recorded_vy", "tab:orange"),
                                  ("v_down", "recorded_vz", "tab:green")):  # fmt: skip
            c = rows["computed_" + name]
            m = np.isfinite(c)
            ax.plot(t[m], c[m], color=colour, lw=1.5, label=f"{name} re-run")
            if rec in rows:
                rv = rows[rec]
                mr = np.isfinite(rv)
                ax.plot(t[mr], rv[mr], color="k", lw=0.6, ls="--")
        ax.plot([], [], color="k", lw=0.6, ls="--", label="recorded (sent live)")
        files.append(finish(fig, ax, out / "replay_setpoints.png", xlabel=tlabel,
                            ylabel="velocity setpoint (m/s)",
                            title="replay: setpoints, open-loop re-run vs recorded"))
    return files


# ---------------------------------------------------------------------------- live


def _run_live(args) -> int:
    """Stream the recorded frames to a MAVLink endpoint with their recorded timing/rate."""
    path = Path(args.tlog)
    if not path.is_file():
        raise ReplayError(EXIT_USAGE, f"TLOG {path}: no such file")
    rate = args.rate if args.rate is not None else 1.0
    reader = _open_reader(path, None, fast=False)
    try:
        conn = mavutil.mavlink_connection(args.live, source_system=GCS_SYSID)
    except Exception as exc:
        reader.close()
        raise ReplayError(EXIT_USAGE, f"--live {args.live}: {exc}") from None
    sent = 0
    first: int | None = None
    t_start = time.monotonic()
    try:
        with reader:
            for ts, msg in reader:
                if first is None:
                    first = ts
                due = t_start + max(ts - first, 0) / 1e6 / rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                conn.write(msg.get_msgbuf())
                sent += 1
    finally:
        conn.close()
    st = reader.stats
    summary = {
        "live": args.live,
        "rate": rate,
        "messages": int(st.records),
        "sent": sent,
        "bad_frames": int(st.bad_frames),
        "counters": {k: int(v) for k, v in st.counters.items() if v},
        "wall_s": time.monotonic() - t_start,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"sent {sent:,} of {st.records:,} messages to {args.live} in "
            f"{summary['wall_s']:.1f} s (x{rate:g}); bad frames {st.bad_frames}"
        )
    return EXIT_OK
