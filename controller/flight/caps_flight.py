"""The interference caps on the whole flight: the power writes and telemetry samples of every phase.

One job: carry out :mod:`controller.flight.power_policy` for one flight over MAVLink. The
policy decides which power a vehicle may transmit on the path it may fly and in which order the
power write and the motion command go out; this class keeps the state that needs (the power that
may be in force, the leg each vehicle was last commanded, its measured speed and WPNAV_ACCEL, the
longest recent write round trip), does the writes (confirmed by read-back) and feeds every
telemetry sample to :class:`~controller.flight.cap_watch.CapWatch` (the per-phase and
per-iteration worst margins of the result JSON, exit 1 on a breach) and to the policy's tracking
statistic. The phases call it from where they live: first contact, the path-safe power before
arming, take-off and transit (:mod:`controller.flight.preflight`), each iteration's moves
(:mod:`controller.flight.iteration`), re-attachment (:mod:`controller.flight.reattach`) and the end
action (:mod:`controller.flight.ending`).

Positions are mission ENU metres; powers W inside, dBm in the power parameter; the latencies of
the stopping distance are vehicle seconds.
"""

from __future__ import annotations

import asyncio
import bisect
import math
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.core.units import dbm_to_w, w_to_dbm
from controller.flight.cap_watch import CapWatch
from controller.flight.context import FlightContext
from controller.flight.fleet import FleetState
from controller.flight.guard import POLLS_PER_PERIOD
from controller.flight.power_policy import (
    DEFAULT_ACCEL_M_S2,
    MovePlan,
    PowerPolicy,
    SpeedEstimate,
    power_change_needed,
    stopping_distance_m,
)
from controller.links.base import LinkError

__all__ = ["CapsFlight", "MoveOrder"]


@dataclass
class MoveOrder:
    """One iteration's moves after the decreases they need were confirmed (chain order of ``sysids``).

    ``setpoints_m`` (mission ENU m): the setpoint of every vehicle (a held one keeps its last);
    ``power_dbm``: the power each flies this iteration; ``later``: the writes (sysid -> dBm) that go
    out with the setpoints; ``go``: indices of the vehicles whose setpoint goes out.
    """

    setpoints_m: NDArray[np.float64]
    power_dbm: NDArray[np.float64]
    later: dict[int, float]
    go: list[int]


class CapsFlight:
    """The power policy of one flight over MAVLink (see the module docstring).

    Parameters
    ----------
    ctx:
        The flight's collaborators.
    fleet:
        Which vehicles are in the chain (a failed write of a silent vehicle marks it lost there).
    refresh_channel:
        Takes the relays' new radio reports into the learned channel before a path's powers are
        chosen (:meth:`controller.flight.radio_estimation.RadioEstimation.refresh`).
    """

    def __init__(self, ctx: FlightContext, fleet: FleetState,
                 refresh_channel: Callable[[], Awaitable[None]]) -> None:
        self.ctx = ctx
        self.fleet = fleet
        self.refresh_channel = refresh_channel
        self.power = PowerPolicy(ctx.mission)
        self.cap_watch = CapWatch(ctx.mission)
        #: per vehicle the power parameter last read back (dBm): the power in force
        self.power_dbm: dict[int, float] = {}
        #: where each vehicle this loop launched stood before take-off (its home for the end path)
        self.ground_m: dict[int, NDArray[np.float64]] = {}
        #: per vehicle the leg last commanded: from, to (mission ENU m) and its stopping distance (m)
        self.legs: dict[int, tuple[NDArray[np.float64], NDArray[np.float64], float]] = {}
        self.speed = SpeedEstimate()
        self.accel_m_s2: dict[int, float] = {}
        #: the longest recent power-write round trip, vehicle s (decays by half per write)
        self.write_s = 0.0
        #: per vehicle (wall time, largest power that may be in force W, settled) after every write and
        #: read-back; ``settled``: no write was unconfirmed then, so the power in force is known exactly
        self.power_log: dict[int, list[tuple[float, float, bool]]] = {}

    # ------------------------------------------------------------------ state and samples
    def in_force_w(self, sysid: int) -> float:
        """The largest power that may be in force on ``sysid`` (W); P_max before any read-back."""
        ctx = self.ctx
        return self.power.in_force_w(sysid, self.power_dbm.get(sysid, ctx.mission.radio.p_max_dbm))

    def note_power(self, sysid: int) -> None:
        """Log (wall time, largest power that may be in force W, settled) after a write or a read-back."""
        settled = sysid not in self.power.unconfirmed_dbm
        self.power_log.setdefault(sysid, []).append((time.monotonic(), self.in_force_w(sysid), settled))

    def in_force_at_w(self, sysid: int, t_wall: float) -> float:
        """The largest power that may have been in force on ``sysid`` at wall time ``t_wall`` (W)."""
        log = self.power_log.get(sysid)
        if not log:
            return self.in_force_w(sysid)
        k = bisect.bisect_right(log, t_wall, key=lambda e: e[0]) - 1
        return log[k][1] if k >= 0 else float(dbm_to_w(self.ctx.mission.radio.p_max_dbm))

    def watch(self, phase: str, sysids: Sequence[int], positions_m: NDArray[np.float64] | None = None,
              iteration: int | None = None) -> None:
        """One telemetry sample: the caps at the measured positions, with the power that may have been
        in force when each was sampled (a position arrives late; a write may have gone out since),
        and the tracking of each leg."""
        ctx = self.ctx
        if not sysids:
            return
        if positions_m is None:
            positions_m, _ = ctx.backend.positions(sysids)
        _, ages = ctx.backend.positions(sysids)
        t_now = time.monotonic()
        p_w = np.array([self.in_force_at_w(s, t_now - a) if np.isfinite(a) else self.in_force_w(s)
                        for s, a in zip(sysids, ages, strict=True)])
        self.cap_watch.sample(phase, sysids, positions_m, p_w, iteration)
        now = ctx.clock.mission_time_s()
        for k, s in enumerate(sysids):
            if np.isfinite(ages[k]):
                self.speed.update(s, positions_m[k], now - ages[k] * ctx.clock.time_scale)
        legs = [k for k, s in enumerate(sysids) if s in self.legs]
        if legs:
            self.power.tracking.observe(positions_m[legs], np.array([self.legs[sysids[k]][0] for k in legs]),
                                        np.array([self.legs[sysids[k]][1] for k in legs]),
                                        np.array([self.legs[sysids[k]][2] for k in legs]))

    async def wait_arrival(self, sysids: Sequence[int], targets_m: NDArray[np.float64],
                           timeout_wall_s: float, tolerance_m: float, phase: str | None = None,
                           iteration: int | None = None) -> bool:
        """:meth:`Guard.wait_arrival` at the clock's poll and resend periods (mission ENU m); with a
        ``phase``, every poll is a telemetry sample of the caps (:meth:`watch`)."""
        on_poll = None if phase is None else (lambda p: self.watch(phase, sysids, p, iteration=iteration))
        clock = self.ctx.clock
        return await self.ctx.guard.wait_arrival(sysids, targets_m, timeout_wall_s, tolerance_m,
                                                 poll_s=clock.poll_s, resend_wall_s=clock.resend_wall_s,
                                                 on_poll=on_poll)

    def set_legs(self, sysids: Sequence[int], from_m: NDArray[np.float64], to_m: NDArray[np.float64]) -> None:
        """Record the legs just commanded (take-off, transit), with no stopping distance."""
        for k, s in enumerate(sysids):
            self.legs[s] = (np.array(from_m[k], dtype=float), np.array(to_m[k], dtype=float), 0.0)

    def fading_g2(self, n_uav: int) -> NDArray[np.float64]:
        """``(N, M)`` the fading draws of each chain position's SI links in the planner's radio model
        (ones without fading), so the path rule and the planner's caps use the same channel."""
        model = getattr(self.ctx.planner, "model", None)
        if model is None or getattr(model, "fading", "none") == "none":
            return np.ones((n_uav, self.power.si_m.shape[0]))
        return np.asarray(model.structure(n_uav).g2_si[1:-1], dtype=float)

    # ------------------------------------------------------------------ writes
    async def write_confirmed(self, change: dict[int, float], *, strict: bool = False) -> set[int]:
        """Write the power parameter (sysid -> dBm) and wait for each read-back; returns the unconfirmed.

        ``strict``: a failure is a :class:`LinkError` (pre-flight, re-attach) instead of a logged retry.
        """
        ctx = self.ctx
        cfg = ctx.cfg
        if not change:
            return set()
        for s, dbm in change.items():
            self.sent(s, dbm)
        t0 = time.monotonic()
        results = await ctx.guard.each(list(change), lambda s: ctx.backend.set_param(
            s, cfg.power_param, change[s], cfg.power_param_component))
        self.write_s = max(0.5 * self.write_s, (time.monotonic() - t0) * ctx.clock.time_scale)
        if strict:
            ctx.guard.raise_first(results)
        ok = self.fleet.split_failures(results, retry_later="power_write_failed")
        for s, readback in ok.items():
            self.confirmed(s, float(readback))
        held = {s for s in change if s not in ok}
        for s in sorted(held):
            if s in self.fleet.active:
                ctx.event("move_held", s, reason="power decrease not confirmed", power_dbm=change[s])
        return held

    def sent(self, sysid: int, dbm: float) -> None:
        """A power write goes out (unconfirmed: it may be in force from now on)."""
        self.power.written(sysid, dbm, confirmed=False)
        self.note_power(sysid)

    def confirmed(self, sysid: int, readback_dbm: float) -> None:
        """A read-back of the power parameter: the power in force now."""
        self.power_dbm[sysid] = float(readback_dbm)
        self.power.written(sysid, float(readback_dbm), confirmed=True)
        self.note_power(sysid)

    async def write_lowest(self, sysids: Sequence[int], *, strict: bool) -> None:
        """The radio's lowest setting on every vehicle, confirmed: the safest power before anything is known."""
        await self.write_confirmed(dict.fromkeys(sysids, float(self.ctx.mission.radio.p_min_dbm)), strict=strict)

    async def write_path_powers(self, sysids: Sequence[int], starts_m: NDArray[np.float64],
                                airborne: Sequence[int] = ()) -> None:
        """Before take-off (or, for the ``airborne`` ones, before the transit): the power that keeps
        every cap on the climb by ``takeoff_altitude_m`` and the transit to ``starts_m`` (mission ENU m,
        order of ``sysids``), confirmed; :class:`PathCapError` if even ``p_min`` cannot."""
        ctx = self.ctx
        b = ctx.backend
        here, _ = b.positions(sysids)
        await self.refresh_channel()  # the reports heard on the ground: the take-off path's caps on the learned channel
        accel = await ctx.guard.each(list(sysids), lambda s: b.get_param(s, "WPNAV_ACCEL", 1))
        for s, v in accel.items():
            # cm/s^2; the braking of the stopping distance (power_policy), ArduCopter's default if unreadable
            if isinstance(v, BaseException) or not float(v) > 0:
                self.accel_m_s2[s] = DEFAULT_ACCEL_M_S2
            else:
                self.accel_m_s2[s] = float(v) / 100.0
        change = {}
        g2 = self.fading_g2(len(ctx.chain))
        for k, s in enumerate(sysids):
            flying = s in airborne
            if not flying:
                self.ground_m[s] = here[k].copy()
            p_w = self.power.preflight_w(b.describe(s), here[k], np.asarray(starts_m[k], dtype=float),
                                         g2[ctx.chain.index(s)], climb_m=0.0 if flying else None)
            change[s] = float(w_to_dbm(p_w))
        ctx.event("preflight_power", powers_dbm={str(s): round(v, 3) for s, v in change.items()},
                  margin_m=round(self.power.margin_m, 3))
        await self.write_confirmed(change, strict=True)

    async def make_safe_here(self, sysid: int) -> None:
        """A vehicle re-attached in the air (it may have flown out of this loop's hands, e.g. RTL and
        back to GUIDED by someone else): its power lowered, confirmed, to what keeps every cap where it
        is, and its leg restarted from where it is (a stale leg would count as tracking error) towards
        its last setpoint (GUIDED keeps flying to it: the bound of the stopping distance)."""
        ctx = self.ctx
        here, _ = ctx.backend.positions([sysid])
        last = self.legs.get(sysid)
        self.legs[sysid] = (here[0].copy(), (last[1] if last is not None else here[0]).copy(), 0.0)
        g2 = self.fading_g2(len(ctx.chain))[ctx.chain.index(sysid)]
        safe_w = float(self.power.point_caps_w(here, g2[None, :])[0])
        if self.in_force_w(sysid) > safe_w * (1 + 1e-9):
            await self.write_confirmed({sysid: float(w_to_dbm(max(safe_w, self.power.p_min_w)))}, strict=True)

    async def write_hold_powers(self, sysids: Sequence[int], positions_m: NDArray[np.float64],
                                planned_w: NDArray[np.float64]) -> None:
        """Vehicles holding at ``positions_m``: the planned powers where safe within the margin, confirmed."""
        safe_w = self.power.point_caps_w(positions_m, self.fading_g2(len(sysids)))
        planned = np.asarray(planned_w, dtype=float).reshape(-1)
        new_dbm = np.asarray(w_to_dbm(np.minimum(planned, safe_w)), dtype=float).reshape(-1)
        change = {s: float(new_dbm[k]) for k, s in enumerate(sysids)
                  if power_change_needed(float(new_dbm[k]), self.power_dbm[s], self.power.deadband_db,
                                         self.power.raise_deadband_db, cap_limited=bool(safe_w[k] < planned[k]))
                  or self.in_force_w(s) > safe_w[k] * (1 + 1e-9)}
        await self.write_confirmed(change)

    async def reread(self, sysids: Sequence[int], written: Sequence[int] = ()) -> None:
        """At a period's end: every power and speed this loop relies on, read back from the vehicles.

        The power parameter of each vehicle not written this period (a write is confirmed by its own
        read-back) and WPNAV_SPEED of every one. A value this loop did not set is an ``outside_write``
        event (another station, a pilot, a script): the power found is the power in force from now
        on (the caps are sampled with it at once, and the next iteration plans from it); a speed
        found is set back to ``safety.max_speed_m_s`` (the stopping distances assume it). A read that
        fails is a ``reread_failed`` event; the flight goes on.
        """
        ctx = self.ctx
        b, cfg = ctx.backend, ctx.cfg
        speed_cm_s = float(np.float32(100.0 * ctx.mission.safety.max_speed_m_s))
        skip = set(written)

        async def one(s: int) -> tuple[float | None, float]:
            async def power() -> float | None:
                return None if s in skip else float(await b.get_param(s, cfg.power_param, cfg.power_param_component))

            async def speed() -> float:
                return float(await b.get_param(s, "WPNAV_SPEED", 1))

            if b.concurrent_params:
                p, v = await asyncio.gather(power(), speed())
                return p, v
            return await power(), await speed()  # one at a time (LinkBackend.concurrent_params)

        results = await ctx.guard.each(list(sysids), one)
        found_power: list[int] = []
        for s, r in results.items():
            if isinstance(r, BaseException):
                ctx.event("reread_failed", s, error=str(r))
                continue
            power_dbm, speed = r
            known = self.power_dbm.get(s)
            if power_dbm is not None and known is not None and abs(power_dbm - known) > 1e-4:
                ctx.event("outside_write", s, param=cfg.power_param, set_dbm=round(known, 3),
                          found_dbm=round(power_dbm, 3), action="the power found is in force")
                self.confirmed(s, power_dbm)
                found_power.append(s)
            if abs(speed - speed_cm_s) > 0.5:
                ctx.event("outside_write", s, param="WPNAV_SPEED", set_cm_s=speed_cm_s, found_cm_s=speed,
                          action="set back")
                try:
                    await b.set_param(s, "WPNAV_SPEED", speed_cm_s, 1)
                except LinkError as exc:
                    ctx.event("reread_failed", s, error=str(exc))
        if found_power:
            self.watch("move", found_power)

    # ------------------------------------------------------------------ moves
    def plan_moves(self, sysids: Sequence[int], measured_m: NDArray[np.float64], setpoints_m: NDArray[np.float64],
                   planned_w: NDArray[np.float64], sampled_wall_s: NDArray[np.float64],
                   extra_latency_s: float = 0.0) -> dict[int, MovePlan]:
        """Each vehicle's :class:`~controller.flight.power_policy.MovePlan` for this iteration.

        ``sampled_wall_s``: when each of ``measured_m`` was sampled (``time.monotonic()``); the
        vehicle has flown on since, and flies on until the setpoint arrives (about one poll later).
        """
        ctx = self.ctx
        planned = np.asarray(planned_w, dtype=float).reshape(-1)
        ages = time.monotonic() - np.asarray(sampled_wall_s, dtype=float)
        poll_s = ctx.cfg.control_period_s / POLLS_PER_PERIOD
        g2 = self.fading_g2(len(sysids))
        plans = {}
        for k, s in enumerate(sysids):
            age_s = float(ages[k]) * ctx.clock.time_scale if np.isfinite(ages[k]) else 1.0
            latency_s = age_s + poll_s + extra_latency_s
            # GUIDED keeps flying to the last setpoint: during the latency a vehicle covers at most the
            # distance left to it; speeds beyond the mission's limit are telemetry artefacts
            leg = self.legs.get(s)
            left_m = float(np.linalg.norm(leg[1] - measured_m[k])) if leg is not None else math.inf
            speed = min(self.speed.speed_m_s.get(s, 0.0), ctx.mission.safety.max_speed_m_s)
            stop_m = stopping_distance_m(speed, latency_s, self.accel_m_s2.get(s, DEFAULT_ACCEL_M_S2), left_m=left_m)
            plan = self.power.plan_move(measured_m[k], setpoints_m[k], self.in_force_w(s), float(planned[k]),
                                        self.power_dbm.get(s, ctx.mission.radio.p_max_dbm), stopping_m=stop_m, g2=g2[k])
            plan.detail["stopping_m"] = stop_m
            if plan.shortened:
                ctx.event("move_shortened", s, by_m=round(float(np.linalg.norm(setpoints_m[k] - plan.setpoint_m)), 3),
                          **{key: round(v, 3) for key, v in plan.detail.items()})
            plans[s] = plan
        return plans

    def slot_safe_w(self, sysids: Sequence[int], setpoints_m: NDArray[np.float64],
                    planned_w: NDArray[np.float64]) -> NDArray[np.float64]:
        """Under spatial reuse, the planned powers (W) capped so that every slot's SI sum stays under
        ``I_th`` about the setpoints (mission ENU m; :func:`controller.optim.reuse_planner.slot_safe_commands`);
        unchanged under TDMA. Lowering a slot member only lowers its slot's sums, so the per-transmitter
        path rule applied after this keeps the slot caps too, to the setpoints' arrival tolerance."""
        ctx = self.ctx
        planned = np.asarray(planned_w, dtype=float).reshape(-1)
        slot_rule = getattr(ctx.planner, "power_commands", None)
        if slot_rule is None:
            return planned
        current_w = np.asarray(dbm_to_w(np.array([self.power_dbm.get(s, ctx.mission.radio.p_max_dbm) for s in sysids])),
                               dtype=float).reshape(-1)
        rule = slot_rule(setpoints_m, planned, current_w, ctx.cfg.arrival_tolerance_m, self.power.deadband_db,
                         self.power.raise_deadband_db)
        return planned if rule is None else np.minimum(planned, np.asarray(rule[1], dtype=float).reshape(-1))

    async def order_moves(self, sysids: Sequence[int], measured_m: NDArray[np.float64],
                          sampled_wall_s: NDArray[np.float64], setpoints_m: NDArray[np.float64],
                          planned_w: NDArray[np.float64]) -> MoveOrder:
        """The caps on the whole leg: decreases a leg needs confirmed before its setpoint goes out (a
        vehicle whose decrease is unconfirmed holds), increases sent with the setpoints."""
        ctx = self.ctx
        targets = np.array(setpoints_m, dtype=float, copy=True)
        planned_w = self.slot_safe_w(sysids, targets, planned_w)
        plans = self.plan_moves(sysids, measured_m, targets, planned_w, sampled_wall_s)
        first = {s: float(p.write_dbm) for s, p in plans.items() if p.write_first and p.write_dbm is not None}
        if first:
            # a vehicle still moving flies on while its decrease is confirmed: its leg is widened by
            # the distance it covers in the longest recent write round trip
            ahead = self.plan_moves(sysids, measured_m, targets, planned_w, sampled_wall_s,
                                    extra_latency_s=self.write_s)
            first = {s: float(w) for s in first if (w := ahead[s].write_dbm) is not None}
        held = await self.write_confirmed(first) if first else set()
        start = measured_m
        if first:
            # the vehicles flew on while the decreases were confirmed: plan again from where they are
            # now; one that would need a further decrease holds this iteration
            start, ages = ctx.backend.positions(sysids)
            plans = self.plan_moves(sysids, start, targets, planned_w, time.monotonic() - ages)
            again = {s for s, p in plans.items() if p.write_first and p.write_dbm is not None}
            for s in sorted(again - held):
                ctx.event("move_held", s, reason="the leg from the position after the power write needs less power")
            held |= again
        # the power each vehicle flies this iteration (a held one keeps what may be in force)
        power_dbm = np.array([float(w_to_dbm(self.in_force_w(s) if s in held else plans[s].flown_w))
                              for s in sysids])
        later = {s: float(p.write_dbm) for s, p in plans.items()
                 if not p.write_first and p.write_dbm is not None and s not in held}
        go = [j for j, s in enumerate(sysids) if s not in held and s in self.fleet.active]
        out = targets.copy()
        for j, s in enumerate(sysids):
            if s in held or s not in self.fleet.active:
                # holds its last setpoint, on the leg its power was written for
                out[j] = self.legs.get(s, (start[j], start[j], 0.0))[1]
            else:
                out[j] = plans[s].setpoint_m
                self.legs[s] = (start[j].copy(), out[j].copy(), plans[s].detail["stopping_m"])
        return MoveOrder(setpoints_m=out, power_dbm=power_dbm, later=later, go=go)

    def summary(self) -> dict[str, Any]:
        """The ``caps_in_flight`` block of the result JSON."""
        return {**self.cap_watch.summary(), "tracking_margin_m": self.power.margin_m,
                "tracking_observed_max_m": self.power.tracking.observed_max_m}

