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
        n, e, d = pymap3d.geodetic2ned(lat, lon, alt, self.lat0, self.lon0, self.alt0)
        return _out(n), _out(e), _out(d)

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
