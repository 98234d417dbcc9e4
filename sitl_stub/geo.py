"""Local NED <-> WGS84 for one origin, in plain floats (no numpy on the per-step path).

The same formulas as pymap3d 3.2 (`ned2geodetic` = `enu2ecef` + `ecef2geodetic` after You,
"Transformation of Cartesian to Geodetic Coordinates without Iterations", J. Surv. Eng. 2000),
written for scalars: pymap3d's array handling costs ~0.3 ms a call, the stub calls it for every
position message of every vehicle. tests/stub/test_geo.py holds the two to 1e-12 degrees.
"""

from __future__ import annotations

import math

import pymap3d

A = 6378137.0  # WGS84 semi-major axis, m
B = 6356752.31424518  # semi-minor axis, m (pymap3d's value)
E2 = A * A - B * B  # E^2 of You (2000)


class LocalFrame:
    """NED metres about a geodetic origin (lat0, lon0 in degrees, h0 in metres)."""

    def __init__(self, lat0: float, lon0: float, h0: float) -> None:
        self.lat0, self.lon0, self.h0 = lat0, lon0, h0
        lat, lon = math.radians(lat0), math.radians(lon0)
        self._slat, self._clat = math.sin(lat), math.cos(lat)
        self._slon, self._clon = math.sin(lon), math.cos(lon)
        n = A * A / math.hypot(A * self._clat, B * self._slat)
        self._x0 = (n + h0) * self._clat * self._clon
        self._y0 = (n + h0) * self._clat * self._slon
        self._z0 = (n * (B / A) ** 2 + h0) * self._slat

    def to_geodetic(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        """(lat deg, lon deg, h m) of a local NED point (pymap3d.ned2geodetic)."""
        up = -down
        t = self._clat * up - self._slat * north
        w = self._slat * up + self._clat * north
        x = self._x0 + self._clon * t - self._slon * east
        y = self._y0 + self._slon * t + self._clon * east
        z = self._z0 + w
        r2 = x * x + y * y + z * z
        u = math.sqrt(0.5 * (r2 - E2) + 0.5 * math.hypot(r2 - E2, 2.0 * math.sqrt(E2) * z))
        hxy = math.hypot(x, y)
        hue = math.hypot(u, math.sqrt(E2))
        if u == 0.0 or hxy == 0.0:
            beta = 0.0 if z == 0.0 else math.copysign(math.pi / 2, z)
        else:
            beta = math.atan(hue / u * z / hxy)
            beta += ((B * u - A * hue + E2) * math.sin(beta)) / (
                A * hue / math.cos(beta) - E2 * math.cos(beta))
        lat = math.atan(A / B * math.tan(beta))
        lon = math.atan2(y, x)
        alt = math.hypot(z - B * math.sin(beta), hxy - A * math.cos(beta))
        if (x * x + y * y) / (A * A) + z * z / (B * B) < 1.0:
            alt = -alt  # inside the ellipsoid
        return math.degrees(lat), math.degrees(lon), alt

    def to_local(self, lat: float, lon: float, h: float) -> tuple[float, float, float]:
        """NED of a geodetic point (commands only: pymap3d itself)."""
        n, e, d = pymap3d.geodetic2ned(lat, lon, h, self.lat0, self.lon0, self.h0)
        return float(n), float(e), float(d)
