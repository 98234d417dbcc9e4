"""sitl_stub.geo's scalar NED -> WGS84 is pymap3d's, to 1e-12 degrees (and 1e-6 m)."""

from __future__ import annotations

import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_stub.geo import LocalFrame

metres = st.floats(-50_000, 50_000, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(st.floats(-80, 80), st.floats(-180, 180), st.floats(-400, 9000), metres, metres,
       st.floats(-9000, 400))
def test_matches_pymap3d(lat0, lon0, h0, north, east, down):
    got = LocalFrame(lat0, lon0, h0).to_geodetic(north, east, down)
    lat, lon, h = pymap3d.ned2geodetic(north, east, down, lat0, lon0, h0)
    assert got[0] == pytest.approx(float(lat), abs=1e-12)
    assert abs((got[1] - float(lon) + 180) % 360 - 180) < 1e-12
    assert got[2] == pytest.approx(float(h), abs=1e-6)


def test_origin_maps_to_itself():
    f = LocalFrame(-35.3632621, 149.1652374, 100.0)
    lat, lon, h = f.to_geodetic(0.0, 0.0, 0.0)
    assert (lat, lon) == pytest.approx((-35.3632621, 149.1652374), abs=1e-13)
    assert h == pytest.approx(100.0, abs=1e-7)
