"""Exact WGS84 geodesy around a local tangent-plane origin.

pymap3d implements the closed-form geodetic <-> ECEF <-> ENU/NED transforms on the
WGS84 ellipsoid (no flat-earth approximation), and every function accepts numpy
arrays, so the same ``LocalFrame`` serves single telemetry samples and whole
trajectories.  This module is pure (no I/O) and is the only place the project
converts between lat/lon/alt and metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeAlias

import numpy as np
import numpy.typing as npt
import pymap3d

FloatOrArray: TypeAlias = float | npt.NDArray[np.float64]

__all__ = ["LocalFrame", "FloatOrArray"]


def _out(x: object) -> FloatOrArray:
    """Return plain floats for scalar input, float64 arrays otherwise."""
    arr = np.asarray(x, dtype=np.float64)
    return float(arr) if arr.ndim == 0 else arr


_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3  # first eccentricity squared, f = 1/298.257223563


def _ecef(lat: float, lon: float, alt: float) -> tuple[float, float, float]:
    la, lo = math.radians(lat), math.radians(lon)
    sla, cla = math.sin(la), math.cos(la)
    n = _WGS84_A / math.sqrt(1.0 - _WGS84_E2 * sla * sla)
    return ((n + alt) * cla * math.cos(lo), (n + alt) * cla * math.sin(lo),
            (n * (1.0 - _WGS84_E2) + alt) * sla)


@dataclass(frozen=True)
class LocalFrame:
    """Local tangent plane at (lat0 deg, lon0 deg, alt0 m above the WGS84 ellipsoid).

    Altitudes in and out are whatever datum the caller uses for ``alt0`` (MAVLink
    GLOBAL_POSITION_INT.alt is AMSL): the geoid undulation is a near-constant offset
    over a formation's extent, so using AMSL consistently for origin and points keeps
    the local Down/Up coordinate exact to well below a millimetre per kilometre.
    """

    lat0: float
    lon0: float
    alt0: float

    def __post_init__(self) -> None:
        for name in ("lat0", "lon0", "alt0"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"LocalFrame.{name} must be a finite number, got {v!r}")
        if not -90.0 <= self.lat0 <= 90.0:
            raise ValueError(f"LocalFrame.lat0 out of range [-90, 90]: {self.lat0}")
        if not -180.0 <= self.lon0 <= 180.0:
            raise ValueError(f"LocalFrame.lon0 out of range [-180, 180]: {self.lon0}")
        # normalise ints so the frozen value is plain floats
        object.__setattr__(self, "lat0", float(self.lat0))
        object.__setattr__(self, "lon0", float(self.lon0))
        object.__setattr__(self, "alt0", float(self.alt0))

    # --- NED -------------------------------------------------------------------------
    def to_ned(
        self, lat: FloatOrArray, lon: FloatOrArray, alt: FloatOrArray
    ) -> tuple[FloatOrArray, FloatOrArray, FloatOrArray]:
        """Geodetic (deg, deg, m) -> local (north, east, down) metres."""
        if isinstance(lat, float) and isinstance(lon, float) and isinstance(alt, float):
            return self._to_ned_scalar(lat, lon, alt)
        n, e, d = pymap3d.geodetic2ned(lat, lon, alt, self.lat0, self.lon0, self.alt0)
        return _out(n), _out(e), _out(d)

    def _to_ned_scalar(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        """The same exact WGS84 transform (geodetic -> ECEF -> NED) in plain floats, with the
        origin's terms cached: pymap3d's numpy path costs ~40 us a sample on the telemetry hot
        path, this ~3 us. Tests hold it to pymap3d within 1e-6 m."""
        x0, y0, z0, slat, clat, slon, clon = self._origin_terms()
        x, y, z = _ecef(lat, lon, alt)
        dx, dy, dz = x - x0, y - y0, z - z0
        t = clon * dx + slon * dy
        east = -slon * dx + clon * dy
        north = -slat * t + clat * dz
        up = clat * t + slat * dz
        return north, east, -up

    def _origin_terms(self) -> tuple[float, ...]:
        cached = self.__dict__.get("_terms")
        if cached is None:
            la, lo = math.radians(self.lat0), math.radians(self.lon0)
            cached = (*_ecef(self.lat0, self.lon0, self.alt0), math.sin(la), math.cos(la),
                      math.sin(lo), math.cos(lo))
            object.__setattr__(self, "_terms", cached)
        return cached

    def from_ned(
        self, north: FloatOrArray, east: FloatOrArray, down: FloatOrArray
    ) -> tuple[FloatOrArray, FloatOrArray, FloatOrArray]:
        """Local (north, east, down) metres -> geodetic (lat deg, lon deg, alt m)."""
        lat, lon, alt = pymap3d.ned2geodetic(north, east, down, self.lat0, self.lon0, self.alt0)
        return _out(lat), _out(lon), _out(alt)

    # --- ENU -------------------------------------------------------------------------
    def to_enu(
        self, lat: FloatOrArray, lon: FloatOrArray, alt: FloatOrArray
    ) -> tuple[FloatOrArray, FloatOrArray, FloatOrArray]:
        """Geodetic (deg, deg, m) -> local (east, north, up) metres."""
        e, n, u = pymap3d.geodetic2enu(lat, lon, alt, self.lat0, self.lon0, self.alt0)
        return _out(e), _out(n), _out(u)

    def from_enu(
        self, east: FloatOrArray, north: FloatOrArray, up: FloatOrArray
    ) -> tuple[FloatOrArray, FloatOrArray, FloatOrArray]:
        """Local (east, north, up) metres -> geodetic (lat deg, lon deg, alt m)."""
        lat, lon, alt = pymap3d.enu2geodetic(east, north, up, self.lat0, self.lon0, self.alt0)
        return _out(lat), _out(lon), _out(alt)
