"""Radio reports into measured gains (controller.flight.radio_estimation): which power and which place
each report of a relay's transmission is read against.

A neighbour's report of relay ``o`` is a gain only once ``o``'s power and position then are known:
between a write and its read-back the power in force is the old one or the new one, and a moving
transmitter is where it was when it was heard, not where it is when the loop reads the report.
"""

from __future__ import annotations

import math
import time
from types import SimpleNamespace
from typing import Any, cast

import numpy as np
import pytest
from numpy.typing import NDArray

from controller.core.units import dbm_to_w
from controller.flight.radio_estimation import RadioEstimation
from controller.links.vehicle_state import RadioReport
from controller.model.mission import Mission

RX, TX = 1, 2  # the reporting relay and the relay it hears (system ids)


class Backend:
    """The two calls ingest makes of a link backend, on a scripted state (positions mission ENU m)."""

    def __init__(self, mission: Mission) -> None:
        self.origin = mission.origin
        self.now_m: dict[int, NDArray[np.float64]] = {}
        self.reports: dict[int, list[RadioReport]] = {RX: [], TX: []}

    def report(self, sysid: int, name: str, dbm: float, t_wall: float, at_m: Any) -> None:
        lla = self.origin.enu_to_geodetic(np.asarray(at_m, dtype=float).reshape(1, 3))[0]
        self.reports[sysid].append(RadioReport(name, dbm, 0, t_wall, (float(lla[0]), float(lla[1]), float(lla[2]))))

    def take_radio_reports(self, sysid: int) -> list[RadioReport]:
        out, self.reports[sysid] = self.reports[sysid], []
        return out

    def positions(self, sysids: list[int]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return np.array([self.now_m[s] for s in sysids]), np.zeros(len(sysids))


def _estimation(mission: Mission, log: list[tuple[float, float, bool]]) -> tuple[RadioEstimation, Backend]:
    backend = Backend(mission)
    ctx = SimpleNamespace(mission=mission, backend=backend, clock=SimpleNamespace(time_scale=10.0), chain=(RX, TX))
    caps = SimpleNamespace(power_log={TX: log}, power=SimpleNamespace(unconfirmed_dbm={}))
    return RadioEstimation(cast(Any, ctx), cast(Any, caps)), backend


def _link_bins(est: RadioEstimation) -> list[tuple[float, float]]:
    """Each relay-to-relay bin as (mean gain dB, mean 10 log10 distance)."""
    return [(v[0] / v[1], v[2] / v[1]) for k, v in est.estimate._link_bins.items() if k[0] and k[1] == (RX, TX)]


def test_a_report_between_a_write_and_its_read_back_is_not_read_against_either_power(
        paper_mission: Mission) -> None:
    t0 = time.monotonic() - 10.0  # every report in the past of the ingest
    old_w, new_w = float(dbm_to_w(10.0)), float(dbm_to_w(0.0))
    # a decrease sent at t0 - 0.5 (the log keeps the larger, old power: what the caps must assume) and
    # read back at t0 + 0.5; before it, 10 dBm settled since long ago
    log = [(t0 - 10.0, old_w, True), (t0 - 0.5, old_w, False), (t0 + 0.5, new_w, True)]
    radio, backend = _estimation(paper_mission, log)
    rx_m, tx_m = np.array([0.0, 0.0, 20.0]), np.array([30.0, 0.0, 20.0])
    backend.now_m = {RX: rx_m, TX: tx_m}
    for t in (t0 - 2.0, t0 - 0.3, t0, t0 + 0.2):  # the transmitter's own fixes (its reports of the BS)
        backend.report(TX, "RXB", -60.0, t, tx_m)
    backend.report(RX, "RXV2", -40.0, t0, rx_m)  # heard inside the write's window: which power is unknown
    backend.report(RX, "RXV2", -45.0, t0 - 2.0, rx_m)  # heard at the settled 10 dBm
    radio.ingest()
    bins = _link_bins(radio)
    assert len(bins) == 1, bins
    gain_db, ld = bins[0]
    assert gain_db == pytest.approx(-45.0 - 10.0)  # only the settled report, at the settled power
    assert ld == pytest.approx(10.0 * math.log10(30.0))


def test_a_moving_transmitter_is_placed_where_it_was_when_heard(paper_mission: Mission) -> None:
    t0 = time.monotonic() - 10.0
    radio, backend = _estimation(paper_mission, [(t0 - 10.0, float(dbm_to_w(10.0)), True)])
    rx_m = np.array([0.0, 0.0, 20.0])
    # the transmitter flies east at 10 m/s (vehicle time, x10): 40 m at t0, 50 m 0.1 wall s later, and
    # 100 m by the time the loop reads the report
    backend.report(TX, "RXB", -60.0, t0, [40.0, 0.0, 20.0])
    backend.report(TX, "RXB", -60.0, t0 + 0.1, [50.0, 0.0, 20.0])
    backend.report(RX, "RXV2", -50.0, t0 + 0.05, rx_m)
    backend.report(RX, "RXV2", -50.0, t0 + 2.0, rx_m)  # no fix of the transmitter near it: dropped
    backend.now_m = {RX: rx_m, TX: np.array([100.0, 0.0, 20.0])}
    dropped = radio.dropped
    radio.ingest()
    bins = _link_bins(radio)
    assert len(bins) == 1, bins
    assert bins[0][1] == pytest.approx(10.0 * math.log10(45.0), abs=1e-6)  # interpolated, not 100 m
    assert radio.dropped == dropped + 1
    assert np.allclose(cast(NDArray[np.float64], radio.position_at(TX, t0 + 0.05)), [45.0, 0.0, 20.0])
