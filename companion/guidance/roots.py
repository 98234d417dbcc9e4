"""Scalar root finding and bounded minimisation for the planner.

Why not scipy.optimize: importing it costs ~0.26 s here (over a second on a Raspberry Pi),
more than the whole plan takes, and the planner needs only these two textbook routines.
scipy stays a test dependency: tests cross-check these against scipy.optimize.
"""

from __future__ import annotations

import math
from collections.abc import Callable


def brent_root(
    f: Callable[[float], float],
    a: float,
    b: float,
    xtol: float = 1e-12,
    rtol: float = 4e-16,
    maxiter: int = 200,
) -> float:
    """Brent's method (Brent 1973, as in Numerical Recipes' zbrent): a root of f in [a, b].

    f(a) and f(b) must not have the same sign; raises ValueError otherwise.
    """
    fa, fb = f(a), f(b)
    if fa == 0.0:
        return a
    if fb == 0.0:
        return b
    if (fa > 0.0) == (fb > 0.0):
        raise ValueError(f"brent_root: f({a:g}) and f({b:g}) have the same sign")
    c, fc = b, fb
    d = e = b - a
    for _ in range(maxiter):
        if (fb > 0.0) == (fc > 0.0):
            c, fc = a, fa
            d = e = b - a
        if abs(fc) < abs(fb):
            a, b, c = b, c, b
            fa, fb, fc = fb, fc, fb
        tol = 2.0 * rtol * abs(b) + 0.5 * xtol
        m = 0.5 * (c - b)
        if abs(m) <= tol or fb == 0.0:
            return b
        if abs(e) >= tol and abs(fa) > abs(fb):
            s = fb / fa
            if a == c:
                p, q = 2.0 * m * s, 1.0 - s
            else:
                q, r = fa / fc, fb / fc
                p = s * (2.0 * m * q * (q - r) - (b - a) * (r - 1.0))
                q = (q - 1.0) * (r - 1.0) * (s - 1.0)
            if p > 0.0:
                q = -q
            p = abs(p)
            if 2.0 * p < min(3.0 * m * q - abs(tol * q), abs(e * q)):
                e, d = d, p / q
            else:
                d = e = m
        else:
            d = e = m
        a, fa = b, fb
        b += d if abs(d) > tol else math.copysign(tol, m)
        fb = f(b)
    return b


_GOLD = (3.0 - math.sqrt(5.0)) / 2.0


def golden_minimum(
    f: Callable[[float], float], a: float, b: float, xtol: float = 1e-10, maxiter: int = 200
) -> tuple[float, float]:
    """(x, f(x)) minimising a unimodal f on [a, b] by golden-section search."""
    x1 = a + _GOLD * (b - a)
    x2 = b - _GOLD * (b - a)
    f1, f2 = f(x1), f(x2)
    for _ in range(maxiter):
        if b - a <= xtol:
            break
        if f1 <= f2:
            b, x2, f2 = x2, x1, f1
            x1 = a + _GOLD * (b - a)
            f1 = f(x1)
        else:
            a, x1, f1 = x1, x2, f2
            x2 = b - _GOLD * (b - a)
            f2 = f(x2)
    return (x1, f1) if f1 <= f2 else (x2, f2)
