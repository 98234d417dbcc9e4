"""The offline leader's motion with scripted turns (guidance.md section 12, interfaces.md
"Manoeuvring leader"): `[leader] turns = [{time, course_change_deg}]`, `turn_rate_deg_s`.

The key and its meaning are sitl_stub's own (sitl_stub/config.py `Turn`, sitl_stub/vehicle.py
`AutoPlan` and `Vehicle.command`): at `time` the desired course changes by the angle (positive:
clockwise, a right turn; cumulative, so a turn still in progress when the next one is due
carries on toward the sum), and the course command ramps toward it at `turn_rate_deg_s`. The
stub's default rate is 0.8 V / R_min of its vehicle (R_min 25 m by default); the same here.

The course is piecewise linear in time, so the leader flies straight segments and arcs of
constant rate at constant ground speed: positions are exact (no integration). All in the
engagement frame: X along the leader's initial course, Y to its left; chi below is the course
relative to +X, clockwise (so the velocity is v (cos chi, -sin chi)).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

STUB_RADIUS = 25.0  # m: sitl_stub VehicleConfig.min_turn_radius default
STUB_RATE_FACTOR = 0.8  # sitl_stub Vehicle.command: 0.8 * max_turn_rate(airspeed)


@dataclass(frozen=True)
class LeaderTurn:
    time: float  # s from the start
    course_change_deg: float  # positive: clockwise (right)


@dataclass(frozen=True)
class _Segment:
    t0: float
    x0: float
    y0: float
    chi0: float  # rad, clockwise from +X
    rate: float  # rad/s


def default_turn_rate_deg_s(speed: float) -> float:
    return math.degrees(STUB_RATE_FACTOR * speed / STUB_RADIUS)


class LeaderTrack:
    """Position, velocity, course and course rate of the scripted leader at any time."""

    def __init__(
        self,
        x0: float,
        y0: float,
        speed: float,
        turns: tuple[LeaderTurn, ...],
        turn_rate_deg_s: float | None = None,
    ) -> None:
        self.speed = speed
        rate = math.radians(
            turn_rate_deg_s if turn_rate_deg_s is not None else default_turn_rate_deg_s(speed)
        )
        # Course command as (start time, course, rate) pieces: ramp toward the target.
        pieces: list[tuple[float, float, float]] = []
        t, c, target = 0.0, 0.0, 0.0
        for turn in sorted(turns, key=lambda tr: tr.time):
            t_next = max(turn.time, 0.0)
            t, c = self._ramp(pieces, t, c, target, rate, t_next)
            target += math.radians(turn.course_change_deg)
        self._ramp(pieces, t, c, target, rate, math.inf)
        segs: list[_Segment] = []
        x, y = x0, y0
        for ts, cs, rs in pieces:
            if segs:
                prev = segs[-1]
                x, y = self._advance(prev, ts - prev.t0)
            segs.append(_Segment(ts, x, y, cs, rs))
        self._segs = segs
        self._starts = [s.t0 for s in segs]

    @staticmethod
    def _ramp(pieces, t, c, target, rate, until):
        """Append the pieces from t to `until` of a command ramping from c toward target."""
        gap = target - c
        if abs(gap) > 1e-12 and rate > 0.0:
            t_reach = t + abs(gap) / rate
            r = math.copysign(rate, gap)
            pieces.append((t, c, r))
            if t_reach >= until:
                return until, c + r * (until - t)
            t, c = t_reach, target
        pieces.append((t, c, 0.0))
        return until, c

    def _advance(self, seg: _Segment, dt: float) -> tuple[float, float]:
        v, w, c = self.speed, seg.rate, seg.chi0
        if abs(w * dt) < 1e-12:
            return seg.x0 + v * dt * math.cos(c), seg.y0 - v * dt * math.sin(c)
        r = v / w
        c1 = c + w * dt
        return seg.x0 + r * (math.sin(c1) - math.sin(c)), seg.y0 + r * (math.cos(c1) - math.cos(c))

    def state(self, t: float) -> tuple[float, float, float, float, float, float]:
        """(x, y, v_x, v_y, chi, omega) at time t (before 0: the initial straight line)."""
        seg = self._segs[max(bisect.bisect_right(self._starts, t) - 1, 0)]
        x, y = self._advance(seg, t - seg.t0)
        chi = seg.chi0 + seg.rate * (t - seg.t0)
        return x, y, self.speed * math.cos(chi), -self.speed * math.sin(chi), chi, seg.rate

    def slot(self, t: float, forward: float, lateral: float, rotating: bool = True):
        """The slot (f_c behind, l_c to the right): rotating with the leader's course
        (guidance.md section 12) or fixed in the frame's axes (slot_frame = "track")."""
        x, y, _, _, chi, _ = self.state(t)
        if not rotating:
            return x - forward, y - lateral
        c, s = math.cos(chi), math.sin(chi)
        # u = (cos chi, -sin chi); its right normal n = (-sin chi, -cos chi)
        return x - forward * c - lateral * s, y + forward * s - lateral * c
