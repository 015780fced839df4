"""The radio in the loop: the relays' reports turned into a learned channel the planner and every cap use.

One job: take the radio reports each vehicle's payload sends (docs/RADIO_REPORTS.md; received by the
backend like all telemetry, from the locked peer, signed when keyed), turn each into a measured gain
at the vehicle's position (mission ENU m; received power less the transmitter's known power), feed
:class:`controller.model.channel_estimate.ChannelEstimate`, and hand the fit to the planner's radio
model (exponents, reference loss, the SI gains' upper bound where the UAVs are), to the path rule
(the upper bound over each flown leg) and to the cap watch (the mean). With ``radio.estimation =
"off"``, or while no report has arrived, nothing changes: the mission's law, as before.
"""

from __future__ import annotations

import asyncio
import bisect
import copy
import math
import sys
import time
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from controller.core.units import w_to_dbm
from controller.model.channel_estimate import ChannelEstimate, EstimateConfig

if TYPE_CHECKING:  # not at run time: the worker process imports this module for _fit, and needs no more
    from controller.flight.caps_flight import CapsFlight
    from controller.flight.context import FlightContext

__all__ = ["FIT_PERIOD_S", "POWER_GUARD_S", "RadioEstimation"]

#: a neighbour's report is used only this long (wall s) away from any power write on the transmitter
POWER_GUARD_S = 0.1
#: the estimate is fitted again at most this often (wall s); it runs in the worker process, off the loop
FIT_PERIOD_S = 0.5
#: a relay-to-relay report is placed where its transmitter was when heard: interpolated between two
#: fixes at most TRACK_GAP_S apart, or the nearest fix within TRACK_NEAR_S (vehicle s); else dropped
TRACK_GAP_S, TRACK_NEAR_S = 1.5, 0.25
#: fixes kept per vehicle for that (a few seconds of reports)
TRACK_KEPT = 32


def _fit(est: ChannelEstimate) -> tuple[ChannelEstimate, float]:
    """The worker's job: ``est`` fitted (in the worker, a pickled copy) and the fit's wall seconds."""
    t0 = time.monotonic()
    est.fit()
    return est, time.monotonic() - t0


class RadioEstimation:
    """The learned channel of one flight; ``caps`` keeps the power log a neighbour's report is read against."""

    def __init__(self, ctx: FlightContext, caps: CapsFlight) -> None:
        self.ctx = ctx
        self.caps = caps
        m = ctx.mission
        r = m.radio
        self.enabled = r.estimation == "on"
        self.estimate = ChannelEstimate(m, EstimateConfig(cap_risk=float(r.cap_risk),
                                                          decorrelation_m=float(r.shadowing_decorrelation_m)))
        self.si_dbm = np.atleast_1d(np.asarray(w_to_dbm(np.asarray(m.interference.si_power_w, dtype=float)),
                                               dtype=float))
        self.bs_dbm = float(r.bs_power_dbm)
        self.ue_dbm = float(r.ue_power_dbm)
        #: per (sysid, report name) the latest value, dBm
        self.latest: dict[tuple[int, str], float] = {}
        #: per (receiving sysid, report name) the latest measured gain, dB
        self.latest_gain_db: dict[tuple[int, str], float] = {}
        self.warned = False
        #: the learned channel is in use (planner, path rule, cap watch); only ever set with estimation on
        self.applied = False
        self.dropped = 0
        self._fitted_s = -math.inf
        #: the fit running in the worker process (its result: the fitted copy and its wall seconds)
        self._fit_task: asyncio.Future[tuple[ChannelEstimate, float]] | None = None
        #: wall seconds of the last fit (on the worker)
        self.fit_s = 0.0
        #: per vehicle its recent fixes (wall time, mission ENU m), from its reports and its telemetry
        self.tracks: dict[int, list[tuple[float, NDArray[np.float64]]]] = {}

    # ------------------------------------------------------------------ reports -> gains
    def ingest(self) -> int:
        """Take every vehicle's new reports into the estimate; returns how many were taken."""
        ctx = self.ctx
        b = ctx.backend
        ids = list(ctx.chain)
        here, age_s = b.positions(ids)
        now = time.monotonic()
        batch: list[tuple[int, Any]] = []
        for s in ids:
            try:
                reports = b.take_radio_reports(s)
            except (KeyError, AttributeError):
                continue
            for rep in reports:
                self.latest[(s, rep.name)] = rep.value_dbm
                if rep.lla is None:
                    self.dropped += 1
                else:
                    batch.append((s, rep))
        # one conversion for every report (the frame conversion is the costly part per report)
        xs = np.asarray(b.origin.geodetic_to_enu(np.array([rep.lla for _, rep in batch], dtype=float)),
                        dtype=float).reshape(-1, 3) if batch else np.zeros((0, 3))
        # every report carries its vehicle's position when it arrived: the track on which a relay's
        # transmission is placed when a neighbour reports it (where it was then, not where it is now)
        for (s, rep), x in zip(batch, xs, strict=True):
            self._fix(s, rep.received_s, x)
        for k, s in enumerate(ids):
            if np.isfinite(here[k]).all() and np.isfinite(age_s[k]):
                self._fix(s, now - float(age_s[k]), here[k])
        for (s, rep), x in zip(batch, xs, strict=True):
            self._add(s, x, rep.name, rep.value_dbm, rep.received_s)
        return len(batch)

    def _fix(self, sysid: int, t_wall: float, x_m: NDArray[np.float64]) -> None:
        """One fix of ``sysid``'s track: at wall time ``t_wall``, at ``x_m`` (mission ENU m)."""
        track = self.tracks.setdefault(sysid, [])
        if track and abs(track[-1][0] - t_wall) < 1e-3:
            return  # one burst of reports, one fix
        bisect.insort(track, (t_wall, np.array(x_m, dtype=float)), key=lambda e: e[0])
        del track[:-TRACK_KEPT]

    def position_at(self, sysid: int, t_wall: float) -> NDArray[np.float64] | None:
        """Where ``sysid`` was at wall time ``t_wall`` (mission ENU m) by its track, or None when no fix
        is near enough (:data:`TRACK_GAP_S`, :data:`TRACK_NEAR_S`, vehicle seconds)."""
        track = self.tracks.get(sysid)
        if not track:
            return None
        scale = self.ctx.clock.time_scale  # vehicle seconds per wall second
        k = bisect.bisect_right(track, t_wall, key=lambda e: e[0])
        before, after = (track[k - 1] if k > 0 else None), (track[k] if k < len(track) else None)
        if before is not None and after is not None and (after[0] - before[0]) * scale <= TRACK_GAP_S:
            u = (t_wall - before[0]) / (after[0] - before[0]) if after[0] > before[0] else 0.0
            return np.asarray(before[1] + u * (after[1] - before[1]), dtype=float)
        near = min((e for e in (before, after) if e is not None), key=lambda e: abs(e[0] - t_wall))
        return near[1].copy() if abs(near[0] - t_wall) * scale <= TRACK_NEAR_S else None

    def _add(self, s: int, x: NDArray[np.float64], name: str, value_dbm: float, t_wall: float) -> None:
        m = self.ctx.mission
        est = self.estimate
        kind, ident = name[2:3], name[3:]
        if kind == "S" and ident.isdigit() and int(ident) < self.si_dbm.size:
            est.add_si(int(ident), s, x, value_dbm - float(self.si_dbm[int(ident)]))
        elif kind == "B" and not ident:
            self.latest_gain_db[(s, name)] = value_dbm - self.bs_dbm
            est.add_link(False, (0, s), m.bs_m, x, value_dbm - self.bs_dbm)
        elif kind == "E" and not ident:
            self.latest_gain_db[(s, name)] = value_dbm - self.ue_dbm
            est.add_link(bool(m.ue_aerial), (-1, s), m.ue_m, x, value_dbm - self.ue_dbm)
        elif kind == "V" and ident.isdigit():
            o = int(ident)
            tx_dbm = self._settled_dbm(o, t_wall)
            tx_m = self.position_at(o, t_wall) if o != s else None
            if tx_dbm is None or tx_m is None:
                self.dropped += 1
                return
            self.latest_gain_db[(s, name)] = value_dbm - tx_dbm
            est.add_link(True, (o, s), tx_m, x, value_dbm - tx_dbm)
        else:
            self.dropped += 1

    def _settled_dbm(self, sysid: int, t_wall: float) -> float | None:
        """The power ``sysid`` transmitted at wall time ``t_wall`` (dBm), or None when a write was near
        (:data:`POWER_GUARD_S`): what a neighbour heard then is attributed to the right power only
        between writes (the power log of :class:`~controller.flight.caps_flight.CapsFlight`)."""
        log = self.caps.power_log.get(sysid)
        if not log:
            return None
        k = bisect.bisect_right(log, t_wall, key=lambda e: e[0]) - 1
        if k < 0 or t_wall - log[k][0] < POWER_GUARD_S or (k + 1 < len(log) and log[k + 1][0] - t_wall < POWER_GUARD_S):
            return None
        if not log[k][2]:
            # between a write and its read-back the vehicle transmits the old power or the new one (the
            # log keeps the larger, which the caps need): a decrease would be read as a weaker channel
            return None
        return float(w_to_dbm(log[k][1]))

    # ------------------------------------------------------------------ the estimate -> planner and caps
    async def refresh(self, uav_m: NDArray[np.float64] | None = None, sysids: list[int] | None = None) -> None:
        """Take the new reports, fit (in the worker process, at most every :data:`FIT_PERIOD_S`), and hand
        the estimate to the planner (at UAV positions ``uav_m``, mission ENU m, chain order of
        ``sysids``), the path rule and the cap watch."""
        if not self.enabled:
            return
        self.ingest()
        if not self.estimate.reports:
            if not self.warned:
                self.warned = True
                print("skyrelay run: warning: no radio reports from the vehicles (docs/RADIO_REPORTS.md): planning "
                      "and capping with the mission's nominal channel", file=sys.stderr)
                self.ctx.event("radio_estimation", status="no_reports")
            return
        task = self._fit_task
        if task is not None and (task.done() or not self.estimate.fitted):
            # the first fit is awaited (before take-off); later ones are taken when done, never waited for
            fitted, self.fit_s = await task
            self._swap(fitted)
        if self._fit_task is None and time.monotonic() - self._fitted_s >= FIT_PERIOD_S:
            # fitted on a copy whose bins are frozen (the live estimate keeps adding), so the caps read
            # a whole estimate while the worker runs; swapped in at a later refresh
            fitting = copy.copy(self.estimate)
            fitting._si_bins = {k: list(v) for k, v in self.estimate._si_bins.items()}
            fitting._link_bins = {k: list(v) for k, v in self.estimate._link_bins.items()}
            fitting.fields = list(fitting.fields)
            self._fitted_s = time.monotonic()
            # in the controller's worker process (a fit holds the GIL for seconds): the fitted copy comes back
            self._fit_task = asyncio.ensure_future(self.ctx.worker.call(_fit, fitting))
            if not self.estimate.fitted:
                fitted, self.fit_s = await self._fit_task
                self._swap(fitted)
        est = self.estimate
        if not est.fitted:
            return
        ctx = self.ctx
        g2 = None
        if uav_m is not None and np.isfinite(uav_m).all():
            g2 = 10.0 ** (est.si_upper_db(uav_m) / 10.0)
        set_channel = getattr(ctx.planner, "set_channel", None)
        if set_channel is not None:
            set_channel(est.alpha_a2a, est.alpha_a2g, est.eta_db, g2)
        power = self.caps.power
        power.alpha, power.eta_db = est.alpha_a2g, est.eta_db
        power.path_residual_db = est.path_upper_db
        watch = self.caps.cap_watch
        watch.alpha, watch.eta_db = est.alpha_a2g, est.eta_db
        watch.residual_db = lambda p: est.si_residual(p)[0]
        if not self.applied:
            self.applied = True
            ctx.event("radio_estimation", status="learning", **{k: v for k, v in est.summary().items()
                                                                if k in ("alpha_a2a", "alpha_a2g", "eta_db")})

    def _swap(self, fitted: ChannelEstimate) -> None:
        """The fitted estimate takes over, with the live bins (reports added while it was fitted)."""
        live = self.estimate
        fitted._si_bins, fitted._link_bins, fitted.reports = live._si_bins, live._link_bins, live.reports
        self.estimate, self._fit_task = fitted, None

    # ------------------------------------------------------------------ the flow the reports give
    def reported_max_flow_bps(self, sysids: list[int], uav_m: NDArray[np.float64], p_w: NDArray[np.float64]) -> float:
        """The chain's max flow (bit/s, line topology) with every hop's gain and each relay's SI
        interference as its reports measured them (the latest); the BS's and UE's interference and
        the safety term from the planner's model. NaN when a hop has no report."""
        ctx = self.ctx
        model = getattr(ctx.planner, "model", None)
        if model is None or ctx.mission.graph.topology != "line" or not np.isfinite(uav_m).all():
            return math.nan
        state = model.evaluate(np.asarray(uav_m, dtype=float), np.asarray(p_w, dtype=float))
        n = len(sysids)
        p_node = state.p_node_w
        gain_db = np.full(n + 1, math.nan)
        for k in range(n + 1):  # hop k joins nodes k and k + 1; node j >= 1 is sysids[j - 1]
            if k == 0:
                gain = self.latest_gain_db.get((sysids[0], "RXB"))
            elif k == n:
                gain = self.latest_gain_db.get((sysids[-1], "RXE"))
            else:
                gain = self.latest_gain_db.get((sysids[k], f"RXV{sysids[k - 1]}"))
                if gain is None:
                    gain = self.latest_gain_db.get((sysids[k - 1], f"RXV{sysids[k]}"))
            if gain is not None:
                gain_db[k] = gain
        if not np.isfinite(gain_db).all():
            return math.nan
        den = state.den_w.copy()
        e = state.topology.n_edges
        for k, s in enumerate(sysids):
            vals = [self.latest.get((s, f"RXS{j}")) for j in range(self.si_dbm.size)]
            if all(v is not None for v in vals):
                i_w = float(np.sum(10.0 ** ((np.array(vals, dtype=float) - 30.0) / 10.0)))
                for h in np.flatnonzero(state.topology.rx == k + 1):
                    den[h] += i_w - state.interference_rx_w[k + 1]
        g = 10.0 ** (gain_db / 10.0)
        sir_f = p_node[:n + 1] * g / den[:n + 1]
        sir_b = p_node[1:n + 2] * g / den[e:e + n + 1]
        rates = 0.5 * model.bandwidth_hz * (np.log2(1.0 + sir_f) + np.log2(1.0 + sir_b))
        return float(rates.min())

    def gains_view(self, sysids: list[int], uav_m: NDArray[np.float64]) -> dict[int, dict[str, float]] | None:
        """Per vehicle at ``uav_m`` (mission ENU m) its strongest SI link as measured (latest report),
        by the mission's law, by the estimate (law and field) and the estimate's sd, dB; None before a fit."""
        if not self.applied or not np.isfinite(uav_m).all():
            return None
        m = self.ctx.mission
        est = self.estimate
        d = np.linalg.norm(uav_m[:, None, :] - est.si_m[None, :, :], axis=-1)
        with np.errstate(divide="ignore"):
            nominal = -(10.0 * m.radio.alpha_a2g * np.log10(d) + m.radio.eta_db)
            law = -(10.0 * est.alpha_a2g * np.log10(d) + est.eta_db)
        mean, sd = est.si_residual(uav_m)
        out: dict[int, dict[str, float]] = {}
        for k, s in enumerate(sysids):
            meas = np.array([self.latest.get((s, f"RXS{j}"), math.nan) for j in range(self.si_dbm.size)]) - self.si_dbm
            j = int(np.nanargmax(meas)) if np.isfinite(meas).any() else int(np.argmax(nominal[k]))
            out[s] = {"measured_db": float(meas[j]), "nominal_db": float(nominal[k, j]),
                      "estimate_db": float(law[k, j] + mean[k, j]), "sd_db": float(sd[k, j])}
        return out

    def summary(self) -> dict[str, Any] | None:
        """The ``radio_estimate`` block of the result JSON (None when off)."""
        if not self.enabled:
            return None
        return {**self.estimate.summary(), "applied": self.applied, "dropped_reports": self.dropped,
                "last_fit_s": self.fit_s}
