"""The vehicles' geodetic positions for telemetry, at every physics step, without a full conversion each step.

GLOBAL_POSITION_INT reports latitude and longitude in 1e-7 degree (about 1 cm) and altitudes in
mm, and a swarm sends one nearly every physics step, so a full ENU -> WGS84 conversion
(:meth:`controller.core.frames.GeoOrigin.enu_to_geodetic`, pymap3d) per step was a large part of the
mock's CPU. :class:`GeoTrack` converts each vehicle exactly at a reference point and moves it by
the conversion's Jacobian there (central differences of the same conversion) while it stays
within :data:`LINEAR_RADIUS_M` of it: the map's second derivatives are of order ``1 / R_earth``,
so the first-order error within that radius is of order ``LINEAR_RADIUS_M**2 / R_earth``, about
1e-6 m (held under 3e-6 m by tests/unit/test_mock_geo_track.py), four orders below the message's
resolution. Positions are mission ENU metres.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from controller.core.frames import GeoOrigin

#: how far (m) a vehicle may move from its reference point before it is converted afresh
LINEAR_RADIUS_M = 2.0
#: the central differences' step, m
_H_M = 1.0
#: a reference point and its six neighbours +-H along each ENU axis, converted together
_STENCIL_M = np.concatenate([np.zeros((1, 3)), _H_M * np.eye(3), -_H_M * np.eye(3)])


class GeoTrack:
    """Geodetic ``(lat_deg, lon_deg, alt_m AMSL)`` of ``(N, 3)`` mission ENU positions, updated
    incrementally (see the module docstring)."""

    def __init__(self, origin: GeoOrigin, n: int) -> None:
        self.origin = origin
        self.ref_enu = np.full((n, 3), np.inf)  # no reference yet: the first call converts all
        self.ref_lla = np.zeros((n, 3))
        self.jacobian = np.zeros((n, 3, 3))  # d(lat, lon, alt) / d(east, north, up) per vehicle
        #: full conversions made (each vehicle counts one)
        self.conversions = 0

    def geodetic(self, enu_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(N, 3)`` lat_deg, lon_deg, alt_m of the mission ENU positions ``enu_m`` (``(N, 3)``)."""
        d = enu_m - self.ref_enu
        far = ~(np.einsum("ij,ij->i", d, d) <= LINEAR_RADIUS_M * LINEAR_RADIUS_M)
        if far.any():
            self._rebase(np.flatnonzero(far), enu_m[far])
            d[far] = 0.0
        lla = self.ref_lla + np.einsum("nij,nj->ni", self.jacobian, d)
        lla[:, 1] = _wrap_deg(lla[:, 1])
        return lla

    def _rebase(self, rows: NDArray[np.intp], enu_m: NDArray[np.float64]) -> None:
        lla = self.origin.enu_to_geodetic(enu_m[:, None, :] + _STENCIL_M[None, :, :])
        self.ref_enu[rows] = enu_m
        self.ref_lla[rows] = lla[:, 0]
        diff = lla[:, 1:4] - lla[:, 4:7]
        diff[..., 1] = _wrap_deg(diff[..., 1])  # a step across the antimeridian
        self.jacobian[rows] = np.transpose(diff / (2.0 * _H_M), (0, 2, 1))
        self.conversions += len(rows)


def _wrap_deg(lon_deg: NDArray[np.float64]) -> NDArray[np.float64]:
    """Longitudes (or their differences) into [-180, 180) degrees."""
    return np.asarray((lon_deg + 180.0) % 360.0 - 180.0, dtype=float)
