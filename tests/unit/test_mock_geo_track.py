"""The mock's incremental geodetic positions (:mod:`sitl_mock.geo_track`) against the full conversion."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.core.frames import GeoOrigin
from sitl_mock.geo_track import LINEAR_RADIUS_M, GeoTrack

#: GLOBAL_POSITION_INT's resolution is 1e-7 degree (1 cm) and 1 mm; the track must be far finer:
#: of the order LINEAR_RADIUS_M**2 / R_earth (0.6e-6 m) of the module docstring (1.5e-6 m seen
#: over 150 random origins)
TOLERANCE_M = 3e-6
M_PER_DEG = 111_320.0  # of latitude, and of longitude at the equator

@settings(max_examples=40, deadline=None)
@given(lat=st.floats(-80.0, 80.0), lon=st.floats(-180.0, 179.999), alt=st.floats(-100.0, 4000.0),
       seed=st.integers(0, 2**32 - 1))
def test_the_track_reports_what_the_full_conversion_does(lat: float, lon: float, alt: float, seed: int) -> None:
    origin = GeoOrigin(lat, lon, alt)
    rng = np.random.default_rng(seed)
    n = 6
    track = GeoTrack(origin, n)
    pos = np.column_stack([rng.uniform(-3000, 3000, (n, 2)), rng.uniform(0, 500, n)])
    vel = rng.normal(0.0, 6.0, (n, 3))
    for _ in range(120):  # small steps (re-based every few) and, now and then, a jump (a reboot)
        pos = pos + vel * 0.02 * rng.integers(1, 40)
        if rng.random() < 0.05:
            pos[rng.integers(n)] += rng.normal(0.0, 500.0, 3)
        got = track.geodetic(pos)
        want = origin.enu_to_geodetic(pos)
        err = np.abs(got - want)
        err[:, 1] = np.minimum(err[:, 1], 360.0 - err[:, 1])  # either side of the antimeridian
        m_per_deg_lon = M_PER_DEG * np.cos(np.radians(want[:, 0]))
        err_m = err * np.column_stack([np.full(len(err), M_PER_DEG), m_per_deg_lon, np.ones(len(err))])
        assert np.all(err_m <= TOLERANCE_M), (err_m.max(axis=0), pos)
    assert track.conversions < 120 * n  # it did not convert every step


def test_a_vehicle_at_rest_is_converted_once_and_one_that_moves_far_again() -> None:
    origin = GeoOrigin(35.7275, -78.696, 100.0)
    track = GeoTrack(origin, 2)
    pos = np.array([[10.0, 20.0, 0.0], [-50.0, 5.0, 30.0]])
    for _ in range(50):
        track.geodetic(pos)
    assert track.conversions == 2
    pos[1, 0] += 0.9 * LINEAR_RADIUS_M
    track.geodetic(pos)
    assert track.conversions == 2
    pos[1, 0] += 0.2 * LINEAR_RADIUS_M
    track.geodetic(pos)
    assert track.conversions == 3
