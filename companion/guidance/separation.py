"""Separation of a formation's vehicles over sampled trajectories (guidance.md section 11).

A pure function of positions at common time samples: which pair came closest, when, where and
how close, and when each pair first breached the limit. It serves the planner (over the
planned ideal trajectories), the offline simulation (over the simulated tracks) and the live
monitor (over one telemetry instant: a single sample per vehicle).

Like Skybrush Studio's safety check (studio-blender, sbstudio/model/safety_check.py:
`SafetyCheckResult.closest_pair` and `min_distance`), the answer names the closest pair; unlike
it, every pair's own minimum and first breach are kept, so that a refusal can name the
binding pair and a flight report can list them all.

Positions are planar (x, y) in one common frame, metres; altitude is outside the method.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Track:
    """One vehicle's positions at the common sample times (arrays of equal length)."""

    name: str
    x: np.ndarray
    y: np.ndarray


@dataclass(frozen=True)
class PairSeparation:
    """A pair's closest approach: distance (m), time (s), place (midpoint, m), first breach."""

    a: str
    b: str
    distance: float
    time: float
    x: float
    y: float
    first_breach: float | None  # first sample time below the limit; None if never

    @property
    def pair(self) -> tuple[str, str]:
        return (self.a, self.b)

    def describe(self) -> str:
        return (
            f"{self.a} and {self.b} come within {self.distance:.2f} m at t = {self.time:.2f} s "
            f"near ({self.x:.1f}, {self.y:.1f}) m"
        )


@dataclass(frozen=True)
class SeparationReport:
    """Every pair's closest approach against the limit `min_separation`."""

    pairs: tuple[PairSeparation, ...]
    min_separation: float

    @property
    def closest(self) -> PairSeparation | None:
        return min(self.pairs, key=lambda p: p.distance) if self.pairs else None

    @property
    def distance(self) -> float:
        """The smallest separation of any pair (inf with fewer than two vehicles)."""
        c = self.closest
        return math.inf if c is None else c.distance

    @property
    def ok(self) -> bool:
        return self.distance >= self.min_separation

    @property
    def breaches(self) -> tuple[PairSeparation, ...]:
        """The pairs below the limit, closest first."""
        return tuple(
            sorted(
                (p for p in self.pairs if p.distance < self.min_separation),
                key=lambda p: p.distance,
            )
        )

    def to_json(self) -> dict:
        c = self.closest
        return {
            "distance": None if c is None else c.distance,
            "pair": None if c is None else [c.a, c.b],
            "time": None if c is None else c.time,
            "place": None if c is None else [c.x, c.y],
            "limit": self.min_separation,
            "ok": self.ok,
            "pairs": [
                {
                    "pair": [p.a, p.b],
                    "distance": p.distance,
                    "time": p.time,
                    "place": [p.x, p.y],
                    "first_breach": p.first_breach,
                }
                for p in self.pairs
            ],
        }


def pair_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (i, j), i < j, of every unordered pair of n vehicles."""
    i, j = np.triu_indices(n, k=1)
    return i, j


def pair_distances(tracks: Sequence[Track]) -> np.ndarray:
    """Distance of every pair (rows in pair_indices order) at every sample: shape (pairs, n)."""
    x = np.vstack([np.asarray(tr.x, dtype=float) for tr in tracks])
    y = np.vstack([np.asarray(tr.y, dtype=float) for tr in tracks])
    i, j = pair_indices(len(tracks))
    return np.hypot(x[i] - x[j], y[i] - y[j])


def _refine(t: np.ndarray, d2: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row's minimum of a sampled smooth d^2 near its sample k, by the parabola through
    three samples around it (all rows at once). Returns (time, d^2) per row.

    The stencil is k-1, k, k+1, moved inward at the ends of the samples (a minimum between the
    first two samples shows as k = 0). The vertex is used only where the parabola is convex,
    kept inside the stencil, and never above the sampled minimum: sampled distances bound the
    true minimum from above, the parabola only tightens that bound.
    """
    n = len(t)
    rows = np.arange(d2.shape[0])
    f_min, t_min = d2[rows, k], t[k]
    if n < 3:
        return t_min, f_min
    c = np.clip(k, 1, n - 2)
    t0, t1, t2 = t[c - 1], t[c], t[c + 1]
    f0, f1, f2 = d2[rows, c - 1], d2[rows, c], d2[rows, c + 1]
    # Newton form: p(s) = f0 + g01 (s - t0) + h (s - t0)(s - t1), h the second divided difference
    g01 = (f1 - f0) / (t1 - t0)
    g12 = (f2 - f1) / (t2 - t1)
    h = (g12 - g01) / (t2 - t0)
    convex = h > 0.0
    safe_h = np.where(convex, h, 1.0)
    tv = np.clip(0.5 * (t0 + t1) - g01 / (2.0 * safe_h), t0, t2)
    fv = f0 + g01 * (tv - t0) + h * (tv - t0) * (tv - t1)
    use = convex & (fv < f_min)
    return np.where(use, tv, t_min), np.where(use, np.maximum(fv, 0.0), f_min)


def _midpoint_at(
    t: np.ndarray, v: np.ndarray, ii: np.ndarray, jj: np.ndarray, tv: np.ndarray
) -> np.ndarray:
    """Pair p's midpoint coordinate 0.5 (v[ii[p]] + v[jj[p]]) linearly interpolated at tv[p]
    (only the two samples around each time are touched, not whole rows)."""
    n = len(t)
    if n == 1:
        return 0.5 * (v[ii, 0] + v[jj, 0])
    j = np.clip(np.searchsorted(t, tv, side="right") - 1, 0, n - 2)
    span = t[j + 1] - t[j]
    w = np.where(span > 0.0, (tv - t[j]) / np.where(span > 0.0, span, 1.0), 0.0)
    lo = 0.5 * (v[ii, j] + v[jj, j])
    hi = 0.5 * (v[ii, j + 1] + v[jj, j + 1])
    return lo + w * (hi - lo)


def separation(
    t: np.ndarray, tracks: Sequence[Track], min_separation: float, refine: bool = True
) -> SeparationReport:
    """Closest approach of every pair of `tracks` sampled at times `t` (guidance.md section 11).

    d_ij = min_t |p_i(t) - p_j(t)|. With `refine`, each pair's minimum is sharpened by a
    parabola through the three samples around it (d^2 is smooth in t for smooth tracks), so a
    coarse grid does not overstate the separation; the place (the pair's midpoint) is
    interpolated at that time. With one sample (a live telemetry instant) it is simply the
    distances at that instant. Vectorised over pairs: no Python loop but building the result.
    """
    t = np.asarray(t, dtype=float)
    names = [tr.name for tr in tracks]
    if len(set(names)) != len(names):
        raise ValueError(f"track names must be unique: {names}")
    if len(tracks) < 2:
        return SeparationReport((), min_separation)
    x = np.vstack([np.asarray(tr.x, dtype=float) for tr in tracks])
    y = np.vstack([np.asarray(tr.y, dtype=float) for tr in tracks])
    if x.shape[1] != t.shape[0] or y.shape != x.shape:
        raise ValueError("every track needs one position per sample time")
    ii, jj = pair_indices(len(tracks))
    dx, dy = x[ii] - x[jj], y[ii] - y[jj]
    d2 = dx * dx + dy * dy
    k = np.argmin(d2, axis=1)
    if refine:
        tm, dm2 = _refine(t, d2, k)
    else:
        tm, dm2 = t[k], d2[np.arange(len(k)), k]
    mx = _midpoint_at(t, x, ii, jj, tm)
    my = _midpoint_at(t, y, ii, jj, tm)
    below = d2 < min_separation * min_separation
    breached = below.any(axis=1)
    first = t[np.argmax(below, axis=1)]
    pairs = tuple(
        PairSeparation(
            names[i],
            names[j],
            math.sqrt(float(dm2[p])),
            float(tm[p]),
            float(mx[p]),
            float(my[p]),
            float(first[p]) if breached[p] else None,
        )
        for p, (i, j) in enumerate(zip(ii.tolist(), jj.tolist(), strict=True))
    )
    return SeparationReport(pairs, min_separation)


def separation_at(
    t: float, positions: Mapping[str, tuple[float, ...]], min_separation: float
) -> SeparationReport:
    """The separation of every pair at one instant (a live telemetry sample per vehicle, all
    at the same time t): the in-flight monitor of guidance.md section 11. A position is
    (x, y), or (x, y, z) for the distance in space (the live monitor: the failsafe's altitude
    layers); the pair's x, y stay its horizontal midpoint.

    Same answer as `separation` over one sample, in plain floats: at 20 Hz with nine vehicles
    (36 pairs) numpy's per-call overhead would be most of the cost. It runs on the master
    follower's fix, before the other followers' fixes of the same instant are read: the
    pairs are made without the frozen dataclass's __init__ (one object.__setattr__ a field,
    half of this function's time), the same values in the same frozen type.
    """
    names = list(positions)
    if len(set(names)) != len(names):
        raise ValueError(f"vehicle names must be unique: {names}")
    pts = [(float(p[0]), float(p[1]), float(p[2]) if len(p) > 2 else 0.0)
           for p in (positions[n] for n in names)]
    t = float(t)
    hypot, new = math.hypot, object.__new__
    pairs = []
    for i, (xi, yi, zi) in enumerate(pts):
        a = names[i]
        for j in range(i + 1, len(pts)):
            xj, yj, zj = pts[j]
            d = hypot(xi - xj, yi - yj, zi - zj)
            p = new(PairSeparation)
            p.__dict__.update(a=a, b=names[j], distance=d, time=t, x=0.5 * (xi + xj),
                              y=0.5 * (yi + yj), first_breach=t if d < min_separation else None)
            pairs.append(p)
    return SeparationReport(tuple(pairs), min_separation)
