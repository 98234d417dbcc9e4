"""The one pass over a tlog that both replays make (replay.py, replay_formation.py).

`scan` reads the file a block at a time (`link.tlog.TlogReader.blocks`: every frame's CRC
checked) and returns a `LogScan`, what every replay needs of the log:

* every system's GLOBAL_POSITION_INT (the tracks; not the companion's own frames), unpacked a
  block at a time with numpy (`TlogReader.unpack`): a quarter of a typical log, never made
  into Python objects unless a replay asks for them;
* each system's first accepted fix (the local frame's origin);
* the frames the companion sent (component 191): its setpoints, recorded, never fed back;
* the first SYSTEM_TIME of each system (its boot clock on UNIX time).

Every other decoded record, and the fixes from `Consumer.fixes_from` on, are handed to the
replay's `Consumer` as messages, in file order, each with its index: what the replay's re-run
is fed. A consumer can change `fixes_from` at any record (its re-run starting or ending), and
the scan follows from the next record on.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from companion.link._mav import mavlink2
from companion.link.frames import (
    IFLAG_SIGNED,
    SIGNATURE_LEN,
    V1_HEADER,
    V2_HEADER,
    V2_MAGIC,
    small_unique,
)
from companion.link.telemetry import TelemetryDecoder
from companion.link.tlog import Block, TlogReader, message_ids

COMPANION_COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER, link/connection.py DEFAULT_COMPONENT_ID

# GLOBAL_POSITION_INT fields kept per sample (int64 each), in this order
TRACK_FIELDS = ("ts_us", "time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz",
                "hdg")  # fmt: skip
NF = len(TRACK_FIELDS)

MSG_GPI = 33
CMD_SPEED, CMD_ALTITUDE, CMD_HEADING = 43000, 43001, 43002
PLANE_KIND = {CMD_HEADING: "heading", CMD_SPEED: "speed", CMD_ALTITUDE: "altitude"}

DECODED = ("GLOBAL_POSITION_INT", "HEARTBEAT", "SYSTEM_TIME", "WIND", "FOLLOW_TARGET",
           "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_INT")  # fmt: skip
_NAME = {i: mavlink2.mavlink_map[i].msgname for i in message_ids(DECODED)}
_GPI_CLASS = mavlink2.MAVLink_global_position_int_message


# ----------------------------------------------------------------------- fast decode


def _field(i: int) -> property:
    return property(lambda self: self._t[i])


class _Gpi:
    """GLOBAL_POSITION_INT as TelemetryDecoder reads it, unpacked with one struct call instead
    of pymavlink's generic decode (or built from a track row); the fields stay in the tuple
    ``_t`` (TRACK_FIELDS[1:] order) until someone reads them."""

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
        m = mavlink2
        self._generic = mav.decode
        self._types: dict[int, tuple[Any, int, type]] = {}
        gpi = _GPI_CLASS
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


def open_reader(path: Any, msg_ids: Any = None, fast: bool = True) -> TlogReader:
    """A TlogReader with the fast decoder (NotATlogError, OSError as TlogReader raises them)."""
    return TlogReader(path, msg_ids=msg_ids, wrap_decoder=_FastDecoder if fast else None)


# ------------------------------------------------------------------------------ scan


class Consumer(Protocol):
    """A replay's side of the scan: what it is handed, in file order."""

    @property
    def fixes_from(self) -> float:
        """Hand GLOBAL_POSITION_INTs over from this record time (us) on: -inf all, inf none.
        Every other decoded record is always handed over."""

    def begin(self, first_ts: int, seen: Seen) -> None:
        """The first record's time, before anything is handed over; `seen` tells what the
        scan has seen up to the record being handed."""

    def record(self, n: int, ts: int, typ: str, src: int, comp: int, msg: Any) -> None:
        """Record `n` (1, 2, ... over the decoded records of the file) at time `ts`."""

    def end(self) -> None:
        """The end of the file."""


@dataclass(frozen=True)
class LogScan:
    """What the one pass collected of the log itself (the replays' re-runs apart)."""

    tracks: dict[int, np.ndarray]  # sysid -> (n, NF) int64 of TRACK_FIELDS, file order
    first_fix: dict[int, Any]  # sysid -> first accepted PositionSample
    # the companion's SET_POSITION_TARGET_LOCAL_NED, file order: (n, 7) of src, target, ts,
    # time_boot_ms, vx, vy, vz
    own_velocity: np.ndarray
    own_plane: tuple[tuple[int, int, str, float, int], ...]  # (src, target, kind, value, ts)
    # (record, src, comp, UNIX - boot time) of the first SYSTEM_TIME with a UNIX time of each
    # (system, companion or not)
    system_time: tuple[tuple[int, int, int, float], ...]
    first_ts: int | None
    last_ts: int | None
    decoded: int
    stats: Any  # TlogStats

    def unix_offset(self, own: Any) -> dict[int, float]:
        """sysid -> UNIX - boot time, from the first SYSTEM_TIME of each system that is not
        the companion's own (`own(src)`: component 191 frames of src are the companion's)."""
        out: dict[int, float] = {}
        for _, src, comp, offset in sorted(self.system_time):
            if src not in out and not (comp == COMPANION_COMPID and own(src)):
                out[src] = offset
        return out

    def own_velocity_of(self, own: Any) -> np.ndarray:
        """(n, 5): ts, time_boot_ms, vx, vy, vz of the setpoints of the systems `own(src)`."""
        v = self.own_velocity
        mine = [s for s in set(v[:, 0].tolist()) if own(int(s))]
        return v[np.isin(v[:, 0], mine)][:, 2:]


class _Collector:
    """What `scan` keeps while it reads: tracks by system, first fixes, own frames."""

    def __init__(self) -> None:
        self.chunks: dict[int, list[np.ndarray]] = {}
        self.first_seen: dict[int, int] = {}  # sysid -> index of its first fix
        self.first_fix: dict[int, Any] = {}
        self.first_fix_n: dict[int, int] = {}
        self.decoder = TelemetryDecoder()
        self.own_velocity = array("d")
        self.own_plane: list[tuple[int, int, str, float, int]] = []
        self.system_time: dict[tuple[int, bool], tuple[int, int, int, float]] = {}

    def fixes(self, reader: TlogReader, blk: Block, sel: np.ndarray, base: int) -> None:
        """A block's fixes, unpacked at once, appended to each system's track."""
        p = reader.unpack(blk, sel, _GPI_CLASS)
        rows = np.empty((len(sel), NF), np.int64)
        rows[:, 0] = blk.ts[sel]
        for c, name in enumerate(TRACK_FIELDS[1:], 1):
            rows[:, c] = p[name]
        src = blk.sysid[sel]
        for s in small_unique(src):
            mine = np.flatnonzero(src == s)
            r = rows[mine]
            self.chunks.setdefault(s, []).append(r)
            self.first_seen.setdefault(s, base + int(sel[mine[0]]) + 1)
            if s not in self.first_fix:
                self._first_fix(s, r, blk.compid[sel[mine]], base + sel[mine] + 1)

    def _first_fix(self, s: int, rows: np.ndarray, comp: np.ndarray, n: np.ndarray) -> None:
        for row, c, k in zip(rows.tolist(), comp.tolist(), n.tolist(), strict=True):
            m = _Gpi()
            m._t, m._src, m._comp, m._buf = tuple(row[1:]), s, c, None
            v = self.decoder.decode(m, row[0] / 1e6)
            if v is not None:
                self.first_fix[s], self.first_fix_n[s] = v, k
                return

    def own(self, ts: int, typ: str, src: int, msg: Any) -> None:
        if typ == "SET_POSITION_TARGET_LOCAL_NED":
            self.own_velocity.extend((src, msg.target_system, ts, msg.time_boot_ms, msg.vx,
                                      msg.vy, msg.vz))  # fmt: skip
        elif typ == "COMMAND_INT" and msg.command in PLANE_KIND:
            kind = PLANE_KIND[msg.command]
            self.own_plane.append((src, msg.target_system, kind,
                                   msg.z if kind == "altitude" else msg.param2, ts))  # fmt: skip

    def system_time_of(self, n: int, src: int, comp: int, msg: Any) -> None:
        key = (src, comp == COMPANION_COMPID)
        if msg.time_unix_usec > 0 and key not in self.system_time:
            self.system_time[key] = (n, src, comp,
                                     msg.time_unix_usec / 1e6 - msg.time_boot_ms / 1000.0)

    def result(self, first_ts: int | None, last_ts: int | None, stats: Any) -> LogScan:
        return LogScan(
            tracks={s: np.concatenate(c) for s, c in self.chunks.items()},
            first_fix=self.first_fix,
            own_velocity=np.frombuffer(self.own_velocity, dtype=np.float64).reshape(-1, 7),
            own_plane=tuple(self.own_plane), system_time=tuple(self.system_time.values()),
            first_ts=first_ts, last_ts=last_ts, decoded=stats.decoded, stats=stats,
        )  # fmt: skip


class Seen:
    """What the scan has seen so far, for a consumer that must decide before the end (which
    systems have sent fixes, which first fixes are known), as of its current record."""

    def __init__(self, col: _Collector) -> None:
        self._col = col
        self.n = 0  # the record being handed over

    def systems(self) -> set[int]:
        return {s for s, k in self._col.first_seen.items() if k <= self.n}

    def first_fix(self, sysid: int) -> Any:
        k = self._col.first_fix_n.get(sysid)
        return self._col.first_fix[sysid] if k is not None and k <= self.n else None


def scan(reader: TlogReader, consumer: Consumer, progress: Any = None) -> LogScan:
    """The one pass (see the module docstring). `reader`: `open_reader` with the ids of
    DECODED, closed here; `progress`: a tqdm or None."""
    col = _Collector()
    seen = Seen(col)
    first_ts = last_ts = None
    base = 0
    try:
        for blk in reader.blocks():
            k = len(blk.ts)
            if first_ts is None:
                first_ts = int(blk.ts[0])
                consumer.begin(first_ts, seen)
            last_ts = int(blk.ts[-1])
            fix = (blk.msgid == MSG_GPI) & (blk.compid != COMPANION_COMPID)
            if fix.any():
                col.fixes(reader, blk, np.flatnonzero(fix), base)
            _hand_over(reader, blk, fix, base, consumer, col, seen)
            base += k
            if progress is not None:
                progress.update(k)
        consumer.end()
    finally:
        reader.close()
    return col.result(first_ts, last_ts, reader.stats)


def _hand_over(reader: TlogReader, blk: Block, fix: np.ndarray, base: int, consumer: Consumer,
               col: _Collector, seen: Seen) -> None:  # fmt: skip
    """The block's records a consumer is handed, in file order: every one but the fixes
    before `fixes_from` (a change of it takes effect at the next record)."""
    at = 0
    while at < len(fix):
        cut = consumer.fixes_from
        rest = np.arange(at, len(fix))
        if cut == -math.inf:
            sel = rest
        else:
            sel = rest[~fix[at:] | (blk.ts[at:] >= cut)]
        at = len(fix)
        for i, ts, s, e, mid, src, comp in zip(
            sel.tolist(), blk.ts[sel].tolist(), blk.start[sel].tolist(), blk.end[sel].tolist(),
            blk.msgid[sel].tolist(), blk.sysid[sel].tolist(), blk.compid[sel].tolist(),
            strict=True,
        ):
            msg = reader.decode(s, e, ts)
            if msg is None:
                continue
            typ = _NAME[mid]
            n = base + i + 1
            if comp == COMPANION_COMPID:
                col.own(ts, typ, src, msg)
            if typ == "SYSTEM_TIME":
                col.system_time_of(n, src, comp, msg)
            seen.n = n
            consumer.record(n, ts, typ, src, comp, msg)
            if consumer.fixes_from != cut:
                at = i + 1  # the selection again from the next record
                break
