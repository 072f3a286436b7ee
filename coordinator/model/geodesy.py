"""WGS-84 geodesy: latitude/longitude/ellipsoidal height <-> ECEF <-> the site's local east-north-up frame.

The site frame (see ``coordinator.model.site``) is a local tangent plane: origin at a WGS-84 point, x east,
y north, z up along the ellipsoid normal at the origin. Angles in degrees only at this module's edges
(GNSS and site files speak degrees); heights are ellipsoidal (GGA altitude + geoid separation).
Functions are vectorized: pass scalars or arrays of equal shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
_EP2 = WGS84_E2 / (1.0 - WGS84_E2)  # second eccentricity squared


def geodetic_to_ecef(latitude_deg: np.ndarray, longitude_deg: np.ndarray, height_m: np.ndarray) -> np.ndarray:
    """Earth-centred, Earth-fixed coordinates (..., 3) in metres of WGS-84 geodetic points."""
    lat = np.radians(np.asarray(latitude_deg, dtype=float))
    lon = np.radians(np.asarray(longitude_deg, dtype=float))
    h = np.asarray(height_m, dtype=float)
    sin_lat = np.sin(lat)
    prime_vertical_m = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * sin_lat**2)
    x = (prime_vertical_m + h) * np.cos(lat) * np.cos(lon)
    y = (prime_vertical_m + h) * np.cos(lat) * np.sin(lon)
    z = (prime_vertical_m * (1.0 - WGS84_E2) + h) * sin_lat
    return np.stack([x, y, z], axis=-1)


def ecef_to_geodetic(ecef_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """WGS-84 (latitude_deg, longitude_deg, height_m) of ECEF points (..., 3); Bowring, sub-mm near the Earth."""
    ecef = np.asarray(ecef_m, dtype=float)
    x, y, z = ecef[..., 0], ecef[..., 1], ecef[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    for _ in range(4):  # Bowring's iteration converges to ~1e-12 rad in 2-3 steps
        beta = np.arctan2((1.0 - WGS84_F) * np.sin(lat), np.cos(lat))
        lat = np.arctan2(z + _EP2 * WGS84_B_M * np.sin(beta) ** 3, p - WGS84_E2 * WGS84_A_M * np.cos(beta) ** 3)
    # Height along the normal, well conditioned at every latitude.
    sin_lat = np.sin(lat)
    height = p * np.cos(lat) + z * sin_lat - WGS84_A_M * np.sqrt(1.0 - WGS84_E2 * sin_lat**2)
    return np.degrees(lat), np.degrees(lon), height


def _enu_rotation(latitude_deg: float, longitude_deg: float) -> np.ndarray:
    """Rows: the east, north and up unit vectors at a geodetic point, in ECEF."""
    lat, lon = np.radians(latitude_deg), np.radians(longitude_deg)
    return np.array(
        [
            [-np.sin(lon), np.cos(lon), 0.0],
            [-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)],
            [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)],
        ]
    )


@dataclass(frozen=True)
class LocalFrame:
    """A local east-north-up frame anchored at a WGS-84 origin (ellipsoidal height)."""

    origin_latitude_deg: float
    origin_longitude_deg: float
    origin_height_m: float

    @property
    def origin_ecef_m(self) -> np.ndarray:
        """The origin in ECEF, metres."""
        return geodetic_to_ecef(self.origin_latitude_deg, self.origin_longitude_deg, self.origin_height_m)

    @property
    def rotation(self) -> np.ndarray:
        """ECEF -> ENU rotation matrix (3, 3)."""
        return _enu_rotation(self.origin_latitude_deg, self.origin_longitude_deg)

    def to_local(self, latitude_deg: np.ndarray, longitude_deg: np.ndarray, height_m: np.ndarray) -> np.ndarray:
        """Local (x east, y north, z up) metres (..., 3) of WGS-84 points."""
        offset = geodetic_to_ecef(latitude_deg, longitude_deg, height_m) - self.origin_ecef_m
        return offset @ self.rotation.T

    def to_geodetic(self, local_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """WGS-84 (latitude_deg, longitude_deg, height_m) of local points (..., 3)."""
        ecef = np.asarray(local_m, dtype=float) @ self.rotation + self.origin_ecef_m
        return ecef_to_geodetic(ecef)
