"""Unions of closed intervals on the real line, for feasible k and engagement-time sets [53]-[54].

An interval is (lo, hi) with hi = math.inf for "no upper bound". Sets are kept as sorted,
disjoint tuples so that equality, printing and JSON are canonical.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

Interval = tuple[float, float]


@dataclass(frozen=True)
class IntervalSet:
    """A finite union of closed intervals [lo, hi] (hi may be +inf)."""

    intervals: tuple[Interval, ...] = ()

    @staticmethod
    def of(pieces: Iterable[Interval]) -> IntervalSet:
        spans = sorted((lo, hi) for lo, hi in pieces if hi >= lo and not math.isinf(lo))
        merged: list[Interval] = []
        for lo, hi in spans:
            if merged and lo <= merged[-1][1]:
                merged[-1] = (merged[-1][0], max(merged[-1][1], hi))
            else:
                merged.append((lo, hi))
        return IntervalSet(tuple(merged))

    @staticmethod
    def from_(lo: float) -> IntervalSet:
        return IntervalSet(((lo, math.inf),))

    @property
    def empty(self) -> bool:
        return not self.intervals

    def __contains__(self, value: float) -> bool:
        return any(lo <= value <= hi for lo, hi in self.intervals)

    def contains(self, value: float, rel_tol: float = 1e-9) -> bool:
        """Membership up to rounding at a closed end (the ends come from root finding)."""
        tol = rel_tol * max(1.0, abs(value))
        return any(lo - tol <= value <= hi + tol for lo, hi in self.intervals)

    def intersect(self, other: IntervalSet) -> IntervalSet:
        out: list[Interval] = []
        for a_lo, a_hi in self.intervals:
            for b_lo, b_hi in other.intervals:
                lo, hi = max(a_lo, b_lo), min(a_hi, b_hi)
                if hi >= lo:
                    out.append((lo, hi))
        return IntervalSet.of(out)

    def map_monotone(self, f: Callable[[float], float]) -> IntervalSet:
        """Image under an increasing function (f(inf) is taken as inf)."""
        return IntervalSet.of(
            (f(lo), math.inf if math.isinf(hi) else f(hi)) for lo, hi in self.intervals
        )

    @property
    def lower(self) -> float:
        return self.intervals[0][0] if self.intervals else math.nan

    def nearest(self, value: float) -> float:
        """The member closest to value (value itself when it is a member)."""
        best, dist = math.nan, math.inf
        for lo, hi in self.intervals:
            candidate = min(max(value, lo), hi)
            if abs(candidate - value) < dist:
                best, dist = candidate, abs(candidate - value)
        return best

    def to_json(self) -> list[list[float | None]]:
        """[[lo, hi], ...] with null for +inf, as interfaces.md asks."""
        return [[lo, None if math.isinf(hi) else hi] for lo, hi in self.intervals]

    def describe(self, unit: str = "") -> str:
        if not self.intervals:
            return "(empty)"
        parts = []
        for lo, hi in self.intervals:
            hi_s = "inf" if math.isinf(hi) else f"{hi:.3f}{unit}"
            parts.append(
                f"[{lo:.3f}{unit}, {hi_s})" if math.isinf(hi) else f"[{lo:.3f}{unit}, {hi_s}]"
            )
        return " U ".join(parts)
