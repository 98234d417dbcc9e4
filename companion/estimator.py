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


@dataclass(frozen=True)
class LineEstimate:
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


class LineFit:
    """Fixes within `window` seconds of the newest; a line fitted on demand."""

    def __init__(self, window: float = 2.0, max_fixes: int = 400) -> None:
        self.window = window
        self._fixes: deque[Fix] = deque(maxlen=max_fixes)

    def __len__(self) -> int:
        return len(self._fixes)

    @property
    def latest(self) -> Fix | None:
        return self._fixes[-1] if self._fixes else None

    def add(self, fix: Fix) -> bool:
        """Insert in time order; a duplicate or a fix older than the window is dropped."""
        if self._fixes:
            newest = self._fixes[-1].time
            if fix.time < newest - self.window:
                return False
            if any(abs(f.time - fix.time) < 1e-9 for f in self._fixes):
                return False
            if fix.time < newest:
                items = sorted([*self._fixes, fix], key=lambda f: f.time)
                self._fixes.clear()
                self._fixes.extend(items)
            else:
                self._fixes.append(fix)
        else:
            self._fixes.append(fix)
        cut = self._fixes[-1].time - self.window
        while self._fixes and self._fixes[0].time < cut:
            self._fixes.popleft()
        return True

    def clear(self) -> None:
        self._fixes.clear()

    def estimate(self, at: float) -> LineEstimate | None:
        """Position and velocity at `at` from the fitted line (extrapolated past the newest fix:
        dead reckoning at the last course and speed)."""
        n = len(self._fixes)
        if n == 0:
            return None
        last = self._fixes[-1]
        if n < 3 or last.time - self._fixes[0].time < 0.2:
            dt = at - last.time
            return LineEstimate(
                at,
                last.north + last.v_north * dt,
                last.east + last.v_east * dt,
                last.down,
                last.v_north,
                last.v_east,
                last.time,
            )
        t0 = last.time
        st = sn = se = sd = stt = stn = ste = 0.0
        for f in self._fixes:
            t = f.time - t0
            st += t
            stt += t * t
            sn += f.north
            se += f.east
            sd += f.down
            stn += t * f.north
            ste += t * f.east
        det = n * stt - st * st
        vn = (n * stn - st * sn) / det
        ve = (n * ste - st * se) / det
        n0 = (sn - vn * st) / n
        e0 = (se - ve * st) / n
        dt = at - t0
        return LineEstimate(at, n0 + vn * dt, e0 + ve * dt, sd / n, vn, ve, last.time)
