"""The one clock: telemetry time.

The follower's own `time_boot_ms` is the master timeline (it is the vehicle being commanded).
Other sources (the leader) are mapped onto it by a minimum-latency offset filter, and the
local monotonic clock is used only to *estimate* telemetry time between samples (for
watchdogs), with the rate of telemetry time per local second learnt from the samples. That is
what lets the same service run unchanged against the stub at 20x: nothing here assumes one
telemetry second is one wall second.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

# What the clock learns is kept over telemetry time, one sample a bucket, not over a count of
# samples: against the stub at 20x, 64 samples at 20 Hz are 0.16 s of wall time, shorter than
# one scheduling stall of a loaded host, after which every link's backlog is read in a burst,
# each datagram late by up to the stall. Learnt over 64 samples the rate came out near 2000
# after a 0.2 s stall, the watchdog's time ran tens of seconds ahead (a silent follower ticked
# alone found the leader lost), and a follower not yet tied through SYSTEM_TIME was mapped
# seconds ahead of its time (tests/fleet/test_fleet_clock.py).
#
# The rate is the lesser of two such lines': one over RATE_BUCKETS (immune to any stall shorter
# than about half of it) and one over the last PACE_BUCKETS (a sped-up stub starved of the CPU
# runs below its pace for a while, and the TIMESYNC lag and the watchdog want its present pace,
# not the long-run one). A burst can only raise the short line's slope, a slower source only
# lower it; the lesser never runs the watchdog's time ahead of the vehicles'.
BUCKET_S = 1.0  # s of telemetry one kept sample stands for
RATE_BUCKETS = 128  # kept for the rate: 2 min of telemetry (6.4 s of wall time at 20x)
PACE_BUCKETS = 6  # the recent pace: the last 6 s of telemetry (0.3 s of wall time at 20x)
OFFSET_BUCKETS = 32  # kept for each source's least offset: 32 s (1.6 s of wall time at 20x)


@dataclass(frozen=True)
class ClockSample:
    telemetry: float  # s, master timeline
    local: float  # s, local monotonic at receipt


def _cross(o: ClockSample, a: ClockSample, b: ClockSample) -> float:
    return (a.telemetry - o.telemetry) * (b.local - o.local) - (a.local - o.local) * (
        b.telemetry - o.telemetry)


def support_line(points: list[ClockSample]) -> tuple[ClockSample, float] | None:
    """The line local = L_p + (telemetry - T_p) / rate below every point that is closest to
    them in sum, as (p, rate): the clock-skew estimate of Moon, Skelly and Towsley (IEEE
    INFOCOM 1999, linear programming over one-way delays). Every datagram is read after it is
    sent, so each point lies on or above the line of zero delay; the lowest line under all of
    them is an edge of their lower convex hull, the one over the mean telemetry time. Points
    read late in a burst lie above the hull and move neither the line nor its rate. `points`
    in telemetry order; None with fewer than two."""
    if len(points) < 2:
        return None
    hull: list[ClockSample] = []
    for p in points:  # Andrew's monotone chain, lower half
        while len(hull) >= 2 and _cross(hull[-2], hull[-1], p) <= 0.0:
            hull.pop()
        hull.append(p)
    mean = sum(p.telemetry for p in points) / len(points)
    i = 1
    while i < len(hull) - 1 and hull[i].telemetry < mean:
        i += 1  # the hull's edge over the mean: hull[i - 1] to hull[i]
    a, b = hull[i - 1], hull[i]
    dl = b.local - a.local
    if dl <= 1e-9:
        return None
    return a, max((b.telemetry - a.telemetry) / dl, 1e-3)


class TelemetryClock:
    """Master timeline from the follower's samples; offsets for every other source."""

    def __init__(self, window: int = 64) -> None:
        self._master: deque[ClockSample] = deque(maxlen=window)
        # (bucket, least offset in it) per source: the least-delay filter of to_master
        self._offsets: dict[str, deque[list]] = {}
        self._unix: dict[str, float] = {}  # source -> unix time minus boot time
        self._window = window
        # The least-delay master sample of each finished bucket, and of the current one.
        self._kept: deque[ClockSample] = deque(maxlen=RATE_BUCKETS)
        self._bucket: tuple[int, ClockSample] | None = None
        self._line: tuple[ClockSample, float] | None = None  # support_line(self._kept)
        self._rate: float | None = None  # the lesser of the long and the recent line's rates

    @property
    def started(self) -> bool:
        return bool(self._master)

    def observe_master(self, telemetry: float, local: float) -> None:
        if self._master and telemetry < self._master[-1].telemetry:
            # A vehicle reboot or a reordered datagram: time never runs backwards here.
            if self._master[-1].telemetry - telemetry > 5.0:
                self._master.clear()
                self._offsets.clear()
                self._kept.clear()
                self._bucket, self._line, self._rate = None, None, None
            else:
                return
        sample = ClockSample(telemetry, local)
        self._master.append(sample)
        bucket = math.floor(telemetry / BUCKET_S)
        if self._bucket is None or bucket != self._bucket[0]:
            if self._bucket is not None:
                # A finished bucket: learn the line again (once a bucket, O(RATE_BUCKETS)).
                self._kept.append(self._bucket[1])
                kept = list(self._kept)
                self._line = support_line(kept)
                pace = support_line(kept[-PACE_BUCKETS:])
                if self._line is not None:
                    self._rate = self._line[1] if pace is None else min(self._line[1], pace[1])
            self._bucket = (bucket, sample)
        elif self._rate is not None:
            kept = self._bucket[1]
            r = self._rate
            if local - telemetry / r < kept.local - kept.telemetry / r:
                self._bucket = (bucket, sample)  # received less late than the one kept

    @property
    def last_local(self) -> float:
        """Local time of the newest master sample (-inf before any)."""
        return self._master[-1].local if self._master else float("-inf")

    def rate(self) -> float:
        """Telemetry seconds per local second (1 in flight, the speed-up against the stub):
        the lesser of the support lines' once two buckets are finished (support_line), until
        then the first and last of the recent samples."""
        if self._rate is not None:
            return self._rate
        if len(self._master) < 2:
            return 1.0
        first, last = self._master[0], self._master[-1]
        dl = last.local - first.local
        if dl <= 1e-3:
            return 1.0
        return max((last.telemetry - first.telemetry) / dl, 1e-3)

    def now(self, local: float) -> float:
        """Telemetry time now, extrapolated from the latest master sample."""
        if not self._master:
            return 0.0
        last = self._master[-1]
        return last.telemetry + max(local - last.local, 0.0) * self.rate()

    def _upper_now(self, local: float) -> float:
        """The master's time at `local`, no earlier than it can be: `now`, or the support line
        (the time of a datagram sent then and read at once), whichever is later. `now` alone
        is behind by the latest master sample's own delay, by a whole stall when the master's
        backlog is read just after another source's fresh datagram; an offset learnt from it
        would be too small, and the least-offset filter keeps the least. (Against a stub that
        lags its own pace the line is ahead of the stub's time: the filter's least offset is
        then that of a moment without the lag.)"""
        t = self.now(local)
        if self._line is not None:
            p, rate = self._line
            t = max(t, p.telemetry + (local - p.local) * rate)
        return t

    def observe_unix(self, source: str, boot: float, unix: float) -> None:
        """A SYSTEM_TIME pair (boot time, UNIX time) of `source` ("master" for the follower)."""
        self._unix[source] = unix - boot

    def tied(self, source: str) -> bool:
        """True when `source` and the master are tied through SYSTEM_TIME."""
        return source in self._unix and "master" in self._unix

    def to_master(self, source: str, telemetry: float, local: float) -> float:
        """Map a source's own timestamp onto the master timeline.

        With SYSTEM_TIME from both vehicles (GPS time on ArduPilot) the boot clocks are tied
        through UNIX time exactly. Otherwise: offset = min over recent samples of
        (master_now_at_receipt - source_time), the sample with the least transport delay
        giving the tightest bound, as in NTP's clock filter.
        """
        if not self._master:
            return telemetry
        if source in self._unix and "master" in self._unix:
            return telemetry + self._unix[source] - self._unix["master"]
        offsets = self._offsets.setdefault(source, deque(maxlen=OFFSET_BUCKETS))
        offset = self._upper_now(local) - telemetry
        bucket = math.floor(telemetry / BUCKET_S)
        if offsets and offsets[-1][0] == bucket:
            if offset < offsets[-1][1]:
                offsets[-1][1] = offset
        else:
            offsets.append([bucket, offset])
        return telemetry + min(o for _, o in offsets)
