from __future__ import annotations

import dataclasses

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.geo import LocalFrame

F = LocalFrame(-35.3632621, 149.1652374, 584.0)


def test_frozen_and_validation() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        F.lat0 = 0.0  # type: ignore[misc]
    for bad in ((91.0, 0.0, 0.0), (0.0, 181.0, 0.0), (float("nan"), 0.0, 0.0)):
        with pytest.raises(ValueError):
            LocalFrame(*bad)


def test_matches_pymap3d_and_enu_is_ned_permuted() -> None:
    n, e, d = F.to_ned(-35.35, 149.17, 600.0)
    assert (n, e, d) == pytest.approx(pymap3d.geodetic2ned(-35.35, 149.17, 600.0,
                                                           F.lat0, F.lon0, F.alt0))
    e2, n2, u2 = F.to_enu(-35.35, 149.17, 600.0)
    assert (e2, n2, -u2) == pytest.approx((e, n, d))
    assert isinstance(n, float)


def test_vectorised_roundtrip() -> None:
    rng = np.random.default_rng(1)
    nn, ee, dd = (rng.uniform(-5000, 5000, 100) for _ in range(3))
    lat, lon, alt = F.from_ned(nn, ee, dd)
    assert isinstance(lat, np.ndarray) and lat.shape == (100,)
    n2, e2, d2 = F.to_ned(lat, lon, alt)
    np.testing.assert_allclose(np.stack([n2, e2, d2]), np.stack([nn, ee, dd]), atol=1e-6)
    lat3, lon3, alt3 = F.from_enu(ee, nn, -dd)
    np.testing.assert_allclose(np.stack([lat3, lon3, alt3]), np.stack([lat, lon, alt]),
                               atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(st.floats(-89.0, 89.0), st.floats(-179.0, 179.0), st.floats(-3000.0, 3000.0),
       st.floats(-3000.0, 3000.0), st.floats(-500.0, 500.0))
def test_roundtrip_property(lat0: float, lon0: float, n: float, e: float, d: float) -> None:
    f = LocalFrame(lat0, lon0, 100.0)
    assert f.to_ned(*f.from_ned(n, e, d)) == pytest.approx((n, e, d), abs=1e-6)


def test_scalar_fast_path_agrees_with_pymap3d():
    """The plain-float transform used per telemetry sample is pymap3d's, to 1e-6 m."""
    import random

    import pymap3d

    from companion.geo import LocalFrame

    rng = random.Random(3)
    frame = LocalFrame(-35.3632621, 149.1652374, 584.0)
    for _ in range(2000):
        lat = frame.lat0 + rng.uniform(-0.2, 0.2)
        lon = frame.lon0 + rng.uniform(-0.2, 0.2)
        alt = frame.alt0 + rng.uniform(-500.0, 3000.0)
        fast = frame.to_ned(lat, lon, alt)
        ref = pymap3d.geodetic2ned(lat, lon, alt, frame.lat0, frame.lon0, frame.alt0)
        assert max(abs(a - b) for a, b in zip(fast, ref, strict=True)) < 1e-6
