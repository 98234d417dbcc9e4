"""Opening MAVLink links from MAVProxy/pymavlink connection strings, asyncio-style.

Design notes (why, with sources checked):

* Connection strings follow pymavlink ``mavutil.mavlink_connection`` (pymavlink 2.4.50
  ``mavutil.py``): ``udpin:H:P`` binds and listens, ``udpout:H:P`` sends to H:P,
  ``udp:H:P`` is the legacy form that listens (``input=True`` default), ``tcp:H:P``
  connects, ``tcpin:H:P`` listens for one client.  Serial is MAVProxy's
  ``--master=/dev/ttyUSB0,57600`` form; ``/dev/ttyACM0:115200`` is accepted too.
  We validate the string ourselves first because mavutil silently treats almost any
  unknown string as a serial device path.
* Receive path: ``loop.add_reader`` on the pymavlink port's file descriptor and the
  pymavlink parser is fed straight from the non-blocking socket in the event loop
  thread.  No thread hop, no polling: measured p50 from ``sendto`` on the fake vehicle
  to the consumer coroutine is reported by ``tests/link/test_link_latency.py``.
* Identity: a companion computer is a *component of the vehicle it sits on*, so it uses
  the vehicle's system id and component ``MAV_COMP_ID_ONBOARD_COMPUTER`` (191).  That is
  the MAVLink id-assignment rule (mavlink.io "MAVLink ID assignment": all components of
  one system share its sysid) and what mavlink/c_uart_interface_example
  ``system_ids.h`` does (sysid = vehicle MAV_SYS_ID, own compid for the offboard
  computer).  255 is the conventional *GCS* id (MAVProxy ``source_system`` default,
  ArduPilot ``MAV_GCS_SYSID``/``SYSID_MYGCS`` default) and using it would make the
  autopilot treat our heartbeats as a second ground station.
* MAVLink 2 is always emitted (v20 dialect instance per link); MAVLink 1 is parsed.
* Fairness between links: a readable link reads at most ``MAX_READS_PER_WAKEUP`` datagrams
  before the event loop serves the next ready one, so a backlog (the loop held up by a
  formation's plan, or a loaded host) is worked off in arrival order across links. A link
  drained whole first makes one vehicle's telemetry leap seconds ahead of another's: at 20x a
  256-datagram batch was 4 s of one follower's telemetry processed before the leader's, and
  the core saw a "leader telemetry lost" that never happened
  (tests/link/test_link_connection.py::test_links_work_off_a_backlog_in_arrival_order).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import errno
import re
import time
from collections.abc import AsyncIterator, Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from companion.link import signing
from companion.link._mav import MAVLinkMessage, mavlink2, mavutil
from companion.link.frames import Header, crc_ok, header_at

__all__ = [
    "ACCEPTED_FORMS",
    "DEFAULT_COMPONENT_ID",
    "DEFAULT_SERIAL_BAUD",
    "Endpoint",
    "Link",
    "LinkClosed",
    "LinkSet",
    "LinkStats",
    "Received",
    "open_links",
    "parse_endpoint",
]

#: MAV_COMP_ID_ONBOARD_COMPUTER -- see module docstring.
DEFAULT_COMPONENT_ID = 191
#: MAVProxy's ``--baudrate`` default (mavproxy.py) and the SERIALn_BAUD=57 default of
#: ArduPilot telemetry ports; a companion on TELEM2 is usually re-configured to 921600,
#: so pass the baud explicitly when you know it.
DEFAULT_SERIAL_BAUD = 57600

ACCEPTED_FORMS = (
    "udpin:HOST:PORT, udpout:HOST:PORT, udp:HOST:PORT (listen), tcp:HOST:PORT, "
    "tcpin:HOST:PORT, or a serial device '/dev/ttyUSB0,57600' / '/dev/ttyACM0:115200' "
    "(baud optional, default 57600)"
)

EndpointKind = Literal["udpin", "udpout", "tcp", "tcpin", "serial"]

_HOST_RE = re.compile(r"^[A-Za-z0-9.\-]+$")
_SERIAL_RE = re.compile(r"^(?P<dev>(/dev/[^\s,:]+|COM\d+))(?:[,:](?P<baud>\d+))?$")


@dataclass(frozen=True)
class Endpoint:
    """A validated connection string."""

    kind: EndpointKind
    text: str
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None

    def pymavlink_device(self) -> str:
        """The string handed to ``mavutil.mavlink_connection``."""
        if self.kind == "serial":
            assert self.device is not None
            return self.device
        return f"{self.kind}:{self.host}:{self.port}"


def _bad(text: str, why: str) -> ValueError:
    return ValueError(
        f"invalid MAVLink connection string {text!r}: {why}; accepted forms: {ACCEPTED_FORMS}"
    )


def parse_endpoint(text: str) -> Endpoint:
    """Validate a MAVProxy/pymavlink connection string; ValueError names it if invalid."""
    if not isinstance(text, str):
        raise _bad(repr(text), "not a string")
    s = text.strip()
    if not s:
        raise _bad(text, "empty")
    m = _SERIAL_RE.match(s)
    if m:
        baud = int(m.group("baud")) if m.group("baud") else DEFAULT_SERIAL_BAUD
        if baud <= 0:
            raise _bad(text, "baud must be positive")
        return Endpoint(kind="serial", text=text, device=m.group("dev"), baud=baud)
    scheme, sep, rest = s.partition(":")
    if not sep or scheme not in ("udpin", "udpout", "udp", "tcp", "tcpin"):
        raise _bad(text, f"unknown scheme {scheme!r}")
    host, sep, port_s = rest.rpartition(":")
    if not sep or not host or not port_s:
        raise _bad(text, "expected HOST:PORT after the scheme")
    if not _HOST_RE.match(host):
        raise _bad(text, f"bad host {host!r}")
    if not port_s.isdigit() or not 0 < int(port_s) < 65536:
        raise _bad(text, f"bad port {port_s!r} (1..65535)")
    kind: EndpointKind = "udpin" if scheme == "udp" else scheme  # type: ignore[assignment]
    return Endpoint(kind=kind, text=text, host=host, port=int(port_s))


UDP_KINDS = ("udpin", "udpout", "udp", "udpbcast")


# Datagrams read per readiness callback (see "Fairness between links" above): a few, so no
# link is read more than a fraction of a second of telemetry ahead of another (an idle link
# reads one anyway). Measured on a 5 s backlog of 20 Hz telemetry on every link of a
# formation: the followers' worst lead over the leader 0.2 s at 4 a wakeup, 4.95 s at 256.
MAX_READS_PER_WAKEUP = 4


class LinkClosed(ConnectionError):
    """Raised by ``Link.recv`` once the link is closed and its queue is drained."""


@dataclass(frozen=True)
class Received:
    """One accepted incoming message and the local receive time (injected clock)."""

    msg: MAVLinkMessage
    receive_time: float


class _LinkFailed(Exception):
    """Raised out of a datagram's frame walk once Link._fail has run: stop reading."""


@dataclass
class LinkStats:
    """Mutable counters owned by one Link (read them, don't write them)."""

    frames_received: int = 0
    accepted: int = 0
    bad_data: int = 0
    self_echo: int = 0
    filtered_sysid: collections.Counter[int] = field(default_factory=collections.Counter)
    dropped_queue_full: int = 0
    skipped: int = 0  # whole frames of skip_unused ids: recorded, counted, not parsed
    sent: int = 0
    send_errors: int = 0
    disconnects: int = 0


class Recorder(Protocol):
    """What Link needs from a recorder (``recorder.TlogRecorder`` satisfies it)."""

    def record(self, msgbuf: bytes, when: float | None = None) -> None: ...


class Link:
    """One MAVLink connection, non-blocking, driven by the running asyncio loop.

    Usage::

        link = Link("udpin:127.0.0.1:14550", source_system=2, accept_sysids={1, 2})
        await link.start()            # opens the port, registers the reader, heartbeats
        async for rx in link: ...     # rx.msg (pymavlink message), rx.receive_time
        link.send(msg)
        link.close()
    """

    def __init__(
        self,
        endpoint: str | Endpoint,
        *,
        source_system: int,
        source_component: int = DEFAULT_COMPONENT_ID,
        accept_sysids: Iterable[int] | None = None,
        clock: Callable[[], float] = time.monotonic,
        recorder: Recorder | None = None,
        queue_size: int = 4096,
        max_reads_per_wakeup: int = MAX_READS_PER_WAKEUP,
        signing_key: bytes | None = None,
        require_signing: bool = False,
        signing_link_id: int = 0,
    ) -> None:
        self.endpoint = endpoint if isinstance(endpoint, Endpoint) else parse_endpoint(endpoint)
        if not 1 <= source_system <= 255:
            raise ValueError(f"source_system must be 1..255, got {source_system}")
        if not 0 <= source_component <= 255:
            raise ValueError(f"source_component must be 0..255, got {source_component}")
        self.source_system = source_system
        self.source_component = source_component
        self.accept_sysids: frozenset[int] | None = (
            frozenset(accept_sysids) if accept_sysids is not None else None
        )
        self._clock = clock
        self._recorder = recorder
        self._max_reads = max_reads_per_wakeup
        self.stats = LinkStats()
        self._queue: collections.deque[Received] = collections.deque(maxlen=queue_size)
        self._waiter: asyncio.Future[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._conn: Any = None
        self._fd: int | None = None
        self._closed = False
        self._heartbeat_task: asyncio.Task[None] | None = None
        self._listeners: list[Callable[[Received], None]] = []
        self._failure_listeners: list[Callable[[str], None]] = []
        self._skip_ids: frozenset[int] = frozenset()
        self._skip_listener: Callable[[int, int, float], None] | None = None
        self.failure: str | None = None
        # MAVLink 2 encoder/parser for this link (see _mav.py).
        self.mav = mavlink2.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        self.signing = signing_key is not None
        if signing_key is not None:
            signing.configure(
                self.mav, signing_key, require=require_signing, link_id=signing_link_id
            )
        elif require_signing:
            raise ValueError("require_signing needs a signing_key")

    # --- lifecycle -----------------------------------------------------------------
    async def start(self, *, heartbeat_period_s: float | None = 1.0) -> Link:
        """Open the port and start receiving (and heartbeating unless period is None)."""
        if self._conn is not None:
            return self
        self._loop = asyncio.get_running_loop()
        ep = self.endpoint
        kwargs: dict[str, Any] = dict(
            source_system=self.source_system, source_component=self.source_component
        )
        if ep.kind == "serial":
            kwargs["baud"] = ep.baud
        if ep.kind == "tcp":
            # mavtcp connects in its constructor (blocking); keep it off the loop thread.
            self._conn = await self._loop.run_in_executor(
                None, lambda: mavutil.mavlink_connection(ep.pymavlink_device(), **kwargs)
            )
        else:
            try:
                self._conn = mavutil.mavlink_connection(ep.pymavlink_device(), **kwargs)
            except OSError as e:
                # "Address already in use" alone does not say which of several links
                raise OSError(e.errno, f"{ep.text}: {e.strerror or e}") from e
        # Route writes through our MAVLink-2 instance; mavtcpin.recv asks conn.mav for
        # bytes_needed, so the attribute must be a MAVLink object.
        self.mav.file = self._conn
        self._conn.mav = self.mav
        self._register_reader()
        if heartbeat_period_s is not None:
            self.start_heartbeat(heartbeat_period_s)
        return self

    async def __aenter__(self) -> Link:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    def skip_unused(self, msgids: Iterable[int],
                    listener: Callable[[int, int, float], None] | None = None) -> None:
        """Whole, unsigned MAVLink 2 frames of these ids, on a UDP link, are CRC-checked,
        recorded and counted (``stats.skipped``) in their place in the datagram, but not
        parsed by pymavlink nor dispatched; ``listener(sysid, msgid, receive_time)`` hears
        of each one from an accepted system. ArduPilot's default streams are mostly what a
        companion does not read (ATTITUDE, LOCAL_POSITION_NED, VFR_HUD, ...: 60 % of the
        frames of the formation demo). Signed frames are always parsed: their signature is
        checked on every one."""
        self._skip_ids = frozenset(msgids)
        self._skip_listener = listener

    def signing_counters(self) -> dict[str, int]:
        """Frames accepted with a good signature, rejected for a bad one or for none."""
        return signing.counters(self.mav)

    def close(self) -> None:
        """Stop heartbeats, unregister the reader, close the port. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._heartbeat_task is not None:
            self._heartbeat_task.cancel()
            self._heartbeat_task = None
        self._unregister_reader()
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._conn.close()
        self._wake()

    @property
    def closed(self) -> bool:
        return self._closed

    # --- receive -------------------------------------------------------------------
    def add_listener(self, callback: Callable[[Received], None]) -> None:
        """Call ``callback`` synchronously, in the reader, for each accepted message.

        Lowest-latency path (no queue hop); the callback must not block.
        """
        self._listeners.append(callback)

    def add_failure_listener(self, callback: Callable[[str], None]) -> None:
        """Call ``callback(reason)`` once if the link fails on its own: the peer closed a
        stream, the port errored, a listener or the recorder raised in the reader, or the
        heartbeat task died. Without a failure listener such an error is raised as before."""
        self._failure_listeners.append(callback)

    def _fail(self, reason: str, exc: BaseException | None = None) -> None:
        if self.failure is None:
            self.failure = reason
        if not self._failure_listeners:
            if exc is not None:
                raise exc
            return
        for cb in self._failure_listeners:
            cb(reason)

    async def recv(self, timeout: float | None = None) -> Received:
        """Next accepted message. Raises TimeoutError, or LinkClosed once closed+drained."""
        while not self._queue:
            if self._closed:
                raise LinkClosed(f"link {self.endpoint.text!r} is closed")
            loop = asyncio.get_running_loop()
            self._waiter = loop.create_future()
            try:
                async with asyncio.timeout(timeout):
                    await self._waiter
            finally:
                self._waiter = None
        return self._queue.popleft()

    def recv_nowait(self) -> Received | None:
        return self._queue.popleft() if self._queue else None

    def __aiter__(self) -> AsyncIterator[Received]:
        return self._iter()

    async def _iter(self) -> AsyncIterator[Received]:
        while True:
            try:
                yield await self.recv()
            except LinkClosed:
                return

    def _wake(self) -> None:
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    def _register_reader(self) -> None:
        assert self._loop is not None
        fd = self._conn.fd if self._conn.fd is not None else self._conn.port.fileno()
        if fd == self._fd:
            return
        self._unregister_reader()
        self._loop.add_reader(fd, self._on_readable)
        self._fd = fd

    def _unregister_reader(self) -> None:
        if self._fd is not None and self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._fd)
        self._fd = None

    def _on_readable(self) -> None:
        conn = self._conn
        kind = self.endpoint.kind
        for i in range(self._max_reads):
            try:
                data = conn.recv(4096)
            except OSError as e:
                if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                    break
                self._on_disconnect(f"{type(e).__name__}: {e}")
                return
            if not data:
                if i == 0 and kind in ("tcp", "tcpin") and conn.fd == self._fd:
                    # readable but empty on the first read: the peer closed the stream
                    self._on_disconnect("the peer closed the connection")
                    return
                break
            t = self._clock()
            try:
                if self._skip_ids and kind in UDP_KINDS and not self.signing:
                    rest = self._skip_frames(data, t)
                else:
                    rest = data
                if rest:
                    self._parse_dispatch(rest, t)
            except _LinkFailed:
                return
            if kind in UDP_KINDS and self.mav.buf_len():
                # A datagram holds whole frames: what is left is a damaged one. Parse the next
                # datagram from a clean state, or one bad length byte would eat a good frame.
                self.stats.bad_data += 1
                self.mav.buf = bytearray()
                self.mav.buf_index = 0
                self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
            if kind == "tcpin" and conn.fd != self._fd:
                break  # accepted a client: re-register below
        if kind == "tcpin" and not self._closed:
            self._register_reader()

    def _on_disconnect(self, why: str) -> None:
        self.stats.disconnects += 1
        if self.endpoint.kind == "tcpin" and self._conn.port is not None:
            # go back to listening for the next client (mavtcpin keeps the listen socket)
            with contextlib.suppress(Exception):
                self._conn.port.close()
            self._conn.port = None
            self._conn.fd = self._conn.listen.fileno()
            self._register_reader()
            return
        self.close()
        self._fail(f"link {self.endpoint.text} closed: {why}")

    def _skip_frames(self, data: bytes, t: float) -> bytes:
        """Walk the datagram's frames: those of skip_unused ids are handled here, in order;
        the others are parsed and dispatched as they come. Returns what is left after the
        last whole frame (normally nothing), for the parser and its damaged-frame count."""
        n, i, keep = len(data), 0, 0
        skip = self._skip_ids
        while i < n:
            h = header_at(data, i, n)
            if not h:
                break
            if h.msgid in skip and not h.signed:
                if keep < i:
                    self._parse_dispatch(data[keep:i], t)
                try:
                    self._skipped(data[i : i + h.length], h, t)
                except Exception as exc:  # the recorder or the listener: never swallowed
                    self._fail(f"link {self.endpoint.text}: {type(exc).__name__}: {exc}", exc)
                    raise _LinkFailed from exc
                keep = i + h.length
            i += h.length
        return data[keep:] if keep else data

    def _parse_dispatch(self, chunk: bytes, t: float) -> None:
        """Parse `chunk` with pymavlink and dispatch each message (a failure: _LinkFailed)."""
        try:
            msgs = self.mav.parse_buffer(chunk)
        except Exception:  # robust_parsing should prevent this; never kill the loop
            self.stats.bad_data += 1
            return
        try:
            for m in msgs or ():
                self._dispatch(m, t)
        except Exception as exc:  # a listener or the recorder: never swallowed
            self._fail(f"link {self.endpoint.text}: {type(exc).__name__}: {exc}", exc)
            raise _LinkFailed from exc

    def _skipped(self, data: bytes, h: Header, t: float) -> None:
        """One frame of a skip_unused id: what _dispatch does, without the parse."""
        st = self.stats
        if not crc_ok(data, 0, len(data)):
            st.bad_data += 1
            return
        st.frames_received += 1
        st.skipped += 1
        if self._recorder is not None:
            self._recorder.record(data, t)
        if h.sysid == self.source_system and h.compid == self.source_component:
            st.self_echo += 1
            return
        if self.accept_sysids is not None and h.sysid not in self.accept_sysids:
            st.filtered_sysid[h.sysid] += 1
            return
        st.accepted += 1
        if self._skip_listener is not None:
            self._skip_listener(h.sysid, h.msgid, t)

    def _dispatch(self, m: MAVLinkMessage, t: float) -> None:
        st = self.stats
        if m.get_type() == "BAD_DATA":
            st.bad_data += 1
            return
        st.frames_received += 1
        if self._recorder is not None:
            self._recorder.record(m.get_msgbuf(), t)
        src = m.get_srcSystem()
        if src == self.source_system and m.get_srcComponent() == self.source_component:
            st.self_echo += 1  # our own frame reflected by a router/broadcast
            return
        if self.accept_sysids is not None and src not in self.accept_sysids:
            st.filtered_sysid[src] += 1
            return
        st.accepted += 1
        rx = Received(m, t)
        if self._queue.maxlen:  # queue_size=0: listeners only (the service's low-latency path)
            if len(self._queue) == self._queue.maxlen:
                st.dropped_queue_full += 1  # deque drops the oldest: newest data wins
            self._queue.append(rx)
        for cb in self._listeners:
            cb(rx)
        self._wake()

    # --- send ----------------------------------------------------------------------
    def send(self, msg: MAVLinkMessage) -> None:
        """Pack (MAVLink 2, our sysid/compid, next seq) and write; record it."""
        if self._closed or self._conn is None:
            raise LinkClosed(f"link {self.endpoint.text!r} is not open")
        try:
            self.mav.send(msg)
        except OSError:
            self.stats.send_errors += 1
            return
        self.stats.sent += 1
        if self._recorder is not None:
            self._recorder.record(msg.get_msgbuf())

    def heartbeat_message(self) -> MAVLinkMessage:
        """Companion HEARTBEAT: onboard controller, no autopilot, active."""
        return mavlink2.MAVLink_heartbeat_message(
            type=mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot=mavlink2.MAV_AUTOPILOT_INVALID,
            base_mode=0,
            custom_mode=0,
            system_status=mavlink2.MAV_STATE_ACTIVE,
            mavlink_version=3,
        )

    def start_heartbeat(self, period_s: float = 1.0) -> None:
        """Send HEARTBEAT every ``period_s`` (MAVLink heartbeat protocol: 1 Hz)."""
        if self._heartbeat_task is not None:
            return
        self._heartbeat_task = asyncio.get_running_loop().create_task(
            self._heartbeat_loop(period_s), name=f"heartbeat {self.endpoint.text}"
        )

    async def _heartbeat_loop(self, period_s: float) -> None:
        try:
            while not self._closed:
                with contextlib.suppress(LinkClosed):
                    self.send(self.heartbeat_message())
                await asyncio.sleep(period_s)
        except Exception as exc:
            # Without our HEARTBEAT a GCS or MAVProxy drops the companion: say so, loudly.
            self._fail(f"link {self.endpoint.text} heartbeat: {type(exc).__name__}: {exc}", exc)


@dataclass(frozen=True)
class LinkSet:
    """The links for a leader/follower pair; ``shared`` when both are the same Link."""

    leader: Link
    follower: Link
    shared: bool

    def distinct(self) -> tuple[Link, ...]:
        return (self.follower,) if self.shared else (self.follower, self.leader)

    def close(self) -> None:
        for link in self.distinct():
            link.close()


async def open_links(
    leader: str,
    follower: str,
    *,
    leader_sysid: int,
    follower_sysid: int,
    companion_sysid: int | None = None,
    companion_compid: int = DEFAULT_COMPONENT_ID,
    clock: Callable[[], float] = time.monotonic,
    recorder: Recorder | None = None,
    heartbeat_period_s: float | None = 1.0,
    signing_key: bytes | None = None,
    require_signing: bool = False,
    queue_size: int = 4096,
) -> LinkSet:
    """Open one shared link when the strings are identical, else one per vehicle.

    ``companion_sysid`` defaults to ``follower_sysid``: the companion is a component of
    the follower (see module docstring).  Each link only accepts the sysids it serves
    and counts the rest in ``stats.filtered_sysid``.
    """
    ep_l, ep_f = parse_endpoint(leader), parse_endpoint(follower)
    sysid = follower_sysid if companion_sysid is None else companion_sysid
    common: dict[str, Any] = dict(
        source_system=sysid,
        source_component=companion_compid,
        clock=clock,
        recorder=recorder,
        signing_key=signing_key,
        require_signing=require_signing,
        queue_size=queue_size,
    )
    if ep_l.text.strip() == ep_f.text.strip():
        link = Link(ep_f, accept_sysids={leader_sysid, follower_sysid}, **common)
        await link.start(heartbeat_period_s=heartbeat_period_s)
        return LinkSet(leader=link, follower=link, shared=True)
    fl = Link(ep_f, accept_sysids={follower_sysid}, signing_link_id=0, **common)
    ll = Link(ep_l, accept_sysids={leader_sysid}, signing_link_id=1, **common)
    await fl.start(heartbeat_period_s=heartbeat_period_s)
    try:
        await ll.start(heartbeat_period_s=heartbeat_period_s)
    except BaseException:
        fl.close()
        raise
    return LinkSet(leader=ll, follower=fl, shared=False)
