"""The leader's state from its telemetry: a line when it flies straight, an arc when it turns.

A least-squares line through the recent fixes (position against telemetry time) gives the
position and ground velocity at any time with the GPS quantisation (1e-7 deg, about 1 cm)
averaged out; each fix keeps its own timestamp, so a late or reordered datagram lands where it
belongs in time and never moves the estimate backwards.

A manoeuvring leader (guidance.md section 12) is a coordinated turn: constant speed, constant
course rate omega. `TurnFit` fits a quadratic through the same window (its least-squares sums
kept running beside the line's, so still O(1) a tick), takes omega = (v x a) / |v|^2 at the
window's centre, and calls the leader straight (the line fit, unchanged) unless |omega| stands
clear of its own noise; a turning leader is propagated along the arc, also when it is silent
(dead reckoning along the arc).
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
    course_rate: float = 0.0  # omega, rad/s clockwise seen from above; 0: flying straight

    @property
    def speed(self) -> float:
        return math.hypot(self.v_north, self.v_east)

    @property
    def course(self) -> float:
        """rad, clockwise from North."""
        return math.atan2(self.v_east, self.v_north)


_new = tuple.__new__


def _from_fix(last: Fix, at: float) -> LineEstimate:
    """Too few fixes for a line: extrapolate the newest with its own velocity."""
    dt = at - last.time
    return LineEstimate(at, last.north + last.v_north * dt, last.east + last.v_east * dt,
                        last.down, last.v_north, last.v_east, last.time)


class LineFit:
    """Fixes within `window` seconds of the newest; a line fitted on demand.

    The least-squares sums are kept running (about a reference time, rebuilt exactly every
    REBASE changes so rounding cannot accumulate), so adding an in-order fix and estimating
    are O(1): this runs on every telemetry sample of the guidance tick. `_version` counts the
    changes, so what is derived from the sums can be kept until the next one.

    `deferred=True` keeps the updates of the sums in a list, in order, and applies them when an
    estimate is asked for; a rebuild drops those it would overwrite and is itself deferred, on a
    copy of the window as it was. The result is the same to the bit, and a fit that is asked
    for rarely (the follower's: only near the slot) costs next to nothing meanwhile.
    """

    REBASE = 256

    def __init__(self, window: float = 2.0, max_fixes: int = 400, deferred: bool = False) -> None:
        self.window = window
        self._fixes: deque[Fix] = deque(maxlen=max_fixes)
        self._ref = 0.0
        self._changes = 0
        self._version = 0
        # deferred, since the last rebuild: (fix, sign) for _acc, (new, old) for _acc_swap, and
        # first (the window's fixes, None) when that rebuild is still to be done
        self._pending: list[tuple] | None = [] if deferred else None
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

    def _acc_swap(self, new: Fix, old: Fix) -> None:
        """_acc(new, +1) then _acc(old, -1) in one pass, the steady state of a stream (one fix
        in, one out of the window): each sum becomes (sum + new term) - old term, the same two
        roundings in the same order (sign * x is exact for sign = +-1), with one attribute
        load and store per sum instead of two."""
        ref = self._ref
        t, u = new.time - ref, old.time - ref
        self._st = self._st + t - u
        self._stt = self._stt + t * t - u * u
        self._sn = self._sn + new.north - old.north
        self._se = self._se + new.east - old.east
        self._sd = self._sd + new.down - old.down
        self._stn = self._stn + t * new.north - u * old.north
        self._ste = self._ste + t * new.east - u * old.east

    def _acc_all(self, fixes) -> None:
        """_acc(f, +1) for every fix, in order, the sums kept in locals (a rebuild)."""
        ref = self._ref
        st = stt = sn = se = sd = stn = ste = 0.0
        for f in fixes:
            t = f.time - ref
            st += t
            stt += t * t
            sn += f.north
            se += f.east
            sd += f.down
            stn += t * f.north
            ste += t * f.east
        self._st, self._stt, self._sn, self._se = st, stt, sn, se
        self._sd, self._stn, self._ste = sd, stn, ste

    def _change(self, f: Fix, sign: float) -> None:
        if self._pending is None:
            self._acc(f, sign)
        else:
            self._pending.append((f, sign))

    def _apply_pending(self) -> None:
        for a, b in self._pending:
            if b is None:  # the rebuild, on the window as it was then
                self._zero()
                self._acc_all(a)
            elif b.__class__ is float:
                self._acc(a, b)
            else:
                self._acc_swap(a, b)
        self._pending.clear()

    def _rebuild(self) -> None:
        self._ref = self._fixes[-1].time if self._fixes else 0.0
        self._changes = 0
        if self._pending is not None:
            # Deferred: what came before is overwritten by the rebuild, which waits too.
            self._pending.clear()
            self._pending.append((tuple(self._fixes), None))
            return
        self._zero()
        self._acc_all(self._fixes)

    def __len__(self) -> int:
        return len(self._fixes)

    @property
    def latest(self) -> Fix | None:
        return self._fixes[-1] if self._fixes else None

    @property
    def span(self) -> float:
        """Seconds from the oldest fix in the window to the newest (0 with fewer than two)."""
        fixes = self._fixes
        return fixes[-1].time - fixes[0].time if len(fixes) > 1 else 0.0

    def add(self, fix: Fix) -> bool:
        """Insert in time order; a duplicate or a fix older than the window is dropped."""
        fixes, t = self._fixes, fix.time
        if fixes:
            newest, window = fixes[-1].time, self.window
            if t < newest - window:
                return False
            if t > newest + 1e-9:  # the usual case: in order
                if len(fixes) == fixes.maxlen:
                    self._change(fixes[0], -1.0)
                fixes.append(fix)
                cut = t - window
                if len(fixes) > 1 and fixes[0].time < cut <= fixes[1].time:
                    # exactly one fix leaves the window: both updates in one pass
                    pending = self._pending
                    if pending is None:
                        self._acc_swap(fix, fixes.popleft())
                    else:
                        pending.append((fix, fixes.popleft()))
                    self._changes += 2
                    if self._changes >= self.REBASE:
                        self._rebuild()
                    self._version += 1
                    return True  # (fixes[0] is in the window: nothing more leaves it)
                else:
                    self._change(fix, 1.0)
                    self._changes += 1
            else:  # late, reordered or duplicated: rare, so the slow path is fine
                if any(abs(f.time - t) < 1e-9 for f in fixes):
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
            self._change(fixes.popleft(), -1.0)
            self._changes += 1
        if self._changes >= self.REBASE:
            self._rebuild()
        self._version += 1
        return True

    def clear(self) -> None:
        self._fixes.clear()
        self._rebuild()
        self._version += 1

    # (_version, the line at the newest fix): (n0, e0, down, vn, ve, t_newest), or the newest
    # Fix itself when there are too few fixes for a line, or None with none
    _line: tuple = (-1, None)

    def estimate(self, at: float) -> LineEstimate | None:
        """Position and velocity at `at` from the fitted line (extrapolated past the newest fix:
        dead reckoning at the last course and speed). The line itself is fitted once per change
        of the window: a formation's cores all ask for it on every fix."""
        version, line = self._line
        if version != self._version:  # else no fix came since: the same line
            if self._pending:
                self._apply_pending()
            fixes = self._fixes
            n = len(fixes)
            if n == 0:
                line = None
            else:
                last = line = fixes[-1]
                if not (n < 3 or last.time - fixes[0].time < 0.2):  # else: the newest fix
                    # The sums are about self._ref; shift them to t0 = newest fix: t' = t - d.
                    d = last.time - self._ref
                    st = self._st - n * d
                    stt = self._stt - 2.0 * d * self._st + n * d * d
                    stn = self._stn - d * self._sn
                    ste = self._ste - d * self._se
                    sn, se = self._sn, self._se
                    det = n * stt - st * st
                    if not det <= 0.0:  # else the newest fix, with its own velocity
                        vn = (n * stn - st * sn) / det
                        ve = (n * ste - st * se) / det
                        line = ((sn - vn * st) / n, (se - ve * st) / n, self._sd / n, vn, ve,
                                last.time)
            self._line = (self._version, line)
        if line is None:
            return None
        if line.__class__ is not tuple:
            return _from_fix(line, at)
        n0, e0, down, vn, ve, t_last = line
        dt = at - t_last
        # (LineEstimate(...) without the generated __new__'s frame: every tick builds one)
        return _new(LineEstimate, (at, n0 + vn * dt, e0 + ve * dt, down, vn, ve, t_last, 0.0))


def line_fit_reading(n: int, span: float, rate: float) -> float:
    """What a least-squares line through n equally spaced samples over `span` seconds reads at
    the newest sample, as a fraction of the true value, when the signal decays as e^(-rate t).

    A line under-reads a convex signal at the end of its window: for the closing gap on the
    exponential's tail (rate = v / k) the follower's 3 s fit reads the gap 0.25 % short at
    k = 210 m, 0.6 mm of eps_p = 0.25 m, which is 0.04 s of arrival at that gap's closing speed
    (the arrival came that much early, offline and over MAVLink). Dividing the fitted gap by this
    reading removes it; the fit keeps its averaging of the 1 cm quantisation.

    With samples of ages j*d (j = 0 the newest, d = span / (n - 1)) and q = e^(rate d), the line's
    value at age 0 is mean(q^j) - j_bar * sum((j - j_bar) q^j) / sum((j - j_bar)^2), in closed form
    (expm1 keeps the sums accurate down to x = rate d = 1e-6; below, its second-order series
    1 - x^2 (n - 1)(n - 2) / 12). 1 where there is nothing to correct (rate or span 0, fewer
    than 3 samples), and where the decay is so fast over the window (reading < 0.5: a time
    constant under about a third of the window) that a line is no measure of it."""
    x = rate * span / (n - 1) if n > 2 else 0.0
    if not x > 0.0:
        return 1.0
    if x < 1e-6:
        return 1.0 - x * x * (n - 1) * (n - 2) / 12.0
    e1 = math.expm1(x)
    en = math.expm1(n * x)
    s0 = en / e1  # sum of q^j, j = 0..n-1
    s1 = (n * (en + 1.0) * e1 - en * (e1 + 1.0)) / (e1 * e1)  # sum of j q^j
    j_bar = 0.5 * (n - 1)
    reading = s0 / n - j_bar * (s1 - j_bar * s0) / (n * (n * n - 1) / 12.0)
    return reading if reading >= 0.5 else 1.0


# The least rate called a turn: 0.1 deg/s is 0.2 deg over the 2 s window, a tenth of the
# manoeuvre test's default 2 deg; below it a straight line is the better model.
MIN_TURN_RATE = math.radians(0.1)  # rad/s
TURN_SIGMAS = 5.0  # |omega| must exceed this many of its standard errors to count as a turn


def arc_displacement(speed: float, course: float, rate: float, dt: float) -> tuple[float, float]:
    """(north, east) flown in dt at constant speed and course rate from `course` (a coordinated
    turn; the straight line when rate is 0)."""
    turn = rate * dt
    if not math.isfinite(turn) or abs(turn) < 1e-9:
        # (a non-finite turn: an estimate asked for an absurd time; the straight line's
        # answer, inf or nan, says so without raising)
        c = course + 0.5 * turn  # chord direction, exact to O(turn^2)
        return speed * dt * math.cos(c), speed * dt * math.sin(c)
    r = speed / rate
    c1 = course + turn
    return r * (math.sin(c1) - math.sin(course)), r * (math.cos(course) - math.cos(c1))


class TurnFit(LineFit):
    """LineFit plus a coordinated-turn fit over the same window (guidance.md section 12).

    Beside the line's sums it keeps t^3, t^4, t^2 p and p^2 (positions about a reference
    position, so the squares stay small), all about the same reference time and rebuilt with
    them. `estimate` is the line's own result while the leader flies straight, so a straight
    leader is estimated exactly as before; the rate test costs a few dozen operations on the
    running sums.
    """

    _turn: tuple[int, tuple | None] = (-1, None)  # (_version, turn(full=False)) last computed

    def _zero(self) -> None:
        super()._zero()
        self._sttt = self._stttt = self._sttn = self._stte = 0.0
        self._qn = self._qe = self._qtn = self._qte = self._qnn = self._qee = 0.0

    def _rebuild(self) -> None:
        last = self._fixes[-1] if self._fixes else None
        self._pref = (last.north, last.east) if last is not None else (0.0, 0.0)
        super()._rebuild()

    def _acc(self, f: Fix, sign: float) -> None:
        # The line's sums and the quadratic's in one pass (this runs on every leader fix).
        t = f.time - self._ref
        fn, fe = f.north, f.east
        st, t2 = sign * t, t * t
        st2 = sign * t2
        self._st += st
        self._stt += st2
        self._sn += sign * fn
        self._se += sign * fe
        self._sd += sign * f.down
        self._stn += st * fn
        self._ste += st * fe
        n = fn - self._pref[0]
        e = fe - self._pref[1]
        self._sttt += st2 * t
        self._stttt += st2 * t2
        self._qn += sign * n
        self._qe += sign * e
        self._qtn += st * n
        self._qte += st * e
        self._sttn += st2 * n
        self._stte += st2 * e
        self._qnn += sign * n * n
        self._qee += sign * e * e

    def _acc_swap(self, new: Fix, old: Fix) -> None:
        # LineFit._acc_swap for all of _acc's sums: (sum + new term) - old term, as _acc(new, +1)
        # then _acc(old, -1) round them.
        ref = self._ref
        pn, pe = self._pref
        t, u = new.time - ref, old.time - ref
        t2, u2 = t * t, u * u
        fn, fe, gn, ge = new.north, new.east, old.north, old.east
        n, e, m, w = fn - pn, fe - pe, gn - pn, ge - pe
        self._st = self._st + t - u
        self._stt = self._stt + t2 - u2
        self._sn = self._sn + fn - gn
        self._se = self._se + fe - ge
        self._sd = self._sd + new.down - old.down
        self._stn = self._stn + t * fn - u * gn
        self._ste = self._ste + t * fe - u * ge
        self._sttt = self._sttt + t2 * t - u2 * u
        self._stttt = self._stttt + t2 * t2 - u2 * u2
        self._qn = self._qn + n - m
        self._qe = self._qe + e - w
        self._qtn = self._qtn + t * n - u * m
        self._qte = self._qte + t * e - u * w
        self._sttn = self._sttn + t2 * n - u2 * m
        self._stte = self._stte + t2 * e - u2 * w
        self._qnn = self._qnn + n * n - m * m
        self._qee = self._qee + e * e - w * w

    def _acc_all(self, fixes) -> None:
        # _acc(f, +1) for every fix in order (sign * x is x), the sums in locals.
        ref = self._ref
        pn, pe = self._pref
        st = stt = sn = se = sd = stn = ste = 0.0
        sttt = stttt = sttn = stte = qn = qe = qtn = qte = qnn = qee = 0.0
        for f in fixes:
            t = f.time - ref
            fn, fe = f.north, f.east
            t2 = t * t
            st += t
            stt += t2
            sn += fn
            se += fe
            sd += f.down
            stn += t * fn
            ste += t * fe
            n = fn - pn
            e = fe - pe
            sttt += t2 * t
            stttt += t2 * t2
            qn += n
            qe += e
            qtn += t * n
            qte += t * e
            sttn += t2 * n
            stte += t2 * e
            qnn += n * n
            qee += e * e
        self._st, self._stt, self._sn, self._se = st, stt, sn, se
        self._sd, self._stn, self._ste = sd, stn, ste
        self._sttt, self._stttt, self._sttn, self._stte = sttt, stttt, sttn, stte
        self._qn, self._qe, self._qtn, self._qte, self._qnn, self._qee = qn, qe, qtn, qte, qnn, qee

    def turn(self, full: bool = True):
        """(t_c, north, east, v_north, v_east, omega, sigma_omega) of the quadratic fit at the
        window's mean time t_c, or None with too few fixes for a turn to show. With
        full=False and |omega| below MIN_TURN_RATE: (t_c, nan, nan, v_north, v_east, omega,
        inf), without the position and the residuals (a straight leader's cheap answer)."""
        if self._pending:
            self._apply_pending()
        fixes = self._fixes
        n = len(fixes)
        if n < 6 or fixes[-1].time - fixes[0].time < 0.5:
            return None
        # Shift the sums about self._ref to the mean time: tau = t - d, sum(tau) = 0.
        s1, s2, s3, s4 = self._st, self._stt, self._sttt, self._stttt
        d = s1 / n
        dd = d * d
        m2 = s2 - d * s1
        m3 = s3 - 3.0 * d * s2 + 2.0 * dd * s1
        m4 = s4 - 4.0 * d * s3 + 6.0 * dd * s2 - 3.0 * dd * d * s1
        # Normal equations for p = c0 + c1 tau + c2 tau^2 (sum tau = 0), by Cramer's rule:
        # [n 0 m2; 0 m2 m3; m2 m3 m4] c = [P0, P1, P2]
        a22 = m2 * m4 - m3 * m3
        m22 = m2 * m2
        det = n * a22 - m22 * m2
        if det <= 1e-12 * max(1.0, n * m2 * m4):
            return None
        qn, qe = self._qn, self._qe
        p1n = self._qtn - d * qn
        p1e = self._qte - d * qe
        p2n = self._sttn - 2.0 * d * self._qtn + dd * qn
        p2e = self._stte - 2.0 * d * self._qte + dd * qe
        vn = (n * (p1n * m4 - m3 * p2n) + qn * m2 * m3 - m22 * p1n) / det
        ve = (n * (p1e * m4 - m3 * p2e) + qe * m2 * m3 - m22 * p1e) / det
        hn = (n * (m2 * p2n - m3 * p1n) - m22 * qn) / det  # c2 = a / 2
        he = (n * (m2 * p2e - m3 * p1e) - m22 * qe) / det
        v2 = vn * vn + ve * ve
        if v2 < 0.25:
            return None
        omega = 2.0 * (vn * he - ve * hn) / v2  # (v x a) / |v|^2, a = 2 c2
        tc = self._ref + d
        if not full and abs(omega) < MIN_TURN_RATE:
            return tc, math.nan, math.nan, vn, ve, omega, math.inf
        n0 = (qn * a22 + m2 * (p1n * m3 - m2 * p2n)) / det
        e0 = (qe * a22 + m2 * (p1e * m3 - m2 * p2e)) / det
        rss = max(self._qnn - (n0 * qn + vn * p1n + hn * p2n), 0.0) + max(
            self._qee - (e0 * qe + ve * p1e + he * p2e), 0.0
        )
        sigma2 = rss / max(2 * n - 6, 1)
        sigma_omega = 2.0 * math.sqrt(sigma2 * (n * m2) / det / v2)  # [(X'X)^-1]_22 = n m2/det
        # On an arc p''' = -omega^2 p', and the quadratic's slope takes up the cubic's share,
        # (m4 / m2) p'''/6 (the t^3 regressor projected on t over a centred window): undo it.
        gain = 1.0 - omega * omega * m4 / (6.0 * m2)
        if gain > 0.5:
            vn, ve = vn / gain, ve / gain
        return tc, n0 + self._pref[0], e0 + self._pref[1], vn, ve, omega, sigma_omega

    def estimate(self, at: float) -> LineEstimate | None:
        """The line's estimate while straight; on a turn, the arc through the quadratic fit's
        state at the window's centre, flown on to `at` at constant speed and course rate."""
        version, fit = self._turn
        if version != self._version:  # else no fix came since: the same fit
            fit = self.turn(full=False)
            self._turn = (self._version, fit)
        if fit is None or abs(fit[5]) < max(MIN_TURN_RATE, TURN_SIGMAS * fit[6]):
            return LineFit.estimate(self, at)
        line = LineFit.estimate(self, at)
        tc, n0, e0, vn, ve, omega, _ = fit
        speed = math.hypot(vn, ve)
        course = math.atan2(ve, vn)
        dn, de = arc_displacement(speed, course, omega, at - tc)
        c = course + omega * (at - tc)
        return LineEstimate(
            at, n0 + dn, e0 + de, line.down, speed * math.cos(c), speed * math.sin(c),
            line.latest_fix, omega,
        )
