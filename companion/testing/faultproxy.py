"""A MAVLink-aware UDP fault proxy for reliability tests (loopback only, bounded).

One `FaultProxy` sits on one link between a vehicle (e.g. `python -m sitl_stub`) and the
service::

    vehicle  udpout:127.0.0.1:LISTEN ─►  proxy  ─► udpout 127.0.0.1:TARGET  service udpin
             ◄── to the vehicle's last seen address ◄── replies to the proxy's own port ◄──

"up" is vehicle -> service, "down" is service -> vehicle. With ``listen_side="service"`` the
roles swap (the service does `udpout` to the proxy, the proxy sends to a vehicle that listens
with `udpin`).

Each datagram is split into MAVLink frames by a header scan (magic 0xFD / 0xFE, payload length,
the signed flag of MAVLink 2); bytes that are not a whole frame travel as one "raw" unit. Every
unit then goes through the faults of its direction (`Faults`): cut windows, loss, corruption,
duplication, reordering, delay with jitter. Each unit leaves as its own datagram.

Reproducibility: every direction has its own `random.Random` seeded from (seed, direction), and
corruption a second one, so the fault *decisions* are a pure function of the seed, the settings
and the sequence of frames that match the filter in that direction (`FaultModel` is that function
on its own). Turning corruption on or off does not change which frames are lost. What is not
reproducible is timing on a shared machine: when a datagram arrives relative to a cut window, and
whether a held-back (reordered) frame is released by its successor or by its hold timeout.

Time: durations in `Faults` / `Cut` / `cut()` are in "configured seconds"; the proxy multiplies
them by ``time_scale`` (wall seconds per configured second). With the stub at 20x speedup,
``time_scale=1/20`` makes ``delay_s=0.1`` mean 100 ms of vehicle time (5 ms wall). The safety
bounds ``max_duration_s`` are always wall seconds.

Use it in-process (``async with FaultProxy(...) as p``), from synchronous code on its own thread
(``with BackgroundProxy(p1, p2): ...``; the control methods of a running proxy are thread-safe),
or as a subprocess (``python -m companion.testing.faultproxy --help``).
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import contextlib
import dataclasses
import heapq
import json
import logging
import math
import random
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from companion.link.frames import SIGNATURE_LEN, header_at

log = logging.getLogger("companion.testing.faultproxy")

__all__ = [
    "COUNTERS",
    "BackgroundProxy",
    "Cut",
    "Decision",
    "FaultModel",
    "FaultProxy",
    "Faults",
    "Frame",
    "main",
    "split_frames",
]

Direction = Literal["up", "down"]
DirectionArg = Literal["up", "down", "both"]
Address = tuple[str, int]

DIRECTIONS: tuple[Direction, Direction] = ("up", "down")

#: Counters kept per direction (`FaultProxy.stats`), all ints.
COUNTERS = (
    "datagrams",  # datagrams received in this direction
    "bytes",  # bytes received
    "frames",  # units parsed: MAVLink v1/v2 frames and raw chunks
    "raw",  # ... of which raw chunks (bytes that are not a whole frame)
    "matched",  # units the `Faults` filter selected (random faults apply to these only)
    "forwarded",  # datagrams sent on, duplicates included, injections excluded
    "bytes_out",  # bytes of those
    "dropped",  # lost by `loss`
    "cut_dropped",  # dropped because a cut was in effect when they arrived
    "delayed",  # units sent with a non-zero delay
    "duplicated",  # units sent twice
    "reordered",  # units held back to go after their successor
    "reorder_timeouts",  # ... of which released by the hold timeout instead (no successor)
    "corrupted",  # units sent with at least one flipped bit
    "corrupted_bytes",  # bytes with a flipped bit (one bit per byte)
    "injected",  # `inject()` datagrams sent
    "no_peer",  # units with nowhere to go (no vehicle heard yet)
    "overflow",  # dropped because the delay queue was full
    "discarded",  # still queued or held when the proxy stopped
    "send_errors",  # OSError on send, ICMP errors reported by the socket
)

_LOOPBACK_NAMES = ("localhost",)


def _loopback(host: str) -> str:
    if host in _LOOPBACK_NAMES:
        return "127.0.0.1"
    parts = host.split(".")
    if len(parts) == 4 and parts[0] == "127" and all(p.isdigit() for p in parts):
        return host
    raise ValueError(f"fault proxy address {host!r}: loopback only (127.x.x.x or localhost)")


def parse_address(value: str | Address, *, allow_port_0: bool) -> Address:
    """'HOST:PORT', 'udpin:HOST:PORT', 'udpout:HOST:PORT', 'udp:HOST:PORT' or (host, port)."""
    if isinstance(value, str):
        text = value
        for scheme in ("udpin:", "udpout:", "udp:"):
            if text.startswith(scheme):
                text = text[len(scheme):]
                break
        host, sep, port_s = text.rpartition(":")
        if not sep or not port_s.isdigit():
            raise ValueError(f"fault proxy address {value!r}: expected HOST:PORT")
        host_port: tuple[str, int] = (host, int(port_s))
    else:
        host_port = (str(value[0]), int(value[1]))
    host, port = host_port
    if not (0 if allow_port_0 else 1) <= port <= 65535:
        raise ValueError(f"fault proxy address {value!r}: port out of range")
    return _loopback(host), port


def _resolve_msg_id(value: int | str) -> int:
    if isinstance(value, str):
        if value.isdigit():
            return int(value)
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        mid = getattr(mavlink, "MAVLINK_MSG_ID_" + value.upper(), None)
        if mid is None:
            raise ValueError(f"unknown MAVLink message name {value!r}")
        return int(mid)
    if not 0 <= int(value) < 1 << 24:
        raise ValueError(f"message id {value!r} out of range")
    return int(value)


def _id_set(values: Iterable[int | str] | int | str | None, *, msg: bool) -> frozenset[int] | None:
    if values is None:
        return None
    if isinstance(values, int | str):
        values = (values,)
    out = set()
    for v in values:
        if msg:
            out.add(_resolve_msg_id(v))
        else:
            if not 0 <= int(v) <= 255:
                raise ValueError(f"system id {v!r} out of range")
            out.add(int(v))
    return frozenset(out)


# --------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class Frame:
    """One unit of a datagram: a whole MAVLink frame (version 1 or 2) or a raw chunk (0)."""

    data: bytes
    version: int  # 2, 1, or 0 for raw bytes
    msgid: int | None = None
    sysid: int | None = None
    compid: int | None = None
    header_len: int = 0  # bytes before the payload
    trailer_len: int = 0  # signature bytes after the checksum (13 if signed)

    @property
    def signed(self) -> bool:
        return self.trailer_len > 0


def split_frames(data: bytes) -> list[Frame]:
    """Split a datagram into whole MAVLink frames and raw chunks, by header only (no CRC check:
    the proxy passes a damaged frame on as it is, the receiver decides), with the one splitter
    `companion.link.frames.header_at`.

    A chunk that is not a whole frame (junk, truncated frame) becomes one raw `Frame` covering
    everything up to the next frame start."""
    out: list[Frame] = []
    n = len(data)
    i = 0
    raw_start = -1
    while i < n:
        h = header_at(data, i, n)
        if not h:
            if raw_start < 0:
                raw_start = i
            i += 1
            continue
        if raw_start >= 0:
            out.append(Frame(bytes(data[raw_start:i]), 0))
            raw_start = -1
        out.append(Frame(bytes(data[i:i + h.length]), h.version, msgid=h.msgid, sysid=h.sysid,
                         compid=h.compid, header_len=h.header_len,
                         trailer_len=SIGNATURE_LEN if h.signed else 0))
        i += h.length
    if raw_start >= 0:
        out.append(Frame(bytes(data[raw_start:]), 0))
    return out


# --------------------------------------------------------------------------- settings


def _check_prob(name: str, v: float) -> None:
    if not (isinstance(v, int | float) and math.isfinite(v) and 0.0 <= v <= 1.0):
        raise ValueError(f"{name} = {v!r}: a probability in [0, 1]")


def _check_seconds(name: str, v: float | None, *, allow_none: bool = False) -> None:
    if v is None and allow_none:
        return
    if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
        raise ValueError(f"{name} = {v!r}: a finite number of seconds >= 0")


@dataclass(frozen=True)
class Cut:
    """A link cut: units arriving in [start_s, start_s + duration_s) are dropped.

    Times are configured seconds (x `time_scale`) since the proxy started; ``duration_s=None``
    lasts until `FaultProxy.restore`. ``msg_ids`` / ``sysids`` restrict the cut to matching
    frames (e.g. only the leader's GLOBAL_POSITION_INT); None means every unit."""

    start_s: float
    duration_s: float | None
    msg_ids: frozenset[int] | None = None
    sysids: frozenset[int] | None = None

    def __post_init__(self) -> None:
        _check_seconds("Cut.start_s", self.start_s)
        _check_seconds("Cut.duration_s", self.duration_s, allow_none=True)
        object.__setattr__(self, "msg_ids", _id_set(self.msg_ids, msg=True))
        object.__setattr__(self, "sysids", _id_set(self.sysids, msg=False))

    def matches(self, frame: Frame) -> bool:
        return _filter_match(frame, self.msg_ids, self.sysids)


def _filter_match(frame: Frame, msg_ids: frozenset[int] | None,
                  sysids: frozenset[int] | None) -> bool:
    if msg_ids is not None and frame.msgid not in msg_ids:
        return False
    return sysids is None or frame.sysid in sysids


@dataclass(frozen=True)
class Faults:
    """The faults of one direction. Defaults: a transparent link.

    loss, duplicate, reorder: probabilities per unit. delay_s +- jitter_s: uniform in
    [delay_s - jitter_s, delay_s + jitter_s], clipped at 0, configured seconds. With
    ``preserve_order`` (default) a unit never overtakes an earlier one in the same direction
    (jitter then stretches the tail instead of reordering, like a FIFO link); reordering comes
    only from ``reorder``: the unit is held back and released right after the next unit sent on
    (or after ``reorder_hold_s`` if none comes). A duplicate is sent right after its original.
    corrupt_per_byte: each byte gets one random bit flipped with this probability; region
    "frame" = every byte (the magic and length too, so the receiver may lose framing),
    "payload" = payload and checksum only (a MAVLink frame then always fails its CRC cleanly).
    msg_ids / sysids: the random faults apply only to matching frames (raw chunks never match
    a filter); others pass untouched. Names like "GLOBAL_POSITION_INT" are accepted.
    cut_at: scheduled `Cut` windows, or (start_s, duration_s) pairs; they have their own
    filters and ignore msg_ids / sysids."""

    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_hold_s: float = 1.0
    corrupt_per_byte: float = 0.0
    corrupt_region: Literal["frame", "payload"] = "frame"
    preserve_order: bool = True
    msg_ids: frozenset[int] | None = None
    sysids: frozenset[int] | None = None
    cut_at: tuple[Cut, ...] = ()

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder", "corrupt_per_byte"):
            _check_prob(name, getattr(self, name))
        for name in ("delay_s", "jitter_s", "reorder_hold_s"):
            _check_seconds(name, getattr(self, name))
        if self.corrupt_region not in ("frame", "payload"):
            raise ValueError(f"corrupt_region = {self.corrupt_region!r}: 'frame' or 'payload'")
        object.__setattr__(self, "msg_ids", _id_set(self.msg_ids, msg=True))
        object.__setattr__(self, "sysids", _id_set(self.sysids, msg=False))
        cuts = self.cut_at
        if isinstance(cuts, Cut) or (isinstance(cuts, tuple) and len(cuts) == 2
                                     and all(isinstance(c, int | float) for c in cuts)):
            cuts = (cuts,)
        object.__setattr__(self, "cut_at", tuple(
            c if isinstance(c, Cut) else Cut(float(c[0]), None if c[1] is None else float(c[1]))
            for c in cuts))

    def matches(self, frame: Frame) -> bool:
        return _filter_match(frame, self.msg_ids, self.sysids)

    def replace(self, **changes: Any) -> Faults:
        return dataclasses.replace(self, **changes)


# --------------------------------------------------------------------------- decisions


@dataclass(frozen=True)
class Decision:
    """What happens to one matched unit (before cuts, which depend on arrival time)."""

    drop: bool
    duplicate: bool
    reorder: bool
    delay_s: float  # configured seconds
    data: bytes  # the bytes to send (corrupted or not)
    flipped: int  # number of bytes with a flipped bit


class FaultModel:
    """The seeded decisions of one direction, with no I/O: `decide()` draws four numbers per
    unit from one RNG (loss, duplicate, reorder, jitter) and the corruption flips from another,
    whatever the outcome, so the same seed and unit sequence give the same decisions."""

    def __init__(self, seed: int | str, direction: Direction) -> None:
        self.rng = random.Random(f"faultproxy/{seed}/{direction}")
        self.corrupt_rng = random.Random(f"faultproxy/{seed}/{direction}/corrupt")

    def decide(self, frame: Frame, faults: Faults) -> Decision:
        r = self.rng.random
        u_loss, u_dup, u_reorder, u_jitter = r(), r(), r(), r()
        delay = max(0.0, faults.delay_s + (2.0 * u_jitter - 1.0) * faults.jitter_s)
        data, flipped = frame.data, 0
        if faults.corrupt_per_byte > 0.0:
            data, flipped = self._corrupt(frame, faults)
        return Decision(drop=u_loss < faults.loss, duplicate=u_dup < faults.duplicate,
                        reorder=u_reorder < faults.reorder, delay_s=delay, data=data,
                        flipped=flipped)

    def _corrupt(self, frame: Frame, faults: Faults) -> tuple[bytes, int]:
        lo, hi = 0, len(frame.data)
        if faults.corrupt_region == "payload" and frame.version:
            lo, hi = frame.header_len, hi - frame.trailer_len
        n = hi - lo
        p = faults.corrupt_per_byte
        rng = self.corrupt_rng
        flips: list[int] = []
        if n > 0 and p >= 1.0:
            flips = list(range(n))
        elif n > 0:
            # geometric gaps between corrupted bytes: one draw per flip instead of per byte
            log_q = math.log1p(-p)
            i = -1
            while True:
                i += 1 + int(math.log1p(-rng.random()) / log_q)
                if i >= n:
                    break
                flips.append(i)
        if not flips:
            return frame.data, 0
        buf = bytearray(frame.data)
        for i in flips:
            buf[lo + i] ^= 1 << rng.randrange(8)
        return bytes(buf), len(flips)


# --------------------------------------------------------------------------- the proxy


class _Side(asyncio.DatagramProtocol):
    def __init__(self, proxy: FaultProxy, side: str) -> None:
        self.proxy = proxy
        self.side = side

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self.proxy._received(self.side, data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable while nobody listens yet on the other side: expected
        self.proxy._side_error(self.side)


@dataclass
class _Lane:
    """The state of one direction."""

    faults: Faults
    model: FaultModel
    counters: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COUNTERS, 0))
    queue: list[tuple[float, int, bytes]] = field(default_factory=list)  # (release, seq, data)
    timer: asyncio.TimerHandle | None = None
    last_release: float = 0.0
    held: list[bytes] | None = None
    held_timer: asyncio.TimerHandle | None = None
    cuts: list[tuple[float, float, Cut]] = field(default_factory=list)  # runtime: (t0, t1, cut)


def _directions(direction: DirectionArg) -> tuple[Direction, ...]:
    if direction == "both":
        return DIRECTIONS
    if direction not in DIRECTIONS:
        raise ValueError(f"direction {direction!r}: 'up', 'down' or 'both'")
    return (direction,)


class FaultProxy:
    """A UDP proxy for one MAVLink link with per-direction, seeded faults.

    listen: where the proxy receives from the side that sends first (port 0: any free port,
    see `listen_address`); replies go to the last address heard there (``peers="all"``: every
    address heard, for several vehicles on one link). target: where the proxy sends the other
    way (the service's udpin port); what arrives from there goes back. listen_side: which side
    `listen` faces ("vehicle": up = listen -> target). Bounds: the proxy stops by itself after
    ``max_duration_s`` wall seconds or ``max_datagrams`` received datagrams (both directions);
    ``max_queue`` bounds the units waiting in each direction."""

    def __init__(
        self,
        listen: str | Address = ("127.0.0.1", 0),
        target: str | Address = ("127.0.0.1", 14550),
        *,
        up: Faults | None = None,
        down: Faults | None = None,
        seed: int | str = 0,
        time_scale: float = 1.0,
        listen_side: Literal["vehicle", "service"] = "vehicle",
        peers: Literal["last", "all"] = "last",
        max_duration_s: float = 600.0,
        max_datagrams: int = 1_000_000,
        max_queue: int = 10_000,
        name: str = "faultproxy",
    ) -> None:
        self.listen = parse_address(listen, allow_port_0=True)
        self.target = parse_address(target, allow_port_0=False)
        if not (math.isfinite(time_scale) and time_scale > 0):
            raise ValueError(f"time_scale = {time_scale!r}: wall seconds per configured second > 0")
        if not (math.isfinite(max_duration_s) and max_duration_s > 0):
            raise ValueError(f"max_duration_s = {max_duration_s!r}: finite wall seconds > 0")
        if not (isinstance(max_datagrams, int) and max_datagrams > 0):
            raise ValueError(f"max_datagrams = {max_datagrams!r}: a positive int")
        if not (isinstance(max_queue, int) and max_queue > 0):
            raise ValueError(f"max_queue = {max_queue!r}: a positive int")
        if listen_side not in ("vehicle", "service"):
            raise ValueError(f"listen_side = {listen_side!r}: 'vehicle' or 'service'")
        if peers not in ("last", "all"):
            raise ValueError(f"peers = {peers!r}: 'last' or 'all'")
        self.seed = seed
        self.time_scale = float(time_scale)
        self.listen_side = listen_side
        self.peers_mode = peers
        self.max_duration_s = float(max_duration_s)
        self.max_datagrams = max_datagrams
        self.max_queue = max_queue
        self.name = name
        self._lanes: dict[Direction, _Lane] = {
            d: _Lane(f or Faults(), FaultModel(seed, d)) for d, f in (("up", up), ("down", down))
        }
        # side "a" = the listen socket, side "b" = the socket that sends to target
        self._in_dir: dict[str, Direction] = (
            {"a": "up", "b": "down"} if listen_side == "vehicle" else {"a": "down", "b": "up"})
        self._out_side: dict[Direction, str] = {d: ("b" if s == "a" else "a")
                                                for s, d in self._in_dir.items()}
        self._transports: dict[str, asyncio.DatagramTransport] = {}
        self._bound: Address | None = None
        self._peers: dict[Address, None] = {}  # insertion-ordered set, last heard = last
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread_id: int | None = None
        self._t0 = 0.0
        self._seq = 0
        self._datagrams = 0
        self._deadline: asyncio.TimerHandle | None = None
        self._stopped: asyncio.Event | None = None
        self._stopped_flag = threading.Event()
        self.stop_reason: str | None = None  # "duration" | "count" | "stopped" once stopped
        self._wall_elapsed: float | None = None

    # ----------------------------------------------------------------- lifecycle

    async def start(self) -> FaultProxy:
        if self._loop is not None:
            raise RuntimeError("FaultProxy already started")
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._thread_id = threading.get_ident()
        self._stopped = asyncio.Event()
        try:
            self._transports["a"], _ = await loop.create_datagram_endpoint(
                lambda: _Side(self, "a"), local_addr=self.listen)
            # Kept after the proxy stops: a sender still holding it gets no reply, not EINVAL
            # from a port-0 address.
            self._bound = self._transports["a"].get_extra_info("sockname")[:2]
            self._transports["b"], _ = await loop.create_datagram_endpoint(
                lambda: _Side(self, "b"), local_addr=("127.0.0.1", 0))
        except OSError:
            self._shutdown("error")
            raise
        self._t0 = loop.time()
        for lane in self._lanes.values():
            lane.last_release = self._t0
        self._deadline = loop.call_later(self.max_duration_s, self._shutdown, "duration")
        log.debug("%s: %s:%d <-> %s:%d", self.name, *self.listen_address, *self.target)
        return self

    async def stop(self) -> None:
        """Stop now (pending units are discarded, counted as `discarded`)."""
        self._call(self._shutdown, "stopped")
        await asyncio.sleep(0)  # let the transports close

    def close(self) -> None:
        """Stop from any thread (synchronous)."""
        self._call(self._shutdown, "stopped")

    async def wait_stopped(self, timeout: float | None = None) -> str | None:
        """Wait until the proxy stops (a bound, `stop()`); returns `stop_reason`."""
        assert self._stopped is not None, "not started"
        await asyncio.wait_for(self._stopped.wait(), timeout)
        return self.stop_reason

    def wait_stopped_sync(self, timeout: float | None = None) -> bool:
        """From another thread: True once stopped."""
        return self._stopped_flag.wait(timeout)

    @property
    def running(self) -> bool:
        return self._loop is not None and not self._stopped_flag.is_set()

    async def __aenter__(self) -> FaultProxy:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    @property
    def listen_address(self) -> Address:
        """The bound listen address (port resolved when 0 was asked)."""
        return self._bound if self._bound is not None else self.listen

    @property
    def target_address(self) -> Address:
        return self.target

    @property
    def source_address(self) -> Address | None:
        """The address the proxy sends to `target` from (what the service sees as its peer)."""
        t = self._transports.get("b")
        return None if t is None or t.is_closing() else t.get_extra_info("sockname")[:2]

    @property
    def peer_addresses(self) -> tuple[Address, ...]:
        """Addresses heard on the listen side, oldest first."""
        return tuple(self._peers)

    @property
    def elapsed_s(self) -> float:
        """Wall seconds since start (frozen at stop)."""
        if self._wall_elapsed is not None:
            return self._wall_elapsed
        return 0.0 if self._loop is None else self._loop.time() - self._t0

    # ----------------------------------------------------------------- control (thread-safe)

    @property
    def stats(self) -> dict[str, dict[str, int]]:
        """A snapshot: {"up": {counter: n}, "down": {...}} (names in `COUNTERS`)."""
        return self._call(lambda: {d: dict(lane.counters) for d, lane in self._lanes.items()})

    def faults(self, direction: Direction) -> Faults:
        return self._lanes[_directions(direction)[0]].faults

    def set_faults(self, direction: DirectionArg, faults: Faults | None = None,
                   **changes: Any) -> None:
        """Replace the faults of a direction (``faults``), or change some fields (``changes``).

        The RNG streams continue; `cut_at` times stay relative to the proxy start."""
        dirs = _directions(direction)
        new = {d: (faults or self._lanes[d].faults).replace(**changes) for d in dirs}

        def apply() -> None:
            for d, f in new.items():
                self._lanes[d].faults = f
        self._call(apply)

    def cut(self, direction: DirectionArg = "both", seconds: float | None = None, *,
            msg_ids: Iterable[int | str] | int | str | None = None,
            sysids: Iterable[int] | int | None = None) -> None:
        """Cut now, for ``seconds`` configured seconds (None: until `restore`), optionally only
        frames with these message ids / source system ids."""
        _check_seconds("seconds", seconds, allow_none=True)
        dirs = _directions(direction)
        spec = Cut(0.0, seconds, msg_ids=msg_ids, sysids=sysids)

        def apply() -> None:
            now = self._now()
            t1 = math.inf if seconds is None else now + seconds * self.time_scale
            for d in dirs:
                self._lanes[d].cuts.append((now, t1, spec))
        self._call(apply)

    def restore(self, direction: DirectionArg = "both") -> None:
        """End every cut in effect now (runtime and scheduled); later windows still apply."""
        dirs = _directions(direction)

        def apply() -> None:
            now = self._now()
            for d in dirs:
                lane = self._lanes[d]
                lane.cuts = [c for c in lane.cuts if c[0] > now]
                lane.faults = lane.faults.replace(cut_at=tuple(
                    c for c in lane.faults.cut_at if not self._cut_active(c, now)))
        self._call(apply)

    def is_cut(self, direction: Direction) -> bool:
        """Whether a cut that matches every unit is in effect now."""
        d = _directions(direction)[0]
        return self._call(lambda: any(c.msg_ids is None and c.sysids is None
                                      for c in self._active_cuts(d, self._now())))

    def inject(self, data: bytes, direction: Direction, *, through_faults: bool = False) -> None:
        """Send raw bytes (e.g. a forged frame) as one datagram in ``direction``, from the
        proxy's socket, so the receiver sees it on the link. By default faults and cuts are
        bypassed; ``through_faults=True`` treats it as if it had arrived on the link."""
        d = _directions(direction)[0]
        payload = bytes(data)

        def apply() -> None:
            if self._stopped_flag.is_set():
                raise RuntimeError("FaultProxy is not running")
            if through_faults:
                self._process(d, payload)
            else:
                self._send(d, payload, injected=True)
        self._call(apply)

    # ----------------------------------------------------------------- internals

    def _call(self, fn: Callable[[], Any] | Callable[..., Any], *args: Any) -> Any:
        """Run fn in the proxy's loop thread (directly if already there or not running)."""
        loop = self._loop
        if (loop is None or self._stopped_flag.is_set() or loop.is_closed()
                or threading.get_ident() == self._thread_id):
            return fn(*args)
        cf: concurrent.futures.Future[Any] = concurrent.futures.Future()

        def run() -> None:
            try:
                cf.set_result(fn(*args))
            except BaseException as exc:  # noqa: BLE001 - handed to the calling thread
                cf.set_exception(exc)
        try:
            loop.call_soon_threadsafe(run)
        except RuntimeError:  # loop closed meanwhile
            return fn(*args)
        return cf.result(timeout=10.0)

    def _now(self) -> float:
        return self._loop.time() if self._loop is not None else 0.0

    def _cut_active(self, c: Cut, now: float) -> bool:
        t0 = self._t0 + c.start_s * self.time_scale
        if now < t0:
            return False
        return c.duration_s is None or now < t0 + c.duration_s * self.time_scale

    def _active_cuts(self, d: Direction, now: float) -> list[Cut]:
        lane = self._lanes[d]
        out = [c for c in lane.faults.cut_at if self._cut_active(c, now)]
        out += [c for (t0, t1, c) in lane.cuts if t0 <= now < t1]
        return out

    def _side_error(self, side: str) -> None:
        # an ICMP error on a socket concerns what that socket sent
        self._lanes[self._dir_out_of(side)].counters["send_errors"] += 1

    def _dir_out_of(self, side: str) -> Direction:
        return next(d for d, s in self._out_side.items() if s == side)

    def _received(self, side: str, data: bytes, addr: Address) -> None:
        if self._stopped_flag.is_set():
            return
        if side == "a":
            self._peers.pop(addr, None)
            self._peers[addr] = None
            while len(self._peers) > 64:
                self._peers.pop(next(iter(self._peers)))
        d = self._in_dir[side]
        c = self._lanes[d].counters
        c["datagrams"] += 1
        c["bytes"] += len(data)
        self._process(d, data)
        self._datagrams += 1
        if self._datagrams >= self.max_datagrams:
            self._shutdown("count")

    def _process(self, d: Direction, data: bytes) -> None:
        lane = self._lanes[d]
        c = lane.counters
        now = self._now()
        cuts = self._active_cuts(d, now)
        for frame in split_frames(data):
            c["frames"] += 1
            if not frame.version:
                c["raw"] += 1
            faults = lane.faults
            dec: Decision | None = None
            if faults.matches(frame):
                c["matched"] += 1
                dec = lane.model.decide(frame, faults)  # drawn before the cut check
            if any(cut.matches(frame) for cut in cuts):
                c["cut_dropped"] += 1
                continue
            if dec is None:
                self._enqueue(lane, d, now, [frame.data], delayed=False)
                continue
            if dec.drop:
                c["dropped"] += 1
                continue
            copies = [dec.data, dec.data] if dec.duplicate else [dec.data]
            if dec.duplicate:
                c["duplicated"] += 1
            if dec.flipped:
                c["corrupted"] += 1
                c["corrupted_bytes"] += dec.flipped
            release = now + dec.delay_s * self.time_scale
            if dec.reorder and lane.held is None:
                c["reordered"] += 1
                if dec.delay_s > 0:
                    c["delayed"] += 1
                lane.held = copies
                assert self._loop is not None
                lane.held_timer = self._loop.call_at(
                    max(release, now + faults.reorder_hold_s * self.time_scale),
                    self._release_held, d)
                continue
            self._enqueue(lane, d, release, copies, delayed=dec.delay_s > 0)

    def _release_held(self, d: Direction) -> None:
        lane = self._lanes[d]
        if lane.held is None:
            return
        lane.counters["reorder_timeouts"] += 1
        held, lane.held, lane.held_timer = lane.held, None, None
        self._enqueue(lane, d, self._now(), held, delayed=False, release_held=False)

    def _enqueue(self, lane: _Lane, d: Direction, release: float, copies: list[bytes], *,
                 delayed: bool, release_held: bool = True) -> None:
        if delayed:
            lane.counters["delayed"] += 1
        if lane.faults.preserve_order:
            release = max(release, lane.last_release)
        items = list(copies)
        if release_held and lane.held is not None:
            items += lane.held  # the held unit goes right after its successor
            lane.held = None
            if lane.held_timer is not None:
                lane.held_timer.cancel()
                lane.held_timer = None
        lane.last_release = max(lane.last_release, release)
        now = self._now()
        if release <= now and not lane.queue:
            for item in items:
                self._send(d, item)
            return
        for item in items:
            if len(lane.queue) >= self.max_queue:
                lane.counters["overflow"] += 1
                continue
            self._seq += 1
            heapq.heappush(lane.queue, (release, self._seq, item))
        self._arm(lane, d)

    def _arm(self, lane: _Lane, d: Direction) -> None:
        if lane.timer is not None:
            lane.timer.cancel()
            lane.timer = None
        if lane.queue and self._loop is not None:
            lane.timer = self._loop.call_at(lane.queue[0][0], self._flush, d)

    def _flush(self, d: Direction) -> None:
        lane = self._lanes[d]
        lane.timer = None
        now = self._now()
        while lane.queue and lane.queue[0][0] <= now + 1e-4:
            _, _, item = heapq.heappop(lane.queue)
            self._send(d, item)
        self._arm(lane, d)

    def _send(self, d: Direction, data: bytes, *, injected: bool = False) -> None:
        c = self._lanes[d].counters
        side = self._out_side[d]
        transport = self._transports.get(side)
        if transport is None or transport.is_closing():
            c["discarded"] += 1
            return
        if side == "b":
            dests: list[Address] = [self.target]
        elif not self._peers:
            c["no_peer"] += 1
            return
        else:
            dests = list(self._peers) if self.peers_mode == "all" else [next(reversed(self._peers))]
        for dest in dests:
            try:
                transport.sendto(data, dest)
            except OSError:
                c["send_errors"] += 1
                continue
            if injected:
                c["injected"] += 1
            else:
                c["forwarded"] += 1
                c["bytes_out"] += len(data)

    def _shutdown(self, reason: str) -> None:
        if self._stopped_flag.is_set():
            return
        self.stop_reason = reason
        if self._loop is not None:
            self._wall_elapsed = self._loop.time() - self._t0
        self._stopped_flag.set()
        if self._deadline is not None:
            self._deadline.cancel()
        for lane in self._lanes.values():
            for h in (lane.timer, lane.held_timer):
                if h is not None:
                    h.cancel()
            lane.counters["discarded"] += len(lane.queue) + len(lane.held or ())
            lane.queue.clear()
            lane.held = None
        for t in self._transports.values():
            t.close()
        if self._stopped is not None:
            self._stopped.set()
        log.debug("%s stopped (%s): %s", self.name, reason,
                  {d: lane.counters for d, lane in self._lanes.items()})


class BackgroundProxy:
    """Run one or more `FaultProxy` on a private thread and event loop, for synchronous tests::

        with BackgroundProxy(leader_proxy, follower_proxy):
            leader_proxy.cut("up", 3.0)   # control methods are thread-safe
            ...

    `start()` returns once every proxy is listening (their `listen_address` is then known)."""

    def __init__(self, *proxies: FaultProxy, timeout: float = 10.0) -> None:
        if not proxies:
            raise ValueError("BackgroundProxy needs at least one FaultProxy")
        self.proxies = proxies
        self.timeout = timeout
        self.error: BaseException | None = None
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._main, name="faultproxy", daemon=True)

    def _main(self) -> None:
        async def run() -> None:
            try:
                for p in self.proxies:
                    await p.start()
            except BaseException as exc:  # noqa: BLE001 - reported by start()
                self.error = exc
                for p in self.proxies:
                    p._shutdown("error")
                return
            finally:
                self._started.set()
            await asyncio.gather(*(p.wait_stopped() for p in self.proxies))

        try:
            asyncio.run(run())
        except BaseException as exc:  # noqa: BLE001 - reported by start()
            self.error = exc
            for p in self.proxies:
                p._shutdown("error")
            self._started.set()

    def start(self) -> BackgroundProxy:
        self._thread.start()
        if not self._started.wait(self.timeout):
            self.stop()
            raise TimeoutError("fault proxy did not start")
        if self.error is not None:
            self._thread.join(self.timeout)
            raise self.error
        return self

    def stop(self) -> None:
        for p in self.proxies:
            with contextlib.suppress(RuntimeError, concurrent.futures.TimeoutError):
                p.close()
        self._thread.join(self.timeout)

    def __enter__(self) -> BackgroundProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def __getitem__(self, i: int) -> FaultProxy:
        return self.proxies[i]

    def __iter__(self):  # noqa: ANN204
        return iter(self.proxies)


# --------------------------------------------------------------------------- CLI

_FAULT_OPTIONS: tuple[tuple[str, str, Callable[[str], Any], str], ...] = (
    ("loss", "loss", float, "loss probability per unit"),
    ("delay", "delay_s", float, "delay, configured seconds"),
    ("jitter", "jitter_s", float, "delay jitter (uniform +-), configured seconds"),
    ("duplicate", "duplicate", float, "duplication probability"),
    ("reorder", "reorder", float, "reordering probability"),
    ("reorder-hold", "reorder_hold_s", float, "max hold of a reordered unit, configured s"),
    ("corrupt-per-byte", "corrupt_per_byte", float, "bit-flip probability per byte"),
    ("corrupt-region", "corrupt_region", str, "frame | payload"),
    ("msgid", "msg_ids", str, "apply random faults only to these ids/names (comma list)"),
    ("sysid", "sysids", str, "apply random faults only to these sysids (comma list)"),
    ("cut-at", "cut_at", str, "cut windows START:DURATION[,START:DURATION...] configured s"),
    ("preserve-order", "preserve_order", str, "true | false (default true)"),
)


def _cli_value(dest: str, text: str) -> Any:
    if dest in ("msg_ids", "sysids"):
        items = [t.strip() for t in text.split(",") if t.strip()]
        return tuple(int(t) if t.isdigit() else t for t in items)
    if dest == "cut_at":
        out = []
        for w in text.split(","):
            start, _, dur = w.partition(":")
            out.append(Cut(float(start), None if dur in ("", "inf") else float(dur)))
        return tuple(out)
    if dest == "preserve_order":
        if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
            raise ValueError("true or false")
        return text.lower() in ("true", "1", "yes")
    if dest == "corrupt_region":
        return text
    return float(text)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m companion.testing.faultproxy",
        description="MAVLink-aware UDP fault proxy on loopback (tests only). Prints "
                    "'READY listen=H:P source=H:P target=H:P' on stdout when listening and "
                    "'STATS {json}' when it stops (bounds, SIGINT, SIGTERM).")
    p.add_argument("--listen", default="127.0.0.1:0", help="HOST:PORT to listen on (0: any)")
    p.add_argument("--target", required=True, help="HOST:PORT to send to (the service udpin)")
    p.add_argument("--listen-side", choices=["vehicle", "service"], default="vehicle")
    p.add_argument("--peers", choices=["last", "all"], default="last")
    p.add_argument("--seed", default="0")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="wall seconds per configured second (1/speedup)")
    p.add_argument("--max-duration", type=float, default=600.0, help="wall seconds")
    p.add_argument("--max-datagrams", type=int, default=1_000_000)
    p.add_argument("--max-queue", type=int, default=10_000)
    p.add_argument("--stats-file", help="also write the final stats JSON here")
    p.add_argument("--log-level", default="WARNING",
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    for opt, dest, _, help_ in _FAULT_OPTIONS:
        p.add_argument(f"--{opt}", dest=f"both_{dest}", help=f"{help_} (both directions)")
        for d in DIRECTIONS:
            p.add_argument(f"--{d}-{opt}", dest=f"{d}_{dest}", help=argparse.SUPPRESS)
    p.epilog = ("Fault options apply to both directions; prefix with up- or down- for one "
                "direction (e.g. --up-loss 0.2), which wins over the both-directions value.")
    return p


def _faults_from_args(args: argparse.Namespace, d: Direction) -> Faults:
    kw: dict[str, Any] = {}
    for opt, dest, _, _ in _FAULT_OPTIONS:
        for key in (f"both_{dest}", f"{d}_{dest}"):
            text = getattr(args, key)
            if text is not None:
                try:
                    kw[dest] = _cli_value(dest, text)
                except ValueError as exc:
                    raise ValueError(f"--{opt} = {text!r}: {exc}") from exc
    return Faults(**kw)


async def _cli_run(proxy: FaultProxy) -> None:
    await proxy.start()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, proxy.close)
    src = proxy.source_address
    (lh, lp), (sh, sp), (th, tp) = proxy.listen_address, src or ("", 0), proxy.target
    print(f"READY listen={lh}:{lp} source={sh}:{sp} target={th}:{tp}", flush=True)
    await proxy.wait_stopped()


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; exit status 0 (stopped), 2 (bad usage), 1 (cannot open a socket)."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        seed: int | str = int(args.seed) if args.seed.lstrip("-").isdigit() else args.seed
        proxy = FaultProxy(
            args.listen, args.target, up=_faults_from_args(args, "up"),
            down=_faults_from_args(args, "down"), seed=seed, time_scale=args.time_scale,
            listen_side=args.listen_side, peers=args.peers, max_duration_s=args.max_duration,
            max_datagrams=args.max_datagrams, max_queue=args.max_queue)
    except (ValueError, TypeError) as exc:
        print(f"faultproxy: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(stream=sys.stderr, level=args.log_level,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        asyncio.run(_cli_run(proxy))
    except KeyboardInterrupt:
        proxy.close()
    except OSError as exc:
        print(f"faultproxy: cannot open sockets: {exc}", file=sys.stderr)
        return 1
    report = {"stop_reason": proxy.stop_reason, "elapsed_s": round(proxy.elapsed_s, 3),
              "stats": proxy.stats}
    text = json.dumps(report, sort_keys=True)
    if args.stats_file:
        with open(args.stats_file, "w", encoding="utf-8") as f:
            f.write(text + "\n")
    print("STATS " + text, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
