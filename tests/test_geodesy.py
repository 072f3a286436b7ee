"""WGS-84 geodesy against textbook values and round trips."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coordinator.model.geodesy import WGS84_A_M, WGS84_B_M, LocalFrame, ecef_to_geodetic, geodetic_to_ecef


def test_known_ecef_points() -> None:
    assert np.allclose(geodetic_to_ecef(0.0, 0.0, 0.0), [WGS84_A_M, 0.0, 0.0])
    assert np.allclose(geodetic_to_ecef(90.0, 0.0, 0.0), [0.0, 0.0, WGS84_B_M], atol=1e-6)
    assert np.allclose(geodetic_to_ecef(0.0, 90.0, 100.0), [0.0, WGS84_A_M + 100.0, 0.0], atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-89.9, 89.9), st.floats(-180.0, 180.0), st.floats(-500.0, 9000.0),
)
def test_ecef_round_trip(lat: float, lon: float, h: float) -> None:
    lat2, lon2, h2 = ecef_to_geodetic(geodetic_to_ecef(lat, lon, h))
    assert lat2 == pytest.approx(lat, abs=1e-10)
    assert (lon2 - lon + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-10)
    assert h2 == pytest.approx(h, abs=1e-6)


def test_local_frame_axes() -> None:
    frame = LocalFrame(46.948, 7.4474, 590.0)
    # 1 arc-second of latitude is about 30.9 m north here; longitude 1" about 21.1 m east.
    north = frame.to_local(46.948 + 1 / 3600, 7.4474, 590.0)
    east = frame.to_local(46.948, 7.4474 + 1 / 3600, 590.0)
    up = frame.to_local(46.948, 7.4474, 600.0)
    assert north[0] == pytest.approx(0.0, abs=1e-6) and north[1] == pytest.approx(30.87, abs=0.05)
    assert east[1] == pytest.approx(0.0, abs=1e-3) and east[0] == pytest.approx(21.12, abs=0.05)
    assert np.allclose(up, [0.0, 0.0, 10.0], atol=1e-9)
    # Curvature: 30 m away along the ground the tangent plane is 30^2 / (2 R) = 0.07 mm above it.
    assert north[2] == pytest.approx(-(30.87**2) / (2 * 6.37e6), abs=2e-5)


def test_local_round_trip_millimetre() -> None:
    frame = LocalFrame(-33.9, 151.2, 40.0)
    points = np.array([[10.0, -20.0, 3.0], [-25.0, -14.434, 10.0], [500.0, 800.0, -20.0]])
    assert np.allclose(frame.to_local(*frame.to_geodetic(points)), points, atol=1e-6)
