"""Obstacles [51]-[54]: the k values a path may take to miss each obstacle.

Everything here is in the mirrored engagement frame (track line at y = Y > 0); `frame.py`
mirrors the obstacles with the geometry. Two tests are offered:

- "square" (the paper's): the obstacle is replaced by its bounding square and the path must
  pass above its top-left corner (k <= k_l) or below its bottom-right corner (k >= k_u) [52];
- "exact" (beyond the paper): the path's minimum distance to the centre must be at least the
  radius; the blocked k values then form one interval [k_a, k_b] inside [k_l, k_u], found by
  bisection. Paths of this family never cross one another (y falls with k at every x > 0),
  which is why the blocked set of a convex obstacle is a single interval.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.guidance.intervals import IntervalSet
from companion.guidance.path import lateral
from companion.guidance.roots import golden_minimum


@dataclass(frozen=True)
class Obstacle:
    """A circular obstacle: centre (x, y) and radius, metres."""

    x: float
    y: float
    radius: float


@dataclass(frozen=True)
class ObstacleLimits:
    """Per-obstacle outcome of [52]: `k_l`/`k_u` are None where that side is unavailable."""

    obstacle: Obstacle
    k_l: float | None
    k_u: float | None
    hindrance: bool
    reason: str

    def allowed_k(self) -> IntervalSet:
        """(0, k_l] U [k_u, inf) (or everything when the obstacle is no hindrance)."""
        if not self.hindrance:
            return IntervalSet.from_(0.0)
        pieces = []
        if self.k_l is not None:
            pieces.append((0.0, self.k_l))
        if self.k_u is not None:
            pieces.append((self.k_u, math.inf))
        return IntervalSet.of(pieces)


def square_limits(obstacle: Obstacle, big_y: float) -> ObstacleLimits:
    """k_l and k_u of [52] for the bounding square [x_o +- r_o] x [y_o +- r_o].

    k_l = -(x_o - r_o) / ln(1 - (y_o + r_o)/Y)  needs x_o - r_o > 0 and y_o + r_o < Y
    k_u = -(x_o + r_o) / ln(1 - (y_o - r_o)/Y)  needs y_o - r_o > 0 (and < Y)
    """
    why, k_l, k_u = _square_sides(obstacle.x, obstacle.y, obstacle.radius, big_y)
    if why is not None:
        return ObstacleLimits(obstacle, None, None, False, why)
    sides = []
    if k_l is None:
        sides.append("no pass above (reaches the track line or the start)")
    if k_u is None:
        sides.append("no pass below (spans the start's altitude line)")
    reason = "; ".join(sides) if sides else "both sides available"
    return ObstacleLimits(obstacle, k_l, k_u, True, reason)


def _square_sides(
    x_o: float, y_o: float, r_o: float, big_y: float
) -> tuple[str | None, float | None, float | None]:
    """(why it is no hindrance, or None; k_l; k_u) of [52], the numbers of square_limits."""
    left, right, bottom, top = x_o - r_o, x_o + r_o, y_o - r_o, y_o + r_o
    if bottom >= big_y:
        return "beyond the track line", None, None
    if right <= 0.0:
        return "behind the start", None, None
    if top <= 0.0:
        return "below the start", None, None
    k_l = -left / math.log(1.0 - top / big_y) if (left > 0.0 and top < big_y) else None
    k_u = -right / math.log(1.0 - bottom / big_y) if bottom > 0.0 else None
    return None, k_l, k_u


def clearance(k: float, obstacle: Obstacle, big_y: float) -> float:
    """Minimum distance from the path (x >= 0) to the obstacle's centre, minus its radius."""
    lo = max(0.0, obstacle.x - obstacle.radius - 4.0 * obstacle.radius)
    hi = max(lo + 1e-9, obstacle.x + obstacle.radius + 4.0 * obstacle.radius)

    def dist2(x: float) -> float:
        return (x - obstacle.x) ** 2 + (float(lateral(x, k, big_y)) - obstacle.y) ** 2

    xs = np.linspace(lo, hi, 257)
    d2 = (xs - obstacle.x) ** 2 + (lateral(xs, k, big_y) - obstacle.y) ** 2
    i = int(np.argmin(d2))
    a, b = xs[max(i - 1, 0)], xs[min(i + 1, len(xs) - 1)]
    best = float(d2[i])
    if b > a:
        best = min(best, golden_minimum(dist2, float(a), float(b), xtol=1e-10)[1])
    # Before x = 0 there is no path; the start point itself still counts.
    best = min(best, obstacle.x**2 + obstacle.y**2)
    return math.sqrt(best) - obstacle.radius


def exact_limits(obstacle: Obstacle, big_y: float, k_lo: float, k_hi: float) -> ObstacleLimits:
    """The blocked interval of k for the circle itself, searched within [k_lo, k_hi].

    Found by scanning a log grid for blocked k, then bisecting both edges to 1e-9 relative.
    """
    square = square_limits(obstacle, big_y)
    if not square.hindrance:
        return square
    # The circle's blocked k lie strictly inside the square's (k_l, k_u): search only there.
    lo = max(k_lo, square.k_l) if square.k_l is not None else k_lo
    hi = min(k_hi, square.k_u) if square.k_u is not None else k_hi
    grid = np.geomspace(lo, max(hi, lo * (1 + 1e-9)), 400)
    blocked = [clearance(float(k), obstacle, big_y) < 0.0 for k in grid]
    if not any(blocked):
        return ObstacleLimits(obstacle, None, None, False, "no path in the k range touches it")
    first = blocked.index(True)
    last = len(blocked) - 1 - blocked[::-1].index(True)

    def edge(free: float, hit: float) -> float:
        for _ in range(200):
            mid = math.sqrt(free * hit)
            if clearance(mid, obstacle, big_y) < 0.0:
                hit = mid
            else:
                free = mid
            if abs(hit - free) <= 1e-9 * hit:
                break
        return free

    k_l = edge(float(grid[first - 1]), float(grid[first])) if first > 0 else None
    k_u = edge(float(grid[last + 1]), float(grid[last])) if last < len(grid) - 1 else None
    return ObstacleLimits(obstacle, k_l, k_u, True, "exact clearance test")


def reanchored_allowed(
    k: float,
    obstacles: tuple[Obstacle, ...],
    x_c: float,
    y_c: float,
    y_final: float,
    exact: bool = False,
) -> float | None:
    """The k nearest to `k` whose re-anchored path (guidance.md section 10: the exponential
    from the follower's (x_c, y_c) to the track line y_f, in the engagement frame, un-mirrored)
    misses every obstacle's bounding square [52] (with `exact`, a k that misses the circle
    itself is kept too); None when no k does.

    The re-anchored path is the exponential [1] in coordinates shifted to (x_c, y_c) and
    mirrored so the track line is at Y = |y_f - y_c| > 0, so [52] applies there unchanged.
    """
    gap = y_final - y_c
    big_y = abs(gap)
    if big_y <= 0.0 or not obstacles:
        return k
    sign = 1.0 if gap > 0.0 else -1.0
    # This runs every tick: first only whether k is clear of every square, on the numbers of
    # [52] (ObstacleLimits.allowed_k().contains(k) written out: (0, k_l] U [k_u, inf), closed
    # ends up to its tolerance). Only a blocked k needs the sets, below.
    tol = 1e-9 * max(1.0, abs(k))
    for o in obstacles:
        why, k_l, k_u = _square_sides(o.x - x_c, sign * (o.y - y_c), o.radius, big_y)
        if why is not None:
            continue
        if (k_l is not None and 0.0 - tol <= k <= k_l + tol) or (
            k_u is not None and k_u < math.inf and k_u - tol <= k  # (IntervalSet.of drops inf)
        ):
            continue
        if exact and clearance(k, Obstacle(o.x - x_c, sign * (o.y - y_c), o.radius), big_y) >= 0.0:
            continue
        break
    else:
        return k
    allowed = IntervalSet.from_(0.0)
    blocked = False
    for o in obstacles:
        shifted = Obstacle(o.x - x_c, sign * (o.y - y_c), o.radius)
        lim = square_limits(shifted, big_y)
        if not lim.hindrance:
            continue
        ok = lim.allowed_k()
        allowed = allowed.intersect(ok)
        if not ok.contains(k) and not (exact and clearance(k, shifted, big_y) >= 0.0):
            blocked = True
    if not blocked:
        return k
    if allowed.empty:
        return None
    return allowed.nearest(k)
