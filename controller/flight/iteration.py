"""One control iteration of Algorithm 1 over MAVLink, from telemetry to the period's end.

One job: :meth:`ControlIteration.fly`. The chain first (rejoins, another station, losses, modes,
health, re-attachments), the stray transmitters; then positions from telemetry (never from the
plan), the learned channel, ``planner.advance(measured_m)``, each target clipped
(:func:`controller.optim.safety.clip_setpoint`, clips logged as events) and kept clear of the
out-of-chain vehicles that may still fly, the moves ordered by the caps (a power decrease the leg
needs confirmed before the setpoint, a vehicle whose decrease is unconfirmed holds), the setpoints
and the other power writes sent, and the wait, sampling the caps at every telemetry poll, until
every vehicle is within ``arrival_tolerance_m`` of its setpoint or the control period has passed.
The period ends with every power and speed read back. Positions are mission ENU metres.
"""

from __future__ import annotations

import asyncio
import math
import re
import time
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from controller.core.units import dbm_to_w
from controller.flight.caps_flight import CapsFlight
from controller.flight.context import FlightContext
from controller.flight.events import EventBus
from controller.flight.fleet import FleetState, keep_clear
from controller.flight.observers import IterationRecord
from controller.flight.other_gcs import OtherGcsPolicy
from controller.flight.radio_estimation import RadioEstimation
from controller.flight.reattach import Reattach
from controller.flight.strays import StrayTransmitters
from controller.links.base import LinkError
from controller.optim.flow_search import FlowPlanner
from controller.optim.iteration import IterationResult
from controller.optim.safety import clip_setpoint, clip_to_box
from controller.record.report import evaluate_configuration

__all__ = ["ControlIteration", "search_from"]


async def search_from(ctx: FlightContext, planner: FlowPlanner, measured_m: NDArray[np.float64],
                      hold_margin_m: float) -> None:
    """The flow planner's whole search from the measured positions ``measured_m`` (mission ENU m),
    planning the caps over ``hold_margin_m`` (m), in the worker process: off the event loop, so
    heartbeats, telemetry and the watchdog keep running while the vehicles hover. The log records
    where it started and the margin it planned over (a replay of the flight log repeats it)."""
    planner.set_hold_margin(hold_margin_m)
    ctx.event("phase", phase="plan_search")
    ctx.event("search_from", from_m=np.asarray(measured_m).tolist(), hold_margin_m=hold_margin_m)
    await ctx.worker.prepare(planner, measured_m)


class ControlIteration:
    """The iterations of one flight; each :meth:`fly` is one (see the module docstring)."""

    def __init__(self, ctx: FlightContext, bus: EventBus, fleet: FleetState, reattach: Reattach,
                 caps: CapsFlight, radio: RadioEstimation, other_gcs: OtherGcsPolicy) -> None:
        self.ctx = ctx
        self.bus = bus
        self.fleet = fleet
        self.reattach = reattach
        self.caps = caps
        self.radio = radio
        self.other_gcs = other_gcs
        self.strays = StrayTransmitters(ctx, fleet, caps)

    def check_chain(self) -> None:
        """Who is in the chain for this iteration: rejoins, the other-station policy, losses, modes,
        health, re-attachments started."""
        fleet = self.fleet
        fleet.rejoin()
        self.other_gcs.check()
        fleet.check_losses()
        fleet.check_modes()
        fleet.check_health()
        self.reattach.start()

    async def fly(self, k: int) -> tuple[IterationRecord, IterationResult]:
        """Fly iteration ``k`` (1, 2, ...); its record and the planner's result."""
        ctx, fleet, caps, radio = self.ctx, self.fleet, self.caps, self.radio
        b, cfg, box, planner = ctx.backend, ctx.cfg, ctx.mission.safety, ctx.planner
        self.bus.start_iteration()
        self.check_chain()
        # controller CPU: the loop thread's, less the receive path that runs in the same window
        cpu0, wall0, rx0 = time.thread_time(), time.monotonic(), b.receive_cpu_s

        self.strays.update()
        sysids = list(fleet.active)
        measured, ages = b.positions(sysids)
        # when each position was sampled (wall): the planner step below takes time while vehicles fly
        sampled = time.monotonic() - ages
        # The trajectory step holds the max-min powers of the measured placement (every UAV at its
        # cap: Planner.step's default, what Planner.run passes); the powers the vehicles transmit
        # (min-power stage, deadband) are an output of the iteration, not the step's input.
        await radio.refresh(measured, sysids)
        hold_margin_m = math.nan
        if isinstance(planner, FlowPlanner):
            # the flow planner plans the caps over the tracking margin the power rule holds them over
            hold_margin_m = caps.power.margin_m
            if planner.needs_search(measured):
                # the whole search again (a vehicle lost or back, a stray transmitter), as before the
                # first leg (search_from sets the margin too)
                await search_from(ctx, planner, measured, hold_margin_m)
            else:
                planner.set_hold_margin(hold_margin_m)
        cpu_plan = time.thread_time()
        result = planner.advance(measured)
        planner_cpu_s = time.thread_time() - cpu_plan

        period = cfg.control_period_s
        setpoints, clips = clip_setpoint(measured, result.uav_positions_m, box, period)
        for text in clips:
            ctx.event("clip", detail=_name_vehicles(text, sysids))
        # vehicles out of the chain that may still fly stay obstacles (last position, growing radius)
        obstacles_m, radii_m = fleet.obstacles()
        if obstacles_m.size:
            setpoints, pushes = keep_clear(setpoints, obstacles_m, radii_m, box.min_separation_m)
            setpoints = clip_to_box(setpoints, box)
            for i, obstacle, d in pushes:
                ctx.event("clip", detail=f"vehicle {i} (sysid {sysids[i]}): {d:.2f} m from an out-of-chain "
                          f"vehicle's last position, pushed to {box.min_separation_m + radii_m[obstacle]:.2f} m")
        # the caps on the whole leg (caps_flight, power_policy): decreases a leg needs confirmed before
        # its setpoint goes out, a vehicle whose decrease is unconfirmed holds; increases go with it
        order = await caps.order_moves(sysids, measured, sampled, setpoints, result.uav_power_w)
        setpoints, new_dbm, later, go = order.setpoints_m, order.power_dbm, order.later, order.go

        # setpoints are fire-and-forget: this is the cost of converting, encoding and sending them all
        try:
            await b.goto_many([sysids[j] for j in go], setpoints[go])
        except LinkError as exc:
            ctx.event("send_error", error=str(exc))
        for s, dbm in later.items():
            caps.sent(s, dbm)
        params_task = asyncio.ensure_future(ctx.guard.each(
            list(later),
            lambda s: b.set_param(s, cfg.power_param, later[s], cfg.power_param_component)))
        await asyncio.sleep(0)  # let every PARAM_SET go out before the clock stops
        cpu_s = time.thread_time() - cpu0 - (b.receive_cpu_s - rx0)
        wall_s = time.monotonic() - wall0
        # the PARAM_VALUE round trips overlap with the vehicles' flight to their setpoints
        arrived = await caps.wait_arrival(sysids, setpoints, ctx.clock.wall(period), cfg.arrival_tolerance_m,
                                          phase="move", iteration=k)
        # a failed write keeps the last confirmed power in power_dbm (and the write as possibly in
        # force in the policy), so the next iteration writes again
        for s, readback in fleet.split_failures(await params_task, retry_later="power_write_failed").items():
            caps.confirmed(s, float(readback))
        # every power and speed the plan relies on, read back: another writer's value is the one in force
        await caps.reread([s for s in sysids if s in fleet.active], written=list(later))

        alive_ids = [s for s in sysids if s in fleet.active]
        readback = np.array([caps.power_dbm[s] for s in sysids])
        # what the chain carries where it is at the end of the period, with the powers read back
        # (the iteration's max_flow_bps is the plan's, at its targets with its powers)
        here_m, _ = b.positions(sysids)
        measured_flow = (float(evaluate_configuration(ctx.mission, here_m, np.asarray(dbm_to_w(readback)))
                               ["max_flow_bps"]) if np.isfinite(here_m).all() else math.nan)
        reported_flow = (radio.reported_max_flow_bps(sysids, here_m, np.asarray(dbm_to_w(readback)))
                         if radio.enabled else math.nan)
        margin = float(getattr(result, "worst_margin_db", math.nan))
        record = IterationRecord(
            iteration=k, mission_time_s=ctx.clock.mission_time_s(), sysids=tuple(sysids), measured_m=measured,
            target_m=np.asarray(result.uav_positions_m, dtype=float), setpoint_m=setpoints,
            power_dbm=new_dbm, readback_power_dbm=readback, max_flow_bps=float(result.max_flow_bps),
            lambda2=float(result.lambda2), worst_margin_db=margin, alive=len(alive_ids),
            n_vehicles=len(ctx.chain), arrived=bool(arrived), controller_cpu_s=cpu_s,
            controller_wall_s=wall_s, planner_cpu_s=planner_cpu_s, events=list(self.bus.iteration_events),
            flown_worst_margin_db=caps.cap_watch.iterations.get(k, math.inf),
            measured_max_flow_bps=measured_flow, reported_max_flow_bps=reported_flow,
            radio_gains_db=radio.gains_view(sysids, here_m),
            hold_margin_m=hold_margin_m,
        )
        return record, result


_VEHICLE_INDEX = re.compile(r"(?<=vehicle )\d+|(?<=vehicles )\d+|(?<= and )\d+")


def _name_vehicles(text: str, sysids: Sequence[int]) -> str:
    """safety.clip_setpoint names vehicles by chain index; add their system ids for the log."""

    def sub(m: re.Match[str]) -> str:
        i = int(m.group(0))
        return f"{i} (sysid {sysids[i]})" if 0 <= i < len(sysids) else m.group(0)

    return _VEHICLE_INDEX.sub(sub, text)
