"""The leader's state from its telemetry: a non-manoeuvring leader is a line, so fit one.

A least-squares line through the recent fixes (position against telemetry time) gives the
position and ground velocity at any time with the GPS quantisation (1e-7 deg, about 1 cm)
averaged out; each fix keeps its own timestamp, so a late or reordered datagram lands where it
belongs in time and never moves the estimate backwards.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple


@dataclass(frozen=True)
class Fix:
    """One position report in the local NED frame, stamped on the master timeline."""

    time: float
    north: float
    east: float
    down: float
    v_north: float
    v_east: float
    v_down: float = 0.0


class LineEstimate(NamedTuple):
    """A named tuple, not a frozen dataclass: built on every guidance tick, and a tuple is
    three times cheaper to make (an immutable value all the same)."""

    time: float  # the estimate is for this instant
    north: float
    east: float
    down: float
    v_north: float
    v_east: float
    latest_fix: float  # time of the newest fix used

    @property
    def speed(self) -> float:
        return math.hypot(self.v_north, self.v_east)

    @property
    def course(self) -> float:
        """rad, clockwise from North."""
        return math.atan2(self.v_east, self.v_north)


def _from_fix(last: Fix, at: float) -> LineEstimate:
    """Too few fixes for a line: extrapolate the newest with its own velocity."""
    dt = at - last.time
    return LineEstimate(at, last.north + last.v_north * dt, last.east + last.v_east * dt,
                        last.down, last.v_north, last.v_east, last.time)


class LineFit:
    """Fixes within `window` seconds of the newest; a line fitted on demand.

    The least-squares sums are kept running (about a reference time, rebuilt exactly every
    REBASE changes so rounding cannot accumulate), so adding an in-order fix and estimating
    are O(1): this runs on every telemetry sample of the guidance tick.
    """

    REBASE = 256

    def __init__(self, window: float = 2.0, max_fixes: int = 400) -> None:
        self.window = window
        self._fixes: deque[Fix] = deque(maxlen=max_fixes)
        self._ref = 0.0
        self._changes = 0
        self._zero()

    def _zero(self) -> None:
        self._st = self._stt = self._sn = self._se = self._sd = self._stn = self._ste = 0.0

    def _acc(self, f: Fix, sign: float) -> None:
        t = f.time - self._ref
        self._st += sign * t
        self._stt += sign * t * t
        self._sn += sign * f.north
        self._se += sign * f.east
        self._sd += sign * f.down
        self._stn += sign * t * f.north
        self._ste += sign * t * f.east

    def _rebuild(self) -> None:
        self._ref = self._fixes[-1].time if self._fixes else 0.0
        self._zero()
        for f in self._fixes:
            self._acc(f, 1.0)
        self._changes = 0

    def __len__(self) -> int:
        return len(self._fixes)

    @property
    def latest(self) -> Fix | None:
        return self._fixes[-1] if self._fixes else None

    def add(self, fix: Fix) -> bool:
        """Insert in time order; a duplicate or a fix older than the window is dropped."""
        fixes = self._fixes
        if fixes:
            newest = fixes[-1].time
            if fix.time < newest - self.window:
                return False
            if fix.time > newest + 1e-9:  # the usual case: in order
                if len(fixes) == fixes.maxlen:
                    self._acc(fixes[0], -1.0)
                fixes.append(fix)
                self._acc(fix, 1.0)
                self._changes += 1
            else:  # late, reordered or duplicated: rare, so the slow path is fine
                if any(abs(f.time - fix.time) < 1e-9 for f in fixes):
                    return False
                items = sorted([*fixes, fix], key=lambda f: f.time)
                fixes.clear()
                fixes.extend(items)
                self._changes = self.REBASE
        else:
            fixes.append(fix)
            self._rebuild()
        cut = fixes[-1].time - self.window
        while fixes and fixes[0].time < cut:
            self._acc(fixes.popleft(), -1.0)
            self._changes += 1
        if self._changes >= self.REBASE:
            self._rebuild()
        return True

    def clear(self) -> None:
        self._fixes.clear()
        self._rebuild()

    def estimate(self, at: float) -> LineEstimate | None:
        """Position and velocity at `at` from the fitted line (extrapolated past the newest fix:
        dead reckoning at the last course and speed)."""
        n = len(self._fixes)
        if n == 0:
            return None
        last = self._fixes[-1]
        if n < 3 or last.time - self._fixes[0].time < 0.2:
            return _from_fix(last, at)
        # The sums are about self._ref; shift them to t0 = newest fix: t' = t - d.
        d = last.time - self._ref
        st = self._st - n * d
        stt = self._stt - 2.0 * d * self._st + n * d * d
        stn = self._stn - d * self._sn
        ste = self._ste - d * self._se
        sn, se = self._sn, self._se
        det = n * stt - st * st
        if det <= 0.0:
            return _from_fix(last, at)
        vn = (n * stn - st * sn) / det
        ve = (n * ste - st * se) / det
        n0 = (sn - vn * st) / n
        e0 = (se - ve * st) / n
        dt = at - last.time
        return LineEstimate(at, n0 + vn * dt, e0 + ve * dt, self._sd / n, vn, ve, last.time)
