"""The one clock: telemetry time.

The follower's own `time_boot_ms` is the master timeline (it is the vehicle being commanded).
Other sources (the leader) are mapped onto it by a minimum-latency offset filter, and the
local monotonic clock is used only to *estimate* telemetry time between samples (for
watchdogs), with the rate of telemetry time per local second learnt from the samples. That is
what lets the same service run unchanged against the stub at 20x: nothing here assumes one
telemetry second is one wall second.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class ClockSample:
    telemetry: float  # s, master timeline
    local: float  # s, local monotonic at receipt


class TelemetryClock:
    """Master timeline from the follower's samples; offsets for every other source."""

    def __init__(self, window: int = 64) -> None:
        self._master: deque[ClockSample] = deque(maxlen=window)
        self._offsets: dict[str, deque[float]] = {}
        self._unix: dict[str, float] = {}  # source -> unix time minus boot time
        self._window = window

    @property
    def started(self) -> bool:
        return bool(self._master)

    def observe_master(self, telemetry: float, local: float) -> None:
        if self._master and telemetry < self._master[-1].telemetry:
            # A vehicle reboot or a reordered datagram: time never runs backwards here.
            if self._master[-1].telemetry - telemetry > 5.0:
                self._master.clear()
                self._offsets.clear()
            else:
                return
        self._master.append(ClockSample(telemetry, local))

    @property
    def last_local(self) -> float:
        """Local time of the newest master sample (-inf before any)."""
        return self._master[-1].local if self._master else float("-inf")

    def rate(self) -> float:
        """Telemetry seconds per local second (1 in flight, the speed-up against the stub)."""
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
        offsets = self._offsets.setdefault(source, deque(maxlen=self._window))
        offsets.append(self.now(local) - telemetry)
        return telemetry + min(offsets)
