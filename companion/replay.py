"""`companion replay TLOG`: post-flight analysis and open-loop re-run of the guidance.

One streaming pass over the tlog (companion.link.tlog.TlogReader: memory-mapped, only the
needed message ids decoded, damaged records counted and skipped):

* every GLOBAL_POSITION_INT of every system goes into a compact int64 array (80 bytes a
  sample; the tracks of the analysis);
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
import json
import math
import sys
from pathlib import Path
from typing import Any

from .link.frames import IFLAG_SIGNED, SIGNATURE_LEN, V1_HEADER, V2_HEADER, V2_MAGIC
from .link.tlog import NotATlogError, TlogReader

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_UNMET = 0, 1, 2, 3

COMPANION_COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER, link/connection.py DEFAULT_COMPONENT_ID
WARMUP_FIXES = 200  # per vehicle, > the 64-sample clock filters + the 2 s leader line fit
RING_SIZE = 8192  # relevant messages kept for the warm-up
ENGAGE_MARGIN_US = 1_000_000  # start feeding this long (wall) before the recorded engagement
RING_WINDOW_US = 300_000_000  # with the engagement known beforehand, fixes older are not kept
GCS_SYSID = 255

# GLOBAL_POSITION_INT fields kept per sample (int64 each), in this order
TRACK_FIELDS = ("ts_us", "time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz",
                "hdg")  # fmt: skip
NF = len(TRACK_FIELDS)

MSG_GPI = 33
CMD_SPEED, CMD_ALTITUDE, CMD_HEADING = 43000, 43001, 43002
PLANE_KIND = {CMD_HEADING: "heading", CMD_SPEED: "speed", CMD_ALTITUDE: "altitude"}


class ReplayError(Exception):
    """A message for stderr and an exit status."""

    def __init__(self, code: int, text: str) -> None:
        super().__init__(text)
        self.code = code


# ------------------------------------------------------------------------------ CLI


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be > 0")
    return v


def _nonneg(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be >= 0 s")
    return v


def _sysid(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 1 <= v <= 255:
        raise argparse.ArgumentTypeError(f"{text!r}: a MAVLink system id is 1..255")
    return v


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
    import stat

    dev = url.split(",")[0]  # pymavlink's DEVICE,BAUD
    try:
        is_char = stat.S_ISCHR(Path(dev).stat().st_mode)
    except OSError:
        is_char = False
    if not is_char:
        raise ReplayError(EXIT_USAGE, f"--live {url}: {allowed}")


def _check_usage(args: argparse.Namespace) -> None:
    """Options that would otherwise be silently ignored."""
    if args.live:
        _check_live_url(args.live)
        ignored = [("--out", args.out), ("--config", args.config), ("--start", args.start),
                   ("--leader-sysid", args.leader_sysid),
                   ("--follower-sysid", args.follower_sysid)]  # fmt: skip
        for option, value in ignored:
            if value is not None:
                raise ReplayError(
                    EXIT_USAGE,
                    f"{option} {value}: not used with --live (which only streams the frames); "
                    "allowed with --live: --rate, --json",
                )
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


# ----------------------------------------------------------------------- fast decode


def _field(i: int) -> property:
    return property(lambda self: self._t[i])


class _Gpi:
    """GLOBAL_POSITION_INT as TelemetryDecoder reads it (the hot message: a quarter of a
    typical tlog), unpacked with one struct call instead of pymavlink's generic decode; the
    fields stay in the tuple ``_t`` (TRACK_FIELDS[1:] order) until someone reads them."""

    __slots__ = ("_t", "_src", "_comp", "_timestamp", "_buf")
    time_boot_ms, lat, lon, alt, relative_alt, vx, vy, vz, hdg = (_field(i) for i in range(9))

    def get_type(self) -> str:
        return "GLOBAL_POSITION_INT"

    def get_srcSystem(self) -> int:  # noqa: N802 - pymavlink's name
        return self._src

    def get_srcComponent(self) -> int:  # noqa: N802
        return self._comp

    def get_msgId(self) -> int:  # noqa: N802
        return MSG_GPI

    def get_msgbuf(self) -> bytes:
        return bytes(self._buf)


def _light_class(cls: Any) -> type:
    """A slotted stand-in for a pymavlink message class without arrays: the wire tuple in
    ``_t``, fields as properties in pymavlink's own order map (what MAVLink.decode does)."""

    def getter(i: int) -> property:
        return property(lambda self: self._t[i])

    name = cls.msgname
    ns: dict[str, Any] = {
        "__slots__": ("_t", "_src", "_comp", "_timestamp", "_buf"),
        "get_type": lambda self: name,
        "get_srcSystem": lambda self: self._src,
        "get_srcComponent": lambda self: self._comp,
        "get_msgId": lambda self: cls.id,
        "get_msgbuf": lambda self: bytes(self._buf),
    }
    for i, field in enumerate(cls.fieldnames):
        ns[field] = getter(cls.orders[i])
    return type("_Light" + cls.__name__, (), ns)


class _FastDecoder:
    """Stands in for TlogReader's MAVLink.decode: GLOBAL_POSITION_INT, HEARTBEAT,
    SYSTEM_TIME and WIND unpacked with pymavlink's own struct (and its own field order),
    every other id by pymavlink. It gets only frames `link.frames` has split and whose CRC
    (with CRC_EXTRA) TlogReader has already checked, so it checks only the length; a signature
    is accepted unverified, as by pymavlink without a key."""

    def __init__(self, mav: Any) -> None:
        from .link._mav import mavlink2 as m

        self._generic = mav.decode
        self._types: dict[int, tuple[Any, int, type]] = {}
        gpi = m.MAVLink_global_position_int_message
        assert list(gpi.orders) == list(range(len(gpi.fieldnames)))  # _t is TRACK_FIELDS[1:]
        for cls in (gpi, m.MAVLink_heartbeat_message, m.MAVLink_system_time_message,
                    m.MAVLink_wind_message):  # fmt: skip
            light = _Gpi if cls is gpi else _light_class(cls)
            self._types[cls.id] = (cls.unpacker.unpack_from, cls.unpacker.size, light)

    def decode(self, buf: bytearray) -> Any:
        if buf[0] == V2_MAGIC:
            spec = self._types.get(buf[7] | (buf[8] << 8) | (buf[9] << 16))
            if spec is None:
                return self._generic(buf)
            hlen, sig = V2_HEADER, SIGNATURE_LEN if buf[2] & IFLAG_SIGNED else 0
            src, comp = buf[5], buf[6]
        else:
            spec = self._types.get(buf[5])
            if spec is None:
                return self._generic(buf)
            hlen, sig, src, comp = V1_HEADER, 0, buf[3], buf[4]
        unpack, size, light = spec
        plen = buf[1]
        end = hlen + plen
        if end + 2 + sig != len(buf):
            raise ValueError("invalid MAVLink length")
        m = light()
        if plen >= size:
            m._t = unpack(buf, hlen)
        else:  # MAVLink 2 trims trailing zero bytes of the payload
            m._t = unpack(bytes(buf[hlen:end]) + bytes(size - plen))
        m._src = src
        m._comp = comp
        m._buf = buf
        return m


def _open_reader(path: Path, msg_ids: Any, fast: bool) -> Any:
    try:
        reader = TlogReader(path, msg_ids=msg_ids, wrap_decoder=_FastDecoder if fast else None)
    except NotATlogError as exc:
        raise ReplayError(EXIT_USAGE, str(exc)) from None
    except OSError as exc:
        raise ReplayError(EXIT_USAGE, f"TLOG {path}: {exc.strerror or exc}") from None
    return reader


# --------------------------------------------------------------------------- events


def _read_events(tlog: Path) -> tuple[Path, list[dict[str, Any]]]:
    from .link.recorder import events_path_for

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


def _resolve_config(args, events: list[dict[str, Any]]) -> tuple[Any, str | None]:
    """(Config or None, where it came from)."""
    from .config import ConfigError, from_dict, load

    if args.config:
        return load(args.config), "argument"
    for ev in events:
        if ev.get("kind") == "start" and isinstance(ev.get("config_text"), str):
            import tomllib

            src = f"recorded config ({ev.get('config') or 'events'})"
            try:
                raw = tomllib.loads(ev["config_text"])
            except tomllib.TOMLDecodeError as exc:
                raise ConfigError("recorded config", src, f"valid TOML ({exc})") from None
            return from_dict(raw, source=src), "recorded"
    return None, None


def settings_for(cfg: Any) -> Any:
    """EngagementSettings from a Config, exactly as the live service builds them."""
    from .engagement import settings_from_config

    return settings_from_config(cfg)


# ---------------------------------------------------------------------------- scan


class _Rerun:
    """The live service's receive path (decoder -> pipeline -> core -> output profile)."""

    def __init__(self, cfg: Any, leader: int, follower: int, synthetic_mode: bool) -> None:
        from array import array

        from .engagement import ACTIVE, Engagement, Setpoint, State, Stop, Transition
        from .link.telemetry import TelemetryDecoder, VehicleStatus
        from .outputs import PlaneCommands
        from .pipeline import Pipeline

        self.cfg = cfg
        self.core = Engagement(cfg.scenario, settings_for(cfg))
        self.pipeline = Pipeline(self.core, leader, follower)
        self.decoder = TelemetryDecoder()
        self.leader, self.follower = leader, follower
        self.synthetic_mode = synthetic_mode
        self.output = cfg.mavlink.output
        self.plane = PlaneCommands()
        self._ACTIVE, self._Setpoint, self._Transition = ACTIVE, Setpoint, Transition
        self._State, self._Stop, self._VehicleStatus = State, Stop, VehicleStatus
        # time, v_north, v_east, v_down, course, ground_speed, airspeed, altitude,
        # along_track_error, cross_track_error, closing_distance
        self.setpoints = array("d")
        self.plane_cmds: list[tuple[str, float, float]] = []  # (kind, value sent, time)
        self.transitions: list[dict[str, Any]] = []
        self.engage_ts: int | None = None
        self.fed = 0
        self.done = False
        self.now_ts = 0

    def feed(self, ts: int, msg: Any) -> None:
        v = self.decoder.decode(msg, ts / 1e6)
        if v is None:
            return
        if (
            self.synthetic_mode
            and isinstance(v, self._VehicleStatus)
            and v.sysid == self.follower
        ):
            return  # --start: the engagement is ours, not the recorded mode's
        self.fed += 1
        self.now_ts = ts
        self.handle(self.pipeline.feed(v))

    def handle(self, outputs: list[Any]) -> None:
        st = self.core.state
        for out in outputs:
            if isinstance(out, self._Transition):
                self.transitions.append(
                    {"old": out.old.value, "new": out.new.value, "time": out.time,
                     "reason": out.reason}  # fmt: skip
                )
                if out.new is self._State.ENGAGING and self.engage_ts is None:
                    self.engage_ts = self.now_ts
                if out.new in (self._State.ENDED, self._State.FAILSAFE):
                    self.done = True
            elif isinstance(out, self._Setpoint) and st in self._ACTIVE:
                self._sent(out)

    def _sent(self, sp: Any) -> None:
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
        from .engagement import FollowerMode

        self.now_ts = ts
        now = self.pipeline.clock.now(ts / 1e6)
        self.handle(self.core.handle(FollowerMode(now, mode, True)))

    def stop(self, time: float, reason: str) -> None:
        if self.core.state not in (self._State.ENDED, self._State.FAILSAFE):
            self.handle(self.core.handle(self._Stop(time, reason)))


class _Scan:
    """Everything one pass over the file collects."""

    def __init__(self) -> None:
        self.tracks: dict[int, Any] = {}  # sysid -> array('q') of TRACK_FIELDS
        self.first_fix: dict[int, Any] = {}  # sysid -> first accepted PositionSample
        self.unix_offset: dict[int, float] = {}  # sysid -> UNIX - boot time (SYSTEM_TIME)
        self.guided: set[int] = set()
        self.heartbeat_sysids: set[int] = set()
        self.autopilot_sysids: set[int] = set()
        self.companion: set[tuple[int, int]] = set()
        self.sp_targets: dict[int, int] = {}
        # setpoints of a companion component under another sysid than the one re-run (for
        # the sysid warning: swapped --leader-sysid/--follower-sysid filter the log's own)
        self.other_sp_targets: dict[int, int] = {}
        self.first_ts: int | None = None
        self.last_ts: int | None = None
        self.decoded = 0
        self.rec_vel: Any = None  # array('d'): ts, time_boot_ms, vx, vy, vz
        self.rec_plane: list[tuple[str, float, int]] = []  # (kind, value, ts)
        self.rerun: _Rerun | None = None
        self.sysid_source: str | None = None
        self.detected_at_start: tuple[int, int] | None = None
        self.stats: Any = None
        self.start_ts: int | None = None


def _detect(scan: _Scan, leader: int | None, follower: int | None) -> tuple[int, int]:
    """(leader, follower) from what the log shows, or ReplayError(3)."""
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


def _scan(path: Path, plan: dict[str, Any], progress: Any) -> _Scan:
    """The one pass. `plan`: cfg, leader, follower, trigger_us (absolute or None),
    start_offset_us (--start), trigger_on_setpoint, stops [(t_us, time, reason)],
    companion_sysid."""
    from array import array
    from collections import deque

    from .link.telemetry import TelemetryDecoder
    from .link.tlog import message_ids

    ids = message_ids(_DECODED)
    sc = _Scan()
    sc.rec_vel = array("d")
    cfg = plan["cfg"]
    leader, follower = plan["leader"], plan["follower"]
    csys = plan["companion_sysid"]
    trigger_us = plan["trigger_us"]
    trigger_at = None if trigger_us is None else trigger_us - ENGAGE_MARGIN_US
    start_off = plan["start_offset_us"]
    on_setpoint = plan["trigger_on_setpoint"]
    stops = list(plan["stops"])
    ring: deque = deque(maxlen=RING_SIZE)
    hist: dict[tuple[int, str], deque] = {}  # HEARTBEAT/SYSTEM_TIME/WIND, kept apart
    tracks = sc.tracks
    first_dec: dict[int, Any] = {}
    first_fix = sc.first_fix
    Gpi = _Gpi  # noqa: N806
    rerun: _Rerun | None = None
    feeding = False
    finished = cfg is None  # nothing to re-run without a config
    pending_mode_us: int | None = None
    n = 0
    first_ts = last_ts = None
    ring_from = -1  # GLOBAL_POSITION_INTs older than this are not kept for the warm-up
    tried: tuple[int, int, int] | None = None  # what the last failed sysid detection saw
    own_comp = COMPANION_COMPID
    tick = 1 << 15
    mask = tick - 1
    reader = _open_reader(path, ids, fast=True)
    try:
        for ts, msg in reader:
            n += 1
            if progress is not None and not n & mask:
                progress.update(tick)
            if first_ts is None:
                first_ts = sc.first_ts = ts
                if start_off is not None:
                    trigger_at = pending_mode_us = ts + start_off
                if trigger_at is not None:
                    ring_from = trigger_at - RING_WINDOW_US
            last_ts = ts
            if msg.__class__ is Gpi and msg._comp != own_comp:
                # the hot path: a quarter of a typical log
                src = msg._src
                tr = tracks.get(src)
                if tr is None:
                    tr = tracks[src] = array("q")
                tr.append(ts)
                tr.extend(msg._t)
                if src not in first_fix:
                    d = first_dec.get(src) or first_dec.setdefault(src, TelemetryDecoder())
                    v = d.decode(msg, ts / 1e6)
                    if v is not None:
                        first_fix[src] = v
                if finished:
                    continue
                if not feeding:
                    if trigger_at is None or ts < trigger_at:
                        if ts >= ring_from:
                            ring.append((n, ts, msg))
                        continue
                typ, comp = "GLOBAL_POSITION_INT", msg._comp
            else:
                typ = msg.get_type()
                src = msg.get_srcSystem()
                comp = msg.get_srcComponent()
            if typ == "GLOBAL_POSITION_INT":
                pass
            elif comp == COMPANION_COMPID and (csys is None or src == csys):
                sc.companion.add((src, comp))
                if typ == "SET_POSITION_TARGET_LOCAL_NED":
                    sc.rec_vel.extend((ts, msg.time_boot_ms, msg.vx, msg.vy, msg.vz))
                    sc.sp_targets[msg.target_system] = sc.sp_targets.get(msg.target_system, 0) + 1
                elif typ == "COMMAND_INT" and msg.command in PLANE_KIND:
                    kind = PLANE_KIND[msg.command]
                    sc.rec_plane.append((kind, msg.z if kind == "altitude" else msg.param2, ts))
                    sc.sp_targets[msg.target_system] = sc.sp_targets.get(msg.target_system, 0) + 1
                else:
                    continue
                if on_setpoint and not feeding and not finished:
                    trigger_at = ts  # engage now: the ring holds the message that caused it
                    on_setpoint = False
                else:
                    continue
            elif comp == COMPANION_COMPID and typ in ("SET_POSITION_TARGET_LOCAL_NED",
                                                      "COMMAND_INT"):  # fmt: skip
                t_ = msg.target_system
                sc.other_sp_targets[t_] = sc.other_sp_targets.get(t_, 0) + 1
            elif typ == "SYSTEM_TIME":
                if msg.time_unix_usec > 0 and src not in sc.unix_offset:
                    sc.unix_offset[src] = msg.time_unix_usec / 1e6 - msg.time_boot_ms / 1000.0
            elif typ == "HEARTBEAT":
                sc.heartbeat_sysids.add(src)
                if comp == 1 and msg.autopilot != 8:  # MAV_AUTOPILOT_INVALID
                    sc.autopilot_sysids.add(src)
                    if src not in sc.guided and _is_guided(msg):
                        sc.guided.add(src)
            if finished:
                continue
            if not feeding and trigger_at is not None and ts >= trigger_at:
                if leader is None or follower is None:
                    m_ = cfg.mavlink
                    if (leader is None and follower is None and m_.leader_sysid in tracks
                            and m_.follower_sysid in tracks):  # fmt: skip
                        leader, follower = m_.leader_sysid, m_.follower_sysid
                        sc.sysid_source = "config"
                    elif (seen := (len(tracks), len(sc.sp_targets), len(sc.guided))) != tried:
                        # The engagement may start before the log has shown enough (at the
                        # first record, no track at all): try again whenever it shows more;
                        # never resolved, the end of the log decides (and names the systems).
                        tried = seen
                        try:
                            found = _detect(sc, leader, follower)
                        except ReplayError:
                            found = None
                        if found is not None:
                            sc.detected_at_start = found
                            leader, follower = found
                            sc.sysid_source = "detected"
            if (
                not feeding
                and trigger_at is not None
                and ts >= trigger_at
                and follower is not None
                and leader is not None
                and follower in sc.first_fix  # nothing happens before the origin fix
            ):
                rerun = _Rerun(cfg, leader, follower, synthetic_mode=start_off is not None)
                _warm_up(rerun, ring, hist, sc.first_fix[follower], stops)
                ring.clear()
                hist.clear()
                sc.start_ts = ts
                feeding = True
            if feeding:
                while stops and ts > stops[0][0]:
                    _, t_stop, why = stops.pop(0)
                    rerun.stop(t_stop, why)
                if pending_mode_us is not None and ts >= pending_mode_us:
                    rerun.mode(pending_mode_us, "GUIDED")
                    pending_mode_us = None
                if comp != COMPANION_COMPID or (csys is not None and src != csys):
                    rerun.feed(ts, msg)
                if rerun.done:
                    finished = True
                    feeding = False
                continue
            if typ in _STATEFUL:
                h = hist.get((src, typ))
                if h is None:
                    h = hist[(src, typ)] = deque(maxlen=RING_SIZE // 8)
                h.append((n, ts, msg))
            else:
                ring.append((n, ts, msg))
        if feeding and pending_mode_us is not None:
            rerun.mode(pending_mode_us, "GUIDED")
    finally:
        sc.last_ts = last_ts
        sc.stats = reader.stats
        reader.close()
        if progress is not None:
            progress.update(n % tick)
    sc.decoded = n
    sc.rerun = rerun
    return sc


_DECODED = ("GLOBAL_POSITION_INT", "HEARTBEAT", "SYSTEM_TIME", "WIND", "FOLLOW_TARGET",
            "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_INT")  # fmt: skip
_STATEFUL = ("HEARTBEAT", "SYSTEM_TIME", "WIND")  # the core/clock keep only their latest


def _is_guided(msg: Any) -> bool:
    """mode_name is total over a HEARTBEAT's integer fields (an unknown type or mode number
    gives "Mode(n)"/"UNKNOWN"), and TlogReader already drops frames that do not decode, so
    nothing is expected to raise here: an exception is a decoder bug and propagates."""
    from .link.telemetry import mode_name

    return mode_name(msg.type, msg.autopilot, msg.base_mode, msg.custom_mode) == "GUIDED"


def _warm_up(rerun: _Rerun, ring: Any, hist: dict, first_fix: Any, stops: list) -> None:
    """Feed the tail of the ring holding >= WARMUP_FIXES fixes of each vehicle, after the
    latest mode, wind and SYSTEM_TIME older than that tail, in file order."""
    from .geo import LocalFrame

    p = rerun.pipeline
    p.frame = LocalFrame(first_fix.lat, first_fix.lon, first_fix.alt_msl)
    p.first_time = first_fix.time_boot_s
    items = list(ring)
    lead = fol = 0
    start = 0
    for i in range(len(items) - 1, -1, -1):
        m = items[i][2]
        if m.__class__ is _Gpi:
            s = m._src
            if s == rerun.leader:
                lead += 1
            elif s == rerun.follower:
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
            rerun.stop(t_stop, why)
        rerun.feed(ts, m)


# ------------------------------------------------------------------------- driver


def _choose(sc: _Scan, args, cfg: Any) -> tuple[int, int, str]:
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


def _plan_scan(args, cfg: Any, events: list[dict[str, Any]]) -> dict[str, Any]:
    plan: dict[str, Any] = {
        "cfg": cfg,
        "leader": args.leader_sysid,
        "follower": args.follower_sysid,
        "trigger_us": None,
        "start_offset_us": None,
        "trigger_on_setpoint": False,
        "stops": [],
        "companion_sysid": None,
        "engagement_source": None,
    }
    if cfg is None:
        return plan
    m = cfg.mavlink
    plan["companion_sysid"] = m.source_system or (args.follower_sysid or m.follower_sysid)
    if args.leader_sysid is None and args.follower_sysid is None and events:
        plan["leader"], plan["follower"] = m.leader_sysid, m.follower_sysid
    if args.start is not None:
        plan["start_offset_us"] = round(args.start * 1e6)
        plan["engagement_source"] = "start"
        return plan
    own = ("station kept", "follower left GUIDED", "refused", "in formation")
    for ev in events:
        if ev.get("kind") != "transition" or not isinstance(ev.get("t"), int | float):
            continue
        if ev.get("new") == "engaging" and plan["trigger_us"] is None:
            plan["trigger_us"] = round(ev["t"] * 1e6)
            plan["engagement_source"] = "events"
        elif ev.get("new") in ("ended", "failsafe") and isinstance(ev.get("time"), int | float):
            reason = str(ev.get("reason") or "")
            if not reason.startswith(own):
                plan["stops"].append((round(ev["t"] * 1e6), float(ev["time"]), reason))
    if plan["trigger_us"] is None:
        if events:
            plan["trigger_us"] = 0  # a companion log that never engaged: re-run it all
            plan["engagement_source"] = "events"
        else:
            plan["trigger_on_setpoint"] = True
    plan["stops"].sort()
    return plan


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
    plan = _plan_scan(args, cfg, events)
    progress = None
    if not args.json and sys.stderr.isatty():
        from tqdm import tqdm

        progress = tqdm(desc="replay", unit=" msg", unit_scale=True, file=sys.stderr)
    try:
        sc = _scan(path, plan, progress)
    finally:
        if progress is not None:
            progress.close()
    if sc.first_ts is None:
        raise ReplayError(EXIT_USAGE, f"TLOG {path}: no MAVLink record in the file")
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
        leader, follower, how = _choose(sc, args, cfg)
    warnings: list[str] = []
    if rerun is None and cfg is not None and plan["engagement_source"] == "start":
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
    if cfg is None:
        warnings.append("no config recorded or given: tracks only, no re-run (pass --config)")
    elif plan["engagement_source"] is None and rerun is None:
        warnings.append("no engagement recorded (no events, no setpoints): pass --start S")
    result = _analyse(sc, rerun, cfg, leader, follower, args)
    result["leader_sysid"], result["follower_sysid"], result["sysid_source"] = (
        leader, follower, how)  # fmt: skip
    result["config_source"] = cfg_source
    result["events_file"] = str(events_path) if events else None
    result["engagement_source"] = (
        plan["engagement_source"] or ("setpoints" if plan["trigger_on_setpoint"] and rerun
                                      else None))  # fmt: skip
    live = next((e.get("summary") for e in events if e.get("kind") == "end"), None)
    if isinstance(live, dict):
        result["live_engagement_time_actual"] = live.get("engagement_time_actual")
        result["live_reached"] = live.get("reached")
        result["live_setpoints_sent"] = live.get("setpoints_sent")
        a, b = result["engagement_time_actual"], live.get("engagement_time_actual")
        result["arrival_difference_s"] = (a - b) if a is not None and b is not None else None
    warnings += _no_setpoints_warning(sc, rerun, result, leader, follower)
    result["warnings"] = warnings + result.pop("_warnings", [])
    if args.out:
        out = Path(args.out)
        files = _write_outputs(out, result.pop("_rows"), result)
        result["files"] = [str(f) for f in files]
    else:
        result.pop("_rows")
    if args.json:
        print(json.dumps(_clean(result), allow_nan=False))
    else:
        print(_report_text(path, result))
    return EXIT_OK


def _absent(sysid: int, what: str, sc: _Scan) -> str:
    return (f"no GLOBAL_POSITION_INT from the {what} (sysid {sysid}) in the log; systems with "
            f"positions: {', '.join(map(str, sorted(sc.tracks))) or 'none'}")  # fmt: skip


def _no_setpoints_warning(sc: _Scan, rerun: _Rerun | None, result: dict[str, Any],
                          leader: int, follower: int) -> list[str]:  # fmt: skip
    """A re-run that computed no setpoints although the log's companion sent some (to another
    system, or the live run counted them), or that never engaged nor ended, most likely has
    the wrong sysids (swapped ones plan from the wrong vehicle and are refused): say so, and
    where the log's own setpoints went."""
    from .engagement import State

    if rerun is None or result.get("setpoints_computed"):
        return []
    targets = dict(sc.other_sp_targets)
    for t, n in sc.sp_targets.items():
        targets[t] = targets.get(t, 0) + n
    elsewhere = {t: n for t, n in targets.items() if t != follower}
    live_sent = result.get("live_setpoints_sent") or 0
    ended = rerun.core.state in (State.ENDED, State.FAILSAFE)
    if ended and not elsewhere and not live_sent:
        return []  # nothing was sent live either: a refused or stopped engagement
    hint = ""
    if elsewhere:
        listed = ", ".join(f"{n} to sysid {t}" for t, n in sorted(elsewhere.items()))
        hint = f"; the log's setpoints went {listed}, not to the follower"
    elif live_sent:
        hint = f"; the live run sent {live_sent}"
    return [
        f"the re-run computed no setpoints (engagement core {rerun.core.state.value}) with "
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


def _track(sc: _Scan, sysid: int) -> Any:
    import numpy as np

    a = np.frombuffer(sc.tracks[sysid], dtype=np.int64).reshape(-1, NF)
    lat, lon, alt = a[:, 2] * 1e-7, a[:, 3] * 1e-7, a[:, 4] * 1e-3
    v = a[:, 6:9] * 0.01
    ok = (
        (np.abs(lat) <= 90) & (np.abs(lon) <= 180) & ~((lat == 0) & (lon == 0))
        & (alt >= -1000) & (alt <= 30000) & (np.sqrt((v * v).sum(axis=1)) <= 300)
    )  # fmt: skip
    a = a[ok]
    a = a[np.argsort(a[:, 0], kind="stable")]
    return a


def _analyse(sc: _Scan, rerun: _Rerun | None, cfg: Any, leader: int, follower: int,
             args) -> dict[str, Any]:  # fmt: skip
    import numpy as np

    from .geo import LocalFrame

    st = sc.stats
    kinds = {k: int(v) for k, v in st.counters.items() if v}
    res: dict[str, Any] = {
        "messages": int(st.records),
        "leader_samples": len(sc.tracks[leader]) // NF,
        "follower_samples": len(sc.tracks[follower]) // NF,
        "setpoints_recorded": 0,
        "setpoints_computed": 0,
        "engagement_start_s": None,
        "engagement_time_actual": None,
        "reached": False,
        "bad_frames": int(st.bad_frames),
        "bad_frame_kinds": {k: kinds[k] for k in ("crc_mismatch", "garbage", "truncated")
                            if k in kinds},  # fmt: skip
        "counters": kinds,
        "duration_s": (sc.last_ts - sc.first_ts) / 1e6,
        "systems": sorted(sc.tracks),
        "output": cfg.mavlink.output if cfg is not None else None,
    }
    warnings: list[str] = []
    f = _track(sc, follower)
    lt = _track(sc, leader)
    first = sc.first_fix.get(follower)
    frame = rerun.pipeline.frame if rerun is not None and rerun.pipeline.frame else (
        LocalFrame(first.lat, first.lon, first.alt_msl) if first is not None else None)
    rows: dict[str, Any] = {}
    if frame is None or len(f) == 0:
        res["_rows"] = rows
        res["_warnings"] = warnings
        return res
    ts0 = sc.first_ts
    fn, fe, fd = frame.to_ned(f[:, 2] * 1e-7, f[:, 3] * 1e-7, f[:, 4] * 1e-3)
    ft = f[:, 1] / 1000.0
    fvn, fve = f[:, 6] * 0.01, f[:, 7] * 0.01
    rows["t_log_s"] = (f[:, 0] - ts0) / 1e6
    rows["t_s"] = ft
    rows["follower_north"], rows["follower_east"], rows["follower_down"] = fn, fe, fd
    rows["follower_speed"] = np.hypot(fvn, fve)
    rows["follower_course_deg"] = np.degrees(np.arctan2(fve, fvn)) % 360.0
    nan = np.full(len(f), np.nan)
    if len(lt):
        # leader time on the follower's timeline: SYSTEM_TIME of both (as clock.py), else
        # the least-delay receive-time offset
        uo = sc.unix_offset
        if leader in uo and follower in uo:
            offset = uo[leader] - uo[follower]
            res["time_alignment"] = "SYSTEM_TIME"
        else:
            lt_recv = np.interp(lt[:, 0], f[:, 0], ft)
            offset = float(np.min(lt_recv - lt[:, 1] / 1000.0))
            res["time_alignment"] = "receive time"
        lt_t = lt[:, 1] / 1000.0 + offset
        order = np.argsort(lt_t, kind="stable")
        lt, lt_t = lt[order], lt_t[order]
        ln, le, ld = frame.to_ned(lt[:, 2] * 1e-7, lt[:, 3] * 1e-7, lt[:, 4] * 1e-3)
        inside = (ft >= lt_t[0]) & (ft <= lt_t[-1] + 1.0)

        def at_f(x):
            return np.where(inside, np.interp(ft, lt_t, x), np.nan)

        rows["leader_north"], rows["leader_east"], rows["leader_down"] = (
            at_f(ln), at_f(le), at_f(ld))  # fmt: skip
        lvn, lve = at_f(lt[:, 6] * 0.01), at_f(lt[:, 7] * 0.01)
        rows["leader_speed"] = np.hypot(lvn, lve)
        rows["leader_course_deg"] = np.degrees(np.arctan2(lve, lvn)) % 360.0
    else:
        for k in ("leader_north", "leader_east", "leader_down", "leader_speed",
                  "leader_course_deg"):  # fmt: skip
            rows[k] = nan
    core = rerun.core if rerun is not None else None
    eng = core.engaged if core is not None else None
    if core is not None:
        s = core.summary()
        for k in ("state", "k", "engagement_time", "engagement_time_error_s",
                  "engagement_time_error_pct", "terminal_distance", "end_reason",
                  "refusal"):  # fmt: skip
            res[k] = s.get(k)
        res["engagement_time_actual"] = s["engagement_time_actual"]
        res["reached"] = bool(s["reached"])
        res["transitions"] = rerun.transitions
        if rerun.engage_ts is not None:
            res["engagement_start_s"] = (rerun.engage_ts - ts0) / 1e6
        res["rerun_start_s"] = (sc.start_ts - ts0) / 1e6 if sc.start_ts is not None else None
    if args.start is not None and res["engagement_start_s"] is None:
        res["engagement_start_s"] = args.start
    if eng is not None:
        sc_ = eng.plan.scenario
        g = sc_.guidance
        res["engagement_start_time"] = eng.t0
        x, y = eng.frame.to_frame(fn, fe)
        rows["t_engagement_s"] = ft - eng.t0
        rows["x"], rows["y"] = x, y
        lx, ly = eng.frame.to_frame(rows["leader_north"], rows["leader_east"])
        rows["leader_x"], rows["leader_y"] = lx, ly
        rows["slot_x"] = lx - sc_.forward_clearance
        rows["slot_y"] = np.full(len(f), eng.plan.y_final)
        p = eng.path
        rows["path_y"] = p.y_final - (p.y_final - p.y0) * np.exp(-(x - p.x0) / p.k)
        rows["path_deviation"] = y - rows["path_y"]
        rows["closing_distance"] = np.hypot(rows["slot_x"] - x, eng.plan.y_final - y)
        after = (ft >= eng.t0) & np.isfinite(rows["closing_distance"])
        hit = np.nonzero(after & (rows["closing_distance"] < g.position_tolerance))[0]
        res["engagement_time_actual_analysis"] = float(ft[hit[0]] - eng.t0) if len(hit) else None
        during = after & (ft <= (eng.arrival if eng.arrival is not None else ft[-1]))
        if during.any():
            res["max_path_deviation"] = float(np.nanmax(np.abs(rows["path_deviation"][during])))
        res["position_tolerance"] = g.position_tolerance
    _compare(sc, rerun, res, rows, f, warnings)
    res["_rows"] = rows
    res["_warnings"] = warnings
    return res


def _compare(sc: _Scan, rerun: _Rerun | None, res: dict, rows: dict, f: Any,
             warnings: list[str]) -> None:  # fmt: skip
    """Recorded vs computed setpoints: counts, the largest difference, float32 agreement."""
    import numpy as np

    rec = np.frombuffer(sc.rec_vel, dtype=np.float64).reshape(-1, 5)
    plane = rerun is not None and rerun.output != "velocity"
    res["setpoints_recorded"] = len(sc.rec_plane) if plane else len(rec)
    if rerun is None:
        return
    comp = np.frombuffer(rerun.setpoints, dtype=np.float64).reshape(-1, 11)
    res["setpoints_computed"] = len(rerun.plane_cmds) if plane else len(comp)
    res["ticks_computed"] = len(comp)
    # computed setpoints beside the follower fixes they were computed at
    if len(comp):
        fms = f[:, 1]
        cms = np.rint(comp[:, 0] * 1000.0).astype(np.int64)
        idx = np.searchsorted(fms, cms)
        idx = np.clip(idx, 0, max(len(fms) - 1, 0))
        hit = fms[idx] == cms
        for j, name in ((1, "v_north"), (2, "v_east"), (3, "v_down"), (4, "course_deg"),
                        (5, "ground_speed"), (6, "airspeed"), (8, "along_track_error"),
                        (9, "cross_track_error"), (10, "closing_distance")):  # fmt: skip
            col = np.full(len(f), np.nan)
            col[idx[hit]] = comp[hit, j]
            rows["computed_" + name] = col
    if len(rec):
        fms = f[:, 1]
        ridx = np.clip(np.searchsorted(fms, rec[:, 1].astype(np.int64)), 0, len(fms) - 1)
        rhit = fms[ridx] == rec[:, 1].astype(np.int64)
        for j, name in enumerate(("vx", "vy", "vz"), start=2):
            col = np.full(len(f), np.nan)
            col[ridx[rhit]] = rec[rhit, j]
            rows["recorded_" + name] = col
    if plane:
        _compare_plane(sc, rerun, res)
        return
    if not len(rec):
        return
    cms = np.rint(comp[:, 0] * 1000.0).astype(np.int64)
    rms = rec[:, 1].astype(np.int64)
    order = np.argsort(cms, kind="stable")
    pos = np.clip(np.searchsorted(cms[order], rms), 0, max(len(cms) - 1, 0))
    if not len(cms):
        res["setpoints_matched"] = 0
        return
    m = cms[order][pos] == rms
    ci = order[pos][m]
    r = rec[m][:, 2:5]
    c = comp[ci][:, 1:4]
    diff = np.abs(r - c)
    ulp = np.spacing(np.abs(c.astype(np.float32))).astype(np.float64)
    res["setpoints_matched"] = int(m.sum())
    res["setpoints_unmatched_recorded"] = int((~m).sum())
    res["setpoints_unmatched_computed"] = int(len(comp) - len(np.unique(ci)))
    if len(diff):
        res["max_setpoint_difference"] = float(diff.max())
        res["max_setpoint_difference_by_axis"] = {
            "v_north": float(diff[:, 0].max()), "v_east": float(diff[:, 1].max()),
            "v_down": float(diff[:, 2].max())}  # fmt: skip
        res["max_setpoint_difference_ulp"] = float((diff / ulp).max())
        res["setpoints_within_float32"] = bool((diff <= ulp).all())
    else:
        res["max_setpoint_difference"] = None
        res["setpoints_within_float32"] = False


def _compare_plane(sc: _Scan, rerun: _Rerun, res: dict) -> None:
    import numpy as np

    worst: dict[str, float] = {}
    ok, matched, unmatched = True, 0, 0
    for kind in ("heading", "speed", "altitude"):
        r = np.array([v for k, v, _ in sc.rec_plane if k == kind], dtype=np.float64)
        c = np.array([v for k, v, _ in rerun.plane_cmds if k == kind], dtype=np.float64)
        n = min(len(r), len(c))
        unmatched += abs(len(r) - len(c))
        if n:
            d = np.abs(r[:n] - c[:n])
            ulp = np.spacing(np.abs(c[:n].astype(np.float32))).astype(np.float64)
            worst[kind] = float(d.max())
            ok = ok and bool((d <= ulp).all())
            matched += n
    res["setpoints_matched"] = matched
    res["setpoints_unmatched"] = unmatched
    res["max_setpoint_difference_by_kind"] = worst
    res["max_setpoint_difference"] = max(worst.values()) if worst else None
    res["setpoints_within_float32"] = bool(worst) and ok and unmatched == 0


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
    import csv

    import numpy as np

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
    import numpy as np

    from .report import _figure, _save

    files: list[Path] = []
    eng = "x" in rows
    t = rows["t_engagement_s"] if eng else rows["t_log_s"]
    tlabel = "time since engagement (s)" if eng else "time since the first record (s)"
    fig, ax = _figure()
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
    files.append(_save(fig, out / "replay_tracks.png"))

    if eng:
        fig, (a1, a2) = _figure(nrows=2, ncols=1, sharex=True)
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
        files.append(_save(fig, out / "replay_closing_distance.png"))

    fig, (a1, a2) = _figure(nrows=2, ncols=1, sharex=True)
    a1.plot(t, rows["follower_speed"], color="tab:red", label="follower")
    a1.plot(t, rows["leader_speed"], color="tab:blue", label="leader")
    a1.set_ylabel("ground speed (m/s)")
    a1.legend(fontsize=8)
    a2.plot(t, rows["follower_course_deg"], color="tab:red", lw=1)
    a2.plot(t, rows["leader_course_deg"], color="tab:blue", lw=1)
    a2.set_ylabel("course (deg)")
    a2.set_xlabel(tlabel)
    a1.set_title("replay: speeds and course over ground")
    files.append(_save(fig, out / "replay_speeds.png"))

    if "computed_v_north" in rows:
        fig, ax = _figure()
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
        ax.set_xlabel(tlabel)
        ax.set_ylabel("velocity setpoint (m/s)")
        ax.set_title("replay: setpoints, open-loop re-run vs recorded")
        ax.legend(fontsize=8)
        files.append(_save(fig, out / "replay_setpoints.png"))
    return files


# ---------------------------------------------------------------------------- live


def _run_live(args) -> int:
    """Stream the recorded frames to a MAVLink endpoint with their recorded timing/rate."""
    import time

    from .link._mav import mavutil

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
