"""Fly a relay mission over MAVLink: the closed control loop, from pre-flight to the end action.

One job: build one flight's parts on its :class:`~controller.flight.context.FlightContext` and run
them in order on one asyncio event loop: pre-flight (:mod:`controller.flight.preflight`), the
iterations of Algorithm 1 on telemetry (:mod:`controller.flight.iteration`) until convergence
(:mod:`controller.flight.convergence`) or the iteration cap, then the end action
(:mod:`controller.flight.ending`). Before any link opens the planner evaluates iteration 0 on the
mission, so a mission ``skyrelay sim`` rejects never arms a vehicle. Any exception or cancellation
(Ctrl-C, SIGTERM) first gives every vehicle this loop armed or took over the safe stop, then
propagates; every way out names the vehicles left flying. docs/ARCHITECTURE.md draws the data flow.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from controller.core.errors import InputError, RuntimeFailure
from controller.flight.caps_flight import CapsFlight
from controller.flight.clock import FlightClock
from controller.flight.context import Custody, FlightContext, FlightRecord
from controller.flight.convergence import Convergence
from controller.flight.ending import Ending
from controller.flight.events import EventBus
from controller.flight.fleet import FleetState
from controller.flight.guard import Guard, VehicleLost
from controller.flight.iteration import ControlIteration, search_from
from controller.flight.observers import IterationRecord, MissionObserver
from controller.flight.other_gcs import OtherGcsPolicy
from controller.flight.preflight import TELEMETRY_RATE_HZ, Preflight
from controller.flight.radio_estimation import RadioEstimation
from controller.flight.reattach import Reattach
from controller.flight.worker_process import WorkerProcess
from controller.links.base import LinkBackend, LinkError, MissionAbort
from controller.model.mission import Mission, VehicleLink
from controller.optim.flow_search import FlowPlanner
from controller.optim.iteration import IterationResult
from controller.optim.planner import Planner
from controller.optim.reuse_planner import make_planner

__all__ = ["TELEMETRY_RATE_HZ", "MissionLoop", "VehicleLost"]


class MissionLoop:
    """Fly ``mission`` through ``backend``; see the module docstring for the sequence.

    Parameters
    ----------
    mission:
        The validated mission (positions mission ENU m).
    backend:
        A not yet connected link backend; its ``on_event`` is taken over by the loop.
    links:
        One link per vehicle (URL and expected system id), in any order.
    time_scale:
        Vehicle seconds per wall second: the embedded mock's speedup, 1 for real vehicles.
    observers:
        Receive start, events, iterations and the result.
    planner:
        The planner to use; :func:`controller.optim.reuse_planner.make_planner` of the mission by default.
    max_iterations:
        Iteration cap; ``mission.planner.max_iterations`` by default.
    """

    def __init__(self, mission: Mission, backend: LinkBackend, links: Sequence[VehicleLink], *,
                 time_scale: float = 1.0, observers: Sequence[MissionObserver] = (),
                 planner: Planner | None = None, max_iterations: int | None = None) -> None:
        clock = FlightClock(mission.vehicles, time_scale)
        self.mission = mission
        self.backend = backend
        self.links = list(links)
        self.planner = planner if planner is not None else make_planner(mission)
        self.max_iterations = int(max_iterations or mission.planner.max_iterations)
        self.chain: tuple[int, ...] = tuple(mission.uav_sysids)
        self.record = FlightRecord()
        self.bus = EventBus(clock, self.record.events, observers)
        self.guard = Guard(backend, lambda: clock.heartbeat_timeout_wall_s)
        #: The flow search and the channel fit run in a worker process (worker_process's docstring says why).
        self.worker = WorkerProcess()
        self.custody = Custody()
        self.ctx = ctx = FlightContext(mission=mission, backend=backend, clock=clock, event=self.bus, guard=self.guard,
                                       planner=self.planner, worker=self.worker, chain=self.chain,
                                       custody=self.custody, record=self.record)
        self.fleet = FleetState(ctx)
        #: the interference caps on the whole path: power writes and telemetry samples of every phase
        self.caps = CapsFlight(ctx, self.fleet, refresh_channel=lambda: self.radio.refresh())
        #: the channel learned from the relays' radio reports (radio.estimation)
        self.radio = RadioEstimation(ctx, self.caps)
        #: the first other ground station a link reported (vehicles.other_gcs decides what follows)
        self.other_gcs = OtherGcsPolicy(mission.vehicles, backend, self.bus)
        self.preflight = Preflight(ctx, self.links, self.caps, self.other_gcs)
        self.reattach = Reattach(ctx, self.fleet, self.preflight, self.caps)
        self.ending = Ending(ctx, self.fleet, self.caps, self.preflight, self.radio)
        self.control = ControlIteration(ctx, self.bus, self.fleet, self.reattach, self.caps, self.radio,
                                        self.other_gcs)
        #: vehicles of this run still armed in the air when it ended (Ending.left_flying)
        self.left_flying: list[dict[str, Any]] = []
        clock.start()

    # ------------------------------------------------------------------ what tests and callers read
    @property
    def clock(self) -> FlightClock:
        return self.ctx.clock

    @property
    def time_scale(self) -> float:
        return self.ctx.clock.time_scale

    @property
    def observers(self) -> list[MissionObserver]:
        return self.bus.observers

    @property
    def events(self) -> list[dict[str, Any]]:
        return self.record.events

    @property
    def iterations(self) -> list[IterationRecord]:
        return self.record.iterations

    @property
    def planner_results(self) -> list[IterationResult]:
        return self.record.planner_results

    @property
    def initial_evaluation(self) -> dict[str, Any] | None:
        return self.record.initial_evaluation

    @property
    def power_dbm(self) -> dict[int, float]:
        """The power parameter last read back per vehicle (dBm)."""
        return self.caps.power_dbm

    @property
    def active(self) -> list[int]:
        """The vehicles in the chain now (chain order)."""
        return self.fleet.active

    @property
    def lost(self) -> set[int]:
        return self.fleet.lost

    def event(self, kind: str, sysid: int | None = None, **detail: Any) -> None:
        """Record an event (and pass it to the observers)."""
        self.bus(kind, sysid, **detail)

    # ------------------------------------------------------------------ the flight
    async def _iterate(self) -> bool:
        """The iterations up to convergence or the cap; whether they converged."""
        self.event("phase", phase="iterate", max_iterations=self.max_iterations)
        listen_s = float(self.mission.radio.listen_s)
        rule = Convergence(self.mission.planner.epsilon_bps,
                           math.ceil(listen_s / float(self.mission.vehicles.control_period_s) - 1e-9))
        for k in range(1, self.max_iterations + 1):
            record, result = await self.control.fly(k)
            self.record.iterations.append(record)
            self.record.planner_results.append(result)
            self.bus.iteration(record, result)
            held = any(e.get("kind") == "move_held" for e in record.events)
            en_route = bool(getattr(self.planner, "en_route", False))
            if rule.update(record.sysids, record.max_flow_bps, float(result.step_m), held=held, en_route=en_route,
                           learning=self.radio.applied):
                return True
            if rule.listening == rule.listen_iterations:
                # converged: the reports heard at the placement narrow the caps' margins, so hold and listen
                self.event("listen", iteration=k, iterations=rule.listen_iterations, listen_s=listen_s,
                           reports=self.radio.estimate.reports)
        return rule.converged  # the cap came first; converged if it cut a listen short

    async def run(self) -> dict[str, Any]:
        """Fly the mission; return the result JSON (see :meth:`Ending.result_json`)."""
        self.bus.started(self.mission, self.chain, self.backend.name)
        watchdog: asyncio.Task[None] | None = None
        out: dict[str, Any] | None = None
        started = False  # past the check of the mission itself: later input errors are the planner's
        try:
            # everything skyrelay sim validates (iteration 0 on the mission), before any link opens
            self.planner.evaluate(np.asarray(self.mission.uav_initial_m, dtype=float), iteration=0)
            started = True
            if isinstance(self.planner, FlowPlanner) or self.radio.enabled:
                self.worker.start()  # the worker's imports overlap the take-off
            initial_evaluation, initial = await self.preflight.run()
            self.record.initial_evaluation = initial_evaluation
            self.record.planner_results.append(initial)
            # from here on a vehicle that falls silent is lost (before, silence is an error)
            watchdog = asyncio.create_task(self.guard.watchdog())
            if isinstance(self.planner, FlowPlanner) and self.planner.needs_prepare:
                # the flow planner's search (a second or more) before the first leg, over the margin
                # each iteration plans over
                measured, _ = self.backend.positions(list(self.active))
                await search_from(self.ctx, self.planner, measured, self.caps.power.margin_m)
            out = await self.ending.finish(await self._iterate())
            # nobody left behind silently: who is still armed in the air, where and why (skyrelay run
            # names them last and exits EXIT_LEFT_FLYING for one the mission did not ask to stay up)
            self.left_flying = out["left_flying"] = self.ending.left_flying()
            self.bus.finished(out)
            return out
        except asyncio.CancelledError as exc:
            # `skyrelay run` cancels with the signal's name as the message; a bare cancel has none
            cause = exc.args[0] if exc.args and isinstance(exc.args[0], str) else None
            if cause:
                self.event("interrupted", signal=cause)
            else:
                self.event("interrupted")
            await asyncio.shield(self.ending.safe_stop(f"interrupted by {cause}" if cause else "interrupted"))
            raise
        except BaseException as exc:
            # any error, not only a link's: a planner ValueError, an OverflowError, a KeyboardInterrupt
            text = str(exc) if isinstance(exc, (LinkError, MissionAbort)) else f"{type(exc).__name__}: {exc}"
            self.event("abort", error=text)
            await asyncio.shield(self.ending.safe_stop(text))
            if started and isinstance(exc, InputError):
                # the mission passed its own check: what the planner could not use came from telemetry
                raise RuntimeFailure(f"the planner failed on the measured telemetry ({exc}); the vehicles "
                                     "were stopped safely") from exc
            raise
        finally:
            self.reattach.cancel()
            self.worker.close()
            if watchdog is not None:
                watchdog.cancel()
            if out is None:  # every other way out: the same account, before the links close
                self.left_flying = self.ending.left_flying()
                if self.left_flying:
                    self.event("left_flying", vehicles=self.left_flying)
            await self.backend.close()
