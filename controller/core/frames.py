"""Coordinate frames: the mission ENU frame, WGS84, and MAVLink's frames.

skyrelay has one mission frame: East-North-Up metres whose origin is the geodetic point
``[mission.origin]`` of the mission file. Every position in the model, the planner, the logs and
the result JSON is in that frame. This module is the only place that converts it to and from:

- WGS84 geodetic coordinates (degrees, metres), through :mod:`pymap3d`'s exact ellipsoidal
  ENU <-> geodetic transforms (no flat-earth shortcut);
- MAVLink ``GLOBAL_INT`` integers (``lat``/``lon`` in degE7, altitude in metres AMSL);
- MAVLink local NED (North-East-Down metres about the same origin).

Altitudes: the origin's ``alt_m`` is taken as metres above mean sea level, which is what
ArduPilot reports in ``GLOBAL_POSITION_INT.alt`` and expects in ``MAV_FRAME_GLOBAL_INT``.
pymap3d works with ellipsoidal heights; over a mission area of a few km the geoid separation is
constant to the centimetre, so treating AMSL as the height datum throughout keeps round trips
exact and setpoints correct (the same offset appears on both sides of every conversion).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

__all__ = ["GeoOrigin", "enu_to_ned", "ned_to_enu"]

DEG_E7 = 1e7


@dataclass(frozen=True)
class GeoOrigin:
    """The geodetic origin of the mission ENU frame.

    Attributes
    ----------
    lat_deg, lon_deg:
        WGS84 latitude and longitude in degrees.
    alt_m:
        Altitude of the origin in metres above mean sea level.
    """

    lat_deg: float
    lon_deg: float
    alt_m: float

    def enu_to_geodetic(self, enu_m: ArrayLike) -> NDArray[np.float64]:
        """Mission ENU metres (shape ``(..., 3)``) to ``(..., 3)`` of (lat_deg, lon_deg, alt_m AMSL)."""
        enu = np.asarray(enu_m, dtype=float)
        lat, lon, alt = pymap3d.enu2geodetic(
            enu[..., 0], enu[..., 1], enu[..., 2], self.lat_deg, self.lon_deg, self.alt_m
        )
        return np.stack([np.asarray(lat), np.asarray(lon), np.asarray(alt)], axis=-1)

    def geodetic_to_enu(self, lla: ArrayLike) -> NDArray[np.float64]:
        """(lat_deg, lon_deg, alt_m AMSL) of shape ``(..., 3)`` to mission ENU metres ``(..., 3)``."""
        g = np.asarray(lla, dtype=float)
        e, n, u = pymap3d.geodetic2enu(
            g[..., 0], g[..., 1], g[..., 2], self.lat_deg, self.lon_deg, self.alt_m
        )
        return np.stack([np.asarray(e), np.asarray(n), np.asarray(u)], axis=-1)

    def enu_to_global_int(self, enu_m: ArrayLike) -> tuple[int, int, float]:
        """One mission-ENU point to MAVLink ``GLOBAL_INT``: (lat degE7, lon degE7, alt m AMSL)."""
        lat, lon, alt = self.enu_to_geodetic(np.asarray(enu_m, dtype=float).reshape(3))
        return int(round(lat * DEG_E7)), int(round(lon * DEG_E7)), float(alt)

    def global_int_to_enu(self, lat_e7: int, lon_e7: int, alt_m: float) -> NDArray[np.float64]:
        """MAVLink ``GLOBAL_INT`` (degE7, degE7, m AMSL) to one mission-ENU point in metres."""
        return self.geodetic_to_enu(np.array([lat_e7 / DEG_E7, lon_e7 / DEG_E7, alt_m]))


def enu_to_ned(enu_m: ArrayLike) -> NDArray[np.float64]:
    """ENU metres ``(..., 3)`` to NED metres about the same origin: (n, e, d) = (y, x, -z)."""
    enu = np.asarray(enu_m, dtype=float)
    return np.stack([enu[..., 1], enu[..., 0], -enu[..., 2]], axis=-1)


def ned_to_enu(ned_m: ArrayLike) -> NDArray[np.float64]:
    """NED metres ``(..., 3)`` to ENU metres about the same origin: (x, y, z) = (e, n, -d)."""
    ned = np.asarray(ned_m, dtype=float)
    return np.stack([ned[..., 1], ned[..., 0], -ned[..., 2]], axis=-1)
