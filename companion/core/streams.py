"""Stream rates the service can trust: measured per vehicle and message, re-asserted when
they fall. Pure: telemetry times in, requests and notices out; the service does the I/O.

Why an interval asked once does not hold. ArduPilot keeps one interval per message, grouped in
streams (SRx_POSITION, SRx_EXTRA3, ...). A REQUEST_DATA_STREAM from any client resets every
interval of the group it names (GCS_MAVLINK::handle_request_data_stream ->
initialise_message_intervals_for_stream, GCS_Common.cpp), and MAVProxy sends one for all
streams (its `streamrate`, 4 Hz by default) on connect and again every 15 s. A companion behind
MAVProxy that asked for 20 Hz positions with MAV_CMD_SET_MESSAGE_INTERVAL silently drops to
4 Hz. So: measure what arrives, ask again when it falls below what was asked, and say so when
it cannot be held.

Timing rules, and why:
- The rate is counted on the telemetry timeline (the service's clock), so 20 Hz means 20 per
  telemetry second also against the stub at 20x.
- A request is judged only after a full window has passed since it was sent: the window
  still holds samples from before it.
- Three failed re-requests in a row (about 3 windows) make a warning; recovery is reported too.
- A request the vehicle refuses (DENIED, UNSUPPORTED, FAILED) is not repeated: the warning
  names the result, and the service runs on whatever rate arrives.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

LOW_FRACTION = 0.8  # below this fraction of the asked rate the stream is "low"
REASSERT_LIMIT = 3  # failed re-requests in a row before the warning
MIN_WINDOW_S = 2.0
MIN_SAMPLES_PER_WINDOW = 4


class RateMeter:
    """Messages per telemetry second over a sliding window."""

    def __init__(self, window: float = MIN_WINDOW_S) -> None:
        self.window = window
        self._times: deque[float] = deque()
        self.first: float | None = None
        self.count = 0

    def add(self, t: float) -> None:
        if self.first is None:
            self.first = t
        self.count += 1
        times = self._times
        if times and t < times[-1]:
            t = times[-1]  # a reordered datagram counts, at the newest time
        times.append(t)
        cut = t - self.window
        while times and times[0] <= cut:
            times.popleft()

    def rate(self, now: float) -> float | None:
        """None until a whole window has been observed."""
        if self.first is None or now - self.first < self.window:
            return None
        cut = now - self.window
        times = self._times
        while times and times[0] <= cut:
            times.popleft()
        return len(times) / self.window


@dataclass(frozen=True)
class StreamTarget:
    """One message we ask a vehicle for."""

    who: str  # "leader" or "follower"
    sysid: int
    msgid: int
    name: str  # MAVLink message name, as telemetry reports it
    rate_hz: float

    @property
    def interval_us(self) -> int:
        return int(round(1e6 / self.rate_hz))

    @property
    def window(self) -> float:
        return max(MIN_WINDOW_S, MIN_SAMPLES_PER_WINDOW / self.rate_hz)


@dataclass(frozen=True)
class Request:
    """Send MAV_CMD_SET_MESSAGE_INTERVAL for `target` now."""

    target: StreamTarget
    reason: str


@dataclass(frozen=True)
class StreamNotice:
    target: StreamTarget
    severity: str  # "info" or "warning"
    text: str


@dataclass
class _Stream:
    target: StreamTarget
    meter: RateMeter
    asked_at: float | None = None
    requests: int = 0
    failed_in_a_row: int = 0
    warned: bool = False
    refused: str | None = None
    ack: str | None = None
    low_episodes: int = 0


@dataclass
class StreamKeeper:
    targets: tuple[StreamTarget, ...]
    _streams: dict[tuple[int, str], _Stream] = field(init=False)

    def __post_init__(self) -> None:
        self._streams = {
            (t.sysid, t.name): _Stream(t, RateMeter(t.window)) for t in self.targets
        }

    def observe(self, sysid: int, name: str, t: float) -> None:
        s = self._streams.get((sysid, name))
        if s is not None:
            s.meter.add(t)

    def acked(self, target: StreamTarget, result: str) -> list[StreamNotice]:
        """The COMMAND_ACK result name for a request ("ACCEPTED", ..., or "TIMEOUT")."""
        s = self._streams[(target.sysid, target.name)]
        s.ack = result
        if result in ("DENIED", "UNSUPPORTED", "FAILED") and s.refused is None:
            s.refused = result
            return [
                StreamNotice(
                    target,
                    "warning",
                    f"{target.who} refused {target.rate_hz:g} Hz {target.name}: {result}",
                )
            ]
        return []

    def due(self, now: float, heard: set[int] | frozenset[int]) -> list[Request | StreamNotice]:
        """What to do at telemetry time `now`, given the systems heard so far (a request sent
        before its target is heard is lost: pymavlink's udpin drops writes to an unknown peer)."""
        out: list[Request | StreamNotice] = []
        for s in self._streams.values():
            t = s.target
            if t.sysid not in heard or s.refused is not None:
                continue
            if s.asked_at is None:
                s.asked_at, s.requests = now, s.requests + 1
                out.append(Request(t, "first request"))
                continue
            if now - s.asked_at < t.window:
                continue  # the window still holds samples from before the request
            rate = s.meter.rate(now)
            if rate is None:
                continue
            # One sample of counting quantisation allowed: a 1 Hz stream shows 3 or 4 in 4 s.
            if rate * t.window >= LOW_FRACTION * t.rate_hz * t.window - 1.0:
                if s.failed_in_a_row and s.warned:
                    out.append(
                        StreamNotice(t, "info", f"{t.who} {t.name} back at {rate:.1f} Hz")
                    )
                s.failed_in_a_row, s.warned = 0, False
                continue
            if s.failed_in_a_row == 0:
                s.low_episodes += 1
            s.failed_in_a_row += 1
            if s.failed_in_a_row > REASSERT_LIMIT and not s.warned:
                s.warned = True
                out.append(
                    StreamNotice(
                        t,
                        "warning",
                        f"cannot hold {t.rate_hz:g} Hz {t.name} from the {t.who}: "
                        f"{rate:.1f} Hz after {REASSERT_LIMIT} re-requests",
                    )
                )
            s.asked_at, s.requests = now, s.requests + 1
            out.append(Request(t, f"measured {rate:.1f} Hz < {t.rate_hz:g} Hz asked"))
        return out

    def rate(self, who: str, name: str, now: float) -> float | None:
        for s in self._streams.values():
            if s.target.who == who and s.target.name == name:
                return s.meter.rate(now)
        return None

    def report(self, now: float) -> dict[str, dict[str, dict]]:
        out: dict[str, dict[str, dict]] = {}
        for s in self._streams.values():
            t = s.target
            out.setdefault(t.who, {})[t.name] = {
                "requested_hz": t.rate_hz,
                "measured_hz": s.meter.rate(now),
                "received": s.meter.count,
                "requests": s.requests,
                "low_episodes": s.low_episodes,
                "held": not s.warned and s.refused is None,
                "ack": s.ack,
            }
        return out


@dataclass
class RateTable:
    """Every message type's rate per system, for the summary (nothing is decided on it)."""

    window: float = 5.0
    _meters: dict[tuple[int, str], RateMeter] = field(default_factory=dict)

    def observe(self, sysid: int, name: str, t: float) -> None:
        m = self._meters.get((sysid, name))
        if m is None:
            m = self._meters[(sysid, name)] = RateMeter(self.window)
        m.add(t)

    def report(self, now: float, names: dict[int, str]) -> dict[str, dict[str, float | None]]:
        out: dict[str, dict[str, float | None]] = {}
        for (sysid, name), m in sorted(self._meters.items()):
            r = m.rate(now)
            out.setdefault(names.get(sysid, str(sysid)), {})[name] = (
                None if r is None else round(r, 2)
            )
        return out


class LagMeter:
    """How old telemetry is when it arrives, from MAVLink TIMESYNC round trips.

    The companion sends TIMESYNC(tc1 = 0, ts1 = its clock); ArduPilot and PX4 answer with their
    own clock in tc1 and ts1 echoed (GCS_MAVLINK::handle_timesync, GCS_Common.cpp). Half the
    round trip is the one-way lag (the usual symmetric-path assumption, as in NTP and PX4's
    Timesync), in local seconds; times the telemetry clock's rate it is telemetry seconds, what
    the guidance loop feels (0.15 s of wall lag through a router is 3 s of flight at 20x).
    The lag is the smallest of the last `keep` round trips: one late reply (a GC pause, a
    scheduler hiccup) is not a lagging link, but a queue that builds up shows in all of them.
    """

    def __init__(self, keep: int = 3, pending_limit: int = 32) -> None:
        self._keep = keep
        self._pending: deque[tuple[int, float]] = deque(maxlen=pending_limit)
        self._rtts: deque[float] = deque(maxlen=keep)
        self.replies = 0
        self.max_rtt = 0.0

    def sent(self, ts1: int, local: float) -> None:
        self._pending.append((ts1, local))

    def reply(self, ts1: int, local: float) -> float | None:
        """A TIMESYNC answer echoing ts1; returns the round trip (local s) if it was ours."""
        for i, (sent_ts1, sent_local) in enumerate(self._pending):
            if sent_ts1 == ts1:
                del self._pending[i]
                rtt = max(local - sent_local, 0.0)
                self._rtts.append(rtt)
                self.replies += 1
                self.max_rtt = max(self.max_rtt, rtt)
                return rtt
        return None

    def unanswered_since(self) -> float | None:
        """Local time of the oldest request still unanswered (a link that stopped answering)."""
        return self._pending[0][1] if self._pending else None

    def lag(self, rate: float) -> float | None:
        """One-way lag in telemetry seconds, or None before a full set of replies."""
        if len(self._rtts) < self._keep:
            return None
        return min(self._rtts) / 2.0 * rate

    def forget_older_than(self, local: float) -> None:
        while self._pending and self._pending[0][1] < local:
            self._pending.popleft()
