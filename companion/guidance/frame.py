"""Engagement frame E and mirroring (guidance.md section 1).

E: origin at the follower's position at engagement start, X along the leader's ground course,
Y 90 deg counter-clockwise from X seen from above; headings psi clockwise from +Y, so the
leader's psi_l = 90 deg. For a geographic leader course chi_L (clockwise from North) the X unit
vector in (north, east) is (cos chi_L, sin chi_L) and Y's is (sin chi_L, -cos chi_L).

Mirroring: with s = sign(y_f), y' = s y makes the track line y' = |y_f| > 0; every formula of
the method is written for that case, and outputs are mirrored back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class EngagementFrame:
    """Maps local north/east (m) to engagement-frame (x, y) and geographic angles to psi."""

    origin_north: float
    origin_east: float
    leader_course: float  # rad, geographic, clockwise from North

    def to_frame(self, north, east):
        dn, de = north - self.origin_north, east - self.origin_east
        c, s = math.cos(self.leader_course), math.sin(self.leader_course)
        return dn * c + de * s, dn * s - de * c

    def to_local(self, x, y):
        c, s = math.cos(self.leader_course), math.sin(self.leader_course)
        return self.origin_north + x * c + y * s, self.origin_east + x * s - y * c

    def vector_to_frame(self, v_north, v_east):
        c, s = math.cos(self.leader_course), math.sin(self.leader_course)
        return v_north * c + v_east * s, v_north * s - v_east * c

    def vector_to_local(self, vx, vy):
        c, s = math.cos(self.leader_course), math.sin(self.leader_course)
        return vx * c + vy * s, vx * s - vy * c

    def psi_to_geographic(self, psi: float) -> float:
        """Engagement-frame heading (cw from +Y) to geographic (cw from North), rad."""
        return psi + self.leader_course - math.pi / 2.0

    def geographic_to_psi(self, chi: float) -> float:
        return chi - self.leader_course + math.pi / 2.0


@dataclass(frozen=True)
class Mirror:
    """y' = sign * y (sign = +1 or -1); headings mirror about the X axis: psi' = pi - psi."""

    sign: float

    @staticmethod
    def for_track(y_final: float) -> Mirror:
        return Mirror(-1.0 if y_final < 0.0 else 1.0)

    def y(self, y):
        return self.sign * y

    def psi(self, psi):
        return psi if self.sign > 0 else math.pi - psi
